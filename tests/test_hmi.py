"""The cell screen's HTTP API: one run at a time, accept/reject, abort, token, history; the CAN button."""

from __future__ import annotations

import can
import numpy as np
import pytest

from app.config import load_config
from app.errors import InputError
from app.hmi.can_button import ButtonListener
from app.hmi.server import check_bind, create_app
from app.hmi.service import CellService
from app.lock import CellBusy, cell_lock

HEADERS = {"X-Tcpcal-Request": "1"}  # what the page sends with every POST


def _wait_state(service: CellService, client, want: set[str], timeout: float = 30.0) -> dict:
    """Wait for the service to reach a state, then read it through the API as the page does."""
    reached = service.wait_for(want, timeout)["state"]
    assert reached in want, f"state stayed {reached}"
    state = client.get("/api/state").get_json()
    assert state["state"] == reached
    return state


def _post(client, path: str):
    return client.post(path, headers=HEADERS)


@pytest.fixture
def service(make_config, tmp_path):
    return CellService(load_config(make_config({"robot": {"event_log": str(tmp_path / "robot.log")}})))


def test_calibrate_accept_writes_and_second_press_is_refused(service):
    client = create_app(service).test_client()
    assert client.get("/api/state").get_json()["state"] == "idle"
    assert _post(client, "/api/calibrate").status_code == 202
    refused = _post(client, "/api/calibrate")
    assert refused.status_code == 409 and "already running" in refused.get_json()["error"]
    state = _wait_state(service, client, {"awaiting_decision", "done"})
    assert state["state"] == "awaiting_decision"  # gates passed: the operator decides
    assert _post(client, "/api/accept").status_code == 200
    state = _wait_state(service, client, {"done"})
    out = state["outcome"]
    assert out["written"] is True and out["exit_code"] == 0
    truth = np.asarray(service.loaded.config.simulation.true_tcp_mm)
    assert np.all(np.abs(np.asarray(out["result"]["tcp_mm"]) - truth) < 0.3)
    assert len(out["residuals_us"]) == out["result"]["samples_used"]  # one bar per fitted sample
    history = client.get("/api/history").get_json()
    assert history[-1]["written"] is True
    assert _post(client, "/api/accept").status_code == 409  # nothing waiting any more


def test_reject_does_not_write(service):
    client = create_app(service).test_client()
    _post(client, "/api/calibrate")
    _wait_state(service, client, {"awaiting_decision"})
    _post(client, "/api/reject")
    out = _wait_state(service, client, {"done"})["outcome"]
    assert out["written"] is False and "rejected" in out["message"]


def test_abort_stops_the_robot_and_ends_the_run(service, tmp_path):
    client = create_app(service).test_client()
    _post(client, "/api/calibrate")
    _wait_state(service, client, {"awaiting_decision"})
    assert _post(client, "/api/abort").get_json()["aborted"] is True
    out = _wait_state(service, client, {"done"})["outcome"]
    assert out["written"] is False
    assert out["exit_code"] == 130 and out["status"] == "interrupted"
    events = (tmp_path / "robot.log").read_text().splitlines()
    assert "stop" in events and not any(e.startswith("write_tcp") for e in events)
    after_stop = events[events.index("stop") + 1:]
    assert not any(e.startswith("move") for e in after_stop)  # no return to start after an Abort


def test_posts_without_the_page_header_are_refused(service):
    client = create_app(service).test_client()
    refused = client.post("/api/calibrate")  # what another site's form or fetch could send
    assert refused.status_code == 403 and "X-Tcpcal-Request" in refused.get_json()["error"]
    assert service.state()["state"] == "idle"


def test_token_is_required_off_loopback(service):
    with pytest.raises(InputError):
        check_bind("0.0.0.0", None)
    check_bind("127.0.0.5", None)
    check_bind("0.0.0.0", "s3cret")
    client = create_app(service, token="s3cret").test_client()
    assert client.get("/").status_code == 200  # the page itself; it passes ?token= on to the API
    assert client.get("/api/state").status_code == 401
    assert client.get("/api/state", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.get("/api/state", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert client.post("/api/abort", headers={**HEADERS, "Authorization": "Bearer s3cret"}).status_code == 200


def test_page_has_no_external_assets(service):
    html = create_app(service).test_client().get("/").get_data(as_text=True)
    assert "Calibrate" in html and "Abort" in html
    assert "http://" not in html.replace("http://www.w3.org/2000/svg", "") and "https://" not in html


def test_cell_lock_refuses_a_second_run(tmp_path):
    path = tmp_path / "cell.lock"
    with cell_lock(path), pytest.raises(CellBusy) as exc, cell_lock(path):
        pass
    assert exc.value.exit_code == 75
    with cell_lock(path):  # released after the first run
        pass


def test_can_frame_presses_the_button(make_config):
    service = CellService(load_config(make_config()), decision_timeout_s=0.01)
    bus = can.Bus(interface="virtual", channel="tcpcal-button-test", receive_own_messages=False)
    listener = ButtonListener(can.Bus(interface="virtual", channel="tcpcal-button-test"), 0x7E0, service)
    try:
        bus.send(can.Message(arbitration_id=0x123, data=[1], is_extended_id=False))  # someone else's frame
        bus.send(can.Message(arbitration_id=0x7E0, data=[1], is_extended_id=False))
        assert service.wait_for({"running", "awaiting_decision", "done"}, 30)["run"] == 1
        assert service.wait_for({"done"}, 30)["state"] == "done"
        assert listener.presses == 1
    finally:
        listener.close()
        bus.shutdown()
