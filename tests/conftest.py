"""Shared fixtures: cell configs derived from the embedded mock cell, and a CLI runner."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
MOCK_CONFIG = ROOT / "configs" / "mock.yaml"
#: the run locks are system-wide (app.lock): give each test worker (and the tcpcal processes it starts) its own
#: directory, so simulated cells with the same identity in another worker or worktree never look busy
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "main")
os.environ["TCPCAL_LOCK_DIR"] = tempfile.mkdtemp(prefix=f"tcpcal-test-locks-{_WORKER}-")
#: under CI a missing optional dependency or browser is a failure, not a quiet skip
STRICT = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def requires(module: str):
    """Import an optional dependency for a test module; skip without it, except under CI where it fails."""
    if STRICT:
        import importlib

        return importlib.import_module(module)  # ImportError: the suite fails, as it must in CI
    return pytest.importorskip(module)


def skip_unless(available: bool, reason: str):
    """A skip mark that turns into a failure under CI (where everything the suite needs is installed)."""
    if STRICT and not available:
        pytest.fail(f"CI=true but {reason}", pytrace=False)
    return pytest.mark.skipif(not available, reason=reason)


def merge_config(base: dict, overrides: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_config(out[key], value)
        elif value is None:
            out.pop(key, None)
        else:
            out[key] = value
    return out


@pytest.fixture
def make_config(tmp_path):
    """Write the mock cell config with overrides (nested dicts merge; None deletes) into tmp_path."""

    def make(overrides: dict | None = None, name: str = "cell.yaml") -> Path:
        doc = yaml.safe_load(MOCK_CONFIG.read_text())
        doc["storage"] = {"capture_dir": str(tmp_path / "runs"), "history_db": str(tmp_path / "history.sqlite")}
        doc = merge_config(doc, overrides or {})
        path = tmp_path / name
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        return path

    return make


@pytest.fixture
def logged_cell(make_config, tmp_path):
    """A maker of mock cells that log every command (``robot.event_log``): returns (loaded config, log path)."""
    from app.config import load_config

    def make(overrides: dict | None = None):
        log = tmp_path / "robot.log"
        overrides = dict(overrides or {})
        overrides["robot"] = {"event_log": str(log), **overrides.get("robot", {})}
        return load_config(make_config(overrides)), log

    return make


def run_cli(*args: str, timeout: float = 60, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``tcpcal`` in a subprocess, as a user would."""
    env = {k: v for k, v in os.environ.items() if k != "TCPCAL_DEBUG"}
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd or ROOT, env=env)


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture(autouse=True)
def _private_cell_locks(tmp_path, monkeypatch):
    """Each test's cell lock in its own directory (inherited by the CLI subprocesses it starts).

    The lock is system-wide by design; simulated controllers that share an identity (the CANopen sim's
    virtual bus) in two xdist workers, or in another checkout's suite on the same machine, are not one arm.
    Tests of the lock itself set their own paths.
    """
    monkeypatch.setenv("TCPCAL_LOCK_DIR", str(tmp_path / "locks"))
