"""Every terminating signal is a stop: SIGTERM, SIGHUP and SIGINT mid-move stop the arm first, save,
record, and exit 143, 129 and 130 (``systemctl stop``, a closed terminal, Ctrl-C)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from app.config import load_config
from app.history import list_runs
from app.signals import ALL_STOPS, TERMINATING, shielded, stop_on_signals
from tests.conftest import ROOT

EXPECTED = {signal.SIGTERM: 143, signal.SIGHUP: 129, signal.SIGINT: 130}


def _signal_mid_move(make_config, tmp_path, command: str, sig: signal.Signals, move: int, *,
                     shell_ignores: str | None = None):
    """``shell_ignores``: start tcpcal as a shell does after ``trap '' SIGNAL`` (a background job of a
    non-interactive shell starts with SIGINT ignored so)."""
    log = tmp_path / "robot.log"
    path = make_config({"robot": {"hang_at_move": move, "event_log": str(log)}})
    cmd = [sys.executable, "-m", "app.cli", command, "--config", str(path)]
    if shell_ignores:
        cmd = ["sh", "-c", f"trap '' {shell_ignores}; exec \"$@\"", "sh", *cmd]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_prefix(log, f"move {move} ", proc)
        proc.send_signal(sig)
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc, log.read_text().splitlines(), load_config(path)


def _wait_for_prefix(path: Path, prefix: str, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and any(e.startswith(prefix) for e in path.read_text().splitlines()):
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (exit {proc.returncode}) before {prefix!r}: {proc.stderr.read()}")
        time.sleep(0.02)
    raise AssertionError(f"no {prefix!r} in {path}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT], ids=lambda s: s.name)
def test_a_signal_mid_move_stops_the_arm_first_records_and_exits_128_plus_n(make_config, tmp_path, sig):
    proc, events, loaded = _signal_mid_move(make_config, tmp_path, "calibrate", sig, move=6)
    assert proc.returncode == EXPECTED[sig], proc.stderr.read()
    after = events[events.index(next(e for e in events if e.startswith("move 6 "))) + 1:]
    assert after[:2] == ["stop", "close"], events  # the stop is the very next thing the controller hears
    assert not any(e.startswith(("move", "write_tcp")) for e in after)
    run = list_runs(loaded.config.storage.history_db)[-1]
    assert run.status == "interrupted" and run.exit_code == EXPECTED[sig]
    if sig != signal.SIGINT:
        assert f"terminated by {sig.name}" in run.message
    assert run.capture_file and Path(run.capture_file).exists()


def test_sigint_stops_a_run_that_inherited_it_ignored(make_config, tmp_path):
    """Python leaves an inherited ignored SIGINT ignored; tcpcal makes it a stop while it holds the arm."""
    proc, events, _ = _signal_mid_move(make_config, tmp_path, "calibrate", signal.SIGINT, move=4,
                                       shell_ignores="INT")
    assert proc.returncode == 130, proc.stderr.read()
    after = events[events.index(next(e for e in events if e.startswith("move 4 "))) + 1:]
    assert after[:2] == ["stop", "close"], events


def test_sigterm_stops_a_verify_too(make_config, tmp_path):
    proc, events, loaded = _signal_mid_move(make_config, tmp_path, "verify", signal.SIGTERM, move=3)
    assert proc.returncode == 143
    assert events[-2:] == ["stop", "close"]
    run = list_runs(loaded.config.storage.history_db)[-1]
    assert (run.kind, run.status, run.exit_code) == ("verify", "interrupted", 143)


def test_tcpcal_abort_from_another_shell_stops_a_cli_run(make_config, tmp_path, cli):
    log = tmp_path / "robot.log"
    path = make_config({"robot": {"hang_at_move": 4, "event_log": str(log)}})
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "calibrate", "--config", str(path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_prefix(log, "move 4 ", proc)
        sent = cli("abort", "--config", str(path))
        assert sent.returncode == 0 and "abort sent" in sent.stderr, sent.stderr
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, proc.stderr.read()
    events = log.read_text().splitlines()
    after = events[events.index(next(e for e in events if e.startswith("move 4 "))) + 1:]
    assert after[0] == "stop" and not any(e.startswith(("move", "write_tcp")) for e in after)
    run = list_runs(load_config(path).config.storage.history_db)[-1]
    assert run.status == "interrupted"
    idle = cli("abort", "--config", str(path))  # nothing holds the arm any more
    assert idle.returncode == 0 and "no run is in progress" in idle.stderr


def test_a_stop_request_counts_again_once_the_stop_and_its_cleanup_are_done():
    """``shielded`` ignores a second signal only while a stop runs (a Ctrl-C on the return to the start pose
    after a fault must stop the arm again); ``stop_on_signals`` gives back what the process had."""
    assert threading.current_thread() is threading.main_thread()  # where the CLI runs, and where signals land
    before = {s: signal.getsignal(s) for s in ALL_STOPS}
    with stop_on_signals():
        inside = {s: signal.getsignal(s) for s in ALL_STOPS}
        seen: dict = {}
        shielded(lambda: seen.update({s: signal.getsignal(s) for s in ALL_STOPS}))
        assert seen == dict.fromkeys(ALL_STOPS, signal.SIG_IGN)
        assert {s: signal.getsignal(s) for s in ALL_STOPS} == inside  # the stops count again
        assert inside[signal.SIGINT] is signal.default_int_handler
        assert all(inside[s] is not before[s] for s in TERMINATING)
    assert {s: signal.getsignal(s) for s in ALL_STOPS} == before
