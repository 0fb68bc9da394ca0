"""Run records: one directory per run, plain data, plus an SQLite index for search.

Layout (DESIGN.md, "Run records")::

    <records root>/
        runs.db                       the index (one row per run)
        <probe serial>/<run id>/      run.json, captures.csv, coefficients.json, report.html …
        unidentified/<run id>/        runs that ended before the probe was identified

``run.json`` is the test record: who, what, when, versions, station, each step with its
status, measurements and limits, and the summary. It is rewritten atomically (temp file +
rename) at every step boundary, so a crash leaves the last consistent state on disk. The
index is derived data: ``RecordStore.reindex()`` rebuilds it from the run.json files.

Serial numbers and run ids become path components only after validation.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import sqlite3
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rig.devices import validate_serial
from rig.errors import BadInput

RUN_FORMAT = "rig-run/1"
RUN_ID_PATTERN = re.compile(r"\d{8}-\d{6}-[0-9a-f]{6}")
ARTIFACT_PATTERN = re.compile(r"[a-z0-9][a-z0-9_.-]{0,63}")
UNIDENTIFIED = "unidentified"
FILE_MODE = 0o644

_COLUMNS = (
    "run_id", "serial", "procedure", "status", "started_at", "ended_at", "station",
    "parent_run", "path", "max_inc_err_deg", "max_tf_err_deg", "max_az_err_deg",
    "cycle_time_s", "coefficients_crc", "reason",
)  # fmt: skip
_SCHEMA = (
    "CREATE TABLE runs (run_id TEXT PRIMARY KEY, serial TEXT, procedure TEXT, status TEXT,"
    " started_at TEXT, ended_at TEXT, station TEXT, parent_run TEXT, path TEXT,"
    " max_inc_err_deg REAL, max_tf_err_deg REAL, max_az_err_deg REAL, cycle_time_s REAL,"
    " coefficients_crc INTEGER, reason TEXT)"
)


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def new_run_id() -> str:
    return f"{datetime.now(UTC):%Y%m%d-%H%M%S}-{secrets.token_hex(3)}"


def validate_run_id(text: str) -> str:
    if not isinstance(text, str) or not RUN_ID_PATTERN.fullmatch(text):
        raise BadInput(f"run id {text!r} is not of the form YYYYMMDD-HHMMSS-xxxxxx")
    return text


def fsync_dir(directory: Path) -> None:
    """Make a rename or a new file in ``directory`` survive a power cut."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a whole file so that readers see the old or the new content, never a mix,
    and so that the new content survives a power cut once this returns."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, FILE_MODE)  # mkstemp makes it 0600: records are read by others (QA)
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_artifact_name(name: str) -> str:
    if not ARTIFACT_PATTERN.fullmatch(name):
        raise ValueError(f"artifact name {name!r} is not a plain file name")
    return name


@dataclass(frozen=True)
class RunSummary:
    """One row of the index."""

    run_id: str
    serial: str | None
    procedure: str
    status: str
    started_at: str
    ended_at: str | None
    station: str
    parent_run: str | None
    path: str
    max_inc_err_deg: float | None
    max_tf_err_deg: float | None
    max_az_err_deg: float | None
    cycle_time_s: float | None
    coefficients_crc: int | None
    reason: str | None  # why it did not pass, in words (rig.reasons)


