"""ur_rtde's clients in a host process, seen from tcpcal; and the small RTDE and dashboard helpers the UR
adapter, the UR button and ``peek_tcp`` share.

Every ur_rtde client lives in a child process (``drivers.ur_host``, which says why: ur_rtde's own
reconnect races its teardown). ``ClientHost`` starts one, sends it requests and waits for each answer
with a time bound; a host that overruns a bound, dies or begins to reconnect is killed (SIGKILL) and
reported as a ``DeviceFault`` with one line that says which. Nothing in tcpcal's own process ever holds
a ur_rtde object, so nothing there can crash on one, and a killed host takes all of ur_rtde's threads
with it. The constructors block (and hold the GIL while they do), but in the host, where that only
delays the host's answer, never tcpcal.

The rest is plain sockets with timeouts: the RTDE handshake that probes a controller before a host is
started, a read-only RTDE session that reads a few outputs once (``read_outputs``: ur_rtde 1.6.5's
receive interface has no ``tcp_offset``), and the dashboard server's line protocol.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from app.errors import DeviceFault
from drivers.ur_host import EXIT_PARENT_GONE, EXIT_RECONNECT

RTDE_PORT, DASHBOARD_PORT = 30004, 29999
RTDE_VERSION, RTDE_URCONTROL, RTDE_OUTPUTS, RTDE_START, RTDE_PAUSE, RTDE_DATA = (
    ord("V"), ord("v"), ord("O"), ord("S"), ord("P"), ord("U"))
HOST_START_S = 10.0  # the host's interpreter starting (not the controller): generous for a loaded machine
KILL_WAIT_S = 2.0
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[1])

log = logging.getLogger("tcpcal.ur")


class ClientHost:
    """One ``drivers.ur_host`` child process and the requests to it, each answered within a bound.

    Requests run in the host one at a time, in order; ``busy`` tells whether one is in flight (a caller
    interrupted by Ctrl-C leaves its request running there, and its answer is dropped when it comes).
    """

    def __init__(self, name: str):
        self.name = name
        self._ids = itertools.count(1)
        self._replies: dict[int, tuple] = {}
        self._waiting: dict[int, threading.Event] = {}
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._death: str | None = None  # why the host is gone, once it is
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._lease: threading.Thread | None = None
        self._lease_stop = threading.Event()
        self._read_done = threading.Event()  # the reader has seen the host go and recorded why
        parent, child = socket.socketpair()
        try:
            env = {**os.environ, "PYTHONPATH": os.pathsep.join(
                p for p in (_PACKAGE_ROOT, os.environ.get("PYTHONPATH", "")) if p)}
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "drivers.ur_host", str(child.fileno()), str(os.getpid())],
                pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL, env=env, start_new_session=True)  # Ctrl-C is the parent's to handle
        except OSError as exc:
            parent.close()
            raise DeviceFault(f"{name}: cannot start the ur_rtde host process: {exc}") from None
        finally:
            child.close()
        self._conn = Connection(os.dup(parent.fileno()))
        parent.close()
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True, name="ur-host-reader").start()
        if not self._ready.wait(HOST_START_S) or self._death:
            why = self._death or f"it did not start within {HOST_START_S:g} s"
            self.kill()
            raise DeviceFault(f"{name}: the ur_rtde host process failed: {why}")

    # ------------------------------------------------------------------------------ messages
    def _read(self) -> None:
        conn = self._conn
        why = "the ur_rtde host process ended"
        try:
            while True:
                message = conn.recv()
                rid, kind = message[0], message[1]
                if kind == "ready":
                    self._ready.set()
                elif kind == "dying":
                    why = message[2]
                else:
                    with self._cond:
                        event = self._waiting.pop(rid, None)
                        if event is not None:
                            self._replies[rid] = message
                            event.set()
                        self._cond.notify_all()
        except (EOFError, OSError):
            pass
        except TypeError:  # kill() closed the connection under this read (multiprocessing then reads from None)
            if not conn.closed:
                raise
        code = self._reap()
        if code == EXIT_RECONNECT and why == "the ur_rtde host process ended":
            why = "the controller link was lost and ur_rtde began to reconnect"
        elif code not in (None, 0, EXIT_RECONNECT, EXIT_PARENT_GONE, -9) and why == "the ur_rtde host process ended":
            why = f"the ur_rtde host process ended with status {code}"
        with self._cond:
            if self._death is None:
                self._death = why
            for event in self._waiting.values():
                event.set()
            self._cond.notify_all()
        self._ready.set()
        self._read_done.set()

    def _reap(self) -> int | None:
        proc = self._proc
        if proc is None:
            return None
        try:
            return proc.wait(KILL_WAIT_S)
        except subprocess.TimeoutExpired:
            return None

    def request(self, what: str, op: str, *args: Any, timeout: float) -> Any:
        """``op(*args)`` in the host; DeviceFault if it fails, or does not answer within ``timeout``
        (then the host is killed: a call that hangs means the controller is not answering)."""
        rid = next(self._ids)
        event = threading.Event()
        with self._cond:
            if self._death:
                raise DeviceFault(f"{self.name}: {self._death}")
            self._waiting[rid] = event
        try:
            with self._send_lock:
                self._conn.send((rid, op, args))
        except (OSError, ValueError):
            with self._cond:
                self._waiting.pop(rid, None)
            self._read_done.wait(KILL_WAIT_S)  # the host is going: the reader is about to record why
            raise DeviceFault(f"{self.name}: {what}: {self._death or 'the ur_rtde host process is gone'}") from None
        if not event.wait(timeout):
            self.kill(f"{what} did not return within {timeout:g} s (controller not answering)")
            raise DeviceFault(f"{self.name}: {what} did not return within {timeout:g} s (controller not answering)")
        with self._cond:
            reply = self._replies.pop(rid, None)
        if reply is None:
            raise DeviceFault(f"{self.name}: {what}: {self._death}")
        if reply[1] == "err":
            said = f" (ur_rtde said: {' / '.join(reply[3])})" if len(reply) > 3 and reply[3] else ""
            raise DeviceFault(f"{self.name}: {what} failed: {_strip_type(reply[2])}{said}")
        return reply[2]

    def notify(self, op: str, *args: Any) -> None:
        """A message without an answer (the watchdog lease); a gone host is noticed by the next request."""
        with contextlib.suppress(OSError, ValueError), self._send_lock:
            self._conn.send((0, op, args))

    @property
    def busy(self) -> bool:
        """A request is in flight (its caller may have given up waiting)."""
        with self._cond:
            return bool(self._waiting)

    def wait_idle(self, timeout: float) -> bool:
        """Wait up to ``timeout`` for the request in flight to end; True if none is (or the host is gone)."""
        end = time.monotonic() + timeout
        with self._cond:
            while self._waiting and not self._death:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    @property
    def death(self) -> str | None:
        """Why the host is gone, or None while it runs."""
        return self._death

    @property
    def alive(self) -> bool:
        return self._death is None

    # --------------------------------------------------------------------------------- lease
    def keep_leased(self, lease_s: float, every_s: float) -> None:
        """Renew the host's watchdog lease from a thread of this process, so the kicks stop with it."""
        if self._lease is not None:
            return

        def renew() -> None:
            while not self._lease_stop.wait(every_s):
                if self._death:
                    return
                self.notify("lease", lease_s)

        self.notify("lease", lease_s)
        self._lease = threading.Thread(target=renew, daemon=True, name="ur-lease")
        self._lease.start()

    def stop_lease(self) -> None:
        self._lease_stop.set()

    # ---------------------------------------------------------------------------------- kill
    def kill(self, why: str = "closed") -> None:
        """End the host at once (SIGKILL: no ur_rtde destructor runs anywhere). Idempotent, bounded."""
        self._lease_stop.set()
        with self._cond:
            if self._death is None:
                self._death = why
            for event in self._waiting.values():
                event.set()
            self._cond.notify_all()
        proc = self._proc
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(OSError):
                proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(KILL_WAIT_S)
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None


