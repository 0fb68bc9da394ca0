"""The local store: one directory per run, plain data, plus an SQLite index for search.

Layout (DESIGN.md, "Run records")::

    <records root>/
        runs.db                       the index (one row per run)
        <probe serial>/<run id>/      run.json, captures.csv, coefficients.json, report.html …
        unidentified/<run id>/        runs that ended before the probe was identified

``run.json`` is the test record: who, what, when, versions, station, each step with its
status, measurements and limits, and the summary. It is rewritten atomically (temp file +
rename) at every step boundary, so a crash leaves the last consistent state on disk. The
index is derived data that follows the files: ``RecordStore.sync()`` re-reads the run.json
files that changed since they were indexed (one that cannot be read is skipped and named,
never the end of the others) and ``reindex()`` rebuilds it.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import sqlite3
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.devices import validate_serial
from rig.errors import BadInput, RecordsError
from rig.files import (
    UNIDENTIFIED,
    before_save,
    check_artifact_name,
    consume,
    records_io,
    set_aside,
    sqlite_damaged,
    validate_run_id,
    write_atomic,
)
from rig.records import stats
from rig.records.outbox import Outbox
from rig.records.record import ANGLE_SUMMARY, BadRecord, read_run

if TYPE_CHECKING:
    from rig.config import StationConfig

log = logging.getLogger("rig.records")
SEQUENCE_NAME = "sequence"  # the station's count of its runs
REPORT_NAME = "report.html"
SET_ASIDE = "set aside to"  # how the index names a damaged run.json it moved aside

_COLUMNS = (
    "run_id", "serial", "procedure", "status", "started_at", "ended_at", "station",
    "parent_run", "path", *ANGLE_SUMMARY, "cycle_time_s", "coefficients_crc", "reason",
    "release", "suspect", "sequence", "report",
)  # fmt: skip
_RUNS_TABLE = (
    "CREATE TABLE runs (run_id TEXT PRIMARY KEY, serial TEXT, procedure TEXT, status TEXT,"
    " started_at TEXT, ended_at TEXT, station TEXT, parent_run TEXT, path TEXT UNIQUE,"
    " max_inc_err_deg REAL, max_tf_err_deg REAL, max_az_err_deg REAL, cycle_time_s REAL,"
    " coefficients_crc INTEGER, reason TEXT, release TEXT, suspect TEXT, sequence INTEGER,"
    " report TEXT)"
)
# what each run.json looked like when it was indexed (or why it was skipped: ``bad``)
_SOURCES_TABLE = (
    "CREATE TABLE sources (path TEXT PRIMARY KEY, inode INTEGER, mtime_ns INTEGER,"
    " size INTEGER, run_id TEXT, bad TEXT, revision INTEGER)"
)
_SOURCES_COLUMNS = ("path", "inode", "mtime_ns", "size", "run_id", "bad", "revision")
# each run's trend point (eol_points), with the stamps of the run.json and coefficients.json
# it was taken from and its form (stats.POINT_FORM): a new process reads only what changed
_POINTS_TABLE = "CREATE TABLE points (path TEXT PRIMARY KEY, stamp TEXT, form TEXT, point TEXT)"
_POINTS_COLUMNS = ("path", "stamp", "form", "point")


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _columns(con: sqlite3.Connection, table: str) -> tuple[str, ...]:
    return tuple(row[1] for row in con.execute(f"PRAGMA table_info({table})"))


def _stamp(st: os.stat_result) -> tuple[int, int, int]:
    # every atomic rewrite is a new inode, so a rewrite within one mtime tick is seen too
    return st.st_ino, st.st_mtime_ns, st.st_size


def _files_stamp(run_dir: Path) -> tuple[int, ...]:
    """The stamps of a run's run.json and coefficients.json (zeros for a missing one)."""
    out: tuple[int, ...] = ()
    for name in ("run.json", "coefficients.json"):
        try:
            out += _stamp(os.stat(os.path.join(run_dir, name)))  # no Path: a year's runs
        except OSError:
            out += (0, 0, 0)
    return out


