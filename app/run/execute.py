"""The calibration run: locate, plan, move → settle → capture, solve, gate, write, return.

Safety order on any fault, Ctrl-C, Abort or terminating signal: stop the robot first, then save (every
completed sample is already on disk: the capture file is rewritten atomically after each one), then
record and exit. A controller is written only when every quality gate passed and writing was not
declined. Storage is checked before anything moves: a run that could not keep what it measures, or
record what it did, does not start.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable

import numpy as np

from app.capture import Capture, utc_now
from app.config import LoadedConfig
from app.errors import CellBusy, DegenerateError, DeviceFault, InputError, TcpcalError
from app.geometry import MM, Pose, pose_from_mm_rotvec, rotvec_to_matrix
from app.history import HistoryError, RunRecord, begin_run, finish_run, last_calibration, last_written, mark_lost
from app.run.measure import run_poses
from app.run.outcome import EXIT_INTERRUPTED, EXIT_NOT_RECORDED, Cancelled, Progress, RunControl, RunOutcome
from app.run.session import Session
from app.run.writeback import write_back
from app.signals import Terminated, shielded
from app.solvers.bundle import NuisancePrior
from app.storage import preflight, run_bytes


def calibrate(loaded: LoadedConfig, *, write: bool = True, method: str = "bundle",
              on_progress: Callable[[Progress], None] | None = None, control: RunControl | None = None,
              capture_dir: str | None = None) -> RunOutcome:
    """Run one calibration; never raises for device, input or quality problems: see ``exit_code``."""
    return _execute(loaded, "calibrate", write, method, on_progress, control, capture_dir, None)


def verify(loaded: LoadedConfig, *, tolerance_mm: float | None = None,
           on_progress: Callable[[Progress], None] | None = None, control: RunControl | None = None,
           capture_dir: str | None = None) -> RunOutcome:
    """A quick drift check: a few poses planned about the controller's current TCP, solved, compared.

    Exit 0 when the measured TCP is within the tolerance of the current one, 4 beyond it (or when the
    few poses cannot tell, i.e. a quality gate failed). Nothing is written.
    """
    tol = tolerance_mm if tolerance_mm is not None else loaded.config.verify.tolerance_mm
    return _execute(loaded, "verify", False, "bundle", on_progress, control, capture_dir, tol)


def _execute(loaded: LoadedConfig, kind: str, write: bool, method: str,
             on_progress: Callable[[Progress], None] | None, control: RunControl | None, capture_dir: str | None,
             tolerance_mm: float | None) -> RunOutcome:
    control = control or RunControl()
    cfg = loaded.config
    outcome = RunOutcome(exit_code=1, status="error", message="the run ended unexpectedly", kind=kind,
                         tool_name=cfg.tool.name)
    record = RunRecord(kind=kind, started_utc=utc_now(), status="running", exit_code=-1,
                       config_source=loaded.source, config_sha256=loaded.sha256, tool_name=cfg.tool.name,
                       controller=cfg.robot.identity())
    s: Session | None = None
    try:
        # Storage first: a run that could not keep what it measures must not move the arm (exit 2).
        preflight(capture_dir or cfg.storage.capture_dir, cfg.storage.history_db,
                  run_bytes(cfg.plan.max_poses + 8, cfg.rig.bursts, len(cfg.rig.receivers_mm)))
        mark_lost(cfg.storage.history_db)
        outcome.history_id = begin_run(cfg.storage.history_db, record)
        if control.on_begin is not None:
            control.on_begin(outcome.history_id)
        s = Session(loaded, on_progress, control, capture_dir)
        outcome.timing = s.timing
        _references(s, outcome)
        s.progress("connect", 0, 0, "connecting")
        s.connect()
        control.stop_callbacks.append(s.stop_robot)
        s.q_start = s.robot.read_joints().q_rad
        outcome.controller_tcp = s.robot.read_tcp()
        outcome.previous_tcp_m = np.asarray(outcome.controller_tcp.translation_m, float)
        if kind == "verify":  # plan about what the controller holds: the tool as the cell uses it now
            s.emitter_m, s.emitters_m = aimed_at(outcome.previous_tcp_m, s.offset_m, s.emitter_m, s.emitters_m)
        tool_extra = {"name": cfg.tool.name}
        if not s.multi:
            tool_extra["emitter_offset_mm"] = list(cfg.tool.emitter_offset_mm)
        s.open_capture(Capture(
            cfg.receivers_m, [], cfg.rig.speed_of_sound.law(), cfg.robot.model, loaded.kinematics,
            extra={"config_sha256": loaded.sha256, **({} if s.multi else {"tool": tool_extra})},
            tool=s.tool if s.multi else None, tool_extra={"name": cfg.tool.name} if s.multi else {}))
        outcome.capture_file = str(s.capture_path)
        run_poses(s, outcome, method, verify_tolerance_mm=tolerance_mm)
        if outcome.exit_code == 0 and kind == "calibrate":
            write_back(s, outcome, write)
        _return_to_start(s, outcome)
    except (KeyboardInterrupt, Cancelled, Terminated) as exc:
        control.cancel.set()  # adapters' own wait loops give up too
        _stop_first(s)  # first, before anything else
        code, how = EXIT_INTERRUPTED, "interrupted"
        if isinstance(exc, Terminated):
            code, how = exc.exit_code, f"terminated by {signal.Signals(exc.signum).name}"
        _set(outcome, code, "interrupted", f"{how}: the robot was stopped; the capture file keeps every completed "
                                           "sample")
    except DeviceFault as exc:
        _stop_first(s)
        if control.cancel.is_set():  # the adapter gave up because the operator aborted
            _set(outcome, EXIT_INTERRUPTED, "interrupted", f"aborted: the robot was stopped ({exc})")
        else:
            _set(outcome, exc.exit_code, "fault", str(exc))
    except DegenerateError as exc:
        _stop_first(s)
        _set(outcome, exc.exit_code, "degenerate", str(exc))
        if s is not None:
            _return_to_start_quietly(s, outcome)
    except CellBusy as exc:  # someone else has the robot (a program runs on it): nothing was moved
        _stop_first(s)
        _set(outcome, exc.exit_code, "busy", str(exc))
    except InputError as exc:
        _stop_first(s)
        _set(outcome, exc.exit_code, "input_error", str(exc))
    except BaseException as exc:
        _stop_first(s)
        _set(outcome, 1, "error", f"internal error: {type(exc).__name__}: {exc}")
        raise
    finally:
        shielded(lambda: _finish(s, outcome, record, cfg.storage.history_db))
    return outcome


def aimed_at(tcp_m: np.ndarray, offset_m: np.ndarray, emitter_m: np.ndarray,
             emitters_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The emitter (and every emitter of a tool frame, moved with it) where a TCP puts it: ``offset_m`` is the
    TCP minus the emitter. verify plans with these, so a wrong nominal TCP in the config changes nothing."""
    shift = np.asarray(tcp_m, float) - offset_m - emitter_m
    return emitter_m + shift, emitters_m + shift


