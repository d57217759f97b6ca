"""Run history in SQLite: every calibration and verification, what it found and what it wrote.

One table, one row per run. A run's row is opened when it starts (status ``running``, with the process
that runs it) and completed when it ends, so a run lost with its process (killed, crashed, power loss) is
found later and marked ``lost`` instead of vanishing. A history that cannot be read or written is never
lost silently: it is checked before the arm moves (``check_writable``), writes are retried while another
process holds the database, and a finished run that still cannot be recorded goes to a journal file next
to the database (``journal_path``), which the next successful write folds back in.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import time
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from app.errors import InputError

BUSY_TIMEOUT_S = 5.0  # how long one statement waits for another process's write to finish
RETRIES = 3  # then a failed write goes to the journal
DEFAULT_PAGE = 200  # rows per page for screens (GET /api/history)

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,                -- calibrate | verify
    started_utc TEXT NOT NULL,
    finished_utc TEXT,
    status TEXT NOT NULL,              -- running | ok | drifted | controller_differs | gates_failed | degenerate
                                       -- | input_error | fault | interrupted | lost | error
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
#: columns added after the first release, with their types; an older database gets them on open
ADDED_COLUMNS = {
    "tool_name": "TEXT",  # the tool (config tool.name) the run measured
    "controller": "TEXT",  # the robot's identity (the lock key)
    "rig_pose_json": "TEXT",  # the plate's pose this run measured, {xyz_mm, rotvec_rad}
    "written_tcp_json": "TEXT",  # what was written, {xyz_mm, rotvec_rad}
    "details_json": "TEXT",  # the run's whole outcome, for screens and audits
    "process": "TEXT",  # host:boot:pid:start of the process running it (finds lost runs)
}
_JSON_FIELDS = {"result": "result_json", "gates": "gates_json", "tcp_mm": "tcp_mm_json",
                "previous_tcp_mm": "previous_tcp_mm_json", "rig_pose": "rig_pose_json",
                "written_tcp": "written_tcp_json", "details": "details_json"}


class HistoryError(InputError):
    """The history database cannot be used; the message says which file and what to do (exit 2)."""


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
    tool_name: str | None = None
    controller: str | None = None
    rig_pose: dict | None = None
    written_tcp: dict | None = None
    details: dict | None = None
    process: str | None = None
    id: int | None = None


_COLUMNS = [f.name for f in fields(RunRecord) if f.name != "id"]


def _column(name: str) -> str:
    return _JSON_FIELDS.get(name, name)


def journal_path(path: str | Path) -> Path:
    """Where runs go that could not be written to the database: one JSON line each."""
    path = Path(path)
    return path.with_name(path.name + ".journal.jsonl")


def _damaged(path: Path, why: str) -> HistoryError:
    return HistoryError(
        f"{path}: the history database is damaged ({why}); move it aside (mv {path} {path}.damaged) and tcpcal "
        "starts a new one, or restore it from a backup"
    )


@contextmanager
def _open(path: str | Path, *, create: bool = True) -> Iterator[sqlite3.Connection]:
    """A connection with the schema in place; HistoryError for a file that is not a usable database."""
    path = Path(path)
    if create:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HistoryError(f"{path.parent}: cannot create the history directory: {exc.strerror}") from None
    try:
        conn = sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
    except sqlite3.Error as exc:
        raise HistoryError(f"{path}: cannot open the history database: {exc}") from None
    with closing(conn):
        try:
            conn.execute(SCHEMA)
            have = {r[1] for r in conn.execute("PRAGMA table_info(runs)")}
            for name, kind in ADDED_COLUMNS.items():
                if name not in have:
                    conn.execute(f"ALTER TABLE runs ADD COLUMN {name} {kind}")
        except sqlite3.DatabaseError as exc:
            if _is_busy(exc):
                raise
            raise _damaged(path, str(exc)) from None
        yield conn


def _is_busy(exc: BaseException) -> bool:
    return isinstance(exc, sqlite3.OperationalError) and "locked" in str(exc).lower()


def _retry(fn, path: Path):
    """Run ``fn`` (one transaction), again while another process holds the database."""
    for attempt in range(RETRIES):
        try:
            return fn()
        except sqlite3.OperationalError as exc:
            if not _is_busy(exc):
                raise HistoryError(f"{path}: cannot write the history database: {exc}") from None
            if attempt == RETRIES - 1:
                raise HistoryError(f"{path}: the history database stayed locked by another process "
                                   f"for {RETRIES * BUSY_TIMEOUT_S:g} s") from None
            time.sleep(0.1 * (attempt + 1))
        except sqlite3.DatabaseError as exc:
            raise _damaged(path, str(exc)) from None
    return None


def check_writable(path: str | Path) -> None:
    """Before a run moves the arm: the database opens, passes SQLite's quick check and takes a write."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise HistoryError(f"{path}: the history database path is not a regular file")

    def probe():
        with _open(path) as conn:
            row = conn.execute("PRAGMA quick_check").fetchone()
            if row is None or row[0] != "ok":
                raise _damaged(path, f"quick check: {row[0] if row else 'no answer'}")
            conn.execute("BEGIN IMMEDIATE")  # takes the write lock: a read-only file or directory fails here
            conn.execute("ROLLBACK")

    try:
        _retry(probe, path)
    except HistoryError:
        raise
    except sqlite3.DatabaseError as exc:
        raise _damaged(path, str(exc)) from None
    _fold_journal(path)


