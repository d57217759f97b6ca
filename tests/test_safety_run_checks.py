"""The run's checks before and around the write, each judged by what the mock controller was told and kept.

The gates that block a write (a hold-out pose, the σ of the worst axis), the run-time path check
(re-planned poses, the return to the start), the capture left whole on a full disk, verify planning about
the controller's TCP, and what the screen is told, in order. The first half of the run's safety lines is in
``test_safety_run.py``; the truth here too is the controller's event log, its state file and the exit code.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys

import numpy as np
import pytest

from app.capture import read_capture
from app.config import load_config
from app.planner import PlannedPose
from app.run import RunControl, calibrate
from tests.conftest import ROOT
from tests.mock_cell import after, controller_tcp_mm, kinds, move_targets_rad, outside_envelope_mm

# ------------------------------------------------------------------------------- gates that block the write


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """One run of the mock cell as shipped: its σ per axis and hold-out errors, to set gates between them."""
    from tests.conftest import MOCK_CONFIG

    tmp = tmp_path_factory.mktemp("baseline")
    text = MOCK_CONFIG.read_text().replace("capture_dir: runs", f"capture_dir: {tmp / 'runs'}")
    text = text.replace("history_db: runs/history.sqlite", f"history_db: {tmp / 'h.sqlite'}")
    (tmp / "cell.yaml").write_text(text)
    out = calibrate(load_config(tmp / "cell.yaml"))
    assert out.exit_code == 0, out.message
    return out


def test_a_holdout_pose_that_alone_fails_blocks_the_write(logged_cell, baseline):
    errors = sorted(baseline.holdout_errors_mm)
    assert len(errors) == 2 and errors[1] - errors[0] > 0.02  # one hold-out pose worse than the other
    loaded, log = logged_cell({"gates": {"max_holdout_error_mm": float(np.mean(errors))}})
    out = calibrate(loaded)
    assert out.exit_code == 4 and out.status == "gates_failed", out.message
    failed = [c for c in out.checks if not c.passed]
    assert [c.name for c in failed] == ["holdout_error"]  # only the worse pose fails, and that alone blocks
    assert failed[0].value == pytest.approx(errors[1])
    assert "write_tcp" not in kinds(log) and controller_tcp_mm(loaded.config) is None


def test_no_measurable_holdout_pose_fails_its_gate_and_the_run_is_recorded(logged_cell, monkeypatch):
    """Every hold-out capture without enough echoes: the gate cannot pass, and the run still ends cleanly."""
    from app.history import list_runs
    from app.run.session import Session

    monkeypatch.setattr(Session, "holdout_errors", lambda self, result: [])
    loaded, log = logged_cell()
    out = calibrate(loaded)
    assert out.exit_code == 4 and out.status == "gates_failed", out.message
    [failed] = [c for c in out.checks if not c.passed]
    assert failed.name == "holdout_error" and failed.value is None
    assert "holdout_error not estimated" in out.message
    assert "write_tcp" not in kinds(log) and controller_tcp_mm(loaded.config) is None
    row = list_runs(loaded.config.storage.history_db)[-1]
    assert row.status == "gates_failed" and not row.written


def test_the_sigma_gate_judges_the_worst_axis(logged_cell, baseline):
    sigma_mm = baseline.result.sigma_m * 1e3
    assert np.max(sigma_mm) > 1.3 * np.min(sigma_mm)  # z is the worst determined axis in this cell
    loaded, log = logged_cell({"gates": {"max_sigma_mm": float(np.mean([np.min(sigma_mm), np.max(sigma_mm)]))}})
    out = calibrate(loaded)
    assert out.exit_code == 4, out.message
    assert [c.name for c in out.checks if not c.passed] == ["sigma"]
    assert "write_tcp" not in kinds(log) and controller_tcp_mm(loaded.config) is None


# ------------------------------------------------------------------------------- the run-time path check


def test_a_replanned_pose_out_of_bounds_is_refused_at_run_time(logged_cell, monkeypatch):
    """Only ``Session.move`` checks re-planned poses' paths: one that swings the shoulder out is never made."""
    import app.run.measure as measure

    real_replan = measure.replan
    swing: list[np.ndarray] = []

    def replan_with_a_swing(ctx, poses):
        rest = real_replan(ctx, poses)
        q = ctx.q_start + np.radians([0.0, -60.0, 0.0, 0.0, 0.0, 0.0])  # the flange ends beyond x = 0
        swing.append(q)
        return [PlannedPose(q, "fit", np.full(3, np.nan), np.eye(3)), *rest]

    monkeypatch.setattr(measure, "replan", replan_with_a_swing)
    loaded, log = logged_cell()
    out = calibrate(loaded)
    assert swing, "the run never re-planned"
    q0 = np.radians(loaded.config.robot.start_joints_deg)
    assert outside_envelope_mm(loaded, q0, swing[0]) > 50  # the premise: that move would leave the box
    assert out.exit_code == 0 and out.written, out.message  # the other poses still did the job
    assert len(out.skipped) == 1 and "leaves the safety envelope" in out.skipped[0]["reason"], out.skipped
    targets = move_targets_rad(log)
    assert not any(np.allclose(t, swing[0], atol=1e-6) for t in targets)
    q = q0
    for t in targets:  # every move the controller was given stays in the envelope, all the way
        assert outside_envelope_mm(loaded, q, t) <= 0
        q = t


