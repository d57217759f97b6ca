"""The mock arm: a named Pinocchio model with joint limits, trapezoidal motion on a simulated clock.

A move takes the cell time a real controller would (all joints scaled to arrive together), but the
clock is simulated, so a run finishes in a fraction of a second of wall time. After each move the joints
ring down for a moment, so the run's settle check has something real to wait for. Fault injection
keys exist for tests and demos of the fault paths.
"""

from __future__ import annotations

import threading

import numpy as np
from pydantic import Field

from app.errors import DeviceFault, InputError
from app.geometry import MM, Pose
from app.kinematics import build_model
from app.motion_timing import trapezoid_duration
from drivers.base import AdapterContext, Clock, JointReading, RobotAdapter, SimClock
from drivers.settings import RobotSettings


class MockRobotSettings(RobotSettings):
    start_joints_deg: list[float] = Field(min_length=1)  # where the operator left the arm
    initial_tcp_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # what the controller holds at start
    ring_amplitude_deg: float = Field(default=0.02, ge=0)  # vibration right after a move
    ring_time_constant_s: float = Field(default=0.06, gt=0)
    fault_at_move: int | None = None  # raise a device fault on this move (1-based), for tests
    hang_at_move: int | None = None  # block forever on this move (a crash test kills the process)
    realtime_factor: float = Field(default=0.0, ge=0, le=1)  # > 0: also wait this share of cell time (demos)
    event_log: str | None = None  # append what the controller was told (connect, move, stop, ...) to this file


class MockRobot(RobotAdapter):
    Settings = MockRobotSettings

    def __init__(self, settings: MockRobotSettings, context: AdapterContext):
        self.settings = settings
        self._clock = SimClock(realtime_factor=settings.realtime_factor)
        self.arm = build_model(settings.kinematics_spec(), joint_limits_rad=settings.joint_limits_rad())
        q0 = np.radians(np.asarray(settings.start_joints_deg, float))
        if len(q0) != self.arm.dof:
            raise InputError(f"robot.start_joints_deg: has {len(q0)} joints, the model has {self.arm.dof}")
        self._q = q0
        self._arrived_at = -1e9
        self._tcp = Pose(np.eye(3), np.asarray(settings.initial_tcp_mm, float) * MM)
        self._moves = 0
        self._stopped = False
        self._connected = False

    @property
    def clock(self) -> Clock:
        return self._clock

    def _log(self, event: str) -> None:
        """The controller's side of the story, for tests that check what was commanded and in what order."""
        if self.settings.event_log:
            with open(self.settings.event_log, "a", encoding="utf-8") as f:
                f.write(event + "\n")

    def connect(self) -> None:
        self._connected = True
        self._log("connect")

    def _ring(self, t: float) -> np.ndarray:
        age = t - self._arrived_at
        amp = np.radians(self.settings.ring_amplitude_deg) * np.exp(-age / self.settings.ring_time_constant_s)
        phases = np.arange(self.arm.dof)
        return amp * np.sin(2 * np.pi * 8.0 * age + phases)

    def read_joints(self) -> JointReading:
        self._require()
        t = self._clock.now()
        return JointReading(self._q + self._ring(t), t)

    def move_joints(self, q_rad: np.ndarray, speed_rad_s: float, accel_rad_s2: float) -> None:
        self._require()
        self._moves += 1
        self._log(f"move {self._moves} speed_rad_s={speed_rad_s:.9g} accel_rad_s2={accel_rad_s2:.9g}")
        if self.settings.fault_at_move == self._moves:
            raise DeviceFault(f"mock robot: protective stop during move {self._moves} (injected)")
        if self.settings.hang_at_move == self._moves:
            threading.Event().wait()  # never returns: the crash test kills the process here
        q = np.asarray(q_rad, float)
        if np.any(q < self.arm.lower_limits_rad) or np.any(q > self.arm.upper_limits_rad):
            raise DeviceFault("mock robot: target outside joint limits")
        self._stopped = False
        duration = trapezoid_duration(float(np.max(np.abs(q - self._q))), speed_rad_s, accel_rad_s2)
        self._clock.sleep(duration)
        self._q = q
        self._arrived_at = self._clock.now()

    def disturb(self, dq_rad: np.ndarray) -> None:
        """Someone nudges the arm (the mock rig's ``bump_at_capture``): the joints jump and ring."""
        self._q = self._q + np.asarray(dq_rad, float)
        self._arrived_at = self._clock.now()

    def is_steady(self) -> bool:
        return bool(np.max(np.abs(self._ring(self._clock.now()))) < np.radians(1e-4))

    def stop(self) -> None:
        self._stopped = True
        self._log("stop")

    def read_tcp(self) -> Pose:
        return self._tcp

    def write_tcp(self, tcp: Pose) -> Pose:
        self._require()
        self._tcp = tcp
        self._log("write_tcp " + " ".join(f"{v:.6f}" for v in tcp.translation_m / MM))
        return self._tcp

    def close(self) -> None:
        self._connected = False
        self._log("close")

    def _require(self) -> None:
        if not self._connected:
            raise DeviceFault("mock robot: not connected")

    def describe_write(self) -> str:
        return "the mock controller keeps it for this session"
