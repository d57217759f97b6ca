"""The handshake on a CAN bus: a command frame from the PLC, a status frame back (python-can).

Command frame (``command_id``, sent by the PLC on change and cyclically): its data bytes are the input
bits, little-endian (byte 0 bit 0 is input 0). The first command frame after tcpcal started (or reopened
the bus) is the baseline, never an edge, so a PLC that holds Start high across a restart of tcpcal does not
start a job by it; after that the last frame's bits hold, until the frames stop for ``command_timeout_s``:
then the PLC counts as gone (a lost link: the bus is reopened and the next frame is a baseline again), so a
PLC that died with Start high is never read as holding it.

Status frame (``status_id``, 8 bytes, sent by tcpcal at every change and every ``status_period_s`` by
python-can's cyclic task, so a PLC notices a dead tcpcal by its silence):

==== ==========================================================
byte content
==== ==========================================================
0–1  output bits, little-endian (Busy, Done, Error, Ok, Nok at the configured bits)
2    the cell's state (index into ``app.plc.jobs.STATES``, the OPC UA enumeration's values)
3    ErrorId: the exit code of the handshake's last job (0 ok, 4 gates failed or drifted, 75 refused …)
4–7  JobId: the run's id (its history row), little-endian
==== ==========================================================
"""

from __future__ import annotations

import contextlib
import struct
import threading
import time
from collections import deque

import can

from app.errors import DeviceFault
from app.plc.digital_io import DigitalIO, Status

QUEUE = 256  # command frames kept between two reads (a PLC sends a few per poll at most)


def status_data(bits: int, status: Status) -> bytes:
    """The status frame's eight bytes."""
    return struct.pack("<HBBI", bits & 0xFFFF, status.state_index & 0xFF, min(max(status.error_id, 0), 255),
                       status.job_id & 0xFFFFFFFF)


class CanDigitalIO(DigitalIO):
    def __init__(self, settings):
        self.settings = settings
        self.name = f"CAN {settings.interface}:{settings.channel} (command 0x{settings.command_id:X}, status " \
                    f"0x{settings.status_id:X})"
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._task = None
        self._bits = 0  # every output level last written
        self._inputs: int | None = None  # the last command frame's bits
        self._last_at = 0.0  # when it came (time.monotonic)
        self._new: deque[int] = deque(maxlen=QUEUE)  # every command frame since the last read
        self._lock = threading.Lock()
        self.commands = 0  # command frames received

    def open(self) -> None:
        s = self.settings
        kwargs = {"interface": s.interface, "channel": s.channel}
        if s.bitrate:
            kwargs["bitrate"] = s.bitrate
        try:
            self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            raise DeviceFault(f"{self.name}: cannot open the bus: {exc}") from None
        self._inputs, self._bits = None, 0
        self._new.clear()
        self._notifier = can.Notifier(self._bus, [self._on_frame])

    def _on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.settings.command_id or msg.is_error_frame or msg.is_remote_frame:
            return
        with self._lock:
            self._inputs = int.from_bytes(bytes(msg.data), "little")
            self._last_at = time.monotonic()
            self._new.append(self._inputs)
            self.commands += 1

    def read(self) -> list[int]:
        if self._bus is None:
            raise DeviceFault(f"{self.name}: not open")
        timeout = self.settings.command_timeout_s
        with self._lock:
            levels = list(self._new)
            self._new.clear()
            if levels or self._inputs is None:
                return levels
            silent_s = time.monotonic() - self._last_at
            if timeout is not None and silent_s > timeout:
                raise DeviceFault(f"{self.name}: no command frame from the PLC for {silent_s:.1f} s "
                                  f"(command_timeout_s {timeout:g}): its inputs are unknown until it sends again")
            return [self._inputs]

    def write(self, levels: dict[int, bool], status: Status) -> None:
        """One status frame carries every output at once, so they change together (none is ever seen
        half-way); then the cyclic task repeats it."""
        if self._bus is None:
            raise DeviceFault(f"{self.name}: not open")
        bits = self._bits
        for bit, high in levels.items():
            bits = bits | (1 << bit) if high else bits & ~(1 << bit)
        msg = can.Message(arbitration_id=self.settings.status_id, data=status_data(bits, status),
                          is_extended_id=self.settings.status_id > 0x7FF)
        try:
            self._bus.send(msg, timeout=1.0)
            if self._task is None:
                self._task = self._bus.send_periodic(msg, self.settings.status_period_s)
            else:
                self._task.modify_data(msg)
        except can.CanError as exc:
            raise DeviceFault(f"{self.name}: cannot send the status frame: {exc}") from None
        self._bits = bits

    def close(self) -> None:
        if self._task is not None:
            with contextlib.suppress(Exception):
                self._task.stop()
            self._task = None
        if self._notifier is not None:
            with contextlib.suppress(Exception):
                self._notifier.stop()
            self._notifier = None
        if self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
            self._bus = None
