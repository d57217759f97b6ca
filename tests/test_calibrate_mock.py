"""End-to-end calibration on the mock cell: truth recovered, gates, faults, crash safety, history."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from app.capture import read_capture
from app.config import load_config
from app.history import list_runs
from app.run import RunControl, calibrate
from tests.conftest import ROOT


def _truth_mm(path) -> np.ndarray:
    return np.asarray(load_config(path).config.simulation.true_tcp_mm, float)


@pytest.mark.parametrize("seed", [7, 21])
def test_recovers_true_tcp_within_3_sigma_and_0_3_mm(make_config, seed):
    path = make_config({"simulation": {"seed": seed}, "plan": {"seed": seed}})
    out = calibrate(load_config(path))
    assert out.exit_code == 0, out.message
    tcp = out.result.tcp_m * 1e3
    sigma = out.result.sigma_m * 1e3
    err = np.abs(tcp - _truth_mm(path))
    assert np.all(err <= 3 * sigma), (err, sigma)
    assert np.all(err <= 0.3), err
    assert out.written
    # the mock controller now holds the new TCP; the capture file solves to the same emitter position
    cap = read_capture(out.capture_file)
    assert len(cap.samples) == out.result.samples_used + len(out.holdout_errors_mm)
    assert {s.extra["purpose"] for s in cap.samples} == {"locate", "fit", "holdout"}


def test_emitter_offset_is_added_to_the_acoustic_centre(make_config):
    path = make_config({"tool": {"emitter_offset_mm": [0, 0, 12.0]}, "simulation": {"seed": 3}})
    out = calibrate(load_config(path))
    assert out.exit_code == 0, out.message
    assert np.all(np.abs(out.result.tcp_m * 1e3 - _truth_mm(path)) <= 0.3)


def test_cli_json_has_result_timing_and_write_state(make_config, cli, tmp_path):
    path = make_config()
    out_json = tmp_path / "out.json"
    proc = cli("calibrate", "--config", str(path), "--json", str(out_json), "--no-write")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out_json.read_text())
    assert set(doc) >= {"result", "timing", "capture_file", "written", "previous_tcp_mm"}
    assert set(doc["timing"]) == {"motion_s", "settle_s", "capture_s", "compute_s", "total_s"}
    assert doc["written"] is False
    assert doc["previous_tcp_mm"] == [0.0, 0.0, 180.0]
    assert doc["result"]["method"] == "bundle" and len(doc["result"]["sigma_mm"]) == 3
    t = doc["timing"]
    assert t["total_s"] == pytest.approx(t["motion_s"] + t["settle_s"] + t["capture_s"] + t["compute_s"])
    assert t["motion_s"] > 5  # cell time of a real arm, not the milliseconds the mock took
    assert "TCP" in proc.stdout


def test_gates_block_the_write_on_bad_data(make_config):
    path = make_config({"simulation": {"tof_noise_s": 4e-5, "seed": 5}, "gates": {"max_sigma_mm": 0.2}})
    out = calibrate(load_config(path))
    assert out.exit_code == 4
    assert not out.written
    assert any(not c.passed for c in out.checks)
    runs = list_runs(load_config(path).config.storage.history_db)
    assert runs[-1].status == "gates_failed" and not runs[-1].written


def test_device_fault_stops_first_saves_and_exits_5(make_config, cli, tmp_path):
    log = tmp_path / "robot.log"
    path = make_config({"robot": {"fault_at_move": 9, "event_log": str(log)}})
    proc = cli("calibrate", "--config", str(path))
    assert proc.returncode == 5
    assert "protective stop" in proc.stderr and "Traceback" not in proc.stderr
    events = log.read_text().splitlines()
    failed = next(i for i, e in enumerate(events) if e.startswith("move 9 "))
    assert events[failed + 1:] == ["stop", "close"]  # the stop comes first, and nothing moves after it
    runs = list_runs(load_config(path).config.storage.history_db)
    assert runs[-1].status == "fault"
    cap = read_capture(runs[-1].capture_file)
    assert len(cap.samples) >= 5  # locate samples and the fit poses before the fault


def test_abort_from_the_screen_stops_like_ctrl_c(make_config, tmp_path):
    log = tmp_path / "robot.log"
    control = RunControl()

    def on_progress(p):
        if p.step == "capture" and p.pose == 3:
            control.abort()  # what the screen's Abort does, from any thread

    out = calibrate(load_config(make_config({"robot": {"event_log": str(log)}})), on_progress=on_progress,
                    control=control)
    assert out.exit_code == 130 and out.status == "interrupted"
    assert not out.written
    assert len(read_capture(out.capture_file).samples) >= 4
    events = log.read_text().splitlines()
    first_stop = events.index("stop")
    assert not any(e.startswith(("move", "write_tcp")) for e in events[first_stop:])


def _wait_for_samples(path_glob, n: int, proc, timeout: float = 30.0):
    """Wait until a capture file with ``n`` samples exists (the run hangs on its next move)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        for f in path_glob():
            try:
                if len(json.loads(f.read_text())["samples"]) >= n:
                    return f
            except (ValueError, KeyError):
                pass  # never happens with atomic writes; tolerated so the assertion below says why
        time.sleep(0.05)
    raise AssertionError("the run never reached the hanging move")