def _strip_type(text: str) -> str:
    """``RuntimeError: msg`` → ``msg`` (ur_rtde's own message is what the operator needs)."""
    head, sep, rest = text.partition(": ")
    return rest if sep and head.isidentifier() else text


# ---------------------------------------------------------------------------------------- RTDE


def rtde_handshake(sock: socket.socket) -> tuple[int, ...]:
    """Protocol version 2 and the controller version request: what every RTDE client starts with."""
    sock.sendall(struct.pack(">HBH", 5, RTDE_VERSION, 2))
    if not rtde_reply(sock, RTDE_VERSION)[:1] == b"\x01":
        raise ConnectionError("the controller refused RTDE protocol version 2")
    sock.sendall(struct.pack(">HB", 3, RTDE_URCONTROL))
    body = rtde_reply(sock, RTDE_URCONTROL)
    return struct.unpack(">4I", body[:16]) if len(body) >= 16 else ()


def rtde_reply(sock: socket.socket, kind: int) -> bytes:
    """The next RTDE package of type ``kind`` (text messages in between are skipped)."""
    while True:
        size, got = struct.unpack(">HB", recv_exact(sock, 3))
        body = recv_exact(sock, size - 3)
        if got == kind:
            return body
        if got != ord("M"):
            raise ConnectionError(f"unexpected RTDE reply {chr(got)!r}")


