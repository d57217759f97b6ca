"""The cell screen in a real headless browser (Debian's chromium driven by Playwright), as an operator uses it.

A server killed mid-run, Abort against a dead server, a run started by the physical button seen on a second
page, each ending's banner, the start confirmation (and hold-to-start), and the decision's layout at
1280x800, 800x480 and a 390 px phone, measured with element bounding boxes — for a one-emitter tool and for
a two-emitter torch whose axis, σ, verify change and drift over time the screen shows.
"""

from __future__ import annotations

import math
import shutil
import signal
import time

import can
import numpy as np
import pytest
import yaml

from app.config import load_config
from app.hmi.can_button import ButtonListener
from app.hmi.service import CellService
from app.tool_frame import axis_angle_rad, tool_pose
from tests.conftest import ROOT, merge_config, skip_unless
from tests.hmi_support import ThreadServer, free_port, start_serve, try_state, until

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = skip_unless(CHROMIUM is not None, "Debian's chromium is not installed (make test installs it)")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
SIZES = {"1280x800": (1280, 800), "800x480": (800, 480), "phone": (390, 844)}
PANEL_DIAGONAL_MM = 10 * 25.4  # the 10" panel the banner must be readable on from 2 m
TORCH = ROOT / "configs" / "mock-torch.yaml"
WARN = "rgb(232, 166, 0)"  # screen.css --warn: abnormal, not an alarm
DECISION = ("#banner-title", "#tcp", "#change-line", "#gates", "#accept", "#reject", "#countdown", "#abort")


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


def _page(browser, url: str, size=(1280, 800)):
    page = browser.new_page(viewport={"width": size[0], "height": size[1]}, bypass_csp=True)
    page.goto(url)
    return page


def _live(page) -> None:
    page.wait_for_function("document.body.dataset.conn === 'live'", timeout=10_000)


def _banner(page) -> dict:
    return page.evaluate("""() => {
        const b = getComputedStyle(document.getElementById('banner'));
        return {title: document.getElementById('banner-title').textContent,
                detail: document.getElementById('banner-detail').textContent,
                icon: document.getElementById('banner-icon').textContent,
                look: [b.backgroundColor, b.borderBottomStyle, b.borderBottomColor, b.borderImageSource].join('|'),
                state: document.body.dataset.state};
    }""")


def _config(make_config, tmp_path, name: str, overrides: dict | None = None, cell: str | None = None):
    """The mock cell with overrides, its storage (and controller) that of ``cell`` (default: its own)."""
    store = tmp_path / (cell or name)
    doc = {"storage": {"capture_dir": str(store / "runs"), "history_db": str(store / "h.sqlite")}, **(overrides or {})}
    return load_config(make_config(doc, name=f"{name}.yaml"))


def _cell(make_config, tmp_path, name: str, overrides: dict | None = None, **kw) -> ThreadServer:
    return ThreadServer(CellService(_config(make_config, tmp_path, name, overrides), **kw))


def _torch(tmp_path, name: str, overrides: dict | None = None):
    """The two-emitter torch cell (configs/mock-torch.yaml) with its storage (and controller) under tmp_path."""
    doc = merge_config(yaml.safe_load(TORCH.read_text()), overrides or {})
    store = tmp_path / "torch"
    doc["storage"] = {"capture_dir": str(store / "runs"), "history_db": str(store / "h.sqlite")}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(path)


def _resize(page, w: int, h: int) -> None:
    """The same page on another panel size (as a fresh page there: scrolled to the top)."""
    page.set_viewport_size({"width": w, "height": h})
    page.evaluate("window.scrollTo(0, 0)")


def _fits(page, name: str, w: int, h: int, selectors) -> dict:
    """Every element shown and inside the viewport: the decision needs no scrolling. Returns the boxes."""
    boxes = page.evaluate("""(sels) => Object.fromEntries(sels.map((s) => {
        const r = document.querySelector(s).getBoundingClientRect();
        return [s, {x: r.x, y: r.y, width: r.width, height: r.height}];
    }))""", list(selectors))  # one round trip for all of them, at the page's scroll position 0
    assert page.evaluate("window.scrollY") == 0
    for sel, box in boxes.items():
        assert box["height"] > 0, f"{name}: {sel} is not shown"
        assert box["x"] >= 0 and box["y"] >= 0 and box["x"] + box["width"] <= w + 0.5 \
            and box["y"] + box["height"] <= h + 0.5, f"{name}: {sel} is outside the viewport: {box}"
    assert page.evaluate("document.scrollingElement.scrollWidth") <= w, f"{name}: wider than the screen"
    return boxes


