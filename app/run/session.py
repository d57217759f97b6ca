"""One run's devices and bookkeeping: safety-checked moves, settling, synchronous captures, solves.

Every move goes through ``Session.move``, which checks the target and the joint-interpolated path
against the safety limits before the arm is commanded; a refused move is reported, never made.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.capture import Capture, CaptureWriter, Sample, utc_now
from app.config import LoadedConfig
from app.errors import DeviceFault
from app.geometry import MM, Pose
from app.kinematics import build_model
from app.planner import PlanContext, with_tool
from app.ranging import tip_from_bursts
from app.run.outcome import Cancelled, Progress, RunControl, Timing
from app.safety import SafetyLimits, path_violation
from app.solvers import bundle, get_solver
from app.solvers.bundle import BundleOptions, NuisancePrior
from app.solvers.observations import observations_from_capture
from app.solvers.result import SolveResult
from app.tool_frame import ToolModel
from drivers.base import AdapterContext, RigAdapter, RobotAdapter, WallClock

SETTLE_POLL_S = 0.02
ALREADY_THERE_RAD = 1e-7  # a move this small is not commanded at all


def tool_points_m(emitters_m: np.ndarray, offset_m: np.ndarray, emitter_m: np.ndarray) -> np.ndarray:
    """Every emitter of the tool, placed so that emitter 0 is at ``emitter_m`` (the others keep their places
    relative to it), then the TCP (``offset_m`` beyond emitter 0), in flange axes."""
    emitters = np.asarray(emitters_m, float)
    return np.vstack([emitters - emitters[0] + emitter_m, emitter_m + offset_m])


class Session:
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
                                      extras={"config": self.cfg, "kinematics": loaded.kinematics,
                                              **control.adapter_extras},
                                      cancel=control.cancel)
        self.robot: RobotAdapter = loaded.robot_class(self.cfg.robot, self.context)
        self.context.robot = self.robot
        self.rig: RigAdapter | None = None
        self.arm = build_model(loaded.kinematics, joint_limits_rad=self.cfg.robot.joint_limits_rad())
        self.tool: ToolModel = self.cfg.tool.tool_model()  # one emitter, or several and the frame they give
        self.offset_m = np.asarray(self.cfg.tool.emitter_offset_mm, float) * MM  # TCP minus emitter 0
        self.emitter_m = self.cfg.nominal_tcp_m - self.offset_m  # emitter 0, the one the plate is located with
        #: every emitter as the run currently believes it (flange frame): nominal, then the provisional solve
        self.emitters_m = self.tool.nominal_m.copy() if self.multi else self.emitter_m[None].copy()
        self.rig_estimate: Pose | None = None  # the plate's pose once located
        self.skipped: list[dict] = []  # poses the safety checks refused, with why
        directory = Path(capture_dir or self.cfg.storage.capture_dir)
        stamp = utc_now().replace(":", "").replace("-", "")
        self.capture_path = directory / f"capture-{stamp}-{time.time_ns() % 1_000_000:06d}.json"
        self.writer: CaptureWriter | None = None
        self.q_start: np.ndarray | None = None
        self.pose_times: list[float] = []
        self.retakes = 0
        self.bursts = self.cfg.rig.bursts  # per capture; a verify may take more (verify.bursts)
        self.located: str | None = None  # "reused": the stored plate pose held; "measured": located anew
        self.notes: list[str] = []  # what the operator should know beyond the outcome (the plate moved, ...)
        self.stored_rig: Pose | None = None  # the plate pose a previous run measured, if it still applies
        self.nuisance: NuisancePrior | None = None  # verify: the last calibration's plate, air and receivers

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
    @property
    def multi(self) -> bool:
        """A tool of several emitters: captures fire each, files are version 2, the frame is solved."""
        return self.tool.n_emitters > 1

    def tool_points(self, emitter_m: np.ndarray) -> np.ndarray:
        """Every emitter and the TCP in flange axes (``emitter_m`` placing emitter 0): all must stay inside
        the bounds."""
        return tool_points_m(self.emitters_m, self.offset_m, emitter_m)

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
            caps = [self.rig.capture(self.bursts, emitter=k) for k in range(self.tool.n_emitters)]
            after = self.robot.read_joints()
            self.timing.capture_s += clock.now() - t0
            reading = caps[0].joints or before
            latched = [c.joints.q_rad for c in caps if c.joints is not None]
            if any(np.max(np.abs(q - reading.q_rad)) > tol for q in [after.q_rad, *latched]):
                self.retakes += 1  # the arm moved during the capture: retake
                continue
            temp = float(np.mean([c.temperature_degc for c in caps]))
            if self.cfg.rig.temperature.source == "fixed":  # the config requires fixed_degc then
                temp = self.cfg.rig.temperature.fixed_degc
            tof: np.ndarray | dict[str, np.ndarray] = np.asarray(caps[0].tof_s, float)
            if self.multi:  # version 2: each emitter heard at this pose, by name
                tof = {name: np.asarray(c.tof_s, float) for name, c in zip(self.tool.names, caps, strict=True)
                       if np.isfinite(c.tof_s).any()}
            return Sample(
                tof_s=tof, temperature_degc=float(temp), joints_rad=reading.q_rad,
                flange_pose=reading.flange, humidity_rh=caps[0].humidity_rh, time_unix_s=time.time(),
                extra={"purpose": purpose},
            )
        return None

    def primary_tof(self, sample: Sample) -> np.ndarray:
        """Emitter 0's times at this sample (all NaN where it was not heard)."""
        if not isinstance(sample.tof_s, dict):
            return sample.tof_s
        got = sample.tof_s.get(self.tool.names[0])
        return got if got is not None else np.full((1, len(self.cfg.rig.receivers_mm)), np.nan)

    def open_capture(self, capture: Capture) -> None:
        """Start the run's capture file (storage was checked before the run; a failure now is a fault)."""
        try:
            self.writer = CaptureWriter(capture, self.capture_path)
        except OSError as exc:
            raise DeviceFault(f"storage: cannot write the capture file {self.capture_path}: {exc.strerror or exc}; "
                              "the robot was stopped") from None

    def save(self, sample: Sample) -> bool:
        """Append a sample to the capture file; False (nothing saved) for a pose no emitter was heard at,
        which a version-2 file cannot hold."""
        if isinstance(sample.tof_s, dict) and not sample.tof_s:
            return False
        t0 = time.perf_counter()
        index = len(self.writer.capture.samples)
        try:
            self.writer.append(sample)
        except OSError as exc:  # disk full or gone mid-run: stop, write nothing to the controller
            raise DeviceFault(f"storage: cannot save sample {index} to "
                              f"{self.capture_path}: {exc.strerror or exc}; the file keeps the samples before it"
                              ) from None
        self.timing.io_s += time.perf_counter() - t0
        if self.control.on_sample is not None:
            self.control.on_sample(sample)
        return True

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
        keep = np.array([i for i, s in enumerate(cap.samples) if s.extra.get("purpose") in purposes], int)
        obs = obs.subset_samples(keep) if self.multi else obs.subset(keep)
        if method == "bundle" and self.nuisance is not None:
            result = bundle.solve(obs, BundleOptions(nuisance=self.nuisance))
        else:
            result = get_solver(method)(obs)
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
            measured_rig = tip_from_bursts(self.primary_tof(s), speed, cap.receivers_m, result.receiver_latency_s)
            if not np.all(np.isfinite(measured_rig)):
                continue
            flange = self.flange_of(s)
            emitter = result.emitters_m[0] if result.emitters_m is not None else result.tcp_m
            predicted = flange.rotation @ emitter + flange.translation_m
            errors.append(float(np.linalg.norm(rig.apply(measured_rig) - predicted) / MM))
        return errors


