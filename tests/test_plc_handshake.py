"""The digital handshake: its rules alone (time passed in, no bus), and end to end on python-can's virtual bus
with the mock cell — a PLC's frames in, the status frames it would read out, the runs the cell really made."""

from __future__ import annotations

import json
import os
import signal
import struct
import threading
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import load_config
from app.hmi.service import CellService
from app.hmi.views import State
from app.plc.digital_io import open_io
from app.plc.handshake import Handshake, HandshakeRunner, Outputs, Phase
from app.plc.jobs import STATES, JobView
from tests.hmi_support import until

pytestmark = pytest.mark.timeout(120)
COMMAND, STATUS = 0x7E1, 0x7E2
BUSY, DONE, ERROR, OK, NOK = 0, 1, 2, 3, 4  # the default output bits
START, ABORT = 0, 1


# ------------------------------------------------------------------------------------ the rules alone
def ended(state: State, job: int = 7, code: int = 0) -> JobView:
    return JobView(state=state, job_id=job, error_id=code)


def test_the_first_level_is_a_baseline_and_a_rising_start_runs_one_job():
    hs = Handshake(min_pulse_s=0.5)
    assert hs.sample(True, False, 0.0) == (False, False)  # held at start-up: no job
    assert hs.sample(False, False, 0.1) == (False, False)  # falling: nothing
    assert hs.sample(True, False, 0.2) == (True, False)
    assert hs.outputs == Outputs(busy=True)
    hs.started(7)
    assert hs.sample(True, False, 0.3) == (False, False)  # still high: still one job
    hs.observe(ended(State.MOVING), 0.3)
    assert hs.outputs == Outputs(busy=True)
    hs.observe(ended(State.WITHIN_TOLERANCE), 0.4)
    assert hs.outputs == Outputs(done=True, ok=True) and hs.error_id == 0
    assert hs.sample(True, False, 5.0) == (False, False)
    assert hs.outputs == Outputs(done=True, ok=True)  # held while Start is high, however long
    hs.sample(False, False, 5.1)
    assert hs.outputs == Outputs() and hs.phase == Phase.IDLE  # reset when Start falls


@pytest.mark.parametrize(("state", "code", "want"), [
    (State.WRITTEN, 0, Outputs(done=True, ok=True)),
    (State.PASSED, 0, Outputs(done=True, ok=True)),
    (State.DRIFTED, 4, Outputs(done=True, nok=True)),
    (State.CONTROLLER_DIFFERS, 4, Outputs(done=True, nok=True)),
    (State.FAILED, 4, Outputs(done=True, nok=True)),
    (State.REJECTED, 0, Outputs(done=True, nok=True)),
    (State.ABORTED, 130, Outputs(error=True)),
    (State.FAULT, 5, Outputs(error=True)),
])
def test_each_ending_has_its_outputs(state, code, want):
    hs = Handshake()
    hs.sample(False, False, 0)
    hs.sample(True, False, 1)
    hs.started(7)
    hs.observe(ended(state, code=code), 2)
    assert hs.outputs == want and hs.error_id == code


def test_a_refused_start_is_an_error_until_start_falls_and_another_runs_view_is_not_ours():
    hs = Handshake()
    hs.sample(False, False, 0)
    assert hs.sample(True, False, 1)[0]
    hs.refused(75, "busy", 1)
    assert hs.outputs == Outputs(error=True) and hs.error_id == 75
    hs.observe(ended(State.WRITTEN, job=3), 2)  # someone else's run ending is not our job's
    assert hs.outputs == Outputs(error=True)
    hs.sample(False, False, 3)
    assert hs.outputs == Outputs()
    assert hs.sample(True, False, 4)[0]  # and the next rising edge tries again
    hs.started(9)
    hs.observe(ended(State.WRITTEN, job=3), 5)  # the previous run's view, still shown: not ours either
    assert hs.outputs == Outputs(busy=True)


