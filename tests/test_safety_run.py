"""The run's safety and write-back lines, each judged by what the mock controller was told and kept.

Every test here fails when one of those lines is removed: the stop first on Ctrl-C, Abort, a terminating
signal, a degenerate plan, an input or internal error; Abort winning over Accept; the read-back after a
write. The run-time path check and the gates that block a write are in ``test_safety_run_checks.py``.
The truth is the controller's event log (order of connect, move, stop, write_tcp, close), its state file
(the TCP it keeps after the process ended) and the exit code, never what tcpcal says about itself.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

from app.capture import read_capture
from app.config import load_config
from app.run import RunControl, calibrate
from tests.conftest import ROOT
from tests.mock_cell import after, controller_tcp_mm, events, kinds, move_targets_rad

INITIAL_TCP_MM = [0.0, 0.0, 180.0]  # robot.initial_tcp_mm of the mock cell: a factory-fresh controller


def _nothing_written(loaded) -> bool:
    tcp = controller_tcp_mm(loaded.config)
    return tcp is None or np.allclose(tcp, INITIAL_TCP_MM)


# ------------------------------------------------------------------------------- stop first, always


def test_ctrl_c_during_a_move_stops_the_robot_before_anything_else(logged_cell):
    loaded, log = logged_cell({"robot": {"interrupt_at_move": 9}})
    control = RunControl()
    out = calibrate(loaded, control=control)
    assert out.exit_code == 130 and out.status == "interrupted", out.message
    # KeyboardInterrupt is raised inside move 9: the run's own handler is the only stop there is
    assert after(log, "move 9 ") == ["stop", "close"]
    assert control.cancel.is_set()  # the adapters' wait loops were told to give up too
    assert _nothing_written(loaded)
    assert len(read_capture(out.capture_file).samples) >= 5  # locate and the poses before it are on disk


def test_a_cancel_without_abort_still_stops_first(logged_cell):
    """The cancel event alone (what Ctrl-C in another thread sets): no stop callback runs, the run stops."""
    loaded, log = logged_cell()
    control = RunControl()

    def on_progress(p):
        if p.step == "capture" and p.pose == 2:
            control.cancel.set()

    out = calibrate(loaded, control=control, on_progress=on_progress)
    assert out.exit_code == 130, out.message
    ev = events(log)
    last_move = max(i for i, e in enumerate(ev) if e.startswith("move"))
    assert ev[last_move + 1:] == ["stop", "close"]
    assert _nothing_written(loaded)


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_terminating_signal_stops_the_robot_first(make_config, tmp_path, signum, code):
    log = tmp_path / "robot.log"
    path = make_config({"robot": {"hang_at_move": 6, "event_log": str(log)}})
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "calibrate", "--config", str(path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _until(lambda: any(e.startswith("move 6 ") for e in events(log)), proc)
        proc.send_signal(signum)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, stderr
    assert after(log, "move 6 ") == ["stop", "close"]
    assert "Traceback" not in stderr and signal.Signals(signum).name in stderr
    assert _nothing_written(load_config(path))


def _until(condition, proc, timeout: float = 60.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "the run never got there"
        time.sleep(0.02)


def test_a_degenerate_plan_stops_the_robot_before_returning(logged_cell):
    # 20 candidates can never give 24 fit poses: the plan degenerates after locating
    loaded, log = logged_cell({"plan": {"candidates": 20, "min_poses": 24, "max_poses": 24}})
    out = calibrate(loaded)
    assert out.exit_code == 3 and out.status == "degenerate" and "plan: only" in out.message, out.message
    ev = kinds(log)
    assert ev[:5] == ["connect", "move", "move", "move", "move"]  # three locate moves and back to the start
    assert ev[5] == "stop"  # the first thing after the plan failed
    assert ev[-1] == "close" and "write_tcp" not in ev


def test_a_locate_that_degenerates_away_from_the_start_stops_then_goes_back(logged_cell):
    # one burst and half the echoes lost: a capture after a locate move hears too few receivers
    loaded, log = logged_cell({"rig": {"bursts": 1}, "simulation": {"dropout_rate": 0.5, "seed": 1}})
    out = calibrate(loaded)
    assert out.exit_code == 3 and "after a locate move" in out.message, out.message  # the premise
    assert kinds(log)[-3:] == ["stop", "move", "close"]  # stopped first, then back to where it started
    np.testing.assert_allclose(move_targets_rad(log)[-1], np.radians(loaded.config.robot.start_joints_deg),
                               atol=1e-8)
    assert _nothing_written(loaded)


@pytest.mark.parametrize("fault, code, says", [
    ({"fault_at_move": 3}, 3, "the return to the start pose failed: mock robot: protective stop"),
    ({"interrupt_at_move": 3}, 130, "interrupted on the way back: the robot was stopped"),
])
def test_a_fault_or_ctrl_c_on_the_way_back_stops_again(logged_cell, fault, code, says):
    """The same degenerate locate; the return to the start (move 3) faults or is interrupted in its turn."""
    loaded, log = logged_cell({"rig": {"bursts": 1}, "simulation": {"dropout_rate": 0.5, "seed": 1}, "robot": fault})
    out = calibrate(loaded)
    assert out.exit_code == code and says in out.message, out.message
    assert after(log, "move 3 ") == ["stop", "close"]
    assert kinds(log).count("stop") == 2  # once for the degenerate locate, once for the failed return


def test_a_controller_busy_with_another_program_moves_nothing(logged_cell, monkeypatch):
    from app.errors import CellBusy
    from drivers.mock_robot import MockRobot

    def busy(self):
        raise CellBusy("robot: a program is running on the controller")

    monkeypatch.setattr(MockRobot, "connect", busy)
    loaded, log = logged_cell()
    out = calibrate(loaded)
    assert out.exit_code == 75 and out.status == "busy" and "a program is running" in out.message
    assert "move" not in kinds(log) and "write_tcp" not in kinds(log)


def test_an_input_error_inside_the_run_stops_first(logged_cell):
    loaded, log = logged_cell()
    out = calibrate(loaded, method="paper")  # the paper's method cannot solve a four-receiver plate
    assert out.exit_code == 2 and out.status == "input_error" and "paper" in out.message, out.message
    ev = kinds(log)
    last_move = max(i for i, e in enumerate(ev) if e == "move")
    assert ev[last_move + 1:] == ["stop", "close"]
    assert _nothing_written(loaded)


def test_an_internal_error_stops_first_then_raises(logged_cell, monkeypatch):
    import app.run.session as session

    def broken(method):
        def solve(obs):
            raise ZeroDivisionError("a bug in a solver")
        return solve

    monkeypatch.setattr(session, "get_solver", broken)
    loaded, log = logged_cell({"plan": {"replan_after": 0}})
    with pytest.raises(ZeroDivisionError):
        calibrate(loaded)
    from app.history import list_runs

    row = list_runs(loaded.config.storage.history_db)[-1]  # recorded as what it was, not left "running"
    assert (row.status, row.exit_code) == ("error", 1) and "ZeroDivisionError" in row.message
    ev = kinds(log)
    last_move = max(i for i, e in enumerate(ev) if e == "move")
    assert ev[last_move + 1:] == ["stop", "close"]
    assert _nothing_written(loaded)


# ------------------------------------------------------------------------------- the write and its checks


def test_abort_between_accept_and_the_write_writes_nothing(logged_cell):
    loaded, log = logged_cell()
    control = RunControl()

    def accept_then_abort(outcome) -> bool:
        control.abort()  # the operator's Abort lands after the Accept was decided
        return True

    control.confirm_write = accept_then_abort
    out = calibrate(loaded, control=control)
    assert out.exit_code == 130 and not out.written, out.message
    ev = kinds(log)
    assert "write_tcp" not in ev
    assert not any(e == "move" for e in ev[ev.index("stop"):])  # nothing moves after the Abort either
    assert controller_tcp_mm(loaded.config) is None  # the controller was never written


def test_no_write_writes_nothing(logged_cell):
    loaded, log = logged_cell()
    out = calibrate(loaded, write=False)
    assert out.exit_code == 0 and not out.written and out.message == "not written (--no-write)"
    assert "write_tcp" not in kinds(log) and controller_tcp_mm(loaded.config) is None


def test_a_device_fault_stops_first_and_is_not_an_abort(logged_cell):
    loaded, log = logged_cell({"robot": {"fault_at_move": 9}})
    out = calibrate(loaded)
    assert out.exit_code == 5 and out.status == "fault" and "protective stop" in out.message, out.message
    assert after(log, "move 9 ") == ["stop", "close"]
    assert _nothing_written(loaded)


def test_a_fault_after_an_abort_is_reported_as_the_abort(logged_cell, monkeypatch):
    """The adapter gives up its wait because the operator aborted: that is an interruption (130), not a fault."""
    from app.errors import DeviceFault
    from drivers.mock_robot import MockRobot

    control = RunControl()
    real_move = MockRobot.move_joints

    def move(self, q, v, a):
        if self._moves == 6:
            control.cancel.set()
            raise DeviceFault("mock robot: the move was abandoned (cancelled)")
        return real_move(self, q, v, a)

    monkeypatch.setattr(MockRobot, "move_joints", move)
    loaded, log = logged_cell()
    out = calibrate(loaded, control=control)
    assert out.exit_code == 130 and out.status == "interrupted" and out.message.startswith("aborted"), out.message
    assert kinds(log)[-2:] == ["stop", "close"] and _nothing_written(loaded)


def test_a_rejected_result_is_not_written(logged_cell):
    loaded, log = logged_cell()
    out = calibrate(loaded, control=RunControl(confirm_write=lambda outcome: False))
    assert out.exit_code == 0 and not out.written and "rejected" in out.message
    assert "write_tcp" not in kinds(log) and controller_tcp_mm(loaded.config) is None


@pytest.mark.parametrize("error_mm", [[0.0, 0.0, 0.01], [-0.002, 0.0, 0.0]])
def test_a_controller_that_keeps_another_tcp_is_a_fault(logged_cell, error_mm):
    loaded, log = logged_cell({"robot": {"readback_error_mm": error_mm}})
    out = calibrate(loaded)
    assert out.exit_code == 5 and out.status == "fault" and "read back" in out.message, out.message
    assert not out.written and out.written_tcp is None
    assert after(log, "write_tcp") == ["stop", "close"]  # stopped at once: no return move
    sent = np.array(next(e for e in events(log) if e.startswith("write_tcp")).split()[1:], float)
    kept = controller_tcp_mm(loaded.config)
    np.testing.assert_allclose(kept, sent + error_mm, atol=1e-6)
    # the message names both values, so the operator knows the controller may hold either
    got = re.search(r"read back as \[(.+?)\] mm, rotation .+?, not the \[(.+?)\] mm, rotation .+? written",
                    out.message)
    assert got, out.message
    # to a tenth of a micrometre: both are rounded to four decimals of a millimetre, no more, no fewer
    for text, truth in ((got.group(1), kept), (got.group(2), sent)):
        values = text.split(", ")
        assert all(re.fullmatch(r"-?\d+(\.\d{1,4})?", v) for v in values), text
        np.testing.assert_allclose(np.array(values, float), truth, atol=0.5e-4 + 1e-6)



@pytest.mark.parametrize(("error_deg", "accepted"), [(0.01, False), (0.00003, True)])  # 1.7e-4 rad; 5e-7 rad
def test_a_controller_that_keeps_another_rotation_is_a_fault(logged_cell, error_deg, accepted):
    """The position read back exactly, the rotation turned: beyond a microradian it is not the TCP written."""
    loaded, log = logged_cell({"robot": {"readback_error_deg": error_deg}})
    out = calibrate(loaded)
    if accepted:
        assert out.exit_code == 0 and out.written, out.message
        return
    assert out.exit_code == 5 and out.status == "fault" and "read back" in out.message, out.message
    assert not out.written and after(log, "write_tcp") == ["stop", "close"]


def test_a_read_back_within_a_micrometre_is_accepted(logged_cell):
    loaded, log = logged_cell({"robot": {"readback_error_mm": [0.0005, 0.0, -0.0005]}})
    out = calibrate(loaded)
    assert out.exit_code == 0 and out.written, out.message
    np.testing.assert_allclose(out.written_tcp.translation_m * 1e3, controller_tcp_mm(loaded.config), atol=1e-6)
    assert kinds(log)[-3:] == ["write_tcp", "move", "close"]  # no fault: back to the start as usual


def test_the_written_tcp_is_what_the_controller_keeps_after_the_process_ended(make_config, cli, tmp_path):
    log = tmp_path / "robot.log"
    path = make_config({"robot": {"event_log": str(log)}})
    out_json = tmp_path / "out.json"
    proc = cli("calibrate", "--config", str(path), "--json", str(out_json))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out_json.read_text())
    kept = controller_tcp_mm(load_config(path).config)
    np.testing.assert_allclose(kept, doc["result"]["tcp_mm"], atol=1e-5)
    assert np.all(np.abs(kept - [1.5, -2.0, 182.0]) < 0.3)  # the simulation's true TCP
    assert kinds(log)[-3:] == ["write_tcp", "move", "close"]  # written, then back to the start