def _references(s: Session, outcome: RunOutcome) -> None:
    """What earlier runs left: the plate pose (to skip locating) and this tool's last written calibration."""
    cfg = s.cfg
    db, controller = cfg.storage.history_db, cfg.robot.identity()
    if cfg.plan.relocate == "auto":
        plate_run = last_calibration(db, controller)
        s.stored_rig = stored_plate(plate_run.rig_pose if plate_run else None, cfg.rig.receivers_mm)
        if s.stored_rig is not None and outcome.kind == "verify" and cfg.verify.use_calibration_priors:
            s.nuisance = nuisance_prior(s.stored_rig, (plate_run.details or {}).get("nuisance") or {})
    cal = last_written(db, cfg.tool.name, controller)
    if cal is not None:
        tcp = (cal.written_tcp or {}).get("xyz_mm", cal.tcp_mm)
        if tcp is not None:
            outcome.calibrated_tcp_m, outcome.calibration_run_id = np.asarray(tcp, float) * MM, cal.id
        frame = (cal.result or {}).get("tool_frame")
        if frame is not None and (cal.result or {}).get("axis_sigma_deg") is not None:  # a measured axis
            outcome.calibrated_axis = rotvec_to_matrix(frame["rotvec_rad"])[:, 2]


def nuisance_prior(rig: Pose, doc: dict) -> NuisancePrior:
    """An earlier calibration's plate, speed-of-sound scale and latencies as a quick check's priors."""
    latency = doc.get("receiver_latency_s")
    return NuisancePrior(rig=rig, speed_scale=doc.get("speed_scale"),
                         latency_s=None if latency is None else np.asarray(latency, float))