def plan_context(s: Session, q_start: np.ndarray, rig: Pose, emitter: np.ndarray) -> PlanContext:
    """What the planner needs; a tool of several emitters plans for its whole frame."""
    cfg = s.cfg
    axis = np.asarray(cfg.tool.beam_axis, float)
    samples = s.writer.capture.samples if s.writer is not None else []
    temp = samples[0].temperature_degc if samples else 20.0
    speed = float(cfg.rig.speed_of_sound.law().speed(temp))
    ctx = PlanContext(
        arm=s.arm, q_start=q_start, receivers_m=cfg.receivers_m, rig=rig, emitter_m=emitter,
        beam_axis=axis / np.linalg.norm(axis), beam_half_angle_rad=float(np.radians(cfg.rig.beam_half_angle_deg)),
        range_m=(cfg.rig.range_mm[0] * MM, cfg.rig.range_mm[1] * MM), limits=s.limits, speed_nominal_mps=speed,
        bursts=s.bursts, tcp_offset_m=s.offset_m,
    )
    if s.multi:
        ctx = with_tool(ctx, s.tool, s.emitters_m - s.emitters_m[0] + emitter, cfg.plan.axis_weight_mm_per_deg)
    return ctx


def tip_in_rig(s: Session, sample: Sample) -> np.ndarray:
    """The tip trilaterated in the rig frame from one sample (NaN where too few receivers heard it)."""
    cap = s.writer.capture
    speed = float(cap.speed_of_sound.speed(sample.temperature_degc, sample.humidity_rh))
    return tip_from_bursts(s.primary_tof(sample), speed, cap.receivers_m)
