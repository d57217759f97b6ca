"""The calibration run: locate, plan, move → settle → capture, solve, gate, write, return.

Safety order on any fault or Ctrl-C: stop the robot first, then save (every completed sample is
already on disk: the capture file is rewritten atomically after each one), then record and exit.
A controller is written only when every quality gate passed and writing was not declined.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from app.capture import Capture, CaptureWriter, Sample, utc_now
from app.config import LoadedConfig
from app.errors import DegenerateError, DeviceFault, InputError, TcpcalError
from app.geometry import MM, Pose
from app.history import RunRecord, record_run
from app.kinematics import build_model
from app.motion_timing import trapezoid_duration
from app.planner import PlanContext, PlannedPose, locate_poses, plan_poses, replan, rig_from_locate
from app.quality import GateCheck, all_passed, check_result, failed_summary
from app.ranging import burst_median, tip_from_bursts
from app.safety import SafetyLimits, path_violation
from app.solvers import get_solver
from app.solvers.observations import observations_from_capture
from app.solvers.result import SolveResult
from drivers.base import AdapterContext, RigAdapter, RobotAdapter, WallClock

EXIT_INTERRUPTED = 130
SETTLE_POLL_S = 0.02
READBACK_TOLERANCE_M = 1e-6
ALREADY_THERE_RAD = 1e-7  # a move this small is not commanded at all


class Cancelled(Exception):
    """The operator pressed Abort (HMI) — handled like Ctrl-C."""


@dataclass
class Progress:
    step: str
    pose: int = 0
    poses: int = 0
    eta_s: float | None = None
    message: str = ""


@dataclass
class Timing:
    motion_s: float = 0.0
    settle_s: float = 0.0
    capture_s: float = 0.0
    compute_s: float = 0.0
    io_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.motion_s + self.settle_s + self.capture_s + self.compute_s + self.io_s

    def to_json(self) -> dict:
        return {"motion_s": self.motion_s, "settle_s": self.settle_s, "capture_s": self.capture_s,
                "compute_s": self.compute_s + self.io_s, "total_s": self.total_s}


@dataclass
class RunControl:
    """Hooks for the cell screen: abort at any time, and confirm the write."""

    cancel: threading.Event = field(default_factory=threading.Event)
    confirm_write: Callable[[RunOutcome], bool] | None = None
    stop_callbacks: list[Callable[[], None]] = field(default_factory=list)

    def abort(self) -> None:
        """Stop the robot now (from any thread), and end the run at its next step."""
        self.cancel.set()
        for stop in list(self.stop_callbacks):
            stop()


@dataclass
class RunOutcome:
    exit_code: int
    status: str
    message: str
    result: SolveResult | None = None  # TCP of the tool (emitter offset applied)
    checks: list[GateCheck] = field(default_factory=list)
    holdout_errors_mm: list[float] = field(default_factory=list)
    timing: Timing = field(default_factory=Timing)
    capture_file: str | None = None
    written: bool = False
    previous_tcp_m: np.ndarray | None = None
    history_id: int | None = None
    poses_planned: int = 0
    predicted_sigma_m: np.ndarray | None = None
    kind: str = "calibrate"
    retakes: int = 0  # captures repeated because the joints moved during them
    skipped: list[dict] = field(default_factory=list)  # moves the safety checks refused, with why
    deviation_mm: float | None = None  # verify: |measured TCP − the controller's TCP|

    def to_json(self) -> dict:
        out: dict = {
            "result": self.result.to_json() if self.result is not None else None,
            "timing": self.timing.to_json(),
            "capture_file": self.capture_file,
            "written": self.written,
            "previous_tcp_mm": None if self.previous_tcp_m is None else (self.previous_tcp_m / MM).tolist(),
            "exit_code": self.exit_code,
            "status": self.status,
            "message": self.message,
            "gates": [c.to_json() for c in self.checks],
            "holdout_error_mm": self.holdout_errors_mm,
            "kind": self.kind,
            "retakes": self.retakes,
            "skipped": self.skipped,
        }
        if self.kind == "verify":
            out["deviation_mm"] = self.deviation_mm
        if self.result is not None:
            out["held_fixed"] = self.result.held_fixed
            out["outliers"] = [o.__dict__ for o in self.result.outliers]
        return out


class _Session:
    """One run's devices, capture file and bookkeeping."""

    def __init__(self, loaded: LoadedConfig, on_progress: Callable[[Progress], None] | None, control: RunControl,
                 capture_dir: str | None):
        self.loaded = loaded
        self.cfg = loaded.config
        self.on_progress = on_progress or (lambda p: None)
        self.control = control
        self.timing = Timing()
        self.limits = SafetyLimits.from_config(self.cfg)
        # a simulated arm keeps its own simulated clock; everything else runs on wall time
        self.context = AdapterContext(clock=WallClock(), simulation=self.cfg.simulation,
                                      extras={"config": self.cfg, "kinematics": loaded.kinematics},
                                      cancel=control.cancel)
        self.robot: RobotAdapter = loaded.robot_class(self.cfg.robot, self.context)
        self.context.robot = self.robot
        self.rig: RigAdapter | None = None
        self.arm = build_model(loaded.kinematics, joint_limits_rad=self.cfg.robot.joint_limits_rad())
        self.offset_m = np.asarray(self.cfg.tool.emitter_offset_mm, float) * MM
        self.emitter_m = self.cfg.nominal_tcp_m - self.offset_m
        self.rig_estimate: Pose | None = None  # the plate's pose once located
        self.skipped: list[dict] = []  # poses the safety checks refused, with why
        directory = Path(capture_dir or self.cfg.storage.capture_dir)
        stamp = utc_now().replace(":", "").replace("-", "")
        self.capture_path = directory / f"capture-{stamp}-{time.time_ns() % 1_000_000:06d}.json"
        self.writer: CaptureWriter | None = None
        self.q_start: np.ndarray | None = None
        self.pose_times: list[float] = []
        self.retakes = 0

    # ------------------------------------------------------------------------------------ devices
    def connect(self) -> None:
        self.robot.connect()
        self.rig = self.loaded.rig_class(self.cfg.rig, self.context)
        self.rig.connect()

    def check_cancel(self) -> None:
        if self.control.cancel.is_set():
            raise Cancelled()

    def stop_robot(self) -> None:
        with contextlib.suppress(Exception):
            self.robot.stop()

    def close(self) -> None:
        for dev in (self.rig, self.robot):
            if dev is not None:
                with contextlib.suppress(Exception):
                    dev.close()

    # ------------------------------------------------------------------------------------- motion
    def tool_points(self, emitter_m: np.ndarray) -> np.ndarray:
        """The emitter and the TCP in flange axes: both must stay inside the bounds."""
        return np.vstack([emitter_m, emitter_m + self.offset_m])

    def move(self, q: np.ndarray, emitter_m: np.ndarray, rig: Pose | None, what: str) -> str | None:
        """Safety-checked joint move; the reason (and no motion) if the path leaves the bounds."""
        self.check_cancel()
        here = self.robot.read_joints().q_rad
        if np.max(np.abs(q - here)) < ALREADY_THERE_RAD:
            return None  # nothing to command
        why = path_violation(self.arm, here, q, self.limits, self.tool_points(emitter_m), rig)
        if why is not None:
            self.skipped.append({"move": what, "reason": why})
            return why
        clock = self.robot.clock
        t0 = clock.now()
        self.robot.move_joints(q, self.limits.speed_rad_s, self.limits.accel_rad_s2)
        self.timing.motion_s += clock.now() - t0
        self.robot.check()
        return None

    def settle(self) -> None:
        """Wait until every joint stays within the tolerance over the settle window."""
        m = self.cfg.motion
        clock = self.robot.clock
        t0 = clock.now()
        window: list[tuple[float, np.ndarray]] = []
        tol = np.radians(m.settle_tolerance_deg)
        while True:
            self.check_cancel()
            r = self.robot.read_joints()
            now = clock.now()
            window.append((now, r.q_rad))
            while len(window) > 1 and now - window[1][0] >= m.settle_window_s:
                window.pop(0)  # keep just enough readings to span the window
            qs = np.array([q for _, q in window])
            if now - window[0][0] >= m.settle_window_s - 1e-9 and np.all(qs.max(axis=0) - qs.min(axis=0) <= tol):
                break
            if now - t0 > m.settle_timeout_s:
                raise DeviceFault(f"robot: the arm did not settle within {m.settle_timeout_s:g} s")
            clock.sleep(SETTLE_POLL_S)
        self.timing.settle_s += clock.now() - t0

    def capture(self, purpose: str) -> Sample | None:
        """One synchronous capture: joints read around it must not change, else it is retaken."""
        m = self.cfg.motion
        clock = self.robot.clock
        tol = np.radians(m.joint_change_tolerance_deg)
        for attempt in range(m.max_retakes + 1):
            self.check_cancel()
            if attempt:
                self.settle()  # whatever moved the arm, let it ring down before the retake
            t0 = clock.now()
            before = self.robot.read_joints()
            cap = self.rig.capture(self.cfg.rig.bursts)
            after = self.robot.read_joints()
            self.timing.capture_s += clock.now() - t0
            reading = cap.joints or before
            if np.max(np.abs(after.q_rad - reading.q_rad)) > tol:
                self.retakes += 1  # the arm moved during the capture: retake
                continue
            temp = cap.temperature_degc
            if self.cfg.rig.temperature.source == "fixed":  # the config requires fixed_degc then
                temp = self.cfg.rig.temperature.fixed_degc
            return Sample(
                tof_s=np.asarray(cap.tof_s, float), temperature_degc=float(temp), joints_rad=reading.q_rad,
                flange_pose=reading.flange, humidity_rh=cap.humidity_rh, time_unix_s=time.time(),
                extra={"purpose": purpose},
            )
        return None

    def save(self, sample: Sample) -> None:
        t0 = time.perf_counter()
        self.writer.append(sample)
        self.timing.io_s += time.perf_counter() - t0

    def progress(self, step: str, i: int, n: int, message: str = "") -> None:
        eta = None
        if self.pose_times and n:
            eta = float(np.mean(self.pose_times[-5:]) * max(n - i, 0))
        self.on_progress(Progress(step, i, n, eta, message))

    # ---------------------------------------------------------------------------------------- solve
    def flange_of(self, sample: Sample) -> Pose:
        return sample.flange_pose if sample.flange_pose is not None else self.arm.flange_pose(sample.joints_rad)

    def solve(self, purposes: tuple[str, ...], method: str = "bundle") -> SolveResult:
        t0 = time.perf_counter()
        cap = self.writer.capture
        obs = observations_from_capture(cap)
        keep = [i for i, s in enumerate(cap.samples) if s.extra.get("purpose") in purposes]
        result = get_solver(method)(obs.subset(np.array(keep, int)))
        self.timing.compute_s += time.perf_counter() - t0
        return result

    def holdout_errors(self, result: SolveResult) -> list[float]:
        """Predicted tip (flange ∘ solved emitter) against the tip the rig measures, per hold-out pose."""
        cap = self.writer.capture
        errors = []
        rig = result.rig_pose
        for s in cap.samples:
            if s.extra.get("purpose") != "holdout":
                continue
            speed = float(cap.speed_of_sound.speed(s.temperature_degc, s.humidity_rh)) * result.speed_scale
            measured_rig = tip_from_bursts(s.tof_s, speed, cap.receivers_m, result.receiver_latency_s)
            if not np.all(np.isfinite(measured_rig)):
                continue
            flange = self.flange_of(s)
            predicted = flange.rotation @ result.tcp_m + flange.translation_m
            errors.append(float(np.linalg.norm(rig.apply(measured_rig) - predicted) / MM))
        return errors


