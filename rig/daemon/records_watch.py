"""The records' disk as `rig serve` sees it. The probe watcher looks at it while the
station is idle: it is ``full`` while it has less room than a run needs (``[records]
min_free_mb``, ``min_free_inodes``) or since a write of the records failed until a look
finds room again. Then starts are refused (503) and the status (``records: "full"``) and
``/metrics`` (``rig_records_full``) say so. What the records still owe — the start's
reconciliation that a full disk cut short, a record kept in the journal, the reports the
disk refused — is done as soon as there is room again (``catch_up``)."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

from rig.errors import RecordsError
from rig.files import free_space
from rig.records import Interrupted, RecordStore, reconcile
from rig.records.reconcile import draw_owed_reports, recover_journal

log = logging.getLogger("rig.daemon")
BY = "rig serve"
RETRY_S = 60.0  # wall: a catch-up the disk refused with room to spare is tried again after


class RecordsWatch:
    def __init__(self, store: RecordStore, min_free_mb: float, min_free_inodes: int) -> None:
        self.store = store
        self.min_bytes, self.min_inodes = int(min_free_mb * 1e6), min_free_inodes
        self.full = False
        self.problem: str | None = None  # why it is full, in words
        self.free_bytes: int | None = None
        self.free_inodes: int | None = None
        self.owed_reports = 0
        self._reconcile_owed = False  # the start's reconciliation did not finish
        self._owes = True  # there may be reports or a journal to catch up on
        self._retry_at = 0.0  # time.monotonic() before which a failed catch-up waits

    @property
    def state(self) -> str:
        return "full" if self.full else "ok"

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "problem": self.problem,
            "free_mb": None if self.free_bytes is None else round(self.free_bytes / 1e6, 3),
            "free_inodes": self.free_inodes,
            "min_free_mb": self.min_bytes / 1e6,
            "min_free_inodes": self.min_inodes,
            "owed_reports": self.owed_reports,
        }

    def reconcile(self) -> tuple[list[Interrupted], list[str]]:
        """The start's reconciliation (``rig.records.reconcile``): the runs it closed and
        its notes; on a disk that cannot take it, none, and it is owed until there is room."""
        try:
            found = reconcile(self.store, by=BY)
        except RecordsError as exc:
            self.failed(f"the records could not be brought up to date at the start ({exc})")
            self._reconcile_owed = True
            return [], []
        self._reconcile_owed = False
        return list(found.interrupted), found.notes()

    def failed(self, problem: str) -> None:
        """A write of the records failed: full until a look finds room again."""
        self._owes = True
        self._set(True, problem)

    def ran(self, record: dict[str, Any]) -> None:
        """A run ended: its save or its report may have failed."""
        error = record.get("error") or {}
        if error.get("type") == "RecordsError":
            self.failed(str(error.get("message")))
        if record.get("report") is None:
            self._owes = True
            with contextlib.suppress(RecordsError):
                self.owed_reports = len(self.store.owed_reports())

    def look(self) -> bool:
        """How much room there is now; True if the state changed."""
        try:
            free = free_space(self.store.root)
        except OSError as exc:
            return self._set(True, f"cannot look at {self.store.root}: {exc.strerror or exc}")
        self.free_bytes, self.free_inodes = free.free_bytes, min(free.free_inodes, 2**31)
        short = []
        if free.free_bytes < self.min_bytes:
            short.append(f"{free.free_bytes / 1e6:.1f} MB free, a run needs "
                         f"{self.min_bytes / 1e6:g} MB")
        if free.free_inodes < self.min_inodes:
            short.append(f"{free.free_inodes} inodes free, a run needs {self.min_inodes}")
        if short:
            return self._set(True, f"{self.store.root}: " + "; ".join(short) +
                             " ([records] min_free_mb, min_free_inodes)")
        return self._set(False, None)  # room: a write that failed is tried again

    def catch_up(self, closed: Callable[[list[Interrupted]], None]) -> list[str]:
        """With room: the reconciliation owed (its interrupted runs handed to ``closed``),
        the journal, the reports owed; the lines for the log. Call it while no run is
        active (the reconciliation closes every run left running)."""
        if self.full or not (self._owes or self._reconcile_owed) or \
                time.monotonic() < self._retry_at:
            return []
        notes: list[str] = []
        try:
            if self._reconcile_owed:
                found, notes = self.reconcile()
                closed(found)
            else:
                notes = recover_journal(self.store, BY) + draw_owed_reports(self.store, BY)
            self.owed_reports = len(self.store.owed_reports())
        except RecordsError as exc:
            self.failed(str(exc))
            return notes
        self._owes = self.owed_reports > 0 or self._reconcile_owed
        if self._owes:  # refused again although there seemed to be room: not every look
            self._retry_at = time.monotonic() + RETRY_S
        return notes

    def _set(self, full: bool, problem: str | None) -> bool:
        changed = full != self.full
        if changed and not full:
            self._retry_at = 0.0  # room again: what is owed is tried at once
        self.full, self.problem = full, problem
        if changed:
            if full:
                log.warning("records: the disk is full: %s; starts are refused", problem)
            else:
                log.info("records: the disk has room again")
        return changed