def test_start_falling_early_lets_the_job_finish_and_shows_done_for_the_minimum_pulse():
    hs = Handshake(min_pulse_s=0.5)
    hs.sample(False, False, 0)
    hs.sample(True, False, 1)
    hs.started(7)
    hs.sample(False, False, 2)  # the PLC let go of Start: the job goes on (Abort is its own input)
    assert hs.outputs == Outputs(busy=True)
    hs.observe(ended(State.DRIFTED, code=4), 10.0)
    assert hs.outputs == Outputs(done=True, nok=True)
    hs.sample(False, False, 10.4)
    assert hs.outputs == Outputs(done=True, nok=True)  # at least min_pulse_s, so a scanning PLC sees it
    hs.sample(False, False, 10.5)
    assert hs.outputs == Outputs()


def test_a_start_pulse_shorter_than_the_answer_still_sees_it_for_the_minimum_pulse():
    """A PLC that drops Start in the same breath (two command frames between two polls) still sees Error."""
    hs = Handshake(min_pulse_s=0.2)
    hs.sample(False, False, 0)
    assert hs.sample(True, False, 1.0)[0]
    hs.refused(75, "busy", 1.0)
    hs.sample(False, False, 1.0)
    assert hs.outputs == Outputs(error=True)
    hs.sample(False, False, 1.19)
    assert hs.outputs == Outputs(error=True)
    hs.sample(False, False, 1.2)
    assert hs.outputs == Outputs()
    assert hs.sample(True, False, 1.3)[0]  # and nothing is left over for the next Start


def test_abort_is_an_edge_in_every_phase():
    hs = Handshake()
    assert hs.sample(False, True, 0) == (False, False)  # held at start-up: a baseline
    assert hs.sample(False, False, 1) == (False, False)
    assert hs.sample(False, True, 2) == (False, True)
    assert hs.sample(False, True, 3) == (False, False)
    hs.rebase()  # a reconnect: the level is a baseline again
    assert hs.sample(False, True, 4) == (False, False)



def test_start_found_low_after_a_lost_link_releases_what_it_held():
    """Done was held while Start was high; the link went away and the PLC let go of Start meanwhile. The first
    level after the reconnect is a baseline (no job from it), yet it ends the hold as a fall would: a PLC
    must never find Done stuck on, and its next rising Start runs the next job."""
    hs = Handshake(min_pulse_s=0.5)
    hs.sample(False, False, 0)
    hs.sample(True, False, 1)
    hs.started(7)
    hs.observe(ended(State.WITHIN_TOLERANCE), 2)
    assert hs.outputs == Outputs(done=True, ok=True)
    hs.rebase()
    assert hs.sample(False, False, 9) == (False, False)
    assert hs.outputs == Outputs() and hs.phase == Phase.IDLE
    assert hs.sample(True, False, 10) == (True, False)
    # the same while busy: a Start found low after a reconnect is a release, the job goes on
    hs.started(8)
    hs.rebase()
    hs.sample(False, False, 11)
    assert hs.outputs == Outputs(busy=True)
    hs.observe(ended(State.DRIFTED, job=8, code=4), 12)
    assert hs.outputs == Outputs(done=True, nok=True)
    hs.sample(False, False, 12.5)
    assert hs.outputs == Outputs()  # released: off after the minimum pulse, with no rising edge needed
    # and a Start found high after a reconnect is neither a start nor a release
    hs.sample(True, False, 13)
    hs.started(9)
    hs.observe(ended(State.WITHIN_TOLERANCE, job=9), 14)
    hs.rebase()
    assert hs.sample(True, False, 20) == (False, False)
    assert hs.outputs == Outputs(done=True, ok=True)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans(), st.sampled_from(list(State)), st.integers(0, 3)),
                max_size=60))
def test_outputs_are_mutually_exclusive_whatever_happens(steps):
    """Any sequence of inputs, job views and refusals: never two of Busy/Done/Error, Ok and Nok only with
    Done and never both."""
    hs = Handshake(min_pulse_s=0.5)
    now = 0.0
    for start, abort, state, what in steps:
        now += 0.3
        run, _ = hs.sample(start, abort, now)
        if run:
            if what == 0:
                hs.refused(75, "busy", now)
            else:
                hs.started(what)
        hs.observe(JobView(state=state, job_id=what), now)
        o = hs.outputs
        assert o.busy + o.done + o.error <= 1
        assert not (o.ok and o.nok) and (o.ok or o.nok) <= o.done
        assert o.done == (hs.phase == Phase.DONE) and o.error == (hs.phase == Phase.ERROR)