def test_server_killed_mid_run_shows_lost_then_recovers_and_reports_the_lost_run(browser, make_config, tmp_path):
    from playwright.sync_api import expect

    config = make_config({"robot": {"realtime_factor": 0.1}})
    port = free_port()
    proc = start_serve(config, port)
    page = _page(browser, f"http://127.0.0.1:{port}/")
    try:
        _live(page)
        page.wait_for_function("navigator.serviceWorker.controller !== null", timeout=10_000)
        page.click("#calibrate")
        page.click("#confirm-start")
        expect(page.locator("#banner-title")).to_have_text("Robot moving", timeout=30_000)
        run_id = try_state(port)["run_id"]
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        t_kill = time.monotonic()
        expect(page.locator("#banner-title")).to_have_text("Connection lost", timeout=2_000)  # within 2 s
        assert time.monotonic() - t_kill < 2.0
        expect(page.locator("#sb-conn")).to_contain_text("connection lost")
        expect(page.locator("#calibrate")).to_be_disabled()

        # Abort on the dead page: it says at once that it tries, then that the stop could not be sent
        page.click("#abort")
        notice = page.locator("#abort-notice")
        expect(notice).to_contain_text("could not be sent", timeout=5_000)
        expect(notice).to_contain_text("emergency stop")
        assert "error" in notice.get_attribute("class")

        page.reload()  # the page itself still comes up (from its service worker), still saying it is lost
        expect(page.locator("#banner-title")).to_have_text("Connection lost", timeout=5_000)

        proc = start_serve(config, port)  # the server comes back: the page recovers by itself
        expect(page.locator("#banner-title")).to_have_text("Ready", timeout=10_000)
        expect(page.locator("#lost-notice")).to_contain_text(f"Run #{run_id}", timeout=5_000)
        expect(page.locator("#lost-notice")).to_contain_text("lost")
        expect(page.locator("#calibrate")).to_be_enabled()
    finally:
        page.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)


def test_a_button_run_seen_on_a_second_page_shows_no_stale_data(browser, make_config, tmp_path):
    from playwright.sync_api import expect

    srv = _cell(make_config, tmp_path, "button")
    service = srv.service
    # slow enough (about 10 s of wall time) that both pages are read while it still moves, on a loaded machine
    slow = load_config(make_config({"robot": {"realtime_factor": 0.3}, "storage": {
        "capture_dir": str(tmp_path / "button" / "runs"), "history_db": str(tmp_path / "button" / "h.sqlite")}},
        name="button-slow.yaml"))
    bus = can.Bus(interface="virtual", channel=f"tcpcal-browser-{id(srv)}", receive_own_messages=False)
    listener = ButtonListener(can.Bus(interface="virtual", channel=f"tcpcal-browser-{id(srv)}"), 0x7E0, service)
    first, second = _page(browser, srv.url), _page(browser, srv.url, SIZES["800x480"])
    try:
        service.start()
        service.wait_for({"awaiting_decision"}, 60)
        service.decide(True)
        service.wait_for({"written"}, 60)
        for page in (first, second):
            expect(page.locator("#banner-title")).to_have_text("Written", timeout=5_000)
            expect(page.locator("#gates")).to_contain_text("pass")
        old_id = service.state()["run_id"]
        service.loaded = slow  # the same cell, slowed so that its next run can be watched
        bus.send(can.Message(arbitration_id=0x7E0, data=[1], is_extended_id=False))  # the physical button
        until(lambda: service.state()["run_id"] not in (None, old_id), "the button's run")
        new_id = service.state()["run_id"]
        for page in (first, second):
            expect(page.locator("#banner-title")).to_have_text("Robot moving", timeout=10_000)
            expect(page.locator("#progress-title")).to_contain_text(f"Run #{new_id}")
            expect(page.locator("#progress-title")).to_contain_text("button")
            expect(page.locator("#result-panel")).to_be_hidden()
            assert page.locator("#gates tbody tr").count() == 0
            assert page.locator("#tcp tbody tr").count() == 0
            assert page.locator("#residuals rect").count() == 0  # no residual bars of the previous run
            assert "✓ pass" not in page.locator("#main").inner_text()  # no green marks of the previous run
            assert "interrupted" not in page.inner_text("body").lower()
        until(lambda: service.state()["current"]["tips"], "a capture of the new run")
        expect(first.locator("#plate circle, #plate path").first).to_be_attached(timeout=10_000)
    finally:
        service.abort()
        listener.close()
        bus.shutdown()
        first.close()
        second.close()
        srv.close()


