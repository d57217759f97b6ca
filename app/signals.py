"""Terminating signals are stops: SIGTERM and SIGHUP end a run the way Ctrl-C does.

``systemctl stop``, a closed terminal and a container stop send SIGTERM or SIGHUP; left at their default
they kill the process with the arm still moving. Inside ``stop_on_signals`` they raise ``Terminated`` in
the main thread instead, which the run handles like ``KeyboardInterrupt``: stop the robot first, save,
record, and exit 128 + the signal number (143, 129; Ctrl-C is 130).

SIGINT is made a stop explicitly too: a process started in the background by a non-interactive shell
(``tcpcal verify &`` in a script, some service wrappers) inherits SIGINT ignored, and Python then leaves
it ignored; an arm that moves must stop for every stop request that reaches its process.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator

TERMINATING = (signal.SIGTERM, signal.SIGHUP)
ALL_STOPS = (signal.SIGINT, *TERMINATING)


class Terminated(BaseException):
    """A terminating signal arrived; ``exit_code`` is 128 + its number."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _raise(signum: int, _frame) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGTERM and SIGHUP raise ``Terminated`` and SIGINT ``KeyboardInterrupt`` while inside, whatever the
    process inherited (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, _raise) for s in TERMINATING}
    old[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def shielded(fn: Callable[[], None]) -> None:
    """Run a stop or the cleanup after it without a second signal cutting it short (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        fn()
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in ALL_STOPS}
    try:
        fn()
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