class RecordStore:
    """The records root: creates run directories, keeps the index, finds runs."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.db_path = self.root / "runs.db"

    # -------------------------------------------------------------- index

    @contextlib.contextmanager
    def _db(self) -> Iterator[sqlite3.Connection]:
        self.root.mkdir(parents=True, exist_ok=True)
        con = sqlite3.connect(self.db_path, timeout=10)
        try:
            if self._columns(con) != _COLUMNS:
                self._rebuild(con)
            yield con
            con.commit()
        finally:
            con.close()

    @staticmethod
    def _columns(con: sqlite3.Connection) -> tuple[str, ...]:
        return tuple(row[1] for row in con.execute("PRAGMA table_info(runs)"))

    def _rebuild(self, con: sqlite3.Connection) -> None:
        """A new index, or one from an older rig (derived data): built from the run.json
        files, under the write lock so that two processes do not build it at once."""
        con.execute("BEGIN IMMEDIATE")
        if self._columns(con) != _COLUMNS:
            con.execute("DROP TABLE IF EXISTS runs")
            con.execute(_SCHEMA)
            con.execute("CREATE INDEX runs_serial ON runs(serial)")
            self._fill(con)
        con.commit()

    def _fill(self, con: sqlite3.Connection) -> None:
        for run_json in sorted(self.root.glob("*/*/run.json")):
            try:
                record = json.loads(run_json.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                continue  # a damaged record is left on disk for a person to inspect
            if record.get("format") == RUN_FORMAT:
                self._upsert(con, record, run_json.parent)

    def _upsert(self, con: sqlite3.Connection, record: Mapping[str, Any], run_dir: Path) -> None:
        summary = record.get("summary") or {}
        row = {
            "run_id": record["run_id"],
            "serial": (record.get("probe") or {}).get("serial"),
            "procedure": record.get("procedure"),
            "status": record.get("status"),
            "started_at": record.get("started_at"),
            "ended_at": record.get("ended_at"),
            "station": (record.get("station") or {}).get("name"),
            "parent_run": record.get("parent_run"),
            "path": str(run_dir.relative_to(self.root)),
            **{k: summary.get(k) for k in _COLUMNS[9:]},
        }
        con.execute(
            f"INSERT OR REPLACE INTO runs ({', '.join(_COLUMNS)})"
            f" VALUES ({', '.join('?' * len(_COLUMNS))})",
            [row[c] for c in _COLUMNS],
        )

    def index(self, record: Mapping[str, Any], run_dir: Path) -> None:
        with self._db() as con:
            self._upsert(con, record, run_dir)

    def reindex(self) -> int:
        """Rebuild the index from the run.json files; returns the number of runs."""
        with self._db() as con:
            con.execute("DELETE FROM runs")
            self._fill(con)
            return con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]

    def list(
        self, serial: str | None = None, status: str | None = None, limit: int = 100
    ) -> list[RunSummary]:
        query, args = "SELECT * FROM runs WHERE 1=1", []
        if serial is not None:
            query += " AND serial = ?"
            args.append(validate_serial(serial, "--serial"))
        if status is not None:
            query += " AND status = ?"
            args.append(status)
        query += " ORDER BY started_at DESC, run_id DESC LIMIT ?"
        args.append(limit)
        if not self.root.is_dir():
            return []  # reading never creates a records root
        with self._db() as con:
            return [RunSummary(*row) for row in con.execute(query, args)]

    def find(self, run_id: str) -> Path:
        """The directory of a run, from the index."""
        validate_run_id(run_id)
        if not self.root.is_dir():
            raise BadInput(f"no run {run_id}: there are no records in {self.root}")
        with self._db() as con:
            row = con.execute("SELECT path FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        if row is None:
            raise BadInput(f"no run {run_id} in {self.root}")
        return self.root / row[0]

    def load(self, run_id: str) -> dict[str, Any]:
        """The run.json of a run."""
        path = self.find(run_id) / "run.json"
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise BadInput(f"{path}: cannot read the run record ({exc})") from exc

    # -------------------------------------------------------------- runs

    def new_run(self, record: dict[str, Any]) -> RunFiles:
        return RunFiles(self, record)


class RunFiles:
    """The files of one run. The directory appears when the probe serial is known (or when
    the run ends without one), so a path never contains an unvalidated serial."""

    def __init__(self, store: RecordStore, record: dict[str, Any]) -> None:
        self.store = store
        self.record = record
        self.run_id = validate_run_id(record["run_id"])
        self.dir: Path | None = None

    def bind_serial(self, serial: str | None) -> Path:
        if self.dir is None:
            folder = UNIDENTIFIED if serial is None else validate_serial(serial)
            self.dir = self.store.root / folder / self.run_id
            self.dir.mkdir(parents=True, exist_ok=False)
        return self.dir

    def path(self, name: str) -> Path:
        """Where an artifact of this run lives (the directory must exist)."""
        check_artifact_name(name)
        if self.dir is None:
            raise RuntimeError("the run directory does not exist before the probe is identified")
        return self.dir / name

    def write(self, name: str, data: str | bytes) -> Path:
        path = self.path(name)
        write_atomic(path, data)
        return path

    def save(self) -> None:
        """Write run.json atomically and update the index."""
        if self.dir is None:
            return  # nothing on disk yet; the runner saves again once there is a place
        write_atomic(self.path("run.json"), json.dumps(self.record, indent=2, default=str) + "\n")
        self.store.index(self.record, self.dir)