def test_each_ending_has_its_own_banner_and_abort_tells_the_truth(browser, make_config, tmp_path):
    from playwright.sync_api import expect

    looks = {}
    ok = _cell(make_config, tmp_path, "ok")
    page = _page(browser, ok.url, SIZES["800x480"])
    try:
        _live(page)
        # the start needs the confirmation: one tap does not move the robot
        page.click("#calibrate")
        dialog = page.locator("#confirm")
        expect(dialog).to_be_visible()
        poses = ok.service.state()["screen"]["poses_max"]
        expect(page.locator("#confirm-text")).to_have_text(
            f"The robot will move to {poses} poses over the plate. Clear the cell.")
        time.sleep(0.3)
        assert ok.service.state()["run"] == 0
        page.click("#confirm-cancel")
        expect(dialog).to_be_hidden()
        assert ok.service.state()["run"] == 0
        for decision, want in (("#accept", "Written"), ("#reject", "Rejected")):
            page.click("#calibrate")
            page.click("#confirm-start")
            try:
                expect(page.locator("#banner-title")).to_have_text("Your decision", timeout=30_000)
            except AssertionError as exc:  # say what the run itself reported, not only what the screen showed
                raise AssertionError(f"{exc}\nthe run: {ok.service.state()['current']}") from None
            page.click(decision)
            expect(page.locator("#banner-title")).to_have_text(want, timeout=30_000)
            looks[want] = _banner(page)
        assert ok.service.state()["last_calibration"]["status"] == "ok"

        for name, overrides, want in (("failed", {"gates": {"max_sigma_mm": 0.001}}, "Failed checks"),
                                      ("fault", {"robot": {"fault_at_move": 6}}, "Fault"),
                                      ("abort", {"robot": {"realtime_factor": 0.1}}, "Aborted")):
            ok.service.loaded = _config(make_config, tmp_path, name, overrides, cell="ok")  # the same cell, changed
            page.click("#calibrate")
            page.click("#confirm-start")
            if want == "Aborted":
                expect(page.locator("#banner-title")).to_have_text("Robot moving", timeout=30_000)
                page.keyboard.press("Escape")  # Esc takes the same path as the Abort button
                expect(page.locator("#abort-notice")).to_contain_text("Robot stopped", timeout=30_000)
                assert "error" not in page.locator("#abort-notice").get_attribute("class")
            expect(page.locator("#banner-title")).to_have_text(want, timeout=60_000)
            looks[want] = _banner(page)
            if want == "Aborted":
                expect(page.locator("#banner-detail")).to_contain_text("robot stopped")
            if want == "Fault":
                expect(page.locator("#banner-detail")).to_contain_text("protective stop")
    finally:
        page.close()
        ok.close()
    assert len({v["look"] for v in looks.values()}) == len(looks), looks  # each ending looks different
    assert len({v["icon"] for v in looks.values()}) >= 4
    assert {v["state"] for v in looks.values()} == {"written", "rejected", "failed", "fault", "aborted"}