@pytest.mark.parametrize("how", ["kill", "interrupt"])
def test_crash_or_ctrl_c_leaves_a_valid_capture_that_solves(make_config, tmp_path, cli, how):
    path = make_config({"robot": {"hang_at_move": 13}})
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "calibrate", "--config", str(path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # 4 locate samples and 8 fit samples are on disk when the run hangs on move 13, so the signal comes
        # while it waits, not while it writes (a kill -9 mid-write must leave the old file, not half a new one)
        capture = _wait_for_samples(lambda: sorted((tmp_path / "runs").glob("capture-*.json")), 12, proc)
        proc.send_signal(signal.SIGKILL if how == "kill" else signal.SIGINT)
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    if how == "interrupt":
        assert proc.returncode == 130
        assert list_runs(load_config(path).config.storage.history_db)[-1].status == "interrupted"
    else:
        assert proc.returncode == -signal.SIGKILL
    assert not list(capture.parent.glob(".*"))  # no half-written temporary file left behind
    solved = cli("solve", str(capture), "--json")
    assert solved.returncode in (0, 4), solved.stderr
    tcp = np.asarray(json.loads(solved.stdout)["tcp_mm"])
    assert np.all(np.abs(tcp - _truth_mm(path)) < 1.0)


def test_history_lists_runs_with_drift(make_config, cli):
    path = make_config({"simulation": {"seed": 11}})
    assert calibrate(load_config(path)).exit_code == 0
    bumped = make_config({"simulation": {"seed": 12, "true_tcp_mm": [1.5, -2.0, 183.0]}})
    assert calibrate(load_config(bumped)).exit_code == 0
    proc = cli("history", "--config", str(bumped), "--json")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)
    assert [r["kind"] for r in rows] == ["calibrate", "calibrate"]
    assert rows[1]["drift_from_last_run_mm"] == pytest.approx(1.0, abs=0.3)
    assert rows[0]["previous_tcp_mm"] == [0.0, 0.0, 180.0]
    assert cli("history", "--config", str(bumped)).returncode == 0