def _run_files(root: Path) -> list[tuple[str, os.stat_result]]:
    """Each run's directory (``<serial>/<run id>``) with its run.json's stat, in path
    order: what ``*/*/run.json`` finds, without listing every run's directory (a year of
    runs is read at every start)."""
    found = []
    for top in _dirs(str(root)):
        for run in _dirs(top.path):
            try:
                st = os.stat(os.path.join(run.path, "run.json"))
            except OSError:
                continue  # none (yet), or it went while we looked
            found.append(((top.name, run.name), st))
    return [(f"{top}/{run}", st) for (top, run), st in sorted(found, key=lambda f: f[0])]


def _dirs(path: str) -> list[os.DirEntry[str]]:
    """The directories in ``path`` (a symlink to one too), as pathlib's glob matches them."""
    try:
        with os.scandir(path) as entries:
            return [e for e in entries if e.is_dir()]
    except OSError:
        return []


def _read_eol(run_dir: Path) -> tuple[dict[str, Any], dict[str, Any] | None] | None:
    """A run's run.json (checked) and coefficients.json (None if missing or unreadable);
    None for a damaged record (the index names it)."""
    try:
        record = read_run(run_dir / "run.json", run_dir=run_dir)
    except BadRecord:
        return None
    coefficients = None
    with contextlib.suppress(OSError, ValueError):
        coefficients = json.loads((run_dir / "coefficients.json").read_text("utf-8"))
    return record, coefficients


def _report_of(record: Mapping[str, Any], run_dir: Path) -> str | None:
    """The index's ``report``: the report's file name; None (NULL) when it is owed — the
    record says its report could not be written (``"report": null``), or the file it
    names is not there; "" for a record that says nothing of one."""
    if "report" not in record:
        return ""
    if record["report"] != REPORT_NAME or not (run_dir / REPORT_NAME).is_file():
        return None
    return REPORT_NAME


def bad_record_note(reason: str) -> str:
    """How a person hears of a bad record the index names: skipped, or moved aside and its
    run listed from its index row."""
    return f"record {reason}" if reason.startswith(SET_ASIDE) else f"record skipped: {reason}"


def _runs_current(con: sqlite3.Connection) -> bool:
    return _columns(con, "runs") == _COLUMNS and _columns(con, "sources") == _SOURCES_COLUMNS


def _is_current(con: sqlite3.Connection) -> bool:
    return _runs_current(con) and _columns(con, "points") == _POINTS_COLUMNS


def _stamp_text(stamp: tuple[int, ...]) -> str:
    return " ".join(map(str, stamp))


def _kept_point(kept: tuple[Any, ...], stamp: tuple[int, ...]) -> stats.RunPoint | None:
    """The point the index kept for a run (its ``points`` row: stamp, form, point), if it
    was taken from these files by this form of the point; None: the files are read."""
    if kept[0] != _stamp_text(stamp) or kept[1] != stats.POINT_FORM:
        return None
    try:
        return stats.point_of_text(kept[2])
    except (TypeError, ValueError):
        return None  # a row no rig wrote: read again, and kept anew


@dataclass(frozen=True)
class IndexSync:
    """What bringing the index up to date did."""

    indexed: int  # runs in the index now
    updated: tuple[str, ...]  # run ids (re)read from new or changed files
    removed: tuple[str, ...]  # run ids whose files are gone
    bad: tuple[tuple[str, str], ...]  # (run directory, why) of the records skipped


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
    release: str | None = None  # the certificate ([quality] require_release): awaiting, released
    suspect: str | None = None  # under review after a failed check: open, cleared
    sequence: int | None = None  # the station's count of its runs (None: before it counted)
    report: str | None = None  # its report's file; None: owed (it could not be written)