def test_the_return_to_the_start_is_checked_and_refused_when_its_path_leaves(logged_cell):
    """A base rotation whose two ends are inside the box sweeps the arm outside it on the way back."""
    from app.run.execute import _return_to_start
    from app.run.outcome import RunOutcome
    from app.run.session import Session

    loaded, log = logged_cell({"safety": {"envelope_min_mm": [-460, -700, 50]}})
    s = Session(loaded, None, RunControl(), None)
    s.connect()
    try:
        s.q_start = s.robot.read_joints().q_rad
        far = s.q_start + np.radians([-60.0, 0, 0, 0, 0, 0])
        assert outside_envelope_mm(loaded, far, far, 0) < 0  # both ends are inside
        assert outside_envelope_mm(loaded, s.q_start, s.q_start, 0) < 0
        assert outside_envelope_mm(loaded, far, s.q_start) > 5  # the premise: the sweep leaves the box
        s.robot.move_joints(far, s.limits.speed_rad_s, s.limits.accel_rad_s2)  # where the last pose left it
        outcome = RunOutcome(0, "ok", "the result passed every quality gate")
        _return_to_start(s, outcome)
    finally:
        s.close()
    assert "the return to the start pose was refused" in outcome.message
    assert "the flange" in outcome.message and "leaves the safety envelope" in outcome.message
    assert len(move_targets_rad(log)) == 1  # only the move this test made; the return was never commanded
    assert s.skipped and s.skipped[0]["move"] == "back to the start pose"


# ------------------------------------------------------------------------------- the capture on disk