def test_poses_preview_moves_nothing_and_plans_safely(make_config, cli, tmp_path):
    log = tmp_path / "robot.log"
    path = make_config({"robot": {"event_log": str(log)}})
    proc = cli("poses", "--config", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    plan = json.loads(proc.stdout)
    cfg = load_config(path).config
    assert np.allclose(plan["start_joints_deg"], cfg.robot.start_joints_deg)
    fit = [p for p in plan["poses"] if p["purpose"] == "fit"]
    assert cfg.plan.min_poses <= len(fit) <= cfg.plan.max_poses
    assert sum(p["purpose"] == "holdout" for p in plan["poses"]) == cfg.plan.holdout_poses
    assert max(p["tilt_deg"] for p in plan["poses"]) <= cfg.plan.max_tilt_deg + 1e-6
    assert max(plan["predicted_sigma_mm"]) <= cfg.plan.target_sigma_mm or len(fit) == cfg.plan.max_poses
    assert not list((path.parent / "runs").glob("capture-*.json"))  # no capture: nothing ran
    events = log.read_text().split()
    assert "connect" in events and not any(e.startswith("move") for e in events)  # nothing was moved


def test_a_capture_whose_joints_moved_is_retaken(make_config):
    path = make_config({"rig": {"bump_at_capture": [6, 9]}})
    out = calibrate(load_config(path))
    assert out.exit_code == 0, out.message
    assert out.retakes == 2
    assert np.all(np.abs(out.result.tcp_m * 1e3 - _truth_mm(path)) <= 0.3)


def test_the_mock_cell_never_imports_the_hardware_clients(make_config):
    code = ("import sys; from app.config import load_config; from app.run import calibrate; "
            f"o = calibrate(load_config({str(make_config())!r})); "
            "bad = [m for m in ('rtde_control', 'rtde_receive', 'canopen', 'can') if m in sys.modules]; "
            "print(o.exit_code, bad)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.stdout.split() == ["0", "[]"], proc.stderr


def test_a_poor_nominal_tcp_is_corrected_by_replanning(make_config):
    path = make_config({"tool": {"nominal_tcp_mm": [20, -15, 150]}})  # 36 mm from the truth
    out = calibrate(load_config(path))
    assert out.exit_code == 0, out.message
    err = np.abs(out.result.tcp_m * 1e3 - _truth_mm(path))
    assert np.all(err <= 0.3) and np.all(err <= 3 * out.result.sigma_m * 1e3)


@pytest.mark.filterwarnings("error")
def test_a_receiver_silent_in_a_holdout_pose_prints_no_warning(make_config):
    # one burst and many dropouts: some receiver surely hears nothing in some hold-out pose
    path = make_config({"rig": {"bursts": 1}, "simulation": {"dropout_rate": 0.15, "seed": 2}})
    out = calibrate(load_config(path))
    assert out.exit_code in (0, 4), out.message  # solved (the gates may well fail on such data)
    holdouts = [s for s in read_capture(out.capture_file).samples if s.extra["purpose"] == "holdout"]
    assert any(np.all(np.isnan(s.tof_s), axis=0).any() for s in holdouts)  # the case this test is about
    assert out.retakes >= 1  # and a locate capture with too few echoes was retaken, not fatal


def test_motion_uses_the_configured_speed_and_acceleration(make_config, tmp_path):
    log = tmp_path / "robot.log"
    path = make_config({"robot": {"event_log": str(log)}, "motion": {"joint_speed_deg_s": 30,
                                                                     "joint_accel_deg_s2": 70}})
    assert calibrate(load_config(path)).exit_code == 0
    moves = [e for e in log.read_text().splitlines() if e.startswith("move")]
    assert len(moves) > 10
    want = f"speed_rad_s={np.radians(30):.9g} accel_rad_s2={np.radians(70):.9g}"
    assert all(m.endswith(want) for m in moves)


def test_an_envelope_with_no_room_to_move_is_never_left(make_config, tmp_path):
    log = tmp_path / "robot.log"
    # a box 40 mm wide around the start flange and tip: every 40 mm locate move would leave it
    path = make_config({"robot": {"event_log": str(log)},
                        "safety": {"envelope_min_mm": [-470, -150, 330], "envelope_max_mm": [-430, -110, 550]}})
    out = calibrate(load_config(path))
    assert out.exit_code == 3 and "locate" in out.message, out.message
    assert not any(e.startswith("move") for e in log.read_text().splitlines())