def process_token(pid: int | None = None) -> str:
    """This process, in a form that a later process can test for being alive (pid reuse included)."""
    pid = os.getpid() if pid is None else pid
    return f"{socket.gethostname()}:{_boot_id()}:{pid}:{_start_ticks(pid)}"


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return "unknown"


def _start_ticks(pid: int) -> str:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[19]  # field 22, the start time in clock ticks
    except (OSError, IndexError):
        return "unknown"


def _alive(token: str | None) -> bool:
    """True unless the process is known to be gone (another host's process counts as alive)."""
    if not token:
        return False
    try:
        host, boot, pid, start = token.rsplit(":", 3)
    except ValueError:
        return False
    if host != socket.gethostname():
        return True
    if boot != _boot_id():
        return False
    return _start_ticks(int(pid)) == start and start != "unknown"


def _values(rec: RunRecord) -> list:
    out = []
    for name in _COLUMNS:
        v = getattr(rec, name)
        if name in _JSON_FIELDS:
            v = None if v is None else json.dumps(v, allow_nan=False, default=_jsonable)
        elif name == "written":
            v = int(bool(v))
        out.append(v)
    return out


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def begin_run(path: str | Path, rec: RunRecord) -> int:
    """Open a run's row (status ``running``, this process as its owner); returns the run id."""
    path = Path(path)
    rec.status, rec.process = "running", process_token()

    def insert():
        with _open(path) as conn:
            cols = ", ".join(_column(c) for c in _COLUMNS)
            cur = conn.execute(f"INSERT INTO runs ({cols}) VALUES ({', '.join('?' * len(_COLUMNS))})", _values(rec))
            return int(cur.lastrowid)

    rec.id = _retry(insert, path)
    return rec.id


def finish_run(path: str | Path, rec: RunRecord) -> int:
    """Complete a run's row (or insert it, without an id). On failure the run goes to the journal and
    HistoryError says where; the caller reports that in its exit code."""
    path = Path(path)

    def write():
        with _open(path) as conn:
            return _write(conn, rec)

    try:
        rec.id = _retry(write, path)
    except HistoryError as exc:
        where = _journal(path, rec)
        raise HistoryError(f"{exc}; the run was kept in {where}") from None
    _fold_journal(path)
    return rec.id


