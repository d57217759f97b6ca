"""Run history in SQLite: every calibration and verification, what it found and what it wrote.

One table, one row per run. ``drift`` compares a run's TCP with the previous TCP the controller had
(and with the previous run), so a bent tool shows up as a jump in the list.
"""

from __future__ import annotations

import json
import sqlite3
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,                -- calibrate | verify
    started_utc TEXT NOT NULL,
    finished_utc TEXT,
    status TEXT NOT NULL,              -- ok | gates_failed | degenerate | input_error | fault | interrupted
    exit_code INTEGER NOT NULL,
    config_source TEXT,
    config_sha256 TEXT,
    capture_file TEXT,
    result_json TEXT,                  -- the spec's solve output
    gates_json TEXT,
    tcp_mm_json TEXT,                  -- the TCP this run found (calibrate) or measured (verify)
    previous_tcp_mm_json TEXT,         -- the controller's TCP before the run
    written INTEGER NOT NULL DEFAULT 0,
    deviation_mm REAL,                 -- verify: |measured - current|
    message TEXT
)
"""


@dataclass
class RunRecord:
    kind: str
    started_utc: str
    status: str
    exit_code: int
    finished_utc: str | None = None
    config_source: str | None = None
    config_sha256: str | None = None
    capture_file: str | None = None
    result: dict | None = None
    gates: list | None = None
    tcp_mm: list[float] | None = None
    previous_tcp_mm: list[float] | None = None
    written: bool = False
    deviation_mm: float | None = None
    message: str | None = None
    id: int | None = None


def _connect(path: str | Path) -> sqlite3.Connection:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(str(path), timeout=10)
    conn.execute(SCHEMA)
    return conn


def _dump(v):
    return None if v is None else json.dumps(v)


def record_run(path: str | Path, rec: RunRecord) -> int:
    with closing(_connect(path)) as conn, conn:
        cur = conn.execute(
            "INSERT INTO runs (kind, started_utc, finished_utc, status, exit_code, config_source, config_sha256,"
            " capture_file, result_json, gates_json, tcp_mm_json, previous_tcp_mm_json, written, deviation_mm,"
            " message) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (rec.kind, rec.started_utc, rec.finished_utc, rec.status, rec.exit_code, rec.config_source,
             rec.config_sha256, rec.capture_file, _dump(rec.result), _dump(rec.gates), _dump(rec.tcp_mm),
             _dump(rec.previous_tcp_mm), int(rec.written), rec.deviation_mm, rec.message),
        )
        return int(cur.lastrowid)


def list_runs(path: str | Path, limit: int | None = None) -> list[RunRecord]:
    if not Path(path).exists():
        return []
    with closing(_connect(path)) as conn:
        rows = conn.execute(
            "SELECT id, kind, started_utc, finished_utc, status, exit_code, config_source, config_sha256,"
            " capture_file, result_json, gates_json, tcp_mm_json, previous_tcp_mm_json, written, deviation_mm,"
            " message FROM runs ORDER BY id"
        ).fetchall()
    out = []
    for r in rows:
        out.append(RunRecord(
            id=r[0], kind=r[1], started_utc=r[2], finished_utc=r[3], status=r[4], exit_code=r[5],
            config_source=r[6], config_sha256=r[7], capture_file=r[8],
            result=json.loads(r[9]) if r[9] else None, gates=json.loads(r[10]) if r[10] else None,
            tcp_mm=json.loads(r[11]) if r[11] else None, previous_tcp_mm=json.loads(r[12]) if r[12] else None,
            written=bool(r[13]), deviation_mm=r[14], message=r[15],
        ))
    return out[-limit:] if limit else out


def drift_rows(runs: list[RunRecord]) -> list[dict]:
    """Each run with its TCP change from the previous TCP and from the previous run's TCP (mm)."""
    out = []
    last_tcp = None
    for r in runs:
        row = {
            "id": r.id, "kind": r.kind, "started_utc": r.started_utc, "status": r.status, "exit_code": r.exit_code,
            "tcp_mm": r.tcp_mm, "sigma_mm": (r.result or {}).get("sigma_mm"), "previous_tcp_mm": r.previous_tcp_mm,
            "written": r.written, "capture_file": r.capture_file, "config_sha256": r.config_sha256,
            "deviation_mm": r.deviation_mm, "message": r.message,
            "drift_from_previous_tcp_mm": None, "drift_from_last_run_mm": None,
        }
        if r.tcp_mm is not None:
            tcp = np.asarray(r.tcp_mm)
            if r.previous_tcp_mm is not None:
                row["drift_from_previous_tcp_mm"] = float(np.linalg.norm(tcp - np.asarray(r.previous_tcp_mm)))
            if last_tcp is not None:
                row["drift_from_last_run_mm"] = float(np.linalg.norm(tcp - last_tcp))
            last_tcp = tcp
        out.append(row)
    return out