def _plan_context(s: _Session, q_start: np.ndarray, rig: Pose, emitter: np.ndarray) -> PlanContext:
    cfg = s.cfg
    axis = np.asarray(cfg.tool.beam_axis, float)
    samples = s.writer.capture.samples if s.writer is not None else []
    temp = samples[0].temperature_degc if samples else 20.0
    speed = float(cfg.rig.speed_of_sound.law().speed(temp))
    return PlanContext(
        arm=s.arm, q_start=q_start, receivers_m=cfg.receivers_m, rig=rig, emitter_m=emitter,
        beam_axis=axis / np.linalg.norm(axis), beam_half_angle_rad=float(np.radians(cfg.rig.beam_half_angle_deg)),
        range_m=(cfg.rig.range_mm[0] * MM, cfg.rig.range_mm[1] * MM), limits=s.limits, speed_nominal_mps=speed,
        bursts=cfg.rig.bursts, tcp_offset_m=s.offset_m,
    )


def _tip_in_rig(s: _Session, sample: Sample) -> np.ndarray:
    """The tip trilaterated in the rig frame from one sample (NaN where too few receivers heard it)."""
    cap = s.writer.capture
    speed = float(cap.speed_of_sound.speed(sample.temperature_degc, sample.humidity_rh))
    return tip_from_bursts(sample.tof_s, speed, cap.receivers_m)


