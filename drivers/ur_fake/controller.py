"""The fake UR controller's state: joints moving on trapezoidal profiles, safety, registers, and an
emulation of the register protocol ur_rtde's control script speaks (only the commands tcpcal uses).

Everything here runs under one lock, driven by the network threads in ``server``: each RTDE input
package calls ``on_inputs`` and each output package calls ``snapshot``. Time is wall time; the joint
positions are a function of it, so there is no physics thread.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.geometry import Pose
from app.kinematics import build_model, named_model

# runtime_state (RTDE): what the controller's program is doing
STOPPED, PLAYING, PAUSED = 1, 2, 4
# safety_mode (RTDE) and the safety_status_bits bit numbers ur_rtde tests
SAFETY_NORMAL, SAFETY_PROTECTIVE, SAFETY_ROBOT_ESTOP = 1, 3, 7
BIT_NORMAL, BIT_PROTECTIVE, BIT_ESTOP = 0, 2, 7
ROBOT_MODE_RUNNING = 7

# command ids of ur_rtde 1.6.5's control script (input_int_register_0)
CMD_MOVEJ, CMD_SET_TCP, CMD_PROTECTIVE_STOP, CMD_STOPL, CMD_STOPJ = 1, 29, 31, 33, 34
CMD_GET_TCP, CMD_FK_DEFAULT, CMD_FK_ARGS, CMD_IS_STEADY, CMD_FLANGE_POSE, CMD_STOP_SCRIPT = 40, 43, 44, 47, 58, 255
REALTIME_CMDS = {6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
READY, DONE = 1, 2
ASYNC_RUNNING_BIT = 1 << 15

DIGITAL_INPUTS = 18  # actual_digital_input_bits: 0-7 standard, 8-15 configurable, 16-17 tool
FAULTS = ("protective_stop", "estop", "script_stop", "dashboard_mute", "vanish", "freeze")
_SET_TCP = re.compile(r"set_tcp\(\s*p\[([^\]]*)\]\s*\)")


def pose_to_vector(pose: Pose) -> list[float]:
    return [*map(float, pose.translation_m), *map(float, pose.rotvec_rad)]


def vector_to_pose(v) -> Pose:
    from app.geometry import rotvec_to_matrix

    v = np.asarray(v, float)
    return Pose(rotvec_to_matrix(v[3:6]), v[:3].copy())


def parse_tcp_script(text: str) -> list[float] | None:
    """The last ``set_tcp(p[...])`` in a URScript file, as the controller would apply it."""
    found = _SET_TCP.findall(text)
    if not found:
        return None
    values = [float(x) for x in found[-1].split(",")]
    return values if len(values) == 6 else None


@dataclass
class Motion:
    """A joint move from rest to rest, all joints scaled to the leading one (as UR's movej)."""

    q0: np.ndarray
    q1: np.ndarray
    t0: float
    v: float
    a: float
    duration: float = field(init=False)

    def __post_init__(self) -> None:
        d = float(np.max(np.abs(self.q1 - self.q0)))
        self.distance = d
        if d <= 0:
            self.duration, self.t_acc, self.v_peak = 0.0, 0.0, 0.0
        elif d >= self.v**2 / self.a:
            self.t_acc, self.v_peak = self.v / self.a, self.v
            self.duration = d / self.v + self.v / self.a
        else:
            self.t_acc = float(np.sqrt(d / self.a))
            self.v_peak = self.a * self.t_acc
            self.duration = 2 * self.t_acc

    def _s(self, t: float) -> tuple[float, float]:
        """Distance and speed of the leading joint ``t`` s after the start."""
        t = min(max(t, 0.0), self.duration)
        a, ta, vp, tt = self.a, self.t_acc, self.v_peak, self.duration
        if t < ta:
            return 0.5 * a * t * t, a * t
        if t <= tt - ta:
            return 0.5 * a * ta * ta + vp * (t - ta), vp
        r = tt - t
        return self.distance - 0.5 * a * r * r, a * r

    def state(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        if self.distance <= 0:
            return self.q1.copy(), np.zeros_like(self.q1)
        s, ds = self._s(now - self.t0)
        unit = (self.q1 - self.q0) / self.distance
        return self.q0 + unit * s, unit * ds

    def done(self, now: float) -> bool:
        return now - self.t0 >= self.duration


@dataclass
class Braking:
    """A stopj: every joint decelerates from its current speed, arriving at rest together."""

    q0: np.ndarray
    qd0: np.ndarray
    t0: float
    duration: float

    def state(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        t = min(max(now - self.t0, 0.0), self.duration)
        if self.duration <= 0:
            return self.q0.copy(), np.zeros_like(self.q0)
        k = 1.0 - t / self.duration
        return self.q0 + self.qd0 * (t - 0.5 * t * t / self.duration), self.qd0 * k

    def done(self, now: float) -> bool:
        return now - self.t0 >= self.duration


class Controller:
    """One fake UR e-Series controller (PolyScope 5.11) with a named kinematic model."""

    VERSION = (5, 11, 0, 108249)

    def __init__(self, model: str = "ur5e", start_q: np.ndarray | None = None, tcp_script_path: str | None = None,
                 faults: dict[str, int] | None = None, log=None):
        self.arm = build_model(named_model(model))
        self.model_name = model
        self.lock = threading.RLock()
        self.t_start = time.monotonic()
        self.q = np.zeros(6) if start_q is None else np.asarray(start_q, float).copy()
        self.motion: Motion | Braking | None = None
        self.runtime_state = STOPPED
        self.safety_mode = SAFETY_NORMAL
        self.program = "<none>"
        self.installation = "default.installation"
        self.tcp_script_path = tcp_script_path
        self.installation_tcp = [0.0] * 6  # what the loaded installation sets at each program start
        self.active_tcp = [0.0] * 6
        self.inputs: dict[str, float | int] = {}  # RTDE input registers
        self.digital_inputs = 0  # the electrical inputs, set by tests through the control port
        self.out_int = [0, 0, 0]
        self.out_double = [0.0] * 6
        self.executing = False
        self.pending_done = False  # a synchronous movej reports done on arrival
        self.async_running = False
        self.async_count = 0
        self.async_op = 0
        self.dashboard_mute = False
        self.frozen = False
        self.faults = dict(faults or {})  # kind -> move number (1-based) it fires in the middle of
        self.scheduled: list[tuple[float, str]] = []
        self.last_movej: dict | None = None  # the target, speed and acceleration the last movej asked for
        self.counts: dict[str, int] = {"movej": 0, "stopj": 0, "stopl": 0, "set_tcp": 0, "stop_script": 0,
                                       "dashboard_stop": 0, "scripts": 0}
        self.log = log or (lambda msg: None)
        self._write_async(-1)
        for kind, at in list(self.faults.items()):
            if at == 0:  # from the start
                self.inject(kind)

    # ------------------------------------------------------------------------------------- time
    def now(self) -> float:
        return time.monotonic() - self.t_start

    def tick(self) -> None:
        """Advance the motion and fire scheduled faults (call under the lock)."""
        now = self.now()
        for when, kind in list(self.scheduled):
            if now >= when:
                self.scheduled.remove((when, kind))
                self.inject(kind)
        if self.motion is not None and self.motion.done(now):
            self.q, _ = self.motion.state(now)
            self.motion = None
            if self.async_running:
                self.async_running = False
                self._write_async(-1)
            if self.pending_done:
                self.pending_done = False
                self.out_int[0] = DONE

    def joints(self) -> tuple[np.ndarray, np.ndarray]:
        if self.motion is None:
            return self.q.copy(), np.zeros(6)
        return self.motion.state(self.now())

    # ---------------------------------------------------------------------------------- faults
    def inject(self, kind: str) -> None:
        """Make a fault happen now (called under the lock; ``vanish`` is handled by the server)."""
        self.log(f"fault: {kind}")
        if kind in ("protective_stop", "estop"):
            self._halt(0.05)
            self.safety_mode = SAFETY_PROTECTIVE if kind == "protective_stop" else SAFETY_ROBOT_ESTOP
            if self.runtime_state == PLAYING:
                self.runtime_state = PAUSED
        elif kind == "script_stop":
            self._halt(0.1)
            self._end_program()
        elif kind == "dashboard_mute":
            self.dashboard_mute = True
        elif kind == "freeze":
            self.frozen = True
        elif kind == "vanish":
            self.vanish()
        elif kind == "reset":
            self.safety_mode, self.dashboard_mute, self.frozen = SAFETY_NORMAL, False, False
            if self.runtime_state == PAUSED:
                self._end_program()

    def vanish(self) -> None:  # replaced by the server with a hard exit
        self.frozen = True

    def _halt(self, duration: float) -> None:
        q, qd = self.joints()
        self.q = q
        self.motion = Braking(q, qd, self.now(), duration) if np.any(qd) else None

    def _end_program(self) -> None:
        self.runtime_state = STOPPED
        self.executing = False
        self.active_tcp = list(self.installation_tcp)
        if self.async_running:
            self.async_running = False
            self._write_async(-1)

    # --------------------------------------------------------------------------- status words
    def safety_status_bits(self) -> int:
        if self.safety_mode == SAFETY_PROTECTIVE:
            return 1 << BIT_PROTECTIVE
        if self.safety_mode == SAFETY_ROBOT_ESTOP:
            return (1 << BIT_ESTOP) | (1 << 6)
        return 1 << BIT_NORMAL

    def robot_status_bits(self) -> int:
        return 1 | (2 if self.runtime_state == PLAYING else 0)

    def _write_async(self, value: int) -> None:
        """The async progress word of the control script: op id, change count, running bit."""
        self.async_count = (self.async_count + 1) % 128
        if value == 0:
            self.async_op = (self.async_op + 1) % 128
        word = self.async_count * 65536 + self.async_op * 16777216
        if value >= 0:
            word += min(value, 32767) + ASYNC_RUNNING_BIT
        self.out_int[2] = word

    # ----------------------------------------------------------------------------- programs
    def start_control_script(self) -> None:
        """A ``def rtde_control():`` program arrived on the script port: it replaces any running one."""
        self.counts["scripts"] += 1
        self._halt(0.05)
        self.program = "rtde_control"
        self.runtime_state = PLAYING
        self.executing = False
        self.pending_done = False
        self.active_tcp = list(self.installation_tcp)
        self._write_async(-1)
        self.out_int[0] = READY

    def start_other_program(self, name: str) -> None:
        """Any other top-level program: run it as a no-op that ends at once."""
        self.counts["scripts"] += 1
        self._halt(0.05)
        self.program = name
        self._end_program()

    def load_installation(self, name: str) -> str:
        if self.runtime_state == PLAYING:
            return f"Failed to load installation: {name} (a program is running)"
        if self.tcp_script_path:
            path = Path(self.tcp_script_path)
            if path.is_file():
                tcp = parse_tcp_script(path.read_text(encoding="utf-8", errors="replace"))
                if tcp is not None:
                    self.installation_tcp = tcp
                    self.active_tcp = list(tcp)
        self.installation = name
        return f"Loading installation: {name}"

    # ------------------------------------------------------------------------------- inputs
    def set_digital_input(self, bit: int, high: bool) -> None:
        """Drive one digital input (a button wired to the controller); call under the lock."""
        if not 0 <= bit < DIGITAL_INPUTS:
            raise ValueError(f"digital input {bit} does not exist (0 … {DIGITAL_INPUTS - 1})")
        mask = 1 << bit
        self.digital_inputs = (self.digital_inputs | mask) if high else (self.digital_inputs & ~mask)
        self.log(f"digital input {bit} {'high' if high else 'low'}")

    def _reg(self, kind: str, i: int) -> float:
        return self.inputs.get(f"input_{kind}_register_{i}", 0)

    def _doubles(self, start: int, n: int = 6) -> np.ndarray:
        return np.array([float(self._reg("double", start + k)) for k in range(n)])

    def on_inputs(self, values: dict[str, float | int]) -> None:
        """An RTDE input package: update the registers and step the control script's main loop."""
        self.tick()
        self.inputs.update(values)
        if "input_int_register_0" not in values or self.runtime_state != PLAYING or self.program != "rtde_control":
            return
        cmd = int(values["input_int_register_0"])
        if cmd in REALTIME_CMDS:
            self._process(cmd)
            self.out_int[0] = READY
        elif cmd == 0:
            self.executing = False
            self.out_int[0] = READY
        elif not self.executing:
            self.executing = True
            self._process(cmd)

    def _process(self, cmd: int) -> None:
        done = True
        if cmd == CMD_MOVEJ:
            done = self._movej(self._doubles(0), float(self._reg("double", 6)), float(self._reg("double", 7)),
                               int(self._reg("int", 1)) == 1)
        elif cmd == CMD_SET_TCP:
            self.counts["set_tcp"] += 1
            self.active_tcp = [float(x) for x in self._doubles(0)]
        elif cmd == CMD_GET_TCP:
            self.out_double = list(self.active_tcp)
        elif cmd == CMD_FK_DEFAULT:
            self.out_double = self._fk(self.joints()[0], self.active_tcp)
        elif cmd == CMD_FK_ARGS:
            self.out_double = self._fk(self._doubles(0), self._doubles(6))
        elif cmd == CMD_FLANGE_POSE:
            self.out_double = self._fk(self.joints()[0], [0.0] * 6)
        elif cmd == CMD_IS_STEADY:
            self.out_int[1] = 1 if self.motion is None else 0
        elif cmd in (CMD_STOPJ, CMD_STOPL):
            self.counts["stopj" if cmd == CMD_STOPJ else "stopl"] += 1
            self._stop(max(float(self._reg("double", 0)), 1e-3))
        elif cmd == CMD_PROTECTIVE_STOP:
            self.inject("protective_stop")
        elif cmd == CMD_STOP_SCRIPT:
            self.counts["stop_script"] += 1
            self._halt(0.05)
            self._end_program()
            return
        if done:
            self.out_int[0] = DONE

    def _movej(self, q: np.ndarray, v: float, a: float, asynchronous: bool) -> bool:
        self.counts["movej"] += 1
        self.last_movej = {"q_rad": [float(x) for x in q], "speed_rad_s": v, "accel_rad_s2": a,
                           "asynchronous": asynchronous}
        q_now, _ = self.joints()
        self.q = q_now
        if self.safety_mode != SAFETY_NORMAL:
            return True
        self.motion = Motion(q_now, np.asarray(q, float), self.now(), max(v, 1e-6), max(a, 1e-6))
        n = self.counts["movej"]
        for kind, at in self.faults.items():
            if at == n:
                self.scheduled.append((self.now() + self.motion.duration / 2, kind))
        self.log(f"movej #{n} to {np.round(np.degrees(q), 3).tolist()} deg in {self.motion.duration:.2f} s")
        if asynchronous:
            self.async_running = True
            self._write_async(0)
            return True
        self.pending_done = True
        return False

    def _stop(self, decel: float) -> None:
        q, qd = self.joints()
        self.q = q
        if self.async_running:
            self.async_running = False
            self._write_async(-1)
        speed = float(np.max(np.abs(qd)))
        self.motion = Braking(q, qd, self.now(), speed / decel) if speed > 0 else None

    def _fk(self, q, tcp) -> list[float]:
        return pose_to_vector(self.arm.flange_pose(np.asarray(q, float)) @ vector_to_pose(tcp))

    # -------------------------------------------------------------------------------- outputs
    def snapshot(self) -> dict[str, object]:
        """The values an RTDE output package may carry, now."""
        self.tick()
        q, qd = self.joints()
        tcp = self._fk(q, self.active_tcp)
        out: dict[str, object] = {
            "timestamp": self.now(), "actual_q": q.tolist(), "target_q": q.tolist(), "actual_qd": qd.tolist(),
            "target_qd": qd.tolist(), "actual_TCP_pose": tcp, "target_TCP_pose": tcp, "actual_TCP_speed": [0.0] * 6,
            "robot_mode": ROBOT_MODE_RUNNING, "safety_mode": self.safety_mode, "runtime_state": self.runtime_state,
            "robot_status_bits": self.robot_status_bits(), "safety_status_bits": self.safety_status_bits(),
            "speed_scaling": 1.0, "target_speed_fraction": 1.0, "actual_execution_time": 0.1,
            "joint_mode": [253] * 6, "actual_digital_input_bits": self.digital_inputs, "actual_digital_output_bits": 0,
        }
        for i, v in enumerate(self.out_int):
            out[f"output_int_register_{i}"] = v
        for i, v in enumerate(self.out_double):
            out[f"output_double_register_{i}"] = v
        return out

    def state_report(self) -> dict:
        with self.lock:
            q, _ = self.joints()
            return {"q_rad": q.tolist(), "moving": self.motion is not None, "runtime_state": self.runtime_state,
                    "safety_mode": self.safety_mode, "active_tcp": self.active_tcp,
                    "installation_tcp": self.installation_tcp, "installation": self.installation,
                    "digital_inputs": self.digital_inputs, "last_movej": self.last_movej,
                    "counts": dict(self.counts)}