# ------------------------------------------------------------------------------------ on a CAN bus
def decode(msg: can.Message) -> dict:
    """The status frame as docs/plc.md defines it (written here from the doc, not from the code)."""
    bits, state, error_id, job = struct.unpack("<HBBI", bytes(msg.data))
    return {"busy": bool(bits >> BUSY & 1), "done": bool(bits >> DONE & 1), "error": bool(bits >> ERROR & 1),
            "ok": bool(bits >> OK & 1), "nok": bool(bits >> NOK & 1), "state": STATES[state], "error_id": error_id,
            "job": job}


class Plc:
    """The PLC's end of the bus: sends the command frame on change and cyclically (as docs/plc.md asks of a
    PLC), records every status frame; ``silent()`` stops its frames, as a PLC that died would, until the
    next ``command()``."""

    PERIOD_S = 0.05

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[dict] = []
        self._cond = threading.Condition()
        self._send = threading.Lock()  # a change and the cyclic repeat never pass each other
        self._bits: int | None = None  # None: nothing to repeat (not yet sent, or silent)
        self._closed = threading.Event()
        self.notifier = can.Notifier(self.bus, [self._on])
        self._cyclic = threading.Thread(target=self._repeat, daemon=True, name="test-plc-cyclic")
        self._cyclic.start()

    def _repeat(self) -> None:
        while not self._closed.wait(self.PERIOD_S):
            with self._send:
                if self._bits is not None:
                    self._frame(self._bits)

    def _frame(self, bits: int) -> None:
        self.bus.send(can.Message(arbitration_id=COMMAND, data=[bits], is_extended_id=False))

    def silent(self) -> None:
        with self._send:
            self._bits = None

    def _on(self, msg: can.Message) -> None:
        if msg.arbitration_id == STATUS:
            with self._cond:
                self.frames.append(decode(msg))
                self._cond.notify_all()

    def command(self, start: bool = False, abort: bool = False) -> None:
        with self._send:
            self._bits = start << START | abort << ABORT
            self._frame(self._bits)

    def until(self, predicate, what: str, timeout: float = 60.0) -> dict:
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self.frames) and predicate(self.frames[-1]), timeout):
                raise AssertionError(f"timed out waiting for {what}; last frames {self.frames[-3:]}")
            return self.frames[-1]

    def baseline(self, runner: HandshakeRunner) -> None:
        """Once the handshake listens (its first status frame), tell it Start and Abort are low."""
        self.until(lambda f: True, "the handshake's first status frame")
        self.command()
        _polls(runner, runner.polls + 3)

    def frames_since(self, n: int) -> list[dict]:
        with self._cond:
            return self.frames[n:]

    def close(self) -> None:
        self._closed.set()
        self._cyclic.join(5)
        self.notifier.stop()
        self.bus.shutdown()


def outputs(f: dict) -> tuple:
    return tuple(k for k in ("busy", "done", "error", "ok", "nok") if f[k])


@pytest.fixture
def channel():
    return f"tcpcal-plc-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def plc(channel):
    p = Plc(channel)
    yield p
    p.close()


def handshake_config(make_config, channel, tmp_path, **handshake):
    return make_config({"robot": {"event_log": str(tmp_path / "robot.log")},
                        "plc": {"handshake": {"type": "can", "interface": "virtual", "channel": channel,
                                              "poll_s": 0.01, "inputs": {"start": START, "abort": ABORT},
                                              **handshake}}})


def start_runner(config, **service_kw) -> tuple[CellService, HandshakeRunner]:
    loaded = load_config(config)
    service = CellService(loaded, **service_kw)
    settings_ = loaded.config.plc.handshake
    return service, HandshakeRunner(settings_, service, open_io(settings_))


