"""A physical Calibrate button wired to a digital input of a Universal Robots controller.

A rising edge of input ``input_index`` (RTDE ``actual_digital_input_bits``: 0–7 standard, 8–15
configurable, 16–17 tool) starts a run, as the screen's Calibrate does; a press while a run is going is
ignored. The level seen when the link comes up is only the baseline, so a button held (or a stuck
input) at start-up or across a reconnect does not start a run by itself.

The controller must never take the cell screen down with it: the poller is a daemon thread, every call
into ur_rtde is bounded in time (``drivers.ur_client``, shared with ``drivers.ur_robot``), and a lost or
refused connection is logged, shown in ``error``/``connected`` and retried every ``retry_s``. ur_rtde is
imported only when a button is made (a missing ur_rtde is an InputError then, not a silently dead
button), so the mock cell never needs it. ``RTDEReceiveInterface``'s constructor cannot be bounded (it
holds the GIL while it blocks), so each connect first checks the RTDE handshake with a Python socket and
a timeout.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from collections.abc import Callable
from typing import Any

from app.errors import DeviceFault, InputError
from app.hmi.service import Busy, CellService
from drivers.ur_client import RTDE_PORT, BoundedCalls, first_line, rtde_handshake

VARIABLES = ["actual_digital_input_bits"]
RETRY_S = 3.0  # between connection attempts while the controller is away
CALL_TIMEOUT_S = 2.0  # any single call into the client, and the handshake probe
INPUTS = 18

log = logging.getLogger("tcpcal.hmi.ur_button")


class URInputButton:
    """Polls one digital input of the controller at ``host`` and presses Calibrate on its rising edge."""

    def __init__(self, host: str, input_index: int, poll_s: float, service: CellService, *,
                 retry_s: float = RETRY_S, call_timeout_s: float = CALL_TIMEOUT_S):
        if not 0 <= input_index < INPUTS:
            raise ValueError(f"UR digital input {input_index} does not exist (0 … {INPUTS - 1})")
        if poll_s <= 0:
            raise ValueError("poll_s must be positive")
        try:
            import rtde_receive  # here, not at module level: the mock cell never needs ur_rtde
        except ImportError:
            raise InputError("button: type: ur_input needs ur_rtde (pip install 'tcpcal[ur]')") from None
        self._rtde_receive = rtde_receive
        self.host = host
        self.input_index = input_index
        self.poll_s = poll_s
        self.service = service
        self.retry_s = retry_s
        self.call_timeout_s = call_timeout_s
        # RTDE sends at this rate; a couple of packages per poll so each poll sees a fresh value
        self.frequency_hz = min(125.0, max(10.0, 2.0 / poll_s))
        self.name = f"UR {host} input {input_index}"
        self.presses = 0  # rising edges seen, including those ignored because a run was going
        self.polls = 0  # successful reads: lets tests wait for "the poller has looked again"
        self.connected = False
        self.error: str | None = None  # why the button is not working right now, for the screen and logs
        self._client: Any = None
        self._calls: BoundedCalls | None = None  # one per client: a stuck one is abandoned with its client
        self._probe_sock: socket.socket | None = None
        self._level: bool | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name=f"ur-button-{host}")
        self._thread.start()

    # ------------------------------------------------------------------------------- loop
    def _loop(self) -> None:
        """Connect, poll until the link fails, retry: never raises, so the server keeps serving."""
        while not self._stop.is_set():
            try:
                self._connect()
                self._poll()
            except DeviceFault as exc:
                self._mark_lost(str(exc))
            except Exception as exc:  # a bug here must not silently kill the button
                self._mark_lost(f"{self.name}: {type(exc).__name__}: {exc}")
            finally:
                self._disconnect()
            self._stop.wait(self.retry_s)

    def _connect(self) -> None:
        self._probe()
        if self._stop.is_set():
            return
        try:
            client = self._rtde_receive.RTDEReceiveInterface(self.host, self.frequency_hz, VARIABLES)
        except (RuntimeError, ValueError) as exc:
            raise DeviceFault(f"{self.name}: RTDE receive interface: {first_line(exc)}") from None
        self._client = client
        self._calls = BoundedCalls(self.name, self.call_timeout_s, lambda: (client,), thread_name="ur-button")
        self._level = None

    def _poll(self) -> None:
        client = self._client
        if client is None:
            return
        mask = 1 << self.input_index
        while not self._stop.is_set():
            connected, bits = self._call("read inputs", lambda: (client.isConnected(),
                                                                  client.getActualDigitalInputBits()))
            if not connected:
                raise DeviceFault(f"{self.name}: lost the RTDE connection to the controller")
            level = bool(int(bits) & mask)
            self.polls += 1
            if self._level is None:  # first reading on this link: the baseline, not a press
                (log.warning if self.error else log.info)("%s: connected (input %s)", self.name,
                                                          "high" if level else "low")
                self.error = None  # before ``connected``: whoever sees it connected sees no stale error
                self.connected = True
            elif level and not self._level:
                self._press()
            self._level = level
            self._stop.wait(self.poll_s)

    def _press(self) -> None:
        self.presses += 1
        try:
            run = self.service.start()
        except Busy:
            log.info("%s: pressed while a run is going: ignored", self.name)
            return
        log.info("%s: pressed: run %d started", self.name, run)

    def _mark_lost(self, why: str) -> None:
        if self._stop.is_set():  # closing: the failure is ours (a probe we shut), not the controller's
            self.connected = False
            return
        if why != self.error:  # once per change, not every retry
            log.warning("%s (retrying every %g s)", why, self.retry_s)
        self.error = why  # before ``connected``: whoever sees it disconnected can read why
        self.connected = False

    # ------------------------------------------------------------------------ bounded calls
    def _probe(self) -> None:
        """The RTDE handshake with a timeout, so the unboundable constructor only runs when it will answer."""
        t = self.call_timeout_s
        try:
            with socket.create_connection((self.host, RTDE_PORT), timeout=t) as sock:
                self._probe_sock = sock  # close() shuts it, so a hung controller does not delay closing
                if self._stop.is_set():
                    return
                rtde_handshake(sock)
        except (OSError, ConnectionError) as exc:
            raise DeviceFault(f"{self.name}: RTDE (port {RTDE_PORT}) not answering: {exc}") from None
        finally:
            self._probe_sock = None

    def _call(self, what: str, fn: Callable[[], Any], timeout: float | None = None) -> Any:
        """One client call on a worker thread; DeviceFault if it fails or overruns (then the client is
        abandoned, and the next connection makes a new one)."""
        calls = self._calls
        if calls is None:
            raise DeviceFault(f"{self.name}: not connected")
        try:
            return calls.call(what, fn, timeout=timeout)
        finally:
            if calls.stuck:
                self._client = None

    def _disconnect(self) -> None:
        """Bounded; a client whose disconnect overruns is abandoned (by ``_call``), not destroyed."""
        self.connected = False
        client = self._client
        if client is not None:
            with contextlib.suppress(DeviceFault):
                self._call("disconnect", client.disconnect, timeout=self.call_timeout_s + 1.0)
        self._client = None

    # ------------------------------------------------------------------------------ close
    def close(self) -> None:
        """Stop polling and disconnect; returns within a few seconds even if the controller hangs."""
        self._stop.set()
        sock = self._probe_sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        if self._thread is not threading.current_thread():
            self._thread.join(2 * self.call_timeout_s + self.poll_s + 1.0)

    @property
    def alive(self) -> bool:
        """The poller thread is still running (False once ``close`` has finished)."""
        return self._thread.is_alive()

