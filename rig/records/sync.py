"""Store and forward: push the outbox to the central store, never in a calibration's way.

Who syncs: `rig serve` in a background thread (``BackgroundSync``: woken when a step or a
run ends, every ``sync_interval_s`` otherwise, backing off while the store is down);
`rig eol` and `rig run` start a detached ``python -m rig.records.sync`` (``background``)
once their run is recorded and exit without waiting for it
(``outbox.spawn_background_sync``);
`rig records sync` by hand. One sync at a time per records directory (a lock file), each
bounded by ``sync_budget_s``; every network wait is bounded by libpq's connect timeout and
the server's statement timeout, and a down, slow or refusing store leaves the backlog
where it was (nothing is lost: an entry leaves the outbox only once the store committed
that revision of the run).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psycopg

from calib.model import CoefficientsFormatError, ProbeCoefficients
from rig.config import StationConfig
from rig.errors import RigError
from rig.records import central
from rig.records.central import CentralUnavailable, SchemaMismatch, Settings
from rig.records.outbox import Entry, Outbox
from rig.records.qualification import station_state
from rig.records.record import BadRecord, read_run
from rig.records.store import RecordStore
from rig.runner import software_versions

log = logging.getLogger("rig.records.sync")

MAX_COEFFICIENTS_BYTES = 1024 * 1024
_LINEAGE_DEPTH = 20
_RETRIES = 3  # a batch that met a deadlock or a serialization failure is tried again


@dataclass
class SyncResult:
    inserted: int = 0
    updated: int = 0
    unchanged: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)  # (run id, why)
    dropped: int = 0  # queued runs whose files are gone
    backlog: int = 0  # still queued at the end
    error: str | None = None  # why the sync stopped early (the store down, a newer schema)
    error_exit_code: int = 0  # the exit code that error maps to (rig.errors)
    seconds: float = 0.0

    @property
    def pushed(self) -> int:
        return self.inserted + self.updated + self.unchanged

    def to_dict(self) -> dict[str, Any]:
        return {
            "pushed": self.pushed, "inserted": self.inserted, "updated": self.updated,
            "unchanged": self.unchanged, "failed": [list(f) for f in self.failed],
            "dropped": self.dropped, "backlog": self.backlog, "error": self.error,
            "seconds": round(self.seconds, 3),
        }  # fmt: skip


@contextlib.contextmanager
def sync_lock(root: Path, wait: bool) -> Iterator[bool]:
    """One sync at a time per records directory; yields whether this one has the lock."""
    root.mkdir(parents=True, exist_ok=True)
    fd = os.open(root / "sync.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


def sync(
    config: StationConfig,
    *,
    budget_s: float | None = None,
    wait: bool = True,
    on_batch: Callable[[SyncResult], None] | None = None,
    stop: threading.Event | None = None,
) -> SyncResult:
    """Push the outbox until it is empty, the budget is spent or ``stop`` is set. Never
    raises for the store being down, slow or refusing: that is ``result.error``."""
    config_settings = Settings.of(config)
    root = Path(config.records_dir)
    store, outbox = RecordStore(root), Outbox(root)
    result = SyncResult()
    started = time.monotonic()
    deadline = started + (config.records.sync_budget_s if budget_s is None else budget_s)
    with sync_lock(root, wait) as held:
        if not held:
            result.error = "another sync of these records is in progress"
            result.error_exit_code = CentralUnavailable.exit_code
            result.backlog = outbox.backlog()
            return result
        try:
            with central.connect(config_settings) as conn:
                central.check_schema(conn, config_settings.shown, writing=True)
                station = central.station_payload(
                    config.name, software_versions(), _qualification(config)
                )
                _drain(conn, store, outbox, station, config, result, deadline, on_batch, stop)
        except (CentralUnavailable, SchemaMismatch) as exc:
            result.error, result.error_exit_code = str(exc), exc.exit_code
        except psycopg.Error as exc:  # the connection broke mid-sync (server gone, timeout)
            failure = central.unavailable(config_settings, exc, "sync stopped")
            result.error, result.error_exit_code = str(failure), failure.exit_code
        outbox.note_sync(error=result.error)
    result.backlog = outbox.backlog()
    result.seconds = time.monotonic() - started
    return result


def _qualification(config: StationConfig) -> dict[str, Any] | None:
    """The station's qualification in force for its row in the central store (null when
    it has none; a records directory that cannot be read says nothing)."""
    try:
        state = station_state(config)
    except OSError:
        return None
    return None if state.latest is None else state.to_dict()


def _drain(
    conn: psycopg.Connection[Any],
    store: RecordStore,
    outbox: Outbox,
    station: dict[str, Any],
    config: StationConfig,
    result: SyncResult,
    deadline: float,
    on_batch: Callable[[SyncResult], None] | None,
    stop: threading.Event | None,
) -> None:
    tried: set[str] = set()
    while time.monotonic() < deadline and not (stop and stop.is_set()):
        entries = outbox.pending(config.records.batch_runs, exclude=tried)
        if not entries:
            return
        tried.update(e.run_id for e in entries)
        payloads = []
        for entry in entries:
            try:
                payloads.append(_payload(store, entry, station))
            except FileNotFoundError:
                outbox.drop(entry.run_id)
                result.dropped += 1
            except BadRecord as exc:
                outbox.failed(entry.run_id, str(exc))
                result.failed.append((entry.run_id, str(exc)))
        if payloads:
            _push(conn, payloads, outbox, result)
        if on_batch is not None:
            on_batch(result)


def _push(
    conn: psycopg.Connection[Any],
    payloads: list[dict[str, Any]],
    outbox: Outbox,
    result: SyncResult,
) -> None:
    """A batch in one transaction; a run the store refuses is found by pushing the batch
    one run at a time, so the others still go. A broken connection ends the sync."""
    for attempt in range(_RETRIES):
        try:
            _record(central.push(conn, payloads), outbox, result)
            return
        except (psycopg.errors.DeadlockDetected, psycopg.errors.SerializationFailure):
            if attempt == _RETRIES - 1:
                break
        except psycopg.errors.OperationalError:
            raise
        except psycopg.Error:
            break
    for payload in payloads:
        try:
            _record(central.push(conn, [payload]), outbox, result)
        except psycopg.errors.OperationalError:
            raise
        except psycopg.Error as exc:  # this run is refused; it stays queued, said why
            why = central.db_message(exc)
            run_id = payload["run"]["run_id"]
            outbox.failed(run_id, why)
            result.failed.append((run_id, why))


def _record(pushed: list[central.Pushed], outbox: Outbox, result: SyncResult) -> None:
    outbox.done({p.run_id: p.revision for p in pushed})
    for p in pushed:
        setattr(result, p.outcome, getattr(result, p.outcome) + 1)


def _payload(store: RecordStore, entry: Entry, station: dict[str, Any]) -> dict[str, Any]:
    run_dir = store.root / entry.path
    if not (run_dir / "run.json").exists():
        raise FileNotFoundError(run_dir)
    record = read_run(run_dir / "run.json", run_dir=run_dir)
    return central.run_payload(record, entry.path, station, _coefficients(store, record, run_dir))


def _coefficients(store: RecordStore, record: dict[str, Any], run_dir: Path) -> Any:
    """The run's coefficients document: its own, or for a run that wrote coefficients
    fitted earlier (``rig run write``), those of the run it came from. None if there are
    none or they are not a valid rig-coefficients document."""
    written = (record.get("summary") or {}).get("coefficients_written") is True
    for _ in range(_LINEAGE_DEPTH):
        path = run_dir / "coefficients.json"
        if path.exists():
            try:
                if path.stat().st_size > MAX_COEFFICIENTS_BYTES:
                    return None
                doc = json.loads(path.read_text(encoding="utf-8"))
                ProbeCoefficients.from_dict(doc)
                return doc
            except (OSError, ValueError, RecursionError, CoefficientsFormatError):
                return None
        parent = record.get("parent_run")
        if not written or parent is None:
            return None
        try:
            run_dir = store.find(parent)
            record = read_run(run_dir / "run.json", run_dir=run_dir)
        except RigError:
            return None
    return None


# ------------------------------------------------------------------ who syncs when


class BackgroundSync:
    """`rig serve`'s sync thread: drains the outbox when woken (a step or a run ended)
    and every ``sync_interval_s``; after a failed sync it waits longer each time (up to
    ten intervals) so a store that is down costs nothing."""

    def __init__(self, config: StationConfig) -> None:
        self.config = config
        self.outbox = Outbox(Path(config.records_dir))
        self.last: SyncResult | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._loop, name="rig serve: records sync", daemon=True
        )

    def start(self) -> BackgroundSync:
        self._thread.start()
        return self

    def wake(self) -> None:
        self._wake.set()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop after the batch in progress (bounded: a stuck network call is abandoned
        with the thread, which is a daemon; the store rolls the transaction back)."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout_s)

    def _loop(self) -> None:
        interval = self.config.records.sync_interval_s
        wait_s = 0.0  # a first look at once: the backlog of the last life
        while not self._stop.is_set():
            self._wake.wait(wait_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                if self.outbox.backlog() == 0:
                    wait_s = interval
                    continue
                self.last = sync(self.config, wait=False, stop=self._stop)
            except Exception:  # the thread must outlive anything one sync can do
                log.exception("records sync")
                self.last = SyncResult(error="internal error (see the log)")
            failed = self.last.error is not None
            if failed:
                log.warning("records sync: %s (%d runs wait)", self.last.error, self.last.backlog)
            wait_s = min(max(wait_s, interval / 2) * 2, 10 * interval) if failed else interval


def background(argv: list[str]) -> int:
    """``python -m rig.records.sync [--station FILE]``: the sync `rig eol` and `rig run`
    leave behind them. Quiet (what happened is in the outbox: `rig records status`), never
    waits for another sync, and ends by itself: a watchdog past the budget and every
    timeout ends even a sync stuck on the network."""
    from rig import config as station_config

    station = Path(argv[1]) if len(argv) == 2 and argv[0] == "--station" else None
    try:
        config = station_config.load(station)
    except RigError as exc:
        log.warning("records sync: %s", exc)
        return exc.exit_code
    r = config.records
    signal.alarm(max(1, round(r.sync_budget_s + r.connect_timeout_s + 2 * r.statement_timeout_s)))
    store = RecordStore.of(config)
    store.catch_up()
    result = sync(config, wait=False)
    return result.error_exit_code if result.error else 0


if __name__ == "__main__":
    sys.exit(background(sys.argv[1:]))