def _write(conn: sqlite3.Connection, rec: RunRecord) -> int:
    if rec.id is not None and conn.execute("SELECT 1 FROM runs WHERE id = ?", (rec.id,)).fetchone():
        sets = ", ".join(f"{_column(c)} = ?" for c in _COLUMNS)
        conn.execute(f"UPDATE runs SET {sets} WHERE id = ?", [*_values(rec), rec.id])
        return rec.id
    cols = ", ".join(_column(c) for c in _COLUMNS)
    cur = conn.execute(f"INSERT INTO runs ({cols}) VALUES ({', '.join('?' * len(_COLUMNS))})", _values(rec))
    return int(cur.lastrowid)


def record_run(path: str | Path, rec: RunRecord) -> int:
    """One finished run in one step (scripts, tests)."""
    return finish_run(path, rec)


def _journal(path: Path, rec: RunRecord) -> Path:
    where = journal_path(path)
    line = json.dumps(asdict(rec), allow_nan=False, default=_jsonable)
    try:
        with open(where, "a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise HistoryError(f"{path}: the run could not be recorded, neither in the database nor in {where} "
                           f"({exc.strerror}); its capture file still holds every sample") from None
    return where


def _fold_journal(path: Path) -> None:
    """Move journalled runs into the database once it takes writes again (then drop the journal)."""
    where = journal_path(path)
    if not where.exists():
        return
    try:
        lines = where.read_text(encoding="utf-8").splitlines()
        recs = [RunRecord(**json.loads(line)) for line in lines if line.strip()]
        with _open(path) as conn:
            conn.execute("BEGIN IMMEDIATE")
            for rec in recs:
                _write(conn, rec)
            conn.execute("COMMIT")
        where.unlink()
    except (OSError, ValueError, TypeError, sqlite3.Error, HistoryError):
        return  # keep the journal; the next write tries again


def mark_lost(path: str | Path) -> list[int]:
    """Runs still ``running`` whose process is gone become ``lost``; returns their ids."""
    path = Path(path)
    if not path.exists():
        return []

    def sweep():
        with _open(path, create=False) as conn:
            rows = conn.execute("SELECT id, process FROM runs WHERE status = 'running'").fetchall()
            lost = [rid for rid, token in rows if not _alive(token)]
            for rid in lost:
                conn.execute(
                    "UPDATE runs SET status = 'lost', exit_code = -1, message = ? WHERE id = ? AND status = 'running'",
                    ("lost: the process running it ended without finishing (killed, crashed or a power loss); "
                     "the capture file keeps every completed sample", rid))
            return lost

    return _retry(sweep, path) or []


def _record(row: sqlite3.Row) -> RunRecord:
    kw = {}
    for name in ("id", *_COLUMNS):
        v = row[_column(name)]
        if name in _JSON_FIELDS and v is not None:
            v = json.loads(v)
        elif name == "written":
            v = bool(v)
        kw[name] = v
    return RunRecord(**kw)


def list_runs(path: str | Path, limit: int | None = None, before: int | None = None,
              tool_name: str | None = None) -> list[RunRecord]:
    """Runs in id order: the last ``limit`` of them (all without a limit), older than ``before`` if given."""
    path = Path(path)
    if not path.exists():
        return []
    where, args = [], []
    if before is not None:
        where.append("id < ?")
        args.append(int(before))
    if tool_name is not None:
        where.append("tool_name = ?")
        args.append(tool_name)
    sql = "SELECT * FROM runs" + (f" WHERE {' AND '.join(where)}" if where else "") + " ORDER BY id DESC"
    if limit is not None:
        sql += " LIMIT ?"
        args.append(int(limit))

    def query():
        with _open(path, create=False) as conn:
            conn.row_factory = sqlite3.Row
            return conn.execute(sql, args).fetchall()

    try:
        rows = _retry(query, path)
    except sqlite3.DatabaseError as exc:
        raise _damaged(path, str(exc)) from None
    try:
        return [_record(r) for r in reversed(rows)]
    except (ValueError, TypeError, IndexError) as exc:
        raise _damaged(path, f"a row cannot be read: {exc}") from None