def stored_plate(doc: dict | None, receivers_mm) -> Pose | None:
    """The stored plate pose, if it was measured with this very receiver layout."""
    if not doc or "receivers_mm" not in doc:
        return None
    same = np.shape(doc["receivers_mm"]) == np.shape(receivers_mm) and np.allclose(
        doc["receivers_mm"], receivers_mm, atol=1e-6)
    return pose_from_mm_rotvec(doc["xyz_mm"], doc["rotvec_rad"]) if same else None


def _finish(s: Session | None, outcome: RunOutcome, record: RunRecord, history_db: str) -> None:
    """Close the devices, then complete the run's history row (or its journal line)."""
    if s is not None:
        outcome.retakes = s.retakes
        outcome.skipped = s.skipped
        if s.notes:
            outcome.message += "; " + "; ".join(s.notes)
        s.close()
    if outcome.history_id is not None:  # a run stopped by its storage check before it began has no row
        receivers = None if s is None else s.cfg.rig.receivers_mm
        _record(outcome, record, history_db, receivers)


def _return_to_start(s: Session, outcome: RunOutcome) -> None:
    s.progress("return", 0, 0, "returning to the start pose")
    why = s.move(s.q_start, s.emitter_m, s.rig_estimate, "back to the start pose")
    if why is not None:
        outcome.message += f"; the return to the start pose was refused ({why}): the arm stays where it is"


def _return_to_start_quietly(s: Session, outcome: RunOutcome) -> None:
    """After a degenerate plan: go back if it is safe; any fault or abort on the way stops the robot."""
    try:
        if s.q_start is not None:
            _return_to_start(s, outcome)
    except (KeyboardInterrupt, Cancelled, Terminated):
        _stop_first(s)
        _set(outcome, EXIT_INTERRUPTED, "interrupted", "interrupted on the way back: the robot was stopped")
    except TcpcalError as exc:
        _stop_first(s)
        outcome.message += f"; the return to the start pose failed: {exc}"


def _stop_first(s: Session | None) -> None:
    """Stop the robot, with no second Ctrl-C or signal able to cut the stop short."""
    if s is not None:
        shielded(s.stop_robot)


def _set(outcome: RunOutcome, code: int, status: str, message: str) -> None:
    outcome.exit_code, outcome.status, outcome.message = code, status, message


def _record(outcome: RunOutcome, record: RunRecord, history_db: str, receivers_mm) -> None:
    """Complete the run's row. A history that fails now keeps the run in its journal and says so: a run that
    succeeded but could not be recorded exits ``EXIT_NOT_RECORDED``."""
    t0 = time.perf_counter()
    res = outcome.result
    record.finished_utc = utc_now()
    record.status, record.exit_code, record.message = outcome.status, outcome.exit_code, outcome.message
    record.capture_file = outcome.capture_file
    record.result = res.to_json() if res else None
    record.gates = [c.to_json() for c in outcome.checks]
    record.tcp_mm = (res.tcp_m / MM).tolist() if res else None
    record.previous_tcp_mm = None if outcome.previous_tcp_m is None else (outcome.previous_tcp_m / MM).tolist()
    record.written = outcome.written
    record.written_tcp = outcome.written_tcp.to_mm_rotvec() if outcome.written_tcp is not None else None
    record.deviation_mm = outcome.deviation_mm
    record.rig_pose = None  # a calibration that passed its gates measured the plate well: the next runs reuse it
    sound = outcome.kind == "calibrate" and outcome.status == "ok"
    if outcome.rig_pose is not None and sound:
        record.rig_pose = {**outcome.rig_pose.to_mm_rotvec(), "receivers_mm": [list(r) for r in receivers_mm]}
    try:
        record.details = outcome.to_json()
        finish_run(history_db, record)
    except HistoryError as exc:
        outcome.message += f" (not recorded in the history: {exc})"
        if outcome.exit_code == 0:
            outcome.exit_code, outcome.status = EXIT_NOT_RECORDED, "not_recorded"
    outcome.timing.io_s += time.perf_counter() - t0
