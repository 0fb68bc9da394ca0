"""The outbox: what this station still owes the central store (``<records>/outbox.db``).

A run is queued (its id, directory and revision) whenever its run.json is saved — at each
step boundary and when it ends — by a local SQLite write that never waits on the network.
The sync pushes the run's files as they are at that moment and then clears the entry, only
up to the revision it pushed (a save that came in meanwhile stays queued). ``pushed``
remembers the last revision the store acknowledged for each run, so ``catch_up`` can queue
whatever the store has not seen (runs from before the central store was configured, an
enqueue lost to a power cut) by comparing with the index. Separate from runs.db, which is
derived data and may be rebuilt at any time; this is not.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import sqlite3
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from rig.files import set_aside, sqlite_damaged, utc_now

if TYPE_CHECKING:
    from rig.config import StationConfig

log = logging.getLogger("rig.records")

_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS queue (run_id TEXT PRIMARY KEY, path TEXT NOT NULL,"
    " revision INTEGER NOT NULL, queued_at TEXT NOT NULL, attempts INTEGER NOT NULL DEFAULT 0,"
    " last_error TEXT, last_attempt_at TEXT)",
    "CREATE TABLE IF NOT EXISTS pushed (run_id TEXT PRIMARY KEY, revision INTEGER NOT NULL,"
    " pushed_at TEXT NOT NULL)",
    "CREATE TABLE IF NOT EXISTS state (key TEXT PRIMARY KEY, value TEXT)",
)


@dataclass(frozen=True)
class Entry:
    run_id: str
    path: str  # the run directory, relative to the records root
    revision: int
    queued_at: str
    attempts: int
    last_error: str | None


@dataclass(frozen=True)
class OutboxStatus:
    backlog: int  # runs queued
    failing: int  # of which the last attempt failed
    oldest_queued_at: str | None
    pushed: int  # runs the central store has acknowledged
    last_success_at: str | None  # the end of the last sync that reached the store
    last_attempt_at: str | None
    last_error: str | None  # of the last sync, if it failed (credentials masked)
    errors: tuple[tuple[str, str], ...]  # (run id, why) of runs that failed to push


class Outbox:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.path = self.root / "outbox.db"
        self._local = threading.local()  # a connection per thread, kept open
        self._checking = threading.Lock()
        self._checked = False  # the file was looked at (``_check``)
        self.warn: Callable[[str], None] = lambda text: log.warning("%s", text)

    @contextlib.contextmanager
    def _db(self) -> Iterator[sqlite3.Connection]:
        # short local writes only: a sync never holds the write lock across the network.
        # The connection stays open: closing the last one checkpoints the WAL (an fsync),
        # which an enqueue at every save of a run must not pay.
        con = getattr(self._local, "con", None)
        if con is None:
            self.root.mkdir(parents=True, exist_ok=True)
            self._check()
            con = sqlite3.connect(self.path, timeout=10)
            con.execute("PRAGMA journal_mode=WAL")  # readers never wait for the writer
            con.execute("PRAGMA synchronous=NORMAL")  # a lost entry is found by catch_up
            for statement in _SCHEMA:
                con.execute(statement)
            con.commit()
            self._local.con = con
        try:
            yield con
            con.commit()
        except BaseException:
            con.rollback()
            raise

    def _check(self) -> None:
        """An outbox that cannot be read is moved aside (named in a warning) and started
        anew: the next catch-up queues every run again, which the store's idempotent
        upsert takes as it is."""
        with self._checking:
            if self._checked:
                return
            why = sqlite_damaged(self.path)
            if why is not None:
                moved = set_aside(self.path, why)
                self.warn(f"the outbox {self.path} could not be read ({why}): moved aside to "
                          f"{moved.name}; every run is queued for the central store again")
            self._checked = True

    def enqueue(self, run_id: str, path: str, revision: int) -> None:
        with self._db() as con:
            con.execute(
                "INSERT INTO queue (run_id, path, revision, queued_at) VALUES (?, ?, ?, ?)"
                " ON CONFLICT (run_id) DO UPDATE SET path = excluded.path,"
                " revision = max(revision, excluded.revision)",
                (run_id, path, revision, utc_now()),
            )

    def pending(self, limit: int, exclude: set[str] | frozenset[str] = frozenset()) -> list[Entry]:
        """Queued runs, those that never failed first, then the oldest."""
        with self._db() as con:
            rows = con.execute(
                "SELECT run_id, path, revision, queued_at, attempts, last_error FROM queue"
                " ORDER BY attempts > 0, queued_at, run_id"
            ).fetchall()
        return [Entry(*row) for row in rows if row[0] not in exclude][:limit]

    def done(self, pushed: Mapping[str, int]) -> None:
        """The store has these runs at these revisions."""
        now = utc_now()
        with self._db() as con:
            for run_id, revision in pushed.items():
                con.execute(
                    "DELETE FROM queue WHERE run_id = ? AND revision <= ?", (run_id, revision)
                )
                con.execute(
                    "INSERT INTO pushed VALUES (?, ?, ?) ON CONFLICT (run_id) DO UPDATE SET"
                    " revision = max(revision, excluded.revision), pushed_at = excluded.pushed_at",
                    (run_id, revision, now),
                )

    def failed(self, run_id: str, error: str) -> None:
        with self._db() as con:
            con.execute(
                "UPDATE queue SET attempts = attempts + 1, last_error = ?, last_attempt_at = ?"
                " WHERE run_id = ?",
                (error, utc_now(), run_id),
            )

    def drop(self, run_id: str) -> None:
        """Forget a queued run (its files are gone: there is nothing left to push)."""
        with self._db() as con:
            con.execute("DELETE FROM queue WHERE run_id = ?", (run_id,))

    def catch_up(self, revisions: Mapping[str, tuple[str, int]]) -> int:
        """Queue every run of ``revisions`` (run id → (path, revision), from the index)
        the store has not acknowledged at that revision; returns how many were queued."""
        with self._db() as con:
            pushed = dict(con.execute("SELECT run_id, revision FROM pushed"))
            queued = dict(con.execute("SELECT run_id, revision FROM queue"))
            owed = [
                (run_id, path, revision)
                for run_id, (path, revision) in revisions.items()
                if pushed.get(run_id, -1) < revision and queued.get(run_id, -1) < revision
            ]
            now = utc_now()
            con.executemany(
                "INSERT INTO queue (run_id, path, revision, queued_at) VALUES (?, ?, ?, ?)"
                " ON CONFLICT (run_id) DO UPDATE SET path = excluded.path,"
                " revision = max(revision, excluded.revision)",
                [(*row, now) for row in owed],
            )
        return len(owed)

    def requeue_all(self) -> None:
        """Forget what the store acknowledged (a new or restored central store)."""
        with self._db() as con:
            con.execute("DELETE FROM pushed")

    def note_sync(self, *, error: str | None) -> None:
        now = utc_now()
        with self._db() as con:
            values = [("last_attempt_at", now), ("last_error", error)]
            if error is None:
                values.append(("last_success_at", now))
            con.executemany("INSERT OR REPLACE INTO state VALUES (?, ?)", values)

    def backlog(self) -> int:
        if not self.path.exists():
            return 0
        with self._db() as con:
            return con.execute("SELECT COUNT(*) FROM queue").fetchone()[0]

    def status(self) -> OutboxStatus:
        if not self.path.exists():
            return OutboxStatus(0, 0, None, 0, None, None, None, ())
        with self._db() as con:
            backlog, failing, oldest = con.execute(
                "SELECT COUNT(*), COUNT(last_error), MIN(queued_at) FROM queue"
            ).fetchone()
            pushed = con.execute("SELECT COUNT(*) FROM pushed").fetchone()[0]
            state = dict(con.execute("SELECT key, value FROM state"))
            errors = con.execute(
                "SELECT run_id, last_error FROM queue WHERE last_error IS NOT NULL"
                " ORDER BY run_id LIMIT 20"
            ).fetchall()
        return OutboxStatus(
            backlog, failing, oldest, pushed, state.get("last_success_at"),
            state.get("last_attempt_at"), state.get("last_error"), tuple(errors),
        )  # fmt: skip


def spawn_background_sync(config: StationConfig, station_file: Path | None) -> bool:
    """After `rig eol`/`rig run`: start ``python -m rig.records.sync`` detached (its own
    session, no terminal, output in nobody's way; it loads less than `rig` does) at the
    lowest CPU priority, so the next calibration never waits for it, and return at once.
    False if it could not be started — the backlog then waits for the next sync."""
    if not config.records.central:
        return False
    nice = [found, "-n", "19"] if (found := shutil.which("nice")) else []
    args = [*nice, sys.executable, "-m", "rig.records.sync"]
    if station_file is not None:
        args += ["--station", str(Path(station_file).resolve())]
    try:
        subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True,
        )  # fmt: skip
    except OSError as exc:
        log.warning("records sync not started: %s", exc)
        return False
    return True