def test_a_verify_on_can_runs_once_and_its_done_nok_holds_until_start_falls(make_config, channel, plc, tmp_path):
    service, runner = start_runner(handshake_config(make_config, channel, tmp_path, job="verify"))
    try:
        plc.until(lambda f: outputs(f) == (), "the first status frame: every output low")
        plc.command(start=True)  # the first command frame is the baseline, even with Start high
        plc.until(lambda f: True, "a frame after the command")
        _polls(runner, runner.polls + 5)
        assert runner.starts == 0 and service.state()["run"] == 0
        plc.command(start=False)
        _polls(runner, runner.polls + 3)
        mark = len(plc.frames)
        plc.command(start=True)
        busy = plc.until(lambda f: f["busy"] and f["job"] > 0, "Busy with the job id")
        done = plc.until(lambda f: not f["busy"], "the end of the job")
        assert outputs(done) == ("done", "nok") and done["error_id"] == 4  # the mock tool has drifted
        assert done["state"] == State.DRIFTED and done["job"] == busy["job"] == service.state()["run_id"]
        assert service.state()["current"]["source"] == "plc" and service.state()["current"]["kind"] == "verify"
        for f in plc.frames_since(mark):  # mutually exclusive in every frame the PLC saw
            assert outputs(f) in ((), ("busy",), ("done", "ok"), ("done", "nok"), ("error",)), f
        _polls(runner, runner.polls + 5)
        assert outputs(plc.frames[-1]) == ("done", "nok")  # held while Start is high
        assert service.state()["run"] == 1  # held high: one job
        plc.command(start=False)
        plc.until(lambda f: outputs(f) == (), "the outputs to reset")
    finally:
        runner.close()
        service.shutdown()
    assert not runner.alive



def test_a_plc_that_goes_silent_is_a_lost_link_and_done_never_sticks(make_config, channel, plc, tmp_path):
    """The PLC's cyclic frames stop while Done is held (it died, or its cable came off) and it comes back with
    Start low: the handshake names the silence, reopens, takes the first frame as a baseline, drops Done
    without a job of its own, and the next rising Start runs the next job."""
    service, runner = start_runner(handshake_config(make_config, channel, tmp_path, job="verify",
                                                    command_timeout_s=0.3, retry_s=0.2))
    try:
        plc.baseline(runner)
        plc.command(start=True)
        first = plc.until(lambda f: f["busy"] and f["job"] > 0, "Busy with the job id")
        plc.until(lambda f: not f["busy"], "the end of the job")
        assert outputs(plc.frames[-1]) == ("done", "nok")
        plc.silent()
        until(lambda: runner.error and "no command frame from the PLC" in runner.error, "the silence to be named")
        plc.command(start=False)  # back, having let go of Start meanwhile
        plc.until(lambda f: outputs(f) == (), "Done to drop after the reconnect")
        assert runner.starts == 1 and service.state()["run"] == 1  # the baseline started nothing
        plc.command(start=True)
        second = plc.until(lambda f: f["busy"] and f["job"] > first["job"], "the next job")
        plc.until(lambda f: not f["busy"], "the end of the next job")
        assert runner.starts == 2 and second["job"] == service.state()["run_id"]
    finally:
        runner.close()
        service.shutdown()


def test_a_calibrate_with_write_on_can_is_written_and_the_controller_keeps_it(make_config, channel, plc, tmp_path):
    service, runner = start_runner(handshake_config(make_config, channel, tmp_path, job="calibrate", write=True))
    try:
        plc.baseline(runner)
        plc.command(start=True)
        done = plc.until(lambda f: f["done"] or f["error"], "the end of the job")
        assert outputs(done) == ("done", "ok") and done["error_id"] == 0 and done["state"] == State.WRITTEN
        cur = service.state()["current"]
        assert cur["written"] is True and cur["decision"] == "accepted" and cur["run_id"] == done["job"]
    finally:
        runner.close()
        service.shutdown()
    # what the controller holds, read from its own memory after the run (and the handshake) ended
    state_file = Path(service.loaded.config.robot.state_file)
    held = json.loads(state_file.read_text(encoding="utf-8"))["tools"]["tool"]["xyz_mm"]
    assert np.allclose(held, cur["result"]["tcp_mm"], atol=1e-6)
    truth = service.loaded.config.simulation.true_tcp_mm
    assert np.all(np.abs(np.asarray(held) - truth) < 0.3)


