"""A controller that stalls (SIGSTOP, then SIGCONT), a Ctrl-C while it is frozen, a tcpcal that is killed
mid-move: ``tcpcal calibrate`` in a subprocess with the real ur_rtde client against the fake.

Each ends in a clean exit with its message (never a crash: ur_rtde's own reconnect raced its teardown
and crashed tcpcal with SIGSEGV), the run recorded, and the fake's own state afterwards: the arm at
rest, a stop received, and ur_rtde's control script uploaded once (it never reconnected).
"""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rtde_control")

from tests.ur_fixtures import (
    PYTHON,
    FakeUR,
    _env,
    cell_config,
    free_loopback,
    history_rows,
    start_calibrate,
    until,
)

pytestmark = pytest.mark.timeout(150)
RUN_BOUND_S = 60.0  # liveness: a stalled run ends within seconds; this only catches a hang
#: a stall that outlasts the call it stops (cell_config's call_timeout_s is 3 s) by a margin a loaded
#: machine's late timer cannot eat
PAST_CALL_TIMEOUT_S = 4.5


def _finish(proc, timeout: float = RUN_BOUND_S) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def _clean(code: int, err: str) -> None:
    assert code >= 0, f"killed by signal {-code}: {err}"  # SIGSEGV was -11
    assert "Traceback" not in err and "Segmentation" not in err, err


def _controller_settled(fake: FakeUR) -> dict:
    """The fake's state once it runs again and any stop it was sent has taken effect."""
    until(lambda: not fake.state()["moving"] and fake.state()["runtime_state"] == 1, "the arm to rest, stopped",
          timeout=15)
    return fake.state()


@pytest.mark.parametrize(("event", "stall_s", "code", "message"), [
    ("script", 3.0, 5, "began to reconnect"),  # during connect: the control script has just arrived
    ("movej:3", 1.6, 5, "UR 127"),  # mid-move: past stall_timeout_s and the watchdog, short of ur_rtde's 2.5 s
    ("movej:3", None, 5, "UR 127"),  # never resumed while tcpcal runs (longer than ur_rtde's own 2.5 s)
    ("set_tcp", PAST_CALL_TIMEOUT_S, 5, "may hold the new TCP or the previous one"),  # during the TCP write
])
def test_a_stalled_controller_ends_the_run_cleanly(tmp_path, event, stall_s, code, message):
    host = free_loopback()
    config = cell_config(tmp_path, host)
    fake = FakeUR(host, config)
    try:
        fake.stall_at(event)
        proc = start_calibrate(config, tmp_path / "out.json", tmp_path)
        try:
            until(fake.stalled, f"the fake to stall at {event}", timeout=60)
            if stall_s is not None:
                time.sleep(stall_s)  # the stall itself is the stimulus: nothing to wait for
                fake.resume()
            got, err = _finish(proc)
        finally:
            fake.resume()
            if proc.poll() is None:
                proc.kill()
        _clean(got, err)
        assert got == code, err
        assert message in err
        rows = history_rows(tmp_path)
        assert rows and rows[-1].exit_code == code and not rows[-1].written
        state = _controller_settled(fake)
        assert state["counts"]["scripts"] == 1  # ur_rtde never reconnected (each reconnect re-uploads)
        if event != "script":  # it had the arm: a stop reached the controller (queued while it was frozen)
            counts = state["counts"]
            assert counts["stopj"] + counts["dashboard_stop"] + counts["watchdog_stops"] >= 1, counts
    finally:
        fake.stop()