def get_run(path: str | Path, run_id: int) -> RunRecord | None:
    runs = list_runs(path, limit=1, before=int(run_id) + 1)
    return runs[0] if runs and runs[0].id == int(run_id) else None


def _newest(path: str | Path, where: str, args: list) -> RunRecord | None:
    """The newest run matching ``where`` (an SQL condition on the runs table), or None."""
    path = Path(path)
    if not path.exists():
        return None

    def query():
        with _open(path, create=False) as conn:
            conn.row_factory = sqlite3.Row
            return conn.execute(f"SELECT * FROM runs WHERE {where} ORDER BY id DESC LIMIT 1", args).fetchone()

    row = _retry(query, path)
    return None if row is None else _record(row)


def last_written(path: str | Path, tool_name: str, controller: str | None = None) -> RunRecord | None:
    """The last run that wrote a TCP for this tool (on this controller, when given)."""
    if controller is None:
        return _newest(path, "written = 1 AND tool_name = ?", [tool_name])
    return _newest(path, "written = 1 AND tool_name = ? AND (controller = ? OR controller IS NULL)",
                   [tool_name, controller])


def last_calibration(path: str | Path, controller: str | None) -> RunRecord | None:
    """The last sound calibration on this controller (runs store a plate pose only when their solve passed
    its quality checks): its plate pose spares the next runs locating the plate, and its speed of sound and
    latencies are a quick check's priors."""
    if controller is None:
        return _newest(path, "rig_pose_json IS NOT NULL", [])
    return _newest(path, "rig_pose_json IS NOT NULL AND controller = ?", [controller])


def _measured_axis(result: dict | None) -> np.ndarray | None:
    """The tool z axis a frame solve measured (flange axes), from the stored solve output."""
    if not result or result.get("axis_sigma_deg") is None or not result.get("tool_frame"):
        return None
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(result["tool_frame"]["rotvec_rad"]).as_matrix()[:, 2]


def drift_rows(runs: list[RunRecord]) -> list[dict]:
    """Each run with its TCP change from the previous TCP and from the previous run's TCP (mm), and for a
    tool frame its axis (tilt from the flange's z) and how far it turned since the previous frame."""
    out = []
    last_tcp = last_axis = None
    for r in runs:
        row = {
            "id": r.id, "kind": r.kind, "started_utc": r.started_utc, "finished_utc": r.finished_utc,
            "status": r.status, "exit_code": r.exit_code, "tool_name": r.tool_name,
            "tcp_mm": r.tcp_mm, "sigma_mm": (r.result or {}).get("sigma_mm"), "previous_tcp_mm": r.previous_tcp_mm,
            "written": r.written, "capture_file": r.capture_file, "config_sha256": r.config_sha256,
            "deviation_mm": r.deviation_mm, "message": r.message,
            "drift_from_previous_tcp_mm": None, "drift_from_last_run_mm": None,
            "axis_sigma_deg": (r.result or {}).get("axis_sigma_deg"),
            "roll_sigma_deg": (r.result or {}).get("roll_sigma_deg"),
            "axis_tilt_deg": None, "axis_drift_deg": None,
            "axis_tolerance_deg": next((g["limit"] for g in r.gates or [] if g.get("name") == "axis_change"), None),
        }
        axis = _measured_axis(r.result)
        if axis is not None:
            row["axis_tilt_deg"] = float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))
            if last_axis is not None:
                row["axis_drift_deg"] = float(np.degrees(np.arccos(np.clip(axis @ last_axis, -1.0, 1.0))))
            last_axis = axis
        if r.tcp_mm is not None:
            tcp = np.asarray(r.tcp_mm)
            if r.previous_tcp_mm is not None:
                row["drift_from_previous_tcp_mm"] = float(np.linalg.norm(tcp - np.asarray(r.previous_tcp_mm)))
            if last_tcp is not None:
                row["drift_from_last_run_mm"] = float(np.linalg.norm(tcp - last_tcp))
            last_tcp = tcp
        out.append(row)
    return out