def test_hold_to_start_needs_the_hold(browser, make_config, tmp_path):
    from playwright.sync_api import expect

    srv = _cell(make_config, tmp_path, "hold", {"screen": {"start": "hold", "hold_s": 0.5}})
    page = _page(browser, srv.url)
    try:
        _live(page)
        page.click("#calibrate")  # a tap is not a hold
        time.sleep(0.8)
        assert srv.service.state()["run"] == 0
        expect(page.locator("#confirm")).to_be_hidden()
        box = page.locator("#calibrate").bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.down()
        until(lambda: srv.service.state()["run"] == 1, "the held button to start the run", timeout=10)
        page.mouse.up()
    finally:
        page.close()
        srv.close()


def test_the_decision_fits_at_every_size_and_the_banner_reads_from_2_m(browser, make_config, tmp_path):
    srv = _cell(make_config, tmp_path, "layout")
    srv.service.start()
    srv.service.wait_for({"awaiting_decision"}, 60)
    try:
        page = _page(browser, srv.url)
        try:
            page.wait_for_function("document.body.dataset.state === 'awaiting_decision'", timeout=10_000)
            page.wait_for_function("document.querySelectorAll('#gates tbody tr').length === 4", timeout=5_000)
            page.wait_for_function("document.getElementById('countdown').textContent !== ''", timeout=5_000)
            for name, (w, h) in SIZES.items():
                _resize(page, w, h)
                boxes = _fits(page, name, w, h, DECISION)
                gates = page.locator("#gates").inner_text()
                assert "Uncertainty" in gates and "mm" in gates and "µs" in gates and "pass" in gates
                # a one-emitter tool: no axis anywhere, not even empty fields
                for sel in ("#axis-line", "#axis-change-line", "#axis-history-panel"):
                    assert page.locator(sel).is_hidden(), f"{name}: {sel} shown for a one-emitter tool"
                main = page.locator("#main").inner_text()
                assert "Tool axis" not in main and "°" not in main, f"{name}: an axis shown for a one-emitter tool"
                assert page.locator("#change-line").inner_text().startswith("Change against the current TCP:")
                assert "Rejected automatically in" in page.locator("#countdown").inner_text()
                a, r = boxes["#accept"], boxes["#reject"]
                gap = max(r["y"] - (a["y"] + a["height"]), a["y"] - (r["y"] + r["height"]),
                          r["x"] - (a["x"] + a["width"]), a["x"] - (r["x"] + r["width"]))
                assert gap >= 40, f"{name}: Accept and Reject only {gap:.0f} px apart"
                assert min(a["height"], r["height"]) >= 60, f"{name}: buttons too small for a gloved hand"
                if name != "phone":  # a 10" panel at this resolution: capital letters >= 12 mm
                    px_per_mm = math.hypot(w, h) / PANEL_DIAGONAL_MM
                    cap_px = page.evaluate("""() => {
                        const t = document.getElementById('banner-title');
                        const ctx = document.createElement('canvas').getContext('2d');
                        ctx.font = getComputedStyle(t).font;
                        return ctx.measureText('H').actualBoundingBoxAscent;
                    }""")
                    assert cap_px / px_per_mm >= 12.0, f"{name}: banner letters {cap_px / px_per_mm:.1f} mm high"
                page.keyboard.press("Tab")  # keyboard use: the focus is visible
                outline = page.evaluate("getComputedStyle(document.activeElement).outlineStyle")
                assert outline != "none"
        finally:
            page.close()
    finally:
        srv.close()
    truth = np.asarray(srv.service.loaded.config.simulation.true_tcp_mm)
    assert np.all(np.abs(np.asarray(srv.service.state()["current"]["result"]["tcp_mm"]) - truth) < 0.3)