_RTDE_FORMATS = {"DOUBLE": ">d", "VECTOR6D": ">6d", "VECTOR3D": ">3d", "INT32": ">i", "UINT32": ">I",
                 "UINT64": ">Q", "UINT8": ">B", "BOOL": ">?", "VECTOR6INT32": ">6i", "VECTOR6UINT32": ">6I"}


def read_outputs(host: str, names: list[str], timeout: float) -> dict[str, Any]:
    """One package of RTDE outputs ``names``, read-only: no inputs, no script, nothing taken over.

    DeviceFault if the controller does not answer within ``timeout`` or does not know a name.
    """
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout) as sock:
            sock.settimeout(timeout)
            rtde_handshake(sock)
            payload = struct.pack(">d", 10.0) + ",".join(names).encode()
            sock.sendall(struct.pack(">HB", 3 + len(payload), RTDE_OUTPUTS) + payload)
            types = rtde_reply(sock, RTDE_OUTPUTS)[1:].decode(errors="replace").split(",")
            missing = [n for n, t in zip(names, types, strict=False) if t not in _RTDE_FORMATS]
            if missing or len(types) != len(names):
                raise DeviceFault(f"UR {host}: the controller does not report RTDE output(s) "
                                  f"{', '.join(missing or names)}")
            sock.sendall(struct.pack(">HB", 3, RTDE_START))
            if rtde_reply(sock, RTDE_START)[:1] != b"\x01":
                raise DeviceFault(f"UR {host}: the controller refused to start the RTDE outputs")
            body = rtde_reply(sock, RTDE_DATA)[1:]
            with contextlib.suppress(OSError):
                sock.sendall(struct.pack(">HB", 3, RTDE_PAUSE))
    except (OSError, ConnectionError, struct.error) as exc:
        raise DeviceFault(f"UR {host}: RTDE (port {RTDE_PORT}) not answering: {exc}") from None
    out: dict[str, Any] = {}
    offset = 0
    for name, kind in zip(names, types, strict=True):
        fmt = _RTDE_FORMATS[kind]
        n = struct.calcsize(fmt)
        values = struct.unpack(fmt, body[offset:offset + n])
        offset += n
        out[name] = values[0] if len(values) == 1 else list(values)
    return out


def recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("connection closed")
        data += chunk
    return data


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (ur_rtde's are multi-line), or its type's name."""
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


# ----------------------------------------------------------------------------------- dashboard


class Dashboard:
    """The dashboard server's line protocol on a socket with timeouts (and ``load installation``,
    which ur_rtde's DashboardClient lacks)."""

    def __init__(self, host: str, timeout: float, name: str):
        self.name = name
        self.timeout = timeout
        try:
            self.sock = socket.create_connection((host, DASHBOARD_PORT), timeout=timeout)
        except OSError as exc:
            raise DeviceFault(f"{name}: dashboard server (port {DASHBOARD_PORT}) unreachable: {exc}") from None
        self.buf = b""
        self._banner_read = False

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, *exc) -> None:
        self.sock.close()

    def _line(self, what: str) -> str:
        end = time.monotonic() + self.timeout
        while b"\n" not in self.buf:
            left = end - time.monotonic()
            try:
                if left <= 0:
                    raise TimeoutError
                self.sock.settimeout(left)
                chunk = self.sock.recv(4096)
            except TimeoutError:
                raise DeviceFault(f"{self.name}: the dashboard server did not answer {what} within "
                                  f"{self.timeout:g} s") from None
            except OSError as exc:
                raise DeviceFault(f"{self.name}: dashboard server: {exc}") from None
            if not chunk:
                raise DeviceFault(f"{self.name}: the dashboard server closed the connection ({what})")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return line.decode(errors="replace").strip()

    def banner(self) -> str:
        self._banner_read = True
        return self._line("with its banner")

    def send(self, cmd: str) -> None:
        try:
            self.sock.sendall(cmd.encode() + b"\n")
        except OSError as exc:
            raise DeviceFault(f"{self.name}: dashboard server: {exc}") from None

    def ask(self, cmd: str) -> str:
        self.send(cmd)
        if not self._banner_read:
            self.banner()
        return self._line(repr(cmd))


STOP_REPLY_S = 1.0  # the dashboard answers "stop" in milliseconds; the stop is sent whether or not it answers


def dashboard_stop(host: str, timeout: float, name: str) -> str:
    """The dashboard's ``stop``, sent before its banner is read: a controller that has stalled still finds
    it waiting when it resumes, even after this process has given up. Connecting is bounded by
    ``timeout``, the answer by ``STOP_REPLY_S`` at most. Raises DeviceFault."""
    with Dashboard(host, timeout, name) as db:
        db.timeout = min(timeout, STOP_REPLY_S)
        return db.ask("stop")