def test_a_stall_while_closing_ends_cleanly(tmp_path):
    """``tcpcal poses`` connects, reads and closes: the control script's end is what stalls.

    The controller stalls as it takes the stop. ur_rtde either sees the link go silent first (tcpcal then
    warns that the watchdog ends the script) or returns from stopScript first (seen on a loaded machine:
    the command was delivered, and the script ends as the controller comes back); either way tcpcal ends
    cleanly at once, never reconnects, and the script ends."""
    host = free_loopback()
    config = cell_config(tmp_path, host)
    fake = FakeUR(host, config)
    try:
        fake.stall_at("stop_script")
        proc = subprocess.Popen([PYTHON, "-m", "app.cli", "poses", "--config", str(config), "--json"],
                                cwd=str(tmp_path), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        err: list[str] = []
        reader = threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True)
        reader.start()
        try:
            until(fake.stalled, "the fake to stall at the control script's end", timeout=60)
            # frozen until tcpcal has given up on the call or ended, however late its timers run
            until(lambda: proc.poll() is not None or any("could not end ur_rtde's control script" in line
                                                          for line in err),
                  "tcpcal's warning or its end", timeout=RUN_BOUND_S)
            fake.resume()
            got = proc.wait(timeout=RUN_BOUND_S)
            reader.join(timeout=RUN_BOUND_S)
        finally:
            fake.resume()
            if proc.poll() is None:
                proc.kill()
        text = "".join(err)
        _clean(got, text)
        assert got == 0, text  # the plan was made; ending the control script is the watchdog's job now
        assert len(err) <= 1, text  # at most the one warning line
        if err:
            assert "could not end ur_rtde's control script" in text and "its watchdog stops it" in text, text
        state = _controller_settled(fake)  # the script ended: by the stop it took, or by the watchdog
        assert state["counts"]["scripts"] == 1 and state["counts"]["stop_script"] == 1
    finally:
        fake.stop()


def test_ctrl_c_while_the_controller_is_frozen_exits_130(tmp_path):
    host = free_loopback()
    config = cell_config(tmp_path, host, stall_timeout_s=10.0)  # so the run is still waiting when Ctrl-C comes
    fake = FakeUR(host, config)
    try:
        fake.stall_at("movej:3")
        proc = start_calibrate(config, tmp_path / "out.json", tmp_path)
        try:
            until(fake.stalled, "the fake to stall mid-move", timeout=60)
            proc.send_signal(signal.SIGINT)
            got, err = _finish(proc)
        finally:
            fake.resume()
            if proc.poll() is None:
                proc.kill()
        _clean(got, err)
        assert got == 130, err
        assert "interrupted" in err
        assert history_rows(tmp_path)[-1].exit_code == 130
        state = _controller_settled(fake)
        counts = state["counts"]
        assert counts["stopj"] + counts["dashboard_stop"] + counts["watchdog_stops"] >= 1, counts
        assert counts["scripts"] == 1
    finally:
        fake.stop()


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def test_kill_9_mid_move_the_watchdog_halts_the_arm(tmp_path):
    host = free_loopback()
    watchdog_s = 0.3
    config = cell_config(tmp_path, host, watchdog_s=watchdog_s)
    import yaml

    doc = yaml.safe_load(config.read_text())
    doc["motion"].update(joint_speed_deg_s=10, joint_accel_deg_s2=20)  # moves of a second or more
    config.write_text(yaml.safe_dump(doc, sort_keys=False))
    fake = FakeUR(host, config)
    try:
        proc = start_calibrate(config, tmp_path / "out.json", tmp_path)
        try:
            until(lambda: fake.state()["motion"] == "motion" and fake.state()["motion_remaining_s"] > 2 * watchdog_s,
                  "a move with time left", timeout=60)
            hosts = _children(proc.pid)
            proc.kill()  # SIGKILL: nothing of tcpcal runs any more
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
        until(lambda: fake.state()["counts"]["watchdog_stops"] >= 1, "the watchdog to fire", timeout=10)
        state = fake.state()
        # in the controller's own clock: one watchdog period after the last input, not later
        assert state["watchdog_fired_at"] - state["last_input_at"] <= watchdog_s + 0.05
        until(lambda: not fake.state()["moving"], "the arm to come to rest")
        state = fake.state()
        assert state["runtime_state"] == 1  # the watchdog stopped the program
        target = np.array(state["last_movej"]["q_rad"])
        assert np.max(np.abs(np.array(state["q_rad"]) - target)) > np.radians(0.05)  # stopped short
        until(lambda: not any(Path(f"/proc/{h}").exists() for h in hosts), "the ur_rtde host to end with tcpcal")
    finally:
        fake.stop()
