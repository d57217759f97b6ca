"""The mock arm: a named Pinocchio model with joint limits, trapezoidal motion on a simulated clock.

A move takes the cell time a real controller would (all joints scaled to arrive together), but the
clock is simulated, so a run finishes in a fraction of a second of wall time. After each move the joints
ring down for a moment, so the run's settle check has something real to wait for. Fault injection
keys exist for tests and demos of the fault paths.

Like a real controller, the mock keeps what was written after tcpcal's process ends: its active TCP and
one TCP slot per tool name live in its own state file (``state_file``, by default
``<storage.capture_dir>/mock-controller.json``), written atomically. A missing state file means a
controller fresh from the factory: it starts from ``initial_tcp_mm``; a damaged one is reported and
treated the same way (and replaced at the next write).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from pydantic import Field

from app.capture import write_json_atomic
from app.errors import DeviceFault, InputError
from app.geometry import MM, Pose, pose_from_mm_rotvec, rotvec_to_matrix
from app.kinematics import build_model
from app.motion_timing import trapezoid_duration
from drivers.base import AdapterContext, Clock, JointReading, RobotAdapter, SimClock
from drivers.settings import RobotSettings

STATE_FORMAT = "tcpcal-mock-controller/1"
log = logging.getLogger("tcpcal.mock")


class MockRobotSettings(RobotSettings):
    start_joints_deg: list[float] = Field(min_length=1)  # where the operator left the arm
    initial_tcp_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # a factory-fresh controller's TCP
    #: the controller's memory across processes; None: <storage.capture_dir>/mock-controller.json
    state_file: str | None = None
    ring_amplitude_deg: float = Field(default=0.02, ge=0)  # vibration right after a move
    ring_time_constant_s: float = Field(default=0.06, gt=0)
    fault_at_move: int | None = None  # raise a device fault on this move (1-based), for tests
    #: this move (1-based) never arrives, like an arm stuck mid-move: it ends only when the run is aborted or
    #: the process is signalled or killed (the crash and signal tests)
    hang_at_move: int | None = None
    realtime_factor: float = Field(default=0.0, ge=0, le=1)  # > 0: also wait this share of cell time (demos)
    event_log: str | None = None  # append what the controller was told (connect, move, stop, ...) to this file
    readback_error_mm: tuple[float, float, float] | None = None  # a controller that keeps a TCP off by this
    readback_error_deg: float | None = None  # a controller that keeps the TCP's rotation turned by this about z
    interrupt_at_move: int | None = None  # Ctrl-C lands in the middle of this move (1-based), for tests

    def identity(self) -> str:
        """The controller is its state file: two runs on one state file are one arm."""
        return f"mock:{Path(self.state_file or 'mock-controller.json').resolve()}"

    def with_storage(self, capture_dir: str) -> MockRobotSettings:
        if self.state_file is not None:
            return self
        return self.model_copy(update={"state_file": str(Path(capture_dir) / "mock-controller.json")})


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
        self._cancel = context.cancel
        config = context.extras.get("config")
        self._tool_name = config.tool.name if config is not None else "tool"
        self._state = self._load_state()
        self._tcp = self._state_pose(self._state.get("active_tcp"))
        self._moves = 0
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
        target = ",".join(f"{v:.6f}" for v in np.degrees(np.asarray(q_rad, float)))
        self._log(f"move {self._moves} q_deg={target} speed_rad_s={speed_rad_s:.9g} accel_rad_s2={accel_rad_s2:.9g}")
        if self.settings.interrupt_at_move == self._moves:
            raise KeyboardInterrupt  # as if the operator's Ctrl-C landed while the arm moved
        if self.settings.fault_at_move == self._moves:
            raise DeviceFault(f"mock robot: protective stop during move {self._moves} (injected)")
        if self.settings.hang_at_move == self._moves:
            self._cancel.wait()  # as a real adapter's wait for arrival, it gives up only on an abort
            raise DeviceFault(f"mock robot: move {self._moves} was aborted")
        q = np.asarray(q_rad, float)
        if np.any(q < self.arm.lower_limits_rad) or np.any(q > self.arm.upper_limits_rad):
            raise DeviceFault("mock robot: target outside joint limits")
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
        self._log("stop")

    # ------------------------------------------------------------------------- the controller's memory
    @property
    def state_path(self) -> Path:
        return Path(self.settings.state_file or "mock-controller.json")

    def _factory_state(self) -> dict:
        tcp = Pose(np.eye(3), np.asarray(self.settings.initial_tcp_mm, float) * MM)
        return {"format": STATE_FORMAT, "active_tcp": tcp.to_mm_rotvec(), "tools": {}}

    def _load_state(self) -> dict:
        path = self.state_path
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
                raise ValueError(f"not a {STATE_FORMAT} file")
            self._state_pose(doc["active_tcp"])
            for slot in doc.get("tools", {}).values():
                self._state_pose(slot)
            return doc
        except FileNotFoundError:
            return self._factory_state()
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.warning("mock controller: %s is damaged (%s); starting from robot.initial_tcp_mm %s", path,
                        str(exc)[:80], list(self.settings.initial_tcp_mm))
            return self._factory_state()

    @staticmethod
    def _state_pose(doc) -> Pose:
        xyz, rv = doc["xyz_mm"], doc["rotvec_rad"]
        if len(xyz) != 3 or len(rv) != 3 or not np.all(np.isfinite(np.r_[xyz, rv])):
            raise ValueError("a TCP in the state file is not three finite numbers and a rotation vector")
        return pose_from_mm_rotvec(xyz, rv)

    def read_tcp(self) -> Pose:
        return self._tcp

    def tool_slot(self, name: str) -> Pose | None:
        """The TCP stored for tool ``name`` (a controller's named tool data), if one was written."""
        slot = self._state.get("tools", {}).get(name)
        return None if slot is None else self._state_pose(slot)

    def write_tcp(self, tcp: Pose) -> Pose:
        self._require()
        kept = tcp
        if self.settings.readback_error_mm is not None:  # a controller that rounds or mangles what it is sent
            kept = Pose(tcp.rotation, tcp.translation_m + np.asarray(self.settings.readback_error_mm) * MM)
        if self.settings.readback_error_deg is not None:
            turn = rotvec_to_matrix([0.0, 0.0, np.radians(self.settings.readback_error_deg)])
            kept = Pose(kept.rotation @ turn, kept.translation_m)
        state = {**self._state, "active_tcp": kept.to_mm_rotvec(), "active_tool": self._tool_name,
                 "tools": {**self._state.get("tools", {}), self._tool_name: kept.to_mm_rotvec()}}
        try:
            write_json_atomic(self.state_path, state)
        except OSError as exc:
            raise DeviceFault(f"mock robot: cannot keep the TCP in {self.state_path}: {exc.strerror or exc}") from None
        self._state, self._tcp = state, kept
        self._log("write_tcp " + " ".join(f"{v:.6f}" for v in tcp.translation_m / MM))
        return self._tcp

    def close(self) -> None:
        self._connected = False
        self._log("close")

    def _require(self) -> None:
        if not self._connected:
            raise DeviceFault("mock robot: not connected")

    def describe_write(self) -> str:
        return f"the mock controller keeps it (as tool {self._tool_name!r}) in {self.state_path}"