def _frame_decision_at_every_size(browser, srv: ThreadServer, cur: dict, loaded, gates: int):
    """A frame result awaiting the decision: its axis (and roll) against the truth, on the screen in words with
    its σ, and the decision still fitting at every size. Returns the page (at 800x480)."""
    cfg = loaded.config
    truth = tool_pose(cfg.simulation.true_emitters_m(cfg.tool), cfg.tool.tool_model()).rotation[:, 2]
    sigma, roll = cur["axis_sigma_deg"], cur["roll_sigma_deg"]
    assert np.degrees(axis_angle_rad(np.asarray(cur["axis"]), truth)) <= 3 * sigma
    assert abs(cur["axis_tilt_deg"] - np.degrees(np.arccos(truth[2]))) <= 3 * sigma
    page = _page(browser, srv.url)
    try:
        page.wait_for_function("document.body.dataset.state === 'awaiting_decision'", timeout=10_000)
        page.wait_for_function(f"document.querySelectorAll('#gates tbody tr').length === {gates}", timeout=5_000)
        page.wait_for_function("document.getElementById('countdown').textContent !== ''", timeout=5_000)
        line = page.locator("#axis-line").inner_text()
        assert line.startswith(f"Tool axis: tilted {cur['axis_tilt_deg']:.2f}° ± "), line
        assert float(line.split("± ")[1].split("°")[0]) == pytest.approx(sigma, rel=0.05), line
        if roll is None:  # two emitters: no roll, not even an empty field
            assert line.endswith("° (1σ) from the flange z") and "roll" not in line, line
        else:
            assert float(line.split("roll ± ")[1].split("°")[0]) == pytest.approx(roll, rel=0.05), line
            assert line.endswith("° (1σ)"), line
        assert page.locator("#axis-change-line").is_hidden()  # a calibration has no axis change
        gate = page.locator("#gates tr", has_text="Axis uncertainty").inner_text()
        assert "°" in gate and "≤ 0.20°" in gate and "pass" in gate, gate
        assert page.locator("#gates tr", has_text="Roll uncertainty").count() == (roll is not None)
        for name, (w, h) in (*SIZES.items(), ("800x480", SIZES["800x480"])):
            _resize(page, w, h)
            _fits(page, name, w, h, (*DECISION, "#axis-line"))
    except BaseException:
        page.close()
        raise
    return page


