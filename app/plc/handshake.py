"""The digital handshake: Start (rising edge) → Busy → Done or Error, with the result on Ok / Nok.

``Handshake`` is the state machine alone (no I/O, time passed in), so its rules are tested without a bus:

- the level of Start seen first (at start-up, after a reconnect) is the baseline, never a start; found low
  after a reconnect, it ends what a held Start kept on (the PLC let go of it meanwhile);
- a rising Start while idle runs the configured job: Busy at once; a start the cell refuses (another run
  holds it) is an Error at once;
- Busy, Done and Error are mutually exclusive, and so are Ok and Nok, which come only with Done;
- Done/Error (and Ok/Nok) hold until Start falls, and at least ``min_pulse_s``, so a scanning PLC always
  sees them: also when Start fell while the job was still busy (the job goes on: Abort is its own input)
  or right after a refusal;
- a rising Abort stops whatever run holds the cell (the screen's Abort does the same).

``HandshakeRunner`` polls a ``DigitalIO`` backend, feeds the machine, starts and watches the job on the
cell service, and writes the outputs whenever they change. A lost link is retried every ``retry_s``; the
job itself does not depend on the link.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

from app.errors import CellBusy, DeviceFault
from app.hmi.service import Busy, CellService
from app.hmi.views import State
from app.plc.digital_io import DigitalIO, Status
from app.plc.jobs import JobView, ResultClass, job_view

log = logging.getLogger("tcpcal.plc.handshake")


class Phase(StrEnum):
    IDLE = "idle"  # waiting for a rising Start
    BUSY = "busy"  # the handshake's job runs (or is being started)
    DONE = "done"  # the job ended with a result
    ERROR = "error"  # the job ended without a result, or the cell refused to start it


@dataclass(frozen=True)
class Outputs:
    busy: bool = False
    done: bool = False
    error: bool = False
    ok: bool = False
    nok: bool = False


class Handshake:
    """The handshake's rules, fed with input levels, the job's view and the time (``time.monotonic``)."""

    def __init__(self, min_pulse_s: float = 0.5):
        self.min_pulse_s = min_pulse_s
        self.phase = Phase.IDLE
        self.job_id: int | None = None
        self.result = ResultClass.NONE
        self.error_id = 0
        self.message = ""
        self._start: bool | None = None  # the last level seen; None: no baseline yet
        self._abort: bool | None = None
        self._released = False  # Start fell while the job was busy
        self._ended_at = 0.0
        self._hold_until: float | None = None

    def rebase(self) -> None:
        """Forget the input levels (the link was lost): the next levels are a baseline, not edges."""
        self._start = self._abort = None

    def sample(self, start: bool, abort: bool, now: float) -> tuple[bool, bool]:
        """Feed the input levels; returns (start the job, abort the run) for the edges that call for it."""
        rising = self._start is False and start
        # a Start found low after a baseline-less gap (a lost link) releases as a fall would: whatever it held
        # must not stay on; a Start found high is neither a start nor a release
        falling = self._start is not False and not start
        abort_edge = self._abort is False and abort
        self._start, self._abort = start, abort
        ended = self.phase in (Phase.DONE, Phase.ERROR)
        if falling and self.phase == Phase.BUSY:
            self._released = True
        elif falling and ended and self._hold_until is None:
            self._hold_until = self._ended_at + self.min_pulse_s  # now, unless they have not been on long enough
        if ended and self._hold_until is not None and (now >= self._hold_until or rising):
            self._reset()
        run = rising and self.phase == Phase.IDLE
        if run:
            self.phase, self.job_id, self._released = Phase.BUSY, None, False
            self.result, self.error_id, self.message = ResultClass.NONE, 0, "starting"
        return run, abort_edge

    def started(self, job_id: int) -> None:
        """The cell accepted the job: from now on its view decides."""
        self.job_id = job_id

    def refused(self, error_id: int, message: str, now: float) -> None:
        """The cell did not run the job (busy: 75): Error at once."""
        self._end(Phase.ERROR, ResultClass.NONE, error_id, message, now)

    def observe(self, view: JobView, now: float) -> None:
        """The cell's current job: ends the handshake's job when it has ended."""
        if self.phase != Phase.BUSY or self.job_id is None:
            return
        if view.job_id == self.job_id:
            if not view.busy:
                self._end(Phase.DONE if view.done else Phase.ERROR, view.result, view.error_id, view.message, now)
        elif view.job_id > self.job_id or view.job_id == 0:  # another run replaced ours before we saw it end
            self._end(Phase.ERROR, ResultClass.NONE, 1, f"run {self.job_id} ended unseen: another run started "
                                                        "right after it; see the history", now)

    def _end(self, phase: Phase, result: ResultClass, error_id: int, message: str, now: float) -> None:
        self.phase, self.result, self.error_id, self.message = phase, result, error_id, message
        self._ended_at = now
        self._hold_until = now + self.min_pulse_s if self._released else None

    def _reset(self) -> None:
        self.phase, self._hold_until, self._released = Phase.IDLE, None, False

    @property
    def outputs(self) -> Outputs:
        done = self.phase == Phase.DONE
        return Outputs(busy=self.phase == Phase.BUSY, done=done, error=self.phase == Phase.ERROR,
                       ok=done and self.result == ResultClass.OK, nok=done and self.result == ResultClass.NOK)


class HandshakeRunner:
    """The handshake on a thread: ``close()`` it when serving ends (it drives every output low)."""

    def __init__(self, settings, service: CellService, io: DigitalIO, *,
                 clock: Callable[[], float] = time.monotonic):
        self.settings = settings
        self.service = service
        self.io = io
        self.clock = clock
        self.machine = Handshake(settings.min_pulse_s)
        self.name = f"PLC handshake on {io.name}"
        self.connected = False
        self.error: str | None = None  # why the handshake is not working right now
        self.polls = 0  # input reads: lets tests wait for "it has looked again"
        self.starts = 0  # jobs started (not counting refusals)
        self._accepted: int | None = None  # the job id auto-accepted (write: true)
        self._written: tuple | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="tcpcal-plc-handshake")
        self._thread.start()

    # ------------------------------------------------------------------------------------ loop
    def _loop(self) -> None:
        """Open, poll until the link fails, retry: never raises, so the server keeps serving."""
        while not self._stop.is_set():
            try:
                self.io.open()
                self.machine.rebase()
                self._written = None  # a fresh link: drive every output once
                self._poll()
            except DeviceFault as exc:
                self._lost(str(exc))
            except Exception as exc:  # a bug must not silently kill the handshake
                log.exception("%s failed", self.name)
                self._lost(f"{self.name}: {type(exc).__name__}: {exc}")
            finally:
                self._close_io(drive_low=self._stop.is_set())
            self._stop.wait(self.settings.retry_s)

    def _poll(self) -> None:
        s = self.settings
        start_mask = 1 << s.inputs.start
        abort_mask = 0 if s.inputs.abort is None else 1 << s.inputs.abort
        while not self._stop.is_set():
            for bits in self.io.read():  # every level since the last poll, oldest first
                now = self.clock()
                run, abort = self.machine.sample(bool(bits & start_mask), bool(abort_mask and bits & abort_mask),
                                                 now)
                if abort:
                    log.warning("%s: Abort: %s", self.name,
                                "stopping the run" if self.service.abort() else "nothing was running")
                if run:  # Busy once the cell took the job (start() answers in milliseconds), Error if it refused
                    self._start_job(now)
            view = job_view(self.service.state())
            self.machine.observe(view, self.clock())
            self._accept(view)
            self._write(view)
            if not self.connected:
                (log.warning if self.error else log.info)("%s: connected", self.name)
                self.error = None  # before ``connected``: whoever sees it connected sees no stale error
                self.connected = True
            self.polls += 1
            self._stop.wait(s.poll_s)

    def _start_job(self, now: float) -> None:
        s = self.settings
        try:
            job_id = self.service.start(kind=s.job, write=s.write, source="plc")
        except Busy as exc:
            log.info("%s: Start refused: %s", self.name, exc)
            self.machine.refused(CellBusy.exit_code, str(exc), now)
            return
        if job_id is None:  # it ended before it had an id (its storage check failed): nothing moved
            view = job_view(self.service.state())
            self.machine.refused(view.error_id or 1, view.message, now)
            return
        self.starts += 1
        log.info("%s: Start: %s job %d", self.name, s.job, job_id)
        self.machine.started(job_id)

    def _accept(self, view: JobView) -> None:
        """write: true: the PLC's Start was the decision; a result that passed every gate is written."""
        m = self.machine
        if not (self.settings.write and m.job_id is not None and view.job_id == m.job_id
                and view.state == State.AWAITING_DECISION and self._accepted != m.job_id):
            return
        self._accepted = m.job_id
        with contextlib.suppress(Busy):  # decided meanwhile (the screen, Abort): the run ends as it says
            self.service.decide(True, m.job_id)

    def _write(self, view: JobView) -> None:
        out, o = self.machine.outputs, self.settings.outputs
        m = self.machine
        status = Status(state_index=view.state_index, error_id=m.error_id, job_id=m.job_id or 0)
        levels = {o.busy: out.busy, o.done: out.done, o.error: out.error, o.ok: out.ok, o.nok: out.nok}
        key = (tuple(sorted(levels.items())), status)
        if key == self._written:
            return
        self.io.write(levels, status)
        self._written = key

    # ------------------------------------------------------------------------------ failures
    def _lost(self, why: str) -> None:
        if self._stop.is_set():
            self.connected = False
            return
        if why != self.error:  # once per change, not every retry
            log.warning("%s (retrying every %g s)", why, self.settings.retry_s)
        self.error = why
        self.connected = False

    def _close_io(self, drive_low: bool) -> None:
        """Close the link; when the handshake ends, drive its outputs low first (no stale Busy or Done)."""
        if drive_low and self._written is not None:
            o = self.settings.outputs
            with contextlib.suppress(Exception):
                self.io.write({b: False for b in (o.busy, o.done, o.error, o.ok, o.nok)}, Status())
        with contextlib.suppress(Exception):
            self.io.close()
        self.connected = False

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the handshake, drive its outputs low and release the I/O."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()


def start_handshake(settings, service: CellService) -> HandshakeRunner:
    """The handshake the config's ``plc.handshake`` section describes, running (``close()`` it at the end)."""
    from app.plc.digital_io import open_io

    return HandshakeRunner(settings, service, open_io(settings))
