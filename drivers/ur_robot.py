"""Universal Robots arms over RTDE with ur_rtde (its control and receive interfaces).

Every ur_rtde client lives in a host process of its own (``drivers.ur_client``, ``drivers.ur_host``):
each call is bounded in time, a host that overruns a bound, dies, or lets ur_rtde start to reconnect is
killed and reported, and tcpcal's own process never holds (nor destroys) a ur_rtde object. A controller
that stops sending its state for ``stall_timeout_s`` is a fault too: joints that do not change because
nothing arrives must never pass for an arm at rest.

Taking control (``control: script``) uploads ur_rtde's control script, which stops whatever program runs;
``take_over: idle_only`` (the default) first asks the dashboard and refuses a running program
(``CellBusy``, exit 75) without moving anything. With ``control: external_control`` a robot program
hands control over at an External Control node (``drivers.ur_program``, ``tcpcal await-program``) and
gets it back afterwards. Either way the control script's watchdog (``setWatchdog``) halts the arm when
tcpcal stops kicking it for ``watchdog_s``: a tcpcal that is killed or hangs mid-move does not leave the
arm moving.

The flange pose comes from the controller's own calibrated kinematics (``getForwardKinematics`` with a
zero TCP for the very joints read). Protective stop, emergency stop, the control script stopping, a lost
or stalled link raise ``DeviceFault`` (exit 5) with one line that says which; so does an operator's
abort (``AdapterContext.cancel``) in the middle of a move. ``stop()`` never queues behind the run's
calls: it uses the control script if it is free within ``STOP_LOCK_S``, else the dashboard's ``stop``.
What a TCP write changes and how long it lasts: docs/ur.md.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import socket
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from app.errors import CellBusy, DeviceFault, InputError
from app.geometry import Pose, matrix_to_rotvec, rotvec_to_matrix
from app.motion_timing import trapezoid_duration
from drivers.base import AdapterContext, Clock, JointReading, RobotAdapter, WallClock
from drivers.settings import RobotSettings
from drivers.ur_client import (
    RTDE_PORT,
    ClientHost,
    Dashboard,
    dashboard_stop,
    read_outputs,
    rtde_handshake,
)

RUNTIME_PLAYING = 2
RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
SAFETY_NAMES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
BIT_PROTECTIVE, BIT_SAFEGUARD, BIT_SYS_ESTOP, BIT_ROBOT_ESTOP, BIT_ESTOP, BIT_VIOLATION, BIT_FAULT = 2, 4, 5, 6, 7, 8, 9
RECEIVE_VARIABLES = ["timestamp", "actual_q", "actual_qd", "robot_mode", "safety_mode", "runtime_state",
                     "safety_status_bits", "robot_status_bits"]
POLL_S = 0.01
STOP_LOCK_S = 0.2  # stop() waits this long for a call in progress to end, then uses the dashboard
STOP_CALL_S = 1.0  # stopJ (asynchronous) answers in a few ms; longer means the controller is not answering
STOPPED_SHORT_S = 0.25  # at rest this long, short of the target and no motion running: stopped
SCRIPT_START_S = 6.0  # ur_rtde's control constructor waits up to 5 s for its script to play
READBACK_TOLERANCE = 1e-6  # m and rad: setTcp → getTCPOffset is exact on a controller
#: ur_rtde 1.6.5 sends an all-zero TCP to getForwardKinematics in a 6-register recipe, so the script
#: reads the offset from registers 6..11 left over from the previous command; this offset (1e-12 rad
#: about z, nothing physical) selects the 12-register recipe that carries it.
ZERO_TCP = [0.0, 0.0, 0.0, 0.0, 0.0, 1e-12]
#: the flags of ur_rtde 1.6.5's RTDEControlInterface (its FLAG_* constants), for the host process
FLAG_UPLOAD_SCRIPT, FLAG_USE_EXT_UR_CAP, FLAG_NO_WAIT, FLAG_DISABLE_REMOTE_CONTROL_CHECK = 0x01, 0x02, 0x10, 0x80

log = logging.getLogger("tcpcal.ur")


class URRobotSettings(RobotSettings):
    """The ``robot:`` section for ``type: ur`` (seconds, degrees, mm in the key names)."""

    type: Literal["ur"] = "ur"
    host: str = "127.0.0.1"
    rtde_frequency_hz: float = Field(default=125.0, gt=0, le=500)
    connect_timeout_s: float = Field(default=5.0, gt=0, le=60)
    call_timeout_s: float = Field(default=5.0, gt=0, le=60)  # any single call into the client
    move_timeout_margin_s: float = Field(default=10.0, gt=0, le=300)  # beyond the move's planned duration
    stall_timeout_s: float = Field(default=0.5, gt=0, le=10)  # no new RTDE state this long: a fault
    watchdog_s: float = Field(default=0.5, ge=0.05, le=10)  # the control script halts the arm without kicks
    arrive_tolerance_deg: float = Field(default=0.01, gt=0, le=1)
    stop_decel_deg_s2: float = Field(default=120.0, gt=0, le=2000)
    remote_control_check: bool = True  # ask the dashboard "is in remote control" (hosts other than localhost)
    take_over: Literal["idle_only", "always"] = "idle_only"  # control: script: stop a running program?
    control: Literal["script", "external_control"] = "script"
    ur_cap_port: int = Field(default=50002, ge=1024, le=65535)  # external_control: the URCap's script port
    program_check: Literal["verify", "calibrate"] = "verify"  # external_control: what a program asks for
    program_on_failure: Literal["stop", "continue"] = "stop"  # external_control: the program after a failed check
    tcp_write: Literal["active", "installation"] = "active"
    tcp_script_path: str | None = None  # installation: the URScript file written with set_tcp(p[...])
    installation: str | None = None  # installation: reload it through the dashboard after the write
    sim_start_joints_deg: list[float] | None = None  # read by the fake controller only (tcpcal sim ur)

    @model_validator(mode="after")
    def _write_mode(self):
        if self.tcp_write == "installation" and not self.tcp_script_path:
            raise ValueError("tcp_write: installation needs tcp_script_path (the URScript file the installation "
                             "or your programs include)")
        if self.tcp_write == "active" and self.installation:
            raise ValueError("installation is only used with tcp_write: installation")
        if self.control == "external_control" and self.installation:
            raise ValueError("installation: a robot program that handed control over is running, and PolyScope "
                             "loads no installation while a program runs (leave installation out, or use "
                             "control: script)")
        return self

    def identity(self) -> str:
        """One arm per controller: ``ur:<host>``."""
        return f"ur:{self.host}"


def tcp_vector(pose: Pose) -> list[float]:
    return [*map(float, pose.translation_m), *map(float, matrix_to_rotvec(pose.rotation))]


def vector_pose(v) -> Pose:
    v = np.asarray(v, float)
    return Pose(rotvec_to_matrix(v[3:6]), v[:3].copy())


def tcp_script(tcp: Pose, note: str = "") -> str:
    """The URScript snippet that makes a TCP active in every program that includes it."""
    v = tcp_vector(tcp)
    stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    head = f"# written by tcpcal {stamp}{(' — ' + note) if note else ''}\n"
    return head + "set_tcp(p[{}])\n".format(", ".join(f"{x:.12g}" for x in v))


def pose_difference(a: Pose, b: Pose) -> tuple[float, float]:
    """Translation (m) and rotation angle (rad) between two poses (rotation vectors are not unique)."""
    r = a.rotation.T @ b.rotation
    angle = math.acos(min(1.0, max(-1.0, (float(np.trace(r)) - 1.0) / 2.0)))
    return float(np.linalg.norm(a.translation_m - b.translation_m)), angle


def status_fault(connected: bool, bits: int, safety: int, runtime: int) -> str | None:
    """Why the controller's RTDE state rules out going on (``safety_status_bits``: any one stop bit is enough),
    or None."""
    if not connected:
        return "lost the RTDE connection to the controller"
    if bits & ((1 << BIT_ESTOP) | (1 << BIT_SYS_ESTOP) | (1 << BIT_ROBOT_ESTOP)):
        return f"emergency stop (safety mode {SAFETY_NAMES.get(safety, safety)})"
    if bits & (1 << BIT_PROTECTIVE):
        return "protective stop: clear it on the pendant before a new run"
    if bits & ((1 << BIT_SAFEGUARD) | (1 << BIT_VIOLATION) | (1 << BIT_FAULT)):
        return f"safety stop (safety mode {SAFETY_NAMES.get(safety, safety)})"
    if runtime != RUNTIME_PLAYING:
        return (f"the control script stopped (program state {RUNTIME_NAMES.get(runtime, runtime)}): was the "
                f"program stopped on the pendant or by another client?")
    return None


class FreshWatch:
    """The controller's clock must move: the same RTDE timestamp for longer than ``timeout_s`` is a stall
    (joints that do not change because nothing arrives must never pass for an arm at rest)."""

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self._last: tuple[float, float] | None = None  # (RTDE timestamp, when it last changed)

    def update(self, timestamp: float, now: float) -> float | None:
        """Seconds without a new state, when that is beyond the timeout; else None."""
        if self._last is None or timestamp != self._last[0]:
            self._last = (timestamp, now)
            return None
        silent = now - self._last[1]
        return silent if silent > self.timeout_s else None


def readback_differs(want: Pose, back: Pose) -> bool:
    """A read-back TCP that is not the one written: beyond ``READBACK_TOLERANCE`` in position (m) or angle (rad)."""
    dt, dr = pose_difference(want, back)
    return dt > READBACK_TOLERANCE or dr > READBACK_TOLERANCE


def describe_tcp(pose: Pose) -> str:
    """mm and the rotation vector in degrees, for messages."""
    v = tcp_vector(pose)
    return (f"[{', '.join(f'{x * 1e3:.4f}' for x in v[:3])}] mm, rotvec "
            f"[{', '.join(f'{math.degrees(x):.4f}' for x in v[3:])}] deg")


class URRobot(RobotAdapter):
    """A UR e-Series or CB3 arm, driven through ur_rtde's control script (see the module docstring)."""

    Settings: ClassVar[type[URRobotSettings]] = URRobotSettings
    has_own_kinematics: ClassVar[bool] = True

    def __init__(self, settings: URRobotSettings, context: AdapterContext):
        self.settings = settings
        self._clock = context.clock if isinstance(context.clock, WallClock) else WallClock()
        self.name = f"UR {settings.host}"
        self._cancel: threading.Event = context.cancel
        self._handover = context.extras.get("ur_handover")  # drivers.ur_program.ProgramHandover
        self._host: ClientHost | None = None
        self._fault: str | None = None
        self._took_control = False  # our control script was started: if the link is lost, stop what runs
        self._fresh = FreshWatch(settings.stall_timeout_s)

    @property
    def clock(self) -> Clock:
        return self._clock

    # ------------------------------------------------------------------------ host calls
    def _call(self, what: str, kind: str, method: str, *args: Any, timeout: float | None = None) -> Any:
        """One client call in the host; DeviceFault if it fails or overruns ``call_timeout_s``."""
        host = self._require()
        return host.request(what, "call", kind, method, list(args),
                            timeout=self.settings.call_timeout_s if timeout is None else timeout)

    def _batch(self, what: str, calls: list[tuple[str, str, list]]) -> list:
        return self._require().request(what, "batch", calls, timeout=self.settings.call_timeout_s)

    def _require(self) -> ClientHost:
        host = self._host
        if host is None:
            raise DeviceFault(f"{self.name}: not connected")
        return host

    # ------------------------------------------------------------------------------ connect
    def connect(self) -> None:
        s = self.settings
        self._fault, self._took_control = None, False  # a new connection: nothing latched
        self._fresh = FreshWatch(self.settings.stall_timeout_s)
        if s.control == "external_control":
            if self._handover is None:
                raise InputError("robot.control: external_control: a robot program hands control over at its "
                                 "External Control node; start the check with `tcpcal await-program`")
            self._host = self._handover.host
            self._took_control = True
            self.check()
            return
        self._probe()
        host = ClientHost(self.name)
        self._host = host
        try:
            host.request("RTDE receive interface", "open", "receive",
                         [s.host, s.rtde_frequency_hz, RECEIVE_VARIABLES], timeout=s.connect_timeout_s)
            flags = FLAG_UPLOAD_SCRIPT | (0 if s.remote_control_check else FLAG_DISABLE_REMOTE_CONTROL_CHECK)
            self._took_control = True  # from here on a program of ours may run there
            host.request("starting ur_rtde's control script", "open", "control",
                         [s.host, s.rtde_frequency_hz, flags, s.ur_cap_port],
                         timeout=s.connect_timeout_s + SCRIPT_START_S)
            self._await_playing()
            start_watchdog(host, s, self.name)
        except BaseException:
            self._drop_host()
            raise
        self.check()

    def _await_playing(self) -> None:
        """The receive interface may still hold the state from before the script upload: wait for PLAYING."""
        deadline = time.monotonic() + self.settings.connect_timeout_s
        while time.monotonic() < deadline:
            if self._cancel.is_set():
                raise DeviceFault(f"{self.name}: connect was aborted")
            if self._call("runtime state", "receive", "getRuntimeState") == RUNTIME_PLAYING:
                return
            time.sleep(1.0 / self.settings.rtde_frequency_hz)  # one RTDE cycle: the next state arrives
        raise DeviceFault(f"{self.name}: ur_rtde's control script did not start playing within "
                          f"{self.settings.connect_timeout_s:g} s")

    def _probe(self) -> None:
        """The dashboard (remote control; a program running?) and the RTDE handshake, with timeouts."""
        s = self.settings
        t = s.connect_timeout_s
        with Dashboard(s.host, t, self.name) as db:
            db.banner()
            version = db.ask("PolyscopeVersion")
            if s.remote_control_check and s.host not in ("localhost", "127.0.0.1") and _ps_at_least(version, 5, 6):
                answer = db.ask("is in remote control")
                if "true" not in answer.lower():
                    raise DeviceFault(f"{self.name}: the robot is not in remote control (the pendant's "
                                      f"Remote Control switch); dashboard said {answer!r}")
            state = db.ask("programState")
            running = state.split(" ", 1)[0].upper() in ("PLAYING", "PAUSED")
            if running and s.take_over == "idle_only":
                raise CellBusy(f"{self.name}: a program is running on the robot; nothing was moved (dashboard "
                               f"programState: {state!r}; robot.take_over: always would stop it)")
            if running:
                # stopped here, not by ur_rtde: its constructor would send a program that is not its own
                # script a stop command and wait up to 300 s for it to obey
                log.warning("%s: a program was running on the robot (%s): stopping it to take control "
                            "(robot.take_over: always)", self.name, state)
                db.ask("stop")
        probe_rtde(s.host, t, self.name)

    # ------------------------------------------------------------------------------- status
    def check(self) -> None:
        """DeviceFault on a lost or stalled link, a protective or emergency stop, or the control script stopped."""
        if self._fault:
            raise DeviceFault(self._fault)
        connected, ts, bits, safety, runtime = self._batch("status", [
            ("receive", "isConnected", []), ("receive", "getTimestamp", []), ("receive", "getSafetyStatusBits", []),
            ("receive", "getSafetyMode", []), ("receive", "getRuntimeState", [])])
        why = status_fault(connected, bits, safety, runtime)
        if why:
            self._fault = f"{self.name}: {why}"
            raise DeviceFault(self._fault)
        self._check_fresh(ts)

    def _check_fresh(self, timestamp: float) -> None:
        silent = self._fresh.update(timestamp, time.monotonic())
        if silent is not None:
            self._fault = (f"{self.name}: the controller stopped sending its state (no RTDE update for "
                           f"{silent:.1f} s): it has stalled, or the network is down")
            raise DeviceFault(self._fault)

    # ----------------------------------------------------------------------------- joints
    def read_joints(self) -> JointReading:
        q, ts = self._batch("joints", [("receive", "getActualQ", []), ("receive", "getTimestamp", [])])
        t = self._clock.now()
        q = np.asarray(q, float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            self.check()
            raise DeviceFault(f"{self.name}: the controller sent no joint positions")
        self._check_fresh(ts)
        flange = self._call("getForwardKinematics", "control", "getForwardKinematics", q.tolist(), ZERO_TCP)
        if len(flange) != 6 or not np.all(np.isfinite(flange)):
            self.check()
            raise DeviceFault(f"{self.name}: getForwardKinematics did not answer")
        return JointReading(q, t, vector_pose(flange))

    def move_joints(self, q_rad: np.ndarray, speed_rad_s: float, accel_rad_s2: float) -> None:
        """moveJ (asynchronous, so stop() can interrupt it) and wait for arrival, watching for faults."""
        self.check()
        target = np.asarray(q_rad, float)
        here = np.asarray(self._call("getActualQ", "receive", "getActualQ"), float)
        planned = trapezoid_duration(float(np.max(np.abs(target - here))), speed_rad_s, accel_rad_s2)
        ok = self._call("moveJ", "control", "moveJ", target.tolist(), float(speed_rad_s), float(accel_rad_s2), True)
        if not ok:
            self.check()
            raise DeviceFault(f"{self.name}: the controller refused moveJ")
        deadline = self._clock.now() + planned + self.settings.move_timeout_margin_s
        tol = math.radians(self.settings.arrive_tolerance_deg)
        still_since: float | None = None
        while True:
            if self._cancel.is_set():  # the operator aborted: the run stops the arm next
                raise DeviceFault(f"{self.name}: the move was aborted")
            self.check()
            progress, q, qd = self._batch("progress", [("control", "getAsyncOperationProgressEx", []),
                                                       ("receive", "getActualQ", []), ("receive", "getActualQd", [])])
            running = progress["running"]
            now = self._clock.now()
            if not running and np.max(np.abs(np.asarray(q) - target)) <= tol:
                return
            if not running and np.max(np.abs(qd)) < 1e-6:  # at rest short of the target: stopped
                still_since = now if still_since is None else still_since
                if now - still_since > STOPPED_SHORT_S:
                    raise DeviceFault(f"{self.name}: the motion stopped short of its target")
            else:
                still_since = None
            if now > deadline:
                self.stop()
                limit = planned + self.settings.move_timeout_margin_s
                raise DeviceFault(f"{self.name}: the arm did not arrive within {limit:.1f} s")
            self._clock.sleep(POLL_S)

    def is_steady(self) -> bool:
        return bool(self._call("isSteady", "control", "isSteady"))

    def stop(self) -> None:
        """stopJ through the control script; where it cannot take it (a fault, the host gone or still inside
        another call after ``STOP_LOCK_S``), the dashboard's ``stop``. Never raises, never queues behind the
        run's calls, every step is bounded, and it works from any thread in any state of the client."""
        host = self._host
        if host is not None and host.alive and host.wait_idle(STOP_LOCK_S):
            decel = math.radians(self.settings.stop_decel_deg_s2)
            with contextlib.suppress(DeviceFault):
                if host.request("stopJ", "stop_j", decel, timeout=min(STOP_CALL_S, self.settings.call_timeout_s)):
                    return
        if not self._took_control:
            return  # nothing of ours runs there (and a program that does is not ours to stop)
        with contextlib.suppress(DeviceFault):
            dashboard_stop(self.settings.host, self.settings.call_timeout_s, self.name)

    # -------------------------------------------------------------------------------- TCP
    def read_tcp(self) -> Pose:
        v = self._call("getTCPOffset", "control", "getTCPOffset")
        if len(v) != 6:
            self.check()
            raise DeviceFault(f"{self.name}: getTCPOffset did not answer")
        return vector_pose(v)

    @classmethod
    def peek_tcp(cls, settings: URRobotSettings, context: AdapterContext) -> Pose:
        """The controller's active TCP from the RTDE output ``tcp_offset``: no control script, nothing stopped."""
        v = read_outputs(settings.host, ["tcp_offset"], settings.connect_timeout_s)["tcp_offset"]
        return vector_pose(v)

    def write_tcp(self, tcp: Pose) -> Pose:
        """Make ``tcp`` active (setTcp, or the installation's reload) and read it back (docs/ur.md)."""
        self.check()
        s = self.settings
        if s.tcp_write == "installation":
            self._write_snippet(tcp)
            if s.installation:
                return self._reload_installation(tcp)
        either = "(the controller may hold the new TCP or the previous one)"
        try:
            ok = self._call("setTcp", "control", "setTcp", tcp_vector(tcp))
        except DeviceFault as exc:
            raise DeviceFault(f"{exc} {either}") from None
        try:
            if not ok:  # why, if the controller says; else the read-back below tells what it holds
                self.check()
            back = self.read_tcp()
        except DeviceFault as exc:
            raise DeviceFault(f"{exc} {either}") from None
        self._compare(tcp, back, "setTcp")
        return back

    def _compare(self, want: Pose, back: Pose, how: str) -> None:
        if readback_differs(want, back):
            raise DeviceFault(f"{self.name}: after {how} the controller reads back TCP {describe_tcp(back)}, not "
                              f"the {describe_tcp(want)} written (it may hold either)")

    def _write_snippet(self, tcp: Pose) -> None:
        """The URScript file that makes the TCP last, written atomically."""
        s = self.settings
        path = Path(s.tcp_script_path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(tcp_script(tcp, f"installation {s.installation}" if s.installation else ""), "utf-8")
            tmp.replace(path)
        except OSError as exc:
            raise DeviceFault(f"{self.name}: cannot write {path}: {exc.strerror or exc}") from None

    def _reload_installation(self, tcp: Pose) -> Pose:
        """Stop the control script, load the installation (which reads the file), start a new control script
        and read back: nothing set the TCP but the installation, so reading the new one proves it lasts."""
        s = self.settings
        with Dashboard(s.host, s.call_timeout_s, self.name) as db:
            db.ask("PolyscopeVersion")  # the dashboard answers before the script is stopped
            self._call("stopScript", "control", "stopScript")
            answer = db.ask(f"load installation {s.installation}")
            if not answer.startswith("Loading installation"):
                raise DeviceFault(f"{self.name}: the dashboard did not load installation {s.installation}: {answer!r}")
        self._drop_host()
        self.connect()
        back = self.read_tcp()
        self._compare(tcp, back, f"reloading installation {s.installation}")
        return back

    def describe_write(self) -> str:
        s = self.settings
        if s.tcp_write == "active":
            return ("set with setTcp: active until a PolyScope program starts, the installation is loaded or the "
                    "controller restarts (tcp_write: installation makes it last)")
        if s.installation:
            return (f"written to {s.tcp_script_path} and installation {s.installation} reloaded: the controller "
                    f"reads it back from the installation")
        return f"set with setTcp and written to {s.tcp_script_path} for the programs that include it"

    # ------------------------------------------------------------------------------ close
    def _drop_host(self) -> None:
        host, self._host = self._host, None
        if host is not None and (self._handover is None or host is not self._handover.host):
            host.kill()

    def close(self) -> None:
        """End ur_rtde's control script (its watchdog would, a little later), then the host process.

        A program's hand-over is not ours to end (``ProgramHandover.release``)."""
        host = self._host
        if host is None:
            return
        if self._handover is not None and host is self._handover.host:
            self._host = None
            return
        if host.alive and host.wait_idle(STOP_LOCK_S):
            try:
                host.request("stopScript", "call", "control", "stopScript", [], timeout=self.settings.call_timeout_s)
            except DeviceFault as exc:
                log.warning("%s: could not end ur_rtde's control script (%s); its watchdog stops it within "
                            "%g s", self.name, exc, self.settings.watchdog_s)
        self._drop_host()


def probe_rtde(host: str, timeout: float, name: str) -> None:
    """The RTDE handshake on a socket with a timeout: the controller answers before a host waits on it."""
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout) as sock:
            rtde_handshake(sock)
    except (OSError, ConnectionError) as exc:
        raise DeviceFault(f"{name}: RTDE (port {RTDE_PORT}) not answering: {exc}") from None


def start_watchdog(host: ClientHost, s: URRobotSettings, name: str) -> None:
    """setWatchdog in the control script, kicked from the host while this process renews its lease.

    The host kicks every ``watchdog_s / 5``; this process renews a lease of ``watchdog_s`` as often, so a
    process that dies stops the kicks at once (the host ends with it) and one that hangs within
    ``watchdog_s``; the control script halts the arm ``watchdog_s`` after the last kick."""
    every = s.watchdog_s / 5
    # setWatchdog fails only where the script does not run or a safety stop holds it: the caller's check says which
    host.request("setWatchdog", "watchdog", 1.0 / s.watchdog_s, every, s.watchdog_s, timeout=s.call_timeout_s)
    host.keep_leased(s.watchdog_s, every)


def _ps_at_least(version: str, major: int, minor: int) -> bool:
    m = re.search(r"(\d+)\.(\d+)\.\d+", version)
    return bool(m) and (int(m.group(1)), int(m.group(2))) >= (major, minor)
