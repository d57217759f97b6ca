"""The fake controller's network side: RTDE (30004), the dashboard (29999), the script port (30003)
and a small line-based control port (30099) for tests to inject faults, drive the digital inputs,
restart the controller and read the state.

One thread per connection; all state lives in ``Controller`` and ``PolyScope`` under the controller's
lock. The RTDE sender pushes output packages at the rate each client asked for, without pause (ur_rtde
drops a link silent for 2.5 s), and answers every handshake request (its handshake reads have no
timeout). Input variables are claimed by the connection that set them up, as on a real controller: a
second client asking for one gets ``IN_USE``.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
import struct
import threading
import time

from drivers.ur_fake.controller import FAULTS, PAUSED, PLAYING, SAFETY_NAMES, SAFETY_PROTECTIVE, Controller
from drivers.ur_fake.polyscope import PolyScope

DASHBOARD_PORT, SCRIPT_PORT, RTDE_PORT, CONTROL_PORT = 29999, 30003, 30004, 30099

# RTDE message types
RTDE_VERSION, RTDE_URCONTROL, RTDE_TEXT = ord("V"), ord("v"), ord("M")
RTDE_OUTPUTS, RTDE_INPUTS, RTDE_START, RTDE_PAUSE, RTDE_DATA = ord("O"), ord("I"), ord("S"), ord("P"), ord("U")

_FMT = {"DOUBLE": ">d", "INT32": ">i", "UINT32": ">I", "UINT64": ">Q", "UINT8": ">B", "BOOL": ">?",
        "VECTOR6D": ">6d", "VECTOR3D": ">3d", "VECTOR6INT32": ">6i", "VECTOR6UINT32": ">6I"}
_OUTPUT_TYPES = {
    "timestamp": "DOUBLE", "actual_q": "VECTOR6D", "target_q": "VECTOR6D", "actual_qd": "VECTOR6D",
    "target_qd": "VECTOR6D", "actual_TCP_pose": "VECTOR6D", "target_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D", "tcp_offset": "VECTOR6D", "robot_mode": "INT32", "safety_mode": "INT32",
    "runtime_state": "UINT32", "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_execution_time": "DOUBLE",
    "joint_mode": "VECTOR6INT32", "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
}
_OUTPUT_TYPES.update({f"output_int_register_{i}": "INT32" for i in range(3)})
_OUTPUT_TYPES.update({f"output_double_register_{i}": "DOUBLE" for i in range(6)})
_INPUT_TYPES = {
    "external_force_torque": "VECTOR6D",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
}


def _input_type(name: str) -> str:
    for prefix, kind in (("input_int_register_", "INT32"), ("input_double_register_", "DOUBLE"),
                         ("input_bit_register_", "BOOL")):
        if name.startswith(prefix) and name[len(prefix):].isdigit() and int(name[len(prefix):]) < 48:
            return kind
    return _INPUT_TYPES.get(name, "NOT_FOUND")


def _pack(kind: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), kind) + payload


class FakeUR:
    """All listeners of one fake controller on one loopback address."""

    def __init__(self, host: str, controller: Controller, polyscope: PolyScope, verbose: bool = False):
        self.host = host
        self.ctl = controller
        self.ps = polyscope
        self.verbose = verbose
        self.stop_event = threading.Event()
        self.listeners: list[socket.socket] = []
        self.connections: set[socket.socket] = set()
        self.claims: dict[str, int] = {}  # RTDE input variable -> the connection that set it up
        self._conn_lock = threading.Lock()
        controller.vanish = self.vanish  # type: ignore[method-assign]
        controller.on_restart = self.drop_connections

    def log(self, msg: str) -> None:
        if self.verbose:
            print(f"[fake-ur {self.host}] {msg}", flush=True)

    # ------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        for port, handler in ((DASHBOARD_PORT, self._dashboard), (SCRIPT_PORT, self._script),
                              (RTDE_PORT, self._rtde), (CONTROL_PORT, self._control)):
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.host, port))
            sock.listen(8)
            self.listeners.append(sock)
            threading.Thread(target=self._accept, args=(sock, handler, port != CONTROL_PORT), daemon=True,
                             name=f"accept-{port}").start()

    def _accept(self, sock: socket.socket, handler, robot_side: bool) -> None:
        while not self.stop_event.is_set():
            try:
                conn, _ = sock.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if robot_side:
                with self._conn_lock:
                    self.connections.add(conn)
            threading.Thread(target=self._guard, args=(handler, conn), daemon=True).start()

    def _guard(self, handler, conn: socket.socket) -> None:
        try:
            handler(conn)
        except (OSError, ConnectionError, struct.error, UnicodeDecodeError):
            pass
        finally:
            with self._conn_lock:
                self.connections.discard(conn)
                for name in [n for n, owner in self.claims.items() if owner == id(conn)]:
                    del self.claims[name]
            with contextlib.suppress(OSError):
                conn.close()

    def drop_connections(self) -> None:
        """A restarting controller closes every client connection (the control port stays)."""
        with self._conn_lock:
            for conn in list(self.connections):
                with contextlib.suppress(OSError):
                    conn.shutdown(socket.SHUT_RDWR)

    def vanish(self) -> None:
        """The controller disappears: every socket closes at once, as when the process dies."""
        self.log("vanishing")
        os._exit(0)

    def _frozen_wait(self) -> None:
        while self.ctl.frozen and not self.stop_event.is_set():
            time.sleep(0.05)

    # ------------------------------------------------------------------------------ dashboard
    def _dashboard(self, conn: socket.socket) -> None:
        if self.ctl.dashboard_mute:
            while conn.recv(1024):  # accept and never answer, as a hung dashboard server
                pass
            return
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        while True:
            data = conn.recv(1024)
            if not data:
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self._frozen_wait()
                if self.ctl.dashboard_mute:
                    continue
                reply = self._dashboard_reply(line.decode(errors="replace").strip())
                if reply is None:
                    return
                conn.sendall(reply.encode() + b"\n")

    def _dashboard_reply(self, cmd: str) -> str | None:
        """The PolyScope 5 dashboard server's answers (the commands tcpcal and ur_rtde use)."""
        ctl, ps = self.ctl, self.ps
        with ctl.lock:
            ctl.tick()
            ctl.event("dashboard")
            low = cmd.lower()
            words = cmd.split(" ", 1)
            if cmd == "PolyscopeVersion":
                return "URSoftware {}.{}.{}.{} (Mar 15 2021)".format(*ctl.VERSION)
            if low == "get serial number":
                return "20185500042"
            if low == "is in remote control":
                return "false" if ctl.local_control else "true"
            if low == "get robot model":
                return "UR5"
            if low == "robotmode":
                return "Robotmode: RUNNING"
            if low in ("safetystatus", "safetymode"):
                return f"{'Safetystatus' if low == 'safetystatus' else 'Safetymode'}: {SAFETY_NAMES[ctl.safety_mode]}"
            if low == "programstate":
                state = {PLAYING: "PLAYING", PAUSED: "PAUSED"}.get(ctl.runtime_state, "STOPPED")
                return f"{state} {ctl.program}"
            if low == "running":
                return f"Program running: {'true' if ctl.runtime_state == PLAYING else 'false'}"
            if low == "stop":
                ctl.counts["dashboard_stop"] += 1
                ctl.stop_program(0.05)
                return "Stopped"
            if low == "play":
                return ps.play()
            if low == "pause":
                return ps.pause()
            if low.startswith("load installation "):
                return ps.load_installation(cmd.split(" ", 2)[2].strip())
            if words[0].lower() == "load" and len(words) == 2:
                return ps.load_program(words[1].strip())
            if low == "get loaded installation":
                return f"Loaded installation: {ps.installation}"
            if low == "get loaded program":
                return f"Loaded program: {ps.loaded_program}" if ps.loaded_program else "No program loaded"
            if low == "unlock protective stop":
                if ctl.safety_mode == SAFETY_PROTECTIVE:
                    ctl.safety_mode = 1
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                ps.popup = None
                return "closing popup"
            if low == "quit":
                return None
            return f"could not understand: '{cmd}'"

    # ---------------------------------------------------------------------------- script port
    def _script(self, conn: socket.socket) -> None:
        buf = ""
        name: str | None = None
        while True:
            data = conn.recv(65536)
            if not data:
                return
            buf += data.decode(errors="replace")
            while "\n" in buf:
                line, buf = buf.split("\n", 1)
                if name is None and line.startswith("def ") and line.rstrip().endswith(":"):
                    name = line[4:].split("(")[0].strip()
                elif name is not None and line.rstrip() == "end":
                    self._frozen_wait()
                    with self.ctl.lock:
                        if name == "rtde_control":
                            self.ctl.start_control_script()
                        else:
                            self.ctl.start_other_program(name)
                    self.log(f"program {name} received")
                    name = None

    # ---------------------------------------------------------------------------------- RTDE
    def _rtde(self, conn: socket.socket) -> None:
        if self.ctl.rtde_refuse:
            return  # closed as it comes
        outputs: list[tuple[str, str]] = []
        period = 1 / 125
        inputs: dict[int, list[tuple[str, str]]] = {}
        started = False
        next_send = 0.0
        buf = b""
        while True:
            if self.ctl.frozen:
                self._frozen_wait()
            if self.ctl.drop_receive and started and not inputs:
                return  # a link that only receives drops (the connection closes)
            timeout = max(0.0, next_send - time.monotonic()) if started else 1.0
            readable, _, _ = select.select([conn], [], [], timeout)
            if readable:
                data = conn.recv(65536)
                if not data:
                    return
                buf += data
                while len(buf) >= 3:
                    size, kind = struct.unpack(">HB", buf[:3])
                    if size < 3 or len(buf) < size:
                        break
                    payload, buf = buf[3:size], buf[size:]
                    if kind == RTDE_VERSION:
                        conn.sendall(_pack(RTDE_VERSION, b"\x01"))
                    elif kind == RTDE_URCONTROL:
                        conn.sendall(_pack(RTDE_URCONTROL, struct.pack(">4I", *self.ctl.VERSION)))
                    elif kind == RTDE_OUTPUTS:
                        freq = struct.unpack(">d", payload[:8])[0]
                        names = [n for n in payload[8:].decode().split(",") if n]
                        outputs = [(n, _OUTPUT_TYPES.get(n, "NOT_FOUND")) for n in names]
                        period = 1 / min(max(freq, 1.0), 500.0)
                        types = ",".join(t for _, t in outputs)
                        conn.sendall(_pack(RTDE_OUTPUTS, b"\x01" + types.encode()))
                    elif kind == RTDE_INPUTS:
                        names = [n for n in payload.decode().split(",") if n]
                        rid = len(inputs) + 1
                        fields = self._claim(conn, names)
                        if all(t not in ("IN_USE", "NOT_FOUND") for _, t in fields):
                            inputs[rid] = fields
                        else:
                            rid = 0
                        types = ",".join(t for _, t in fields)
                        conn.sendall(_pack(RTDE_INPUTS, bytes([rid]) + types.encode()))
                    elif kind == RTDE_START:
                        started = all(t != "NOT_FOUND" for _, t in outputs) and bool(outputs)
                        conn.sendall(_pack(RTDE_START, b"\x01" if started else b"\x00"))
                        next_send = time.monotonic()
                    elif kind == RTDE_PAUSE:
                        started = False
                        conn.sendall(_pack(RTDE_PAUSE, b"\x01"))
                    elif kind == RTDE_DATA:
                        self._on_data(payload, inputs)
            if started and time.monotonic() >= next_send and not self.ctl.frozen:
                conn.sendall(self._package(outputs))
                next_send += period
                if next_send < time.monotonic() - period:
                    next_send = time.monotonic() + period

    def _claim(self, conn: socket.socket, names: list[str]) -> list[tuple[str, str]]:
        """Input variables for this connection; ``IN_USE`` where another live connection holds one."""
        out = []
        with self._conn_lock:
            for name in names:
                kind = _input_type(name)
                owner = self.claims.get(name)
                if kind != "NOT_FOUND" and owner is not None and owner != id(conn):
                    kind = "IN_USE"
                elif kind != "NOT_FOUND":
                    self.claims[name] = id(conn)
                out.append((name, kind))
        return out

    def _on_data(self, payload: bytes, inputs: dict[int, list[tuple[str, str]]]) -> None:
        fields = inputs.get(payload[0])
        if fields is None:
            return
        values: dict[str, float | int] = {}
        offset = 1
        for name, kind in fields:
            fmt = _FMT.get(kind)
            if fmt is None:
                return
            n = struct.calcsize(fmt)
            if offset + n > len(payload):
                break  # a short package: the registers it lacks keep their values
            vals = struct.unpack(fmt, payload[offset:offset + n])
            offset += n
            values[name] = vals[0] if len(vals) == 1 else list(vals)
        with self.ctl.lock:
            self.ctl.on_inputs(values)

    def _package(self, outputs: list[tuple[str, str]]) -> bytes:
        with self.ctl.lock:
            snap = self.ctl.snapshot()
        parts = [b"\x01"]
        for name, kind in outputs:
            v = snap.get(name, 0)
            parts.append(struct.pack(_FMT[kind], *(v if isinstance(v, list | tuple) else [v])))
        return _pack(RTDE_DATA, b"".join(parts))

    # ------------------------------------------------------------------------------- control
    def _control(self, conn: socket.socket) -> None:
        """Test hooks, one command a line, one JSON line back:

        ``state``; ``fault KIND`` / ``fault KIND at_move N`` / ``fault reset``; ``set_input BIT 0|1`` (a
        digital input, as a button wired to the controller would drive it); ``restart`` (the controller
        restarts); ``stall_at EVENT`` (the process stops itself with SIGSTOP when EVENT next happens:
        ``script``, ``movej:N``, ``set_tcp``, ``stop_script``, ``load_installation``, ``dashboard``);
        ``hang_at EVENT`` (the control script hangs inside that command: it never signals done).
        """
        f = conn.makefile("rw", encoding="utf-8", newline="\n")
        for line in f:
            words = line.split()
            if not words:
                continue
            reply: dict = {"ok": True}
            if words[0] == "state":
                reply = self.ctl.state_report()
                with self.ctl.lock:
                    reply.update(self.ps.report())
            elif words[0] == "set_input" and len(words) == 3 and words[1].isdigit() and words[2] in ("0", "1"):
                try:
                    with self.ctl.lock:
                        self.ctl.set_digital_input(int(words[1]), words[2] == "1")
                        reply = {"ok": True, "digital_inputs": self.ctl.digital_inputs}
                except ValueError as exc:
                    reply = {"ok": False, "error": str(exc)}
            elif words[0] == "restart" and len(words) == 1:
                with self.ctl.lock:
                    self.ps.restart()
            elif words[0] in ("stall_at", "hang_at") and len(words) == 2:
                with self.ctl.lock:
                    getattr(self.ctl, words[0]).add(words[1])
            elif words[0] == "fault" and len(words) >= 2 and words[1] in (*FAULTS, "reset"):
                if len(words) == 4 and words[2] == "at_move":
                    with self.ctl.lock:
                        self.ctl.faults[words[1]] = self.ctl.counts["movej"] + int(words[3])
                elif words[1] == "vanish":  # the process ends inside inject: the answer goes first
                    f.write(json.dumps(reply) + "\n")
                    f.flush()
                    with self.ctl.lock:
                        self.ctl.inject(words[1])
                    continue
                else:  # answered once it has happened: a test's next step sees the fault (or its reset)
                    with self.ctl.lock:
                        self.ctl.inject(words[1])
            else:
                reply = {"ok": False, "error": f"unknown command {line.strip()!r}"}
            f.write(json.dumps(reply) + "\n")
            f.flush()