def test_a_disk_that_fills_mid_run_leaves_the_capture_whole(make_config, tmp_path):
    """The file-size limit of the process stands in for a full disk: writes past 100 kB fail (EFBIG).

    The capture file is rewritten after every sample; written in place, the failing write would leave half
    a file. Written atomically, the file on disk still holds every sample before the one that failed, and
    no temporary file is left behind.
    """
    import resource

    from app.history import list_runs

    log = tmp_path / "robot.log"
    path = make_config({"rig": {"bursts": 64}, "robot": {"event_log": str(log)}})  # ~8 kB a sample

    def small_disk() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

    proc = subprocess.run([sys.executable, "-m", "app.cli", "calibrate", "--config", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, preexec_fn=small_disk)
    assert proc.returncode == 5, proc.stderr
    failed = re.search(r"storage: cannot save sample (\d+) to (\S+): File too large", proc.stderr)
    assert failed, proc.stderr
    capture = read_capture(failed.group(2))
    assert len(capture.samples) == int(failed.group(1)) >= 10  # every sample before the failed one
    assert not [f.name for f in capture_dir_files(tmp_path) if f.name.startswith(".")]  # no temporary left
    assert after(log, "stop") == ["close"] and "write_tcp" not in kinds(log)
    assert list_runs(load_config(path).config.storage.history_db)[-1].status == "fault"


def capture_dir_files(tmp_path):
    return list((tmp_path / "runs").iterdir())


# ------------------------------------------------------------------------------- verify


def test_verify_plans_about_the_controllers_tcp_not_the_nominal(logged_cell):
    """After a calibration the controller holds the TCP; verify aims its poses with that one, so a wrong
    ``tool.nominal_tcp_mm`` (80 mm off) changes nothing: every tip lands where the planner meant it, over the
    plate at the planned height (the truth: the simulation's emitter and plate, not tcpcal's estimate)."""
    from app.run import verify

    offset = {"tool": {"emitter_offset_mm": [0.0, 0.0, 40.0]}}  # the TCP 40 mm beyond the emitter
    loaded, _ = logged_cell(offset)
    assert calibrate(loaded).exit_code == 0
    wrong, _ = logged_cell({"tool": {**offset["tool"], "nominal_tcp_mm": [80.0, 0.0, 180.0]}})
    out = verify(wrong)
    assert out.exit_code == 0 and out.message.startswith("verify: the TCP is within 0.5 mm"), out.message
    assert not out.written
    capture = read_capture(out.capture_file)
    fit = [s for s in capture.samples if s.extra["purpose"] == "fit"]
    assert len(fit) == wrong.config.verify.poses
    _assert_tips_where_planned(wrong, fit)
    # the capture keeps the offset (an offline solve needs it) and the tool's name, as version 1 has them
    assert capture.tool is None and capture.extra["tool"] == {"name": "tool", "emitter_offset_mm": [0.0, 0.0, 40.0]}
    assert np.allclose(capture.emitter_offset_m, [0.0, 0.0, 0.04])


def test_verify_aims_every_emitter_where_the_controllers_tcp_puts_it():
    """The emitter lands at the controller's TCP minus the offset, and a tool frame's other emitters move with
    it, keeping their shape."""
    from app.run.execute import aimed_at

    offset = np.array([0.0, 0.0, 0.04])
    emitters = np.array([[0.001, 0.0, 0.2], [0.001, 0.0, 0.13]])  # the tip emitter first, the rear one 70 mm back
    tcp = np.array([0.0015, -0.002, 0.187])  # what the controller holds
    emitter, moved = aimed_at(tcp, offset, emitters[0], emitters)
    assert np.allclose(emitter, tcp - offset, atol=1e-12)
    assert np.allclose(moved[0], emitter, atol=1e-12)
    assert np.allclose(moved - moved[0], emitters - emitters[0], atol=1e-12)  # the same shape, moved as one


def test_calibrate_plans_about_the_nominal_tcp_not_the_controllers(logged_cell):
    """A controller holding a TCP 80 mm off (the last tool's): calibrate starts from ``tool.nominal_tcp_mm``."""
    loaded, _ = logged_cell({"robot": {"initial_tcp_mm": [80.0, 0.0, 180.0]}})
    out = calibrate(loaded)
    assert out.exit_code == 0 and out.written, out.message
    _assert_tips_where_planned(loaded, [s for s in read_capture(out.capture_file).samples
                                        if s.extra["purpose"] == "fit"])


def _assert_tips_where_planned(loaded, samples) -> None:
    """Each sample's true tip (the simulation's emitter and plate) is over the plate at the planned height."""
    from app.geometry import MM
    from app.kinematics import build_model

    cfg = loaded.config
    arm = build_model(loaded.kinematics)
    rig = cfg.simulation.rig_pose.pose()
    emitter = (np.asarray(cfg.simulation.true_tcp_mm) - cfg.tool.emitter_offset_mm) * MM
    lo, hi = cfg.receivers_m[:, :2].min(axis=0), cfg.receivers_m[:, :2].max(axis=0)
    margin = 0.15 * (hi - lo)  # the planner's candidates keep the tip this far inside the receivers
    slack = 0.01  # the plate as located from four uncorrected echoes (latency, air) is a few mm off
    for s in samples:
        f = arm.flange_pose(s.joints_rad)
        tip = rig.inverse().apply(f.rotation @ emitter + f.translation_m)
        assert np.all(tip[:2] >= lo + margin - slack) and np.all(tip[:2] <= hi - margin + slack), tip / MM
        assert abs(tip[2] - cfg.plan.height_mm * MM) <= 0.06 + slack, tip / MM


# ------------------------------------------------------------------------------- what the screen is told


def test_the_screen_sees_every_step_in_order_and_the_run_while_it_goes(logged_cell):
    """Progress is the screen's only view of a run: connect first, poses counted 1..n, the return last;
    while the arm moves the history already holds the run as running (exit code -1 until it ends)."""
    from app.history import list_runs

    loaded, _ = logged_cell()
    seen, rows = [], []

    def on_progress(p):
        seen.append(p)
        if p.step == "move" and p.pose == 1:
            rows.append(list_runs(loaded.config.storage.history_db)[-1])

    out = calibrate(loaded, on_progress=on_progress)
    assert out.exit_code == 0, out.message
    assert (seen[0].step, seen[0].pose, seen[0].poses) == ("connect", 0, 0)
    assert (seen[-1].step, seen[-1].pose, seen[-1].poses) == ("return", 0, 0)
    moves = [p for p in seen if p.step == "move"]
    assert [p.pose for p in moves] == list(range(1, len(moves) + 1)) and moves[-1].poses == len(moves)
    [running] = rows
    assert (running.status, running.exit_code) == ("running", -1)
    assert list_runs(loaded.config.storage.history_db)[-1].status == "ok"


@pytest.mark.parametrize("short_by, moved", [(1, False), (0, True)])
def test_the_storage_check_asks_for_room_for_every_sample(logged_cell, monkeypatch, short_by, moved):
    """Free space one byte short of what the longest run needs (max_poses + 8 samples) refuses the run before
    anything moves; exactly enough lets it start."""
    import shutil as real_shutil
    from collections import namedtuple

    import app.storage as storage

    loaded, log = logged_cell({"robot": {"interrupt_at_move": 1}})
    cfg = loaded.config
    need = storage.run_bytes(cfg.plan.max_poses + 8, cfg.rig.bursts, len(cfg.rig.receivers_mm))
    usage = namedtuple("usage", "total used free")

    class Disk:
        @staticmethod
        def disk_usage(path):
            return usage(10 * need, 9 * need, need - short_by)

        def __getattr__(self, name):
            return getattr(real_shutil, name)

    monkeypatch.setattr(storage, "shutil", Disk())
    out = calibrate(loaded)
    if moved:
        assert out.exit_code == 130 and "move" in kinds(log)  # it started (and was interrupted at move 1)
    else:
        assert out.exit_code == 2 and "MiB free" in out.message and "storage.capture_dir" in out.message
        assert kinds(log) == []  # the controller was never even connected