def _locate_capture(s: _Session, where: str) -> tuple[Sample, np.ndarray]:
    """A locate capture the tip can be trilaterated from; a capture missing echoes is retaken.

    Every capture is kept in the file (the solver uses whatever echoes it has); only after
    ``max_retakes`` retakes with too few receivers hearing the tool does the run give up.
    """
    heard = 0
    for _ in range(s.cfg.motion.max_retakes + 1):
        sample = s.capture("locate")
        if sample is None:
            raise DeviceFault(f"robot: the arm kept moving during the locate capture {where}")
        s.save(sample)
        tip = _tip_in_rig(s, sample)
        if np.all(np.isfinite(tip)):
            return sample, tip
        heard = int(np.isfinite(burst_median(sample.tof_s)).sum())
        s.retakes += 1
    raise DegenerateError(
        f"locate: {where}, only {heard} of {s.cfg.receivers_m.shape[0]} receivers heard the tool; put the tool tip "
        "above the plate, pointing at it, and start again"
    )


def _locate(s: _Session) -> Pose:
    """Capture at the start pose and after three short translations; estimate the rig pose."""
    s.progress("locate", 0, 0, "locating the tool over the plate")
    first, tip = _locate_capture(s, "at the start pose")
    start_flange = s.flange_of(first)  # the controller's own kinematics where it has them
    flange_positions = [start_flange.translation_m]
    tips = [tip]
    ctx = _plan_context(s, s.q_start, Pose.identity(), s.emitter_m)
    for pose in locate_poses(ctx):
        if s.move(pose.q_rad, s.emitter_m, None, "locate") is not None:
            continue
        s.settle()
        sample, tip = _locate_capture(s, "after a locate move")
        flange_positions.append(s.flange_of(sample).translation_m)
        tips.append(tip)
    if len(tips) < 3:
        raise DegenerateError("locate: the arm could not make the short locate moves from the start pose")
    return rig_from_locate(np.array(flange_positions), np.array(tips), start_flange, s.emitter_m)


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
    started = utc_now()
    outcome = RunOutcome(exit_code=1, status="error", message="the run ended unexpectedly", kind=kind)
    s: _Session | None = None
    try:
        s = _Session(loaded, on_progress, control, capture_dir)
        outcome.timing = s.timing
        s.progress("connect", 0, 0, "connecting")
        s.connect()
        control.stop_callbacks.append(s.stop_robot)
        s.q_start = s.robot.read_joints().q_rad
        outcome.previous_tcp_m = np.asarray(s.robot.read_tcp().translation_m, float)
        if kind == "verify":
            s.emitter_m = outcome.previous_tcp_m - s.offset_m
        s.writer = CaptureWriter(
            Capture(loaded.config.receivers_m, [], loaded.config.rig.speed_of_sound.law(), loaded.config.robot.model,
                    loaded.kinematics,
                    extra={"tool": {"emitter_offset_mm": list(loaded.config.tool.emitter_offset_mm)},
                           "config_sha256": loaded.sha256}),
            s.capture_path,
        )
        outcome.capture_file = str(s.capture_path)
        _run_poses(s, outcome, method, verify_tolerance_mm=tolerance_mm)
        if outcome.exit_code == 0 and kind == "calibrate":
            _write_back(s, outcome, write)
        _return_to_start(s, outcome)
    except (KeyboardInterrupt, Cancelled):
        control.cancel.set()  # adapters' own wait loops give up too
        _stop_first(s)  # first, before anything else
        _set(outcome, EXIT_INTERRUPTED, "interrupted",
             "interrupted: the robot was stopped; the capture file keeps every completed sample")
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
    except InputError as exc:
        _stop_first(s)
        _set(outcome, exc.exit_code, "input_error", str(exc))
    except BaseException as exc:
        _stop_first(s)
        _set(outcome, 1, "error", f"internal error: {type(exc).__name__}: {exc}")
        raise
    finally:
        if s is not None:
            outcome.retakes = s.retakes
            outcome.skipped = s.skipped
            _shielded(s.close)
            _record(s, outcome, started)
    return outcome