def test_a_torch_shows_its_axis_fits_at_every_size_and_its_turn_over_time(browser, tmp_path):
    """A two-emitter torch: the axis with its σ in the decision (which still fits at 800x480), the verify's axis
    change against its tolerance (marked only beyond it) and the history's axis plot with its tolerance band."""
    from playwright.sync_api import expect

    # a verify's TCP tolerance well above its few poses' noise: the bend below turns the axis, the TCP stays within
    straight = _torch(tmp_path, "straight", {"simulation": {"tool_bend": None}, "verify": {"tolerance_mm": 1.0}})
    srv = ThreadServer(CellService(straight))
    service = srv.service
    try:
        service.start()
        cur = service.wait_for({"awaiting_decision"}, 60)["current"]
        page = _frame_decision_at_every_size(browser, srv, cur, straight, gates=5)
        try:
            page.click("#accept")
            expect(page.locator("#banner-title")).to_have_text("Written", timeout=30_000)
            expect(page.locator("#axis-line")).to_contain_text("Tool axis: tilted")
            expect(page.locator("#axis-history-panel")).to_be_visible()  # one frame run: nothing turned yet
            expect(page.locator("#axis-history")).to_contain_text("second run that measures the axis")

            service.start(kind="verify")  # the same torch: the axis stays within its tolerance
            expect(page.locator("#banner-title")).to_have_text("Within tolerance", timeout=30_000)
            same = service.state()["current"]
            assert same["axis_change_deg"] < 0.5
            expect(page.locator("#banner-detail")).to_contain_text(f"tool axis turned {same['axis_change_deg']:.2f}°")
            change = page.locator("#axis-change-line")
            expect(change).to_have_text(f"Tool axis turned {same['axis_change_deg']:.2f}° against the reference "
                                        "(tolerance 0.5°)")
            assert page.locator("#result-panel .beyond").count() == 0  # no colour within the tolerance

            # the neck bends 1.5° about a point 7 mm behind the TCP: the tip barely moves, the axis turns
            service.loaded = _torch(tmp_path, "bent", {"verify": {"tolerance_mm": 1.0}, "simulation": {"tool_bend": {
                "angle_deg": 1.5, "axis": [1, 0, 0], "pivot_mm": [1.5, -2.0, 190]}}})
            service.start(kind="verify")
            expect(page.locator("#banner-title")).to_have_text("Drifted", timeout=30_000)
            bent = service.state()["current"]
            assert 1.0 < bent["axis_change_deg"] < 2.0 and bent["deviation_mm"] < 1.0
            words = f"Tool axis turned {bent['axis_change_deg']:.2f}°, beyond 0.5° · TCP moved "
            expect(page.locator("#banner-detail")).to_have_text(f"{words}{bent['deviation_mm']:.2f} mm, within 1 mm")
            expect(page.locator("#change-line")).to_have_text(f"TCP moved {bent['deviation_mm']:.2f} mm from the "
                                                              "controller's TCP (tolerance 1 mm)")
            expect(change).to_have_text(f"Tool axis turned {bent['axis_change_deg']:.2f}° against the reference — "
                                        "beyond the 0.5° tolerance")
            # read in one go: the page redraws the result (and the plots) on every answer
            marked = page.evaluate("""() => [...document.querySelectorAll('#result-panel .beyond')].map(
                (e) => [e.textContent, getComputedStyle(e).backgroundColor])""")
            assert marked == [[f"{bent['axis_change_deg']:.2f}°", WARN]]  # the axis change only, in the warn colour
            assert page.locator("#change-line .beyond").count() == 0  # the TCP stayed within its tolerance
            expect(page.locator("#gates tr", has_text="Axis change")).to_contain_text("FAIL")

            # the history: one mark per run whose axis turned since the previous one, against the 0.5° band
            rows = [r for r in service.history() if r["axis_drift_deg"] is not None]
            assert [r["kind"] for r in rows] == ["verify", "verify"]
            assert rows[-1]["axis_drift_deg"] == pytest.approx(bent["axis_change_deg"], abs=0.3)
            plot = page.locator("#axis-history")
            expect(plot.locator("[data-run]")).to_have_count(2, timeout=5_000)
            expect(plot).to_contain_text("axis tolerance 0.5°")
            drawn = page.evaluate("""() => {
                const svg = document.getElementById('axis-history');
                const marks = Object.fromEntries([...svg.querySelectorAll('[data-run]')].map((e) => {
                    const b = e.getBBox();
                    return [e.dataset.run, [e.querySelector('title').textContent, b.y + b.height / 2]];
                }));
                return [svg.querySelector('rect.band').getBBox().y, marks];
            }""")
            band_top, marks = drawn
            for r in rows:
                title, centre = marks[str(r["id"])]
                assert f"turned {r['axis_drift_deg']:.2f}°" in title
                assert (centre < band_top) == (r["axis_drift_deg"] > 0.5), (r, centre, band_top)
            expect(page.locator("#history [data-run]")).to_have_count(3)  # the TCP plot: every run
            assert [r["axis_tolerance_deg"] for r in service.history()] == [None, 0.5, 0.5]

            srv.close()  # tcpcal restarted: no run on the screen, the history still has the band
            srv = ThreadServer(CellService(straight))
            page.goto(srv.url)
            expect(page.locator("#banner-title")).to_have_text("Ready", timeout=10_000)
            expect(plot.locator("[data-run]")).to_have_count(2, timeout=5_000)
            expect(plot).to_contain_text("axis tolerance 0.5°")
        finally:
            page.close()
    finally:
        srv.close()


def test_a_three_emitter_tool_shows_its_roll_and_the_decision_still_fits(browser, tmp_path):
    """A third emitter off the axis measures the roll: its σ and its check join the decision, which still fits
    at 800x480 without scrolling."""
    doc = yaml.safe_load(TORCH.read_text())
    loaded = _torch(tmp_path, "triple", {
        "tool": {"emitters": [*doc["tool"]["emitters"], {"name": "side", "nominal_mm": [40, 0, 150]}],
                 "frame": {"x_toward": "side"}},
        "simulation": {"true_emitters_mm": {"side": [41.0, -1.5, 151.0]}}})
    srv = ThreadServer(CellService(loaded))
    try:
        srv.service.start()
        cur = srv.service.wait_for({"awaiting_decision"}, 60)["current"]
        assert cur["roll_sigma_deg"] is not None
        _frame_decision_at_every_size(browser, srv, cur, loaded, gates=6).close()
    finally:
        srv.close()