class RecordStore:
    """The records root: creates run directories, keeps the index, finds runs. With an
    ``outbox``, every save of a run also queues it for the central store."""

    def __init__(self, root: Path, outbox: Outbox | None = None) -> None:
        self.root = Path(root)
        self.db_path = self.root / "runs.db"
        self.outbox = outbox
        self._checked = False  # the index file was looked at (``_check_index``)
        self.warnings: list[str] = []  # damaged files set aside, for the person at the station
        if outbox is not None:
            outbox.warn = self.warn
        # eol_points: each run's trend point with the stamp of the files it was read from
        self._points: dict[Path, tuple[tuple[int, ...], stats.RunPoint]] = {}

    @classmethod
    def of(cls, config: StationConfig) -> RecordStore:
        """A station's records; with a central store, every save also queues the run."""
        root = Path(config.records_dir)
        return cls(root, Outbox(root) if config.records.central else None)

    # -------------------------------------------------------------- index

    @contextlib.contextmanager
    def _db(self, *, reading: bool = False) -> Iterator[sqlite3.Connection]:
        """The index. ``reading``: a reader that finds it cannot be written where it must
        be (rebuilt on a full or read-only disk) reads one built in memory from the run
        records instead, with a warning; a writer gets ``RecordsError``."""
        self.root.mkdir(parents=True, exist_ok=True)
        if not self._checked:
            self._check_index()
        con = None
        try:
            con = sqlite3.connect(self.db_path, timeout=10)
            if not _is_current(con):
                self._rebuild(con)
        except sqlite3.OperationalError as exc:  # full, read-only, cannot be opened
            if con is not None:
                con.close()
            if not reading:
                raise RecordsError(errno.EIO, f"the index {self.db_path} cannot be written "
                                   f"({exc})") from exc
            con = self._in_memory(exc)
        try:
            yield con
            con.commit()
        except sqlite3.DatabaseError as exc:
            if isinstance(exc, sqlite3.OperationalError):  # full, read-only, locked too long
                raise RecordsError(errno.EIO, f"cannot use the index {self.db_path} ({exc})"
                                   ) from exc
            self._checked = False  # damaged meanwhile: looked at again on the next use
            raise RecordsError(errno.EIO, f"the index {self.db_path} is damaged ({exc}); "
                               "it is rebuilt from the run records on the next use") from exc
        finally:
            con.close()

    def _in_memory(self, why: Exception) -> sqlite3.Connection:
        """An index built in memory from the run records, for reading only."""
        self.warn(f"the index {self.db_path} cannot be written ({why}): the runs are read "
                  "from their records (read-only) until it can")
        con = sqlite3.connect(":memory:")
        self._rebuild(con)
        return con

    def _check_index(self) -> None:
        """The index is a cache of the run records: one that cannot be read is moved
        aside (named in a warning) and rebuilt from them."""
        why = sqlite_damaged(self.db_path)
        if why is not None:
            moved = set_aside(self.db_path, why)
            self.warn(f"the index {self.db_path} could not be read ({why}): moved aside to "
                      f"{moved.name}, rebuilt from the run records")
        self._checked = True

    def warn(self, text: str) -> None:
        """A warning for the person at the station (reconcile hands them on)."""
        log.warning("%s", text)
        self.warnings.append(text)

    def _rebuild(self, con: sqlite3.Connection) -> None:
        """A new index, or one from an older rig (derived data): built from the run.json
        files, under the write lock so that two processes do not build it at once. One
        from before the kept points only gains their table: a year of runs is not read
        again at the first start after an upgrade."""
        con.execute("BEGIN IMMEDIATE")
        if _runs_current(con) and not _columns(con, "points"):
            con.execute(_POINTS_TABLE)
        if not _is_current(con):
            con.execute("DROP TABLE IF EXISTS runs")
            con.execute("DROP TABLE IF EXISTS sources")
            con.execute("DROP TABLE IF EXISTS points")
            con.execute(_RUNS_TABLE)
            con.execute("CREATE INDEX runs_serial ON runs(serial)")
            con.execute("CREATE INDEX runs_status ON runs(status)")
            con.execute(_SOURCES_TABLE)
            con.execute(_POINTS_TABLE)
            self._sync(con)
        con.commit()

    def _sync(self, con: sqlite3.Connection, *, set_aside_damaged: bool = False) -> IndexSync:
        """Make the index say what the run.json files say. A file whose inode, mtime and
        size are those last indexed is not read again; a bad one is skipped, named, and
        its row (if any) dropped — or, with ``set_aside_damaged``, a damaged one whose run
        the index has is moved aside (``run.json.damaged-<time>``) and the run kept from
        its row, named as such at every sync; the rows of files that are gone are
        dropped."""
        known = {
            row[0]: row[1:]
            for row in con.execute("SELECT path, inode, mtime_ns, size, run_id, bad FROM sources")
        }
        paths = dict(con.execute("SELECT run_id, path FROM runs"))
        seen: set[str] = set()
        updated: list[str] = []
        bad: list[tuple[str, str]] = []
        for rel, st in _run_files(self.root):
            seen.add(rel)
            stamp = _stamp(st)
            previous = known.get(rel)
            if previous is not None and previous[:3] == stamp:
                if previous[4] is not None:
                    bad.append((rel, previous[4]))
                continue
            run_dir = self.root / rel
            run_json = run_dir / "run.json"
            try:
                record = read_run(run_json, run_dir=run_dir)
                other = paths.get(record["run_id"])
                if other not in (None, rel) and (self.root / other / "run.json").exists():
                    stamp = (None, None, None)  # looked at again until the duplicate is gone
                    raise BadRecord(f"{run_json}: run {record['run_id']} is also in {other}/")
            except BadRecord as exc:
                kept = (self._set_aside(con, run_json, rel, exc, previous)
                        if set_aside_damaged else None)
                if kept is not None:
                    bad.append((rel, kept))
                    continue
                con.execute("DELETE FROM runs WHERE path = ?", (rel,))
                con.execute(
                    "INSERT OR REPLACE INTO sources VALUES (?, ?, ?, ?, NULL, ?, NULL)",
                    (rel, *stamp, str(exc)),
                )
                bad.append((rel, str(exc)))
                continue
            self._upsert(con, record, run_dir, stamp)
            paths[record["run_id"]] = rel
            updated.append(record["run_id"])
        removed = []
        for rel in set(known) - seen:
            why = known[rel][4]
            if why is not None and why.startswith(SET_ASIDE) and \
                    any((self.root / rel).glob("run.json.damaged-*")):
                bad.append((rel, why))  # listed from its row until a good run.json is back
                continue
            removed += [r for (r,) in con.execute("SELECT run_id FROM runs WHERE path = ?", (rel,))]
            con.execute("DELETE FROM runs WHERE path = ?", (rel,))
            con.execute("DELETE FROM sources WHERE path = ?", (rel,))
            con.execute("DELETE FROM points WHERE path = ?", (rel,))
        count = con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
        return IndexSync(count, tuple(updated), tuple(sorted(removed)), tuple(bad))

    def _set_aside(
        self, con: sqlite3.Connection, run_json: Path, rel: str, exc: BadRecord,
        previous: tuple[Any, ...] | None,
    ) -> str | None:
        """A damaged run.json of a run the index has: moved aside, the run kept from its
        row; what to say of it (None: not damage, or no row to keep it from)."""
        run_id = None if previous is None else previous[3]
        if not exc.damaged or run_id is None or con.execute(
                "SELECT 1 FROM runs WHERE path = ?", (rel,)).fetchone() is None:
            return None
        try:
            moved = set_aside(run_json, str(exc))
        except RecordsError:
            return None  # left where it is, skipped and named
        why = (f"{SET_ASIDE} {moved.name}: {exc}; run {run_id} is listed from its index "
               "row")
        con.execute("UPDATE sources SET inode = NULL, mtime_ns = NULL, size = NULL, bad = ? "
                    "WHERE path = ?", (why, rel))
        return why

    def _upsert(
        self,
        con: sqlite3.Connection,
        record: Mapping[str, Any],
        run_dir: Path,
        stamp: tuple[int | None, int | None, int | None],
    ) -> None:
        summary = record.get("summary") or {}
        rel = run_dir.relative_to(self.root).as_posix()
        row = {
            "run_id": record["run_id"],
            "serial": (record.get("probe") or {}).get("serial"),
            "procedure": record.get("procedure"),
            "status": record.get("status"),
            "started_at": record.get("started_at"),
            "ended_at": record.get("ended_at"),
            "station": (record.get("station") or {}).get("name"),
            "parent_run": record.get("parent_run"),
            "path": rel,
            **{k: summary.get(k) for k in _COLUMNS[9:]},
            "sequence": record.get("sequence") if _is_count(record.get("sequence")) else None,
            "report": _report_of(record, run_dir),
        }
        con.execute(
            f"INSERT OR REPLACE INTO runs ({', '.join(_COLUMNS)})"
            f" VALUES ({', '.join('?' * len(_COLUMNS))})",
            [row[c] for c in _COLUMNS],
        )
        con.execute(
            "INSERT OR REPLACE INTO sources VALUES (?, ?, ?, ?, ?, NULL, ?)",
            (rel, *stamp, row["run_id"], record.get("revision") or 0),
        )

    def index(self, record: Mapping[str, Any], run_dir: Path) -> None:
        """Index a record just written to ``run_dir``/run.json (``RecordsError`` if the
        index cannot take it: a full disk)."""
        stamp = _stamp((run_dir / "run.json").stat())
        try:
            with self._db() as con:
                self._upsert(con, record, run_dir, stamp)
        except sqlite3.OperationalError as exc:  # "database or disk is full", read-only
            raise RecordsError(errno.EIO, f"cannot index run {record['run_id']} in "
                               f"{self.db_path}: {exc}") from exc
        if self.outbox is not None:
            rel = run_dir.relative_to(self.root).as_posix()
            try:
                self.outbox.enqueue(record["run_id"], rel, record.get("revision") or 0)
            except sqlite3.Error as exc:  # never the run's problem: catch_up queues it later
                log.warning(
                    "%s: run %s not queued for the central store: %s",
                    self.outbox.path,
                    record["run_id"],
                    exc,
                )

    def sync(self) -> IndexSync:
        """Bring the index up to date with the files (see ``_sync``); a damaged run.json
        of an indexed run is set aside (call it holding the station lock)."""
        with self._db() as con:
            con.execute("BEGIN IMMEDIATE")
            return self._sync(con, set_aside_damaged=True)

    def reindex(self) -> int:
        """Rebuild the index from the run.json files; returns the number of runs."""
        with self._db() as con:
            con.execute("BEGIN IMMEDIATE")
            con.execute("DELETE FROM runs")
            con.execute("DELETE FROM sources")
            con.execute("DELETE FROM points")
            return self._sync(con).indexed

    def next_sequence(self, started_at: str) -> tuple[int, str | None]:
        """The next run's number in this station's count (one more than any run's so far,
        from ``<records>/sequence`` and the index, so losing either loses nothing), and a
        warning if ``started_at`` is before the last run's start (the clock stepped
        back). Call it holding the station lock."""
        path = self.root / SEQUENCE_NAME
        last, last_started = 0, None
        with contextlib.suppress(OSError, ValueError, TypeError):
            doc = json.loads(path.read_text("utf-8"))
            last, last_started = int(doc["last"]), doc.get("started_at")
        if self.root.is_dir():
            with contextlib.suppress(sqlite3.Error, RecordsError):
                with self._db(reading=True) as con:
                    row = con.execute("SELECT max(sequence) FROM runs").fetchone()
                if row and row[0] is not None and row[0] > last:
                    last, last_started = row[0], None
        number = last + 1
        write_atomic(path, json.dumps({"last": number, "started_at": started_at}) + "\n")
        warning = None
        if isinstance(last_started, str) and started_at < last_started:
            warning = (f"the station's clock stepped back: this run started at {started_at}, "
                       f"before the previous run (number {last}) at {last_started}; the runs "
                       "are ordered by their numbers, not by the clock")
        return number, warning

    def revisions(self) -> dict[str, tuple[str, int]]:
        """run id → (its directory, the revision of its run.json) for every indexed run."""
        if not self.root.is_dir():
            return {}
        with self._db(reading=True) as con:
            rows = con.execute(
                "SELECT run_id, path, coalesce(revision, 0) FROM sources WHERE run_id IS NOT NULL"
            ).fetchall()
        return {run_id: (path, revision) for run_id, path, revision in rows}

    def catch_up(self) -> int:
        """Queue for the central store what it has not acknowledged (no outbox: nothing)."""
        return 0 if self.outbox is None else self.outbox.catch_up(self.revisions())

    def owed_reports(self) -> list[Path]:
        """The directories of the ended runs whose report is owed: it could not be written
        (a full disk) or is not the one drawn from their record, oldest first."""
        if not self.db_path.exists():
            return []
        with self._db(reading=True) as con:
            rows = con.execute("SELECT path FROM runs WHERE report IS NULL AND status != "
                               "'running' ORDER BY sequence, started_at").fetchall()
        return [self.root / path for (path,) in rows]

    def skipped(self) -> list[tuple[str, str]]:
        """The records the index skipped: (run directory, why)."""
        if not self.db_path.exists():
            return []
        with self._db(reading=True) as con:
            return list(
                con.execute("SELECT path, bad FROM sources WHERE bad IS NOT NULL ORDER BY path")
            )

    def list(
        self, serial: str | None = None, status: str | None = None, limit: int = 100
    ) -> list[RunSummary]:
        query, args = f"SELECT {', '.join(_COLUMNS)} FROM runs WHERE 1=1", []
        if serial is not None:
            query += " AND serial = ?"
            args.append(validate_serial(serial, "--serial"))
        if status is not None:
            query += " AND status = ?"
            args.append(status)
        # the station's count orders its runs, whatever its clock said (uncounted: older)
        query += " ORDER BY sequence IS NULL, sequence DESC, started_at DESC, run_id DESC LIMIT ?"
        args.append(limit)
        if not self.root.is_dir():
            return []  # reading never creates a records root
        with self._db(reading=True) as con:
            return [RunSummary(*row) for row in con.execute(query, args)]

    def after(self, run_id: str | None, procedure: str | None = None) -> list[RunSummary]:
        """The runs after ``run_id`` in the station's order (its count; a run it did not
        count, by start time), oldest first, of one ``procedure`` or all; every run when
        ``run_id`` is None."""
        if not self.root.is_dir():
            return []
        query, args = f"SELECT {', '.join(_COLUMNS)} FROM runs WHERE 1=1", []
        if procedure is not None:
            query += " AND procedure = ?"
            args.append(procedure)
        with self._db() as con:
            if run_id is not None:
                row = con.execute("SELECT sequence, started_at FROM runs WHERE run_id = ?",
                                  (validate_run_id(run_id),)).fetchone()
                if row is None:
                    raise BadInput(f"no run {run_id} in {self.root}")
                if row[0] is not None:
                    query += " AND sequence > ?"
                    args.append(row[0])
                else:
                    query += " AND (sequence IS NOT NULL OR started_at > ?)"
                    args.append(row[1])
            query += " ORDER BY sequence IS NOT NULL, sequence, started_at, run_id"
            return [RunSummary(*r) for r in con.execute(query, args)]

    def eol_runs(
        self, since: str | None = None, serial_prefix: str | None = None,
        procedures: tuple[str, ...] = ("eol",),
    ) -> list[tuple[dict[str, Any], dict[str, Any] | None]]:
        """The EOL runs (run.json, coefficients.json or None) started on or after ``since``
        (an ISO date or time, UTC) of serials starting with ``serial_prefix``, oldest
        first: what the trends (rig.records.stats) are computed from (``procedures``: with
        the intermediate checks too, for their charts). A damaged record is left out (the
        index names it)."""
        out = []
        for run_dir, _ in self._eol_dirs(since, serial_prefix, procedures, kept=False):
            pair = _read_eol(run_dir)
            if pair is not None:
                out.append(pair)
        return out

    def eol_points(
        self, since: str | None = None, serial_prefix: str | None = None,
        procedures: tuple[str, ...] = ("eol",),
    ) -> list[stats.RunPoint]:
        """The trend points of ``eol_runs`` (``stats.run_point`` of each). A run whose
        files have not changed since its point was taken is not read again: this store
        remembers the points, and the index keeps them for the next process, so an EOL's
        seat watch and the daemon's /stats stay quick on a year of records."""
        out, taken = [], []
        for run_dir, kept in self._eol_dirs(since, serial_prefix, procedures, kept=True):
            stamp = _files_stamp(run_dir)
            known = self._points.get(run_dir)
            if known is None or known[0] != stamp:
                point = _kept_point(kept, stamp)
                if point is None:
                    pair = _read_eol(run_dir)
                    if pair is None:
                        self._points.pop(run_dir, None)
                        continue
                    point = stats.run_point(*pair)
                    taken.append((run_dir.relative_to(self.root).as_posix(),
                                  _stamp_text(stamp), stats.POINT_FORM, stats.point_text(point)))
                known = self._points[run_dir] = (stamp, point)
            out.append(known[1])
        if taken:
            # a cache: one the disk cannot take now (full, read-only) is taken again later
            with contextlib.suppress(RecordsError), self._db() as con:
                con.executemany("INSERT OR REPLACE INTO points VALUES (?, ?, ?, ?)", taken)
        return out

    def _eol_dirs(
        self, since: str | None, serial_prefix: str | None, procedures: tuple[str, ...], *,
        kept: bool,
    ) -> list[tuple[Path, tuple[Any, ...]]]:
        """The directories of the runs ``eol_runs`` reads, each with (``kept``) the point
        the index kept for it (stamp, form, point; Nones when none), else ()."""
        query = ("SELECT runs.path, points.stamp, points.form, points.point FROM runs LEFT JOIN"
                 " points ON points.path = runs.path" if kept else "SELECT runs.path FROM runs")
        query += f" WHERE procedure IN ({', '.join('?' * len(procedures))})"
        args: list[Any] = list(procedures)
        if since is not None:
            query += " AND started_at >= ?"
            args.append(since)
        if serial_prefix:
            query += " AND serial LIKE ? ESCAPE '\\'"
            escaped = serial_prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
            args.append(escaped + "%")
        query += " ORDER BY sequence IS NOT NULL, sequence, started_at, run_id"
        if not self.root.is_dir():
            return []
        with self._db(reading=True) as con:
            return [(self.root / row[0], row[1:]) for row in con.execute(query, args)]

    def find(self, run_id: str) -> Path:
        """The directory of a run, from the index."""
        validate_run_id(run_id)
        if not self.root.is_dir():
            raise BadInput(f"no run {run_id}: there are no records in {self.root}")
        with self._db(reading=True) as con:
            row = con.execute("SELECT path FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        if row is None:
            raise BadInput(f"no run {run_id} in {self.root}")
        return self.root / row[0]

    def load(self, run_id: str) -> dict[str, Any]:
        """The run.json of a run, checked (``BadRecord`` if it is damaged)."""
        run_dir = self.find(run_id)
        aside = sorted(p.name for p in run_dir.glob("run.json.damaged-*"))
        if aside and not (run_dir / "run.json").exists():
            raise BadRecord(f"run {run_id}: its record was damaged and moved aside "
                            f"({', '.join(aside)}); only its index row is left")
        return read_run(run_dir / "run.json", run_dir=run_dir)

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
            where = self.intended_dir(serial)
            with records_io(where, "make the run directory"):
                consume(where, 4096)  # a directory block (a full simulated disk has none)
                where.mkdir(parents=True, exist_ok=False)
            self.dir = where
        return self.dir

    def intended_dir(self, serial: str | None) -> Path:
        """Where this run's files are (or would be, once its directory can be made)."""
        if self.dir is not None:
            return self.dir
        folder = UNIDENTIFIED if serial is None else validate_serial(serial)
        return self.store.root / folder / self.run_id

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
        """Write run.json atomically (its ``revision`` counts the saves) and update the
        index (and the outbox)."""
        if self.dir is None:
            return  # nothing on disk yet; the runner saves again once there is a place
        before_save(self.record)
        self.record["revision"] = (self.record.get("revision") or 0) + 1
        write_atomic(self.path("run.json"), json.dumps(self.record, indent=2, default=str) + "\n")
        self.store.index(self.record, self.dir)