def _shielded(fn) -> None:
    """Run cleanup without a second Ctrl-C cutting it short (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        fn()
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        fn()
    finally:
        signal.signal(signal.SIGINT, old)


def _run_poses(s: _Session, outcome: RunOutcome, method: str, verify_tolerance_mm: float | None = None) -> None:
    cfg = s.cfg
    plan_settings = cfg.plan
    if verify_tolerance_mm is not None:
        n = cfg.verify.poses
        plan_settings = cfg.plan.model_copy(update={"poses": n, "min_poses": min(n, cfg.plan.min_poses),
                                                     "holdout_poses": 0, "replan_after": 0})
    rig = _locate(s)
    s.rig_estimate = rig
    why = s.move(s.q_start, s.emitter_m, rig, "back to the start after locating")
    if why is not None:
        raise DegenerateError(f"locate: cannot return to the start pose within the safety bounds: {why}")
    t0 = time.perf_counter()
    ctx = _plan_context(s, s.q_start, rig, s.emitter_m)
    plan = plan_poses(ctx, plan_settings)
    s.timing.compute_s += time.perf_counter() - t0
    outcome.poses_planned = len(plan.poses)
    outcome.predicted_sigma_m = plan.predicted_sigma_m
    n_fit = sum(p.purpose == "fit" for p in plan.poses)
    if n_fit < plan_settings.min_poses:
        raise DegenerateError(
            f"plan: only {n_fit} safe, reachable poses with every receiver in the beam "
            f"(need {plan_settings.min_poses}); "
            "start with the tip nearer the plate centre at the planned height, or lower plan.max_tilt_deg"
        )
    poses: list[PlannedPose] = list(plan.poses)
    emitter, done_fit, replanned, i = s.emitter_m, 0, False, 0
    while i < len(poses):
        pose = poses[i]
        i += 1
        s.progress("move", i, len(poses), f"pose {i} of {len(poses)}")
        t_pose = s.robot.clock.now()
        if s.move(pose.q_rad, emitter, rig, f"pose {i} ({pose.purpose})") is not None:
            continue
        s.progress("settle", i, len(poses))
        s.settle()
        s.progress("capture", i, len(poses))
        sample = s.capture(pose.purpose)
        if sample is None:
            continue
        s.save(sample)
        s.pose_times.append(s.robot.clock.now() - t_pose)
        done_fit += pose.purpose == "fit"
        if not replanned and plan_settings.replan_after and done_fit >= plan_settings.replan_after:
            replanned = True
            try:
                provisional = s.solve(("locate", "fit"), method="bundle")
            except DegenerateError:
                continue
            t0 = time.perf_counter()
            emitter, rig = provisional.tcp_m, provisional.rig_pose
            s.rig_estimate = rig
            rest = replan(_plan_context(s, s.q_start, rig, emitter), poses[i:])
            poses = poses[:i] + rest
            s.timing.compute_s += time.perf_counter() - t0
    s.progress("solve", len(poses), len(poses), "solving")
    result = s.solve(("locate", "fit"), method=method)
    outcome.holdout_errors_mm = s.holdout_errors(result) if method == "bundle" else []
    tool_result = replace(result, tcp_m=result.tcp_m + s.offset_m)
    outcome.result = tool_result
    gates = cfg.gates.gates()
    checks = check_result(result, gates, sum(sm.extra.get("purpose") != "holdout" for sm in s.writer.capture.samples))
    if verify_tolerance_mm is not None:
        outcome.deviation_mm = float(np.linalg.norm(tool_result.tcp_m - outcome.previous_tcp_m) / MM)
        checks.append(GateCheck("deviation", outcome.deviation_mm, verify_tolerance_mm,
                                outcome.deviation_mm <= verify_tolerance_mm, "mm"))
    elif plan_settings.holdout_poses:
        worst = max(outcome.holdout_errors_mm) if outcome.holdout_errors_mm else float("nan")
        checks.append(GateCheck("holdout_error", worst, gates.max_holdout_error_mm,
                                bool(outcome.holdout_errors_mm) and worst <= gates.max_holdout_error_mm, "mm"))
    outcome.checks = checks
    if verify_tolerance_mm is not None:
        dev = outcome.deviation_mm
        if not all_passed([c for c in checks if c.name != "deviation"]):
            outcome.exit_code, outcome.status = 4, "gates_failed"
            outcome.message = ("verify: inconclusive, the few poses failed their quality checks "
                               f"({failed_summary(checks)})")
        elif dev > verify_tolerance_mm:
            outcome.exit_code, outcome.status = 4, "drifted"
            outcome.message = f"verify: the TCP moved {dev:.3f} mm, beyond the {verify_tolerance_mm:g} mm tolerance"
        else:
            outcome.exit_code, outcome.status = 0, "ok"
            outcome.message = f"verify: the TCP is within {verify_tolerance_mm:g} mm (measured {dev:.3f} mm)"
    elif not all_passed(checks):
        outcome.exit_code, outcome.status = 4, "gates_failed"
        outcome.message = f"the result failed its quality checks ({failed_summary(checks)}); nothing was written"
    else:
        outcome.exit_code, outcome.status, outcome.message = 0, "ok", "the result passed every quality gate"


def _write_back(s: _Session, outcome: RunOutcome, write: bool) -> None:
    if not write:
        outcome.message = "not written (--no-write)"
        return
    if s.control.confirm_write is not None and not s.control.confirm_write(outcome):
        outcome.message = "not written: the operator rejected the result"
        return
    s.check_cancel()  # an Abort that raced the operator's Accept wins: nothing is written
    previous = s.robot.read_tcp()
    new = Pose(previous.rotation, outcome.result.tcp_m)
    back = s.robot.write_tcp(new)
    if back is None:
        outcome.message = f"not written: {s.robot.describe_write()}"
        return
    if np.max(np.abs(back.translation_m - new.translation_m)) > READBACK_TOLERANCE_M:
        raise DeviceFault(
            f"robot: TCP read back as {np.round(back.translation_m / MM, 4).tolist()} mm, "
            f"not the {np.round(new.translation_m / MM, 4).tolist()} mm written (the controller may hold either)"
        )
    outcome.written = True
    outcome.message = f"TCP written: {s.robot.describe_write()}"


def _return_to_start(s: _Session, outcome: RunOutcome) -> None:
    s.progress("return", 0, 0, "returning to the start pose")
    why = s.move(s.q_start, s.emitter_m, s.rig_estimate, "back to the start pose")
    if why is not None:
        outcome.message += f"; the return to the start pose was refused ({why}): the arm stays where it is"


def _return_to_start_quietly(s: _Session, outcome: RunOutcome) -> None:
    """After a degenerate plan: go back if it is safe; any fault or abort on the way stops the robot."""
    try:
        if s.q_start is not None:
            _return_to_start(s, outcome)
    except (KeyboardInterrupt, Cancelled):
        _stop_first(s)
        _set(outcome, EXIT_INTERRUPTED, "interrupted", "interrupted on the way back: the robot was stopped")
    except TcpcalError as exc:
        _stop_first(s)
        outcome.message += f"; the return to the start pose failed: {exc}"


def _stop_first(s: _Session | None) -> None:
    """Stop the robot, with no second Ctrl-C able to cut the stop short."""
    if s is not None:
        _shielded(s.stop_robot)


def _set(outcome: RunOutcome, code: int, status: str, message: str) -> None:
    outcome.exit_code, outcome.status, outcome.message = code, status, message


def _record(s: _Session, outcome: RunOutcome, started: str) -> None:
    try:
        t0 = time.perf_counter()
        res = outcome.result
        outcome.history_id = record_run(s.cfg.storage.history_db, RunRecord(
            kind=outcome.kind, deviation_mm=outcome.deviation_mm, started_utc=started, finished_utc=utc_now(),
            status=outcome.status,
            exit_code=outcome.exit_code, config_source=s.loaded.source, config_sha256=s.loaded.sha256,
            capture_file=outcome.capture_file, result=res.to_json() if res else None,
            gates=[c.to_json() for c in outcome.checks], tcp_mm=(res.tcp_m / MM).tolist() if res else None,
            previous_tcp_mm=None if outcome.previous_tcp_m is None else (outcome.previous_tcp_m / MM).tolist(),
            written=outcome.written, message=outcome.message,
        ))
        s.timing.io_s += time.perf_counter() - t0
    except Exception as exc:
        outcome.message += f" (history not recorded: {exc})"


def preview_plan(loaded: LoadedConfig) -> dict:
    """The plan from where the arm is now, without moving: one capture at the start pose locates the tip.

    The rig is assumed parallel to the base here; the real run measures its rotation with three short
    translations first, so its poses differ slightly from this preview.
    """
    s = _Session(loaded, None, RunControl(), None)
    try:
        s.connect()
        s.q_start = s.robot.read_joints().q_rad
        cap = s.rig.capture(s.cfg.rig.bursts)
        speed = float(s.cfg.rig.speed_of_sound.law().speed(cap.temperature_degc, cap.humidity_rh))
        tip = tip_from_bursts(cap.tof_s, speed, s.cfg.receivers_m)
        if not np.all(np.isfinite(tip)):
            raise DegenerateError("locate: the rig does not hear the tool at the start pose; put the tip above the "
                                  "plate, pointing at it")
        start = s.arm.flange_pose(s.q_start)
        rig = Pose(np.eye(3), start.rotation @ s.emitter_m + start.translation_m - tip)
        plan = plan_poses(_plan_context(s, s.q_start, rig, s.emitter_m), s.cfg.plan)
    finally:
        s.close()
    q, cycle = s.q_start, 0.0
    for p in [*plan.poses, None]:
        target = s.q_start if p is None else p.q_rad
        cycle += trapezoid_duration(float(np.max(np.abs(target - q))), s.limits.speed_rad_s, s.limits.accel_rad_s2)
        q = target
        if p is not None:
            cycle += s.cfg.motion.settle_window_s + 0.02 * s.cfg.rig.bursts
    return {
        "start_joints_deg": np.degrees(s.q_start).tolist(),
        "rig_position_mm": (rig.translation_m / MM).tolist(),
        "poses": [p.to_json() for p in plan.poses],
        "predicted_sigma_mm": (plan.predicted_sigma_m / MM).tolist(),
        "candidates_considered": plan.candidates_considered,
        "candidates_feasible": plan.candidates_feasible,
        "estimated_cycle_s": cycle,
    }