def test_a_calibrate_without_write_passes_and_the_controller_keeps_its_tcp(make_config, channel, plc, tmp_path):
    service, runner = start_runner(handshake_config(make_config, channel, tmp_path, job="calibrate"))
    try:
        plc.baseline(runner)
        plc.command(start=True)
        done = plc.until(lambda f: f["done"] or f["error"], "the end of the job")
        assert outputs(done) == ("done", "ok") and done["state"] == State.PASSED and done["error_id"] == 0
        cur = service.state()["current"]
        assert cur["written"] is False and cur["decision"] is None  # nobody was asked, nothing was written
    finally:
        runner.close()
        service.shutdown()
    events = (tmp_path / "robot.log").read_text().splitlines()
    assert not any(e.startswith("write_tcp") for e in events)
    state_file = Path(service.loaded.config.robot.state_file)
    assert not state_file.exists() or json.loads(state_file.read_text())["tools"] == {}


def test_a_start_while_the_screen_runs_is_an_error_and_abort_stops_the_screens_run(make_config, channel, plc,
                                                                                   tmp_path):
    service, runner = start_runner(handshake_config(make_config, channel, tmp_path, job="verify"),
                                   decision_timeout_s=60)
    try:
        plc.baseline(runner)
        service.start(source="screen")  # write=True: it holds at the decision
        service.wait_for({"awaiting_decision"}, 60)
        plc.command(start=True)
        refused = plc.until(lambda f: f["error"] or f["busy"], "the answer to Start")
        assert outputs(refused) == ("error",) and refused["error_id"] == 75
        assert refused["state"] == State.AWAITING_DECISION  # the cell's state: the screen's run
        assert service.state()["current"]["source"] == "screen"
        plc.command(start=False)
        plc.until(lambda f: outputs(f) == (), "the outputs to reset")
        plc.command(abort=True)
        service.wait_for({"aborted"}, 30)
        assert service.wait(30)
        plc.until(lambda f: f["state"] == State.ABORTED, "the aborted state in the status frame")
    finally:
        runner.close()
        service.shutdown()
    events = (tmp_path / "robot.log").read_text().splitlines()
    assert "stop" in events and not any(e.startswith("write_tcp") for e in events)


def test_serve_without_a_screen_runs_the_handshake_until_a_signal(make_config, channel, plc, tmp_path):
    """``tcpcal serve --no-http`` in this process (a virtual bus lives in one): the handshake answers, a verify
    runs, and SIGTERM ends serving with the outputs driven low."""
    from app.hmi.logs import ServerLog
    from app.hmi.serve import serve

    loaded = load_config(handshake_config(make_config, channel, tmp_path, job="verify"))
    done = threading.Event()
    box: dict = {}

    def drive() -> None:
        try:
            plc.until(lambda f: True, "the handshake's first frame")
            plc.command()  # the baseline: Start low
            plc.command(start=True)  # an edge, even if both frames come between two polls
            box["done"] = plc.until(lambda f: f["done"] or f["error"], "the end of the job")
        except BaseException as exc:
            box["error"] = exc
        finally:
            done.set()
            os.kill(os.getpid(), signal.SIGTERM)

    t = threading.Thread(target=drive, daemon=True)
    devnull = os.open(os.devnull, os.O_WRONLY)
    out = ServerLog(fd=devnull)
    harmless = signal.signal(signal.SIGTERM, lambda *_: None)  # should serve end early, the signal hurts nobody
    t.start()
    try:
        code = serve(loaded, "127.0.0.1", 0, None, [], out, http=False)
    finally:
        out.close()
        t.join(10)
        signal.signal(signal.SIGTERM, harmless)
        os.close(devnull)
    assert done.is_set() and "error" not in box, box.get("error")
    assert code == 143
    assert outputs(box["done"]) == ("done", "nok")
    plc.until(lambda f: outputs(f) == (), "the outputs driven low when serving ended")


def _polls(runner: HandshakeRunner, n: int, timeout: float = 30.0) -> None:
    """Wait until the runner has read its inputs ``n`` times in all (it has seen what was sent before)."""
    until(lambda: runner.polls >= n, f"the handshake to poll {n} times", timeout)
