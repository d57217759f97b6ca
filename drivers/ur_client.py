"""Bounded calls into ur_rtde clients, and the small socket helpers the UR adapter and the UR button share.

ur_rtde calls block on sockets (a dead controller can hold one for minutes), so each runs on a daemon
worker thread that the caller stops waiting for after a timeout. A client with a call that never
returned is *abandoned*: never called again and never destroyed (its destructor would block on the
dead link), and at exit the process leaves without running destructors (one process-wide hook).

The lock that keeps calls to one client one at a time is released by the worker when the client call
ends, never by the caller: a caller interrupted while it waits (Ctrl-C lands there) cannot leave it
held. The constructors cannot be bounded this way (they hold the GIL while they block), so callers
first check the peer with ``rtde_handshake`` on a socket with a timeout.
"""

from __future__ import annotations

import atexit
import os
import socket
import struct
import sys
import threading
from collections.abc import Callable, Iterable
from typing import Any

from app.errors import DeviceFault

RTDE_PORT = 30004
RTDE_VERSION, RTDE_URCONTROL = ord("V"), ord("v")

_abandoned: list[object] = []  # clients with a call that never returned: kept alive, never destroyed
_abandon_lock = threading.Lock()
_exit_hook_registered = False


class ClientBusy(DeviceFault):
    """The client is still inside another call (``call`` could not take it within ``lock_timeout``)."""


def abandon(*clients: object) -> None:
    """Keep ``clients`` alive for the life of the process and leave it without their destructors."""
    global _exit_hook_registered
    with _abandon_lock:
        _abandoned.extend(c for c in clients if c is not None)
        if not _exit_hook_registered:
            _exit_hook_registered = True
            atexit.register(_exit_without_destructors)


def _exit_without_destructors() -> None:
    """At exit with abandoned clients: their destructors may block forever on a dead link."""
    if _abandoned:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(5)


class BoundedCalls:
    """One at a time, each on a daemon thread with a time bound: the calls into one set of clients.

    ``clients`` returns the client objects a stuck call makes unusable (all of them: they share the
    controller link); after a call overruns they are abandoned and every later call is refused.
    """

    def __init__(self, name: str, timeout_s: float, clients: Callable[[], Iterable[object]], *,
                 thread_name: str = "ur"):
        self.name = name
        self.timeout_s = timeout_s
        self._clients = clients
        self._thread_name = thread_name
        self._lock = threading.Lock()
        self.stuck = False  # a call overran: the clients are abandoned

    def call(self, what: str, fn: Callable[..., Any], *args: Any, timeout: float | None = None,
             lock_timeout: float | None = None) -> Any:
        """``fn(*args)`` on a worker thread; DeviceFault if it raises or overruns ``timeout``, ClientBusy if
        another call holds the client longer than ``lock_timeout`` (default: ``timeout``)."""
        timeout = self.timeout_s if timeout is None else timeout
        lock_timeout = timeout if lock_timeout is None else lock_timeout
        if self.stuck:
            raise DeviceFault(f"{self.name}: not answering (an earlier call never returned)")
        box: dict[str, Any] = {}
        done = threading.Event()
        handoff = threading.Lock()  # decides who releases the client lock if start() is interrupted
        owner = {"worker": False, "withdrawn": False}

        def run() -> None:
            with handoff:
                if owner["withdrawn"]:
                    return
                owner["worker"] = True
            try:
                box["value"] = fn(*args)
            except BaseException as exc:
                box["error"] = exc
            finally:
                self._lock.release()  # here, when the client call ends, whatever the caller is doing
                done.set()

        if not self._lock.acquire(timeout=lock_timeout):
            raise ClientBusy(f"{self.name}: {what}: the client is busy with a call that has not returned")
        try:
            threading.Thread(target=run, daemon=True, name=f"{self._thread_name}-{what}").start()
        except BaseException:  # no thread, or interrupted in start(): release unless the worker owns it
            with handoff:
                if not owner["worker"]:
                    owner["withdrawn"] = True
                    self._lock.release()
            raise
        if not done.wait(timeout):
            self.stuck = True
            abandon(*self._clients())
            raise DeviceFault(f"{self.name}: {what} did not return within {timeout:g} s (controller not answering)")
        if "error" in box:
            raise DeviceFault(f"{self.name}: {what} failed: {first_line(box['error'])}")
        return box["value"]

    @property
    def busy(self) -> bool:
        """A call is inside the client right now (for tests and diagnostics)."""
        return self._lock.locked()


# ----------------------------------------------------------------------------------------- sockets


def rtde_handshake(sock: socket.socket) -> None:
    """Protocol version 2 and the controller version request: what every RTDE client starts with."""
    sock.sendall(struct.pack(">HBH", 5, RTDE_VERSION, 2))
    rtde_reply(sock, RTDE_VERSION)
    sock.sendall(struct.pack(">HB", 3, RTDE_URCONTROL))
    rtde_reply(sock, RTDE_URCONTROL)


def rtde_reply(sock: socket.socket, kind: int) -> bytes:
    """One RTDE package of type ``kind``; ConnectionError on another type or a closed socket."""
    size, got = struct.unpack(">HB", recv_exact(sock, 3))
    body = recv_exact(sock, size - 3)
    if got != kind:
        raise ConnectionError(f"unexpected RTDE reply {chr(got)!r}")
    return body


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
