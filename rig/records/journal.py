"""The journal: where a run's outcome survives a records disk that took nothing more.

``<records>/journal`` is a file of ``JOURNAL_BYTES`` written in full (zeros) before a run
starts, so the blocks are the file's own: keeping a record in it later overwrites them in
place and needs no free space (on a file system that overwrites in place — ext4, XFS,
tmpfs; not a copy-on-write one such as btrfs or ZFS). When the last save of a run fails
(ENOSPC, no inodes) the runner keeps the closed record here; the next start under the
station lock (``rig.records.reconcile``) turns it into the run's ``run.json`` and empties
the journal. One slot: the journal holds the last run that could not be saved (a run
that finds it full and cannot turn it into its record refuses to start: the disk is full).

Layout: ``MAGIC``, the length of the JSON (8 bytes, big-endian), its SHA-256, the JSON;
anything else (all zeros: empty) holds no record.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
from pathlib import Path
from typing import Any

from rig.files import fsync_dir, records_io

JOURNAL_NAME = "journal"
JOURNAL_BYTES = 256 * 1024  # a run.json is ~25 kB; a larger one is kept without step data
MAGIC = b"rig-journal/1\n"
_HEADER = len(MAGIC) + 8 + 32


class Journal:
    def __init__(self, root: Path) -> None:
        self.path = Path(root) / JOURNAL_NAME

    def prepare(self) -> None:
        """Make the journal its full size on disk (a failure: ``RecordsError``)."""
        with records_io(self.path, "prepare the journal"):
            if self.path.exists() and self.path.stat().st_size >= JOURNAL_BYTES:
                return
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o644)
            try:
                size = os.fstat(fd).st_size
                while size < JOURNAL_BYTES:  # real blocks, not a hole; a full disk takes part
                    written = os.pwrite(fd, bytes(JOURNAL_BYTES - size), size)
                    if written <= 0:
                        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                    size += written
                os.fsync(fd)
            finally:
                os.close(fd)
            fsync_dir(self.path.parent)

    def keep(self, record: dict[str, Any]) -> bool:
        """Keep ``record`` (a step's data is dropped if the whole does not fit: the steps'
        statuses, the summary and the error always do). False if there is no journal."""
        doc = dict(record)
        payload = _encode(doc)
        if len(payload) > JOURNAL_BYTES - _HEADER:
            doc["steps"] = [
                {k: v for k, v in step.items() if k not in ("data", "measurements")}
                for step in doc.get("steps") or []
            ]
            doc["journal_trimmed"] = True
            payload = _encode(doc)
        if len(payload) > JOURNAL_BYTES - _HEADER:
            return False
        try:
            fd = os.open(self.path, os.O_WRONLY)
        except OSError:
            return False
        try:
            if os.fstat(fd).st_size < JOURNAL_BYTES:
                return False  # never grow it: that would need the space there is not
            frame = MAGIC + len(payload).to_bytes(8, "big") + hashlib.sha256(payload).digest()
            os.pwrite(fd, frame + payload, 0)
            os.fsync(fd)
            return True
        except OSError:
            return False
        finally:
            os.close(fd)

    def read(self) -> dict[str, Any] | None:
        """The record kept, or None (empty, missing, or not a whole frame)."""
        try:
            with self.path.open("rb") as f:
                head = f.read(_HEADER)
                if len(head) < _HEADER or not head.startswith(MAGIC):
                    return None
                n = int.from_bytes(head[len(MAGIC):len(MAGIC) + 8], "big")
                if n > JOURNAL_BYTES:
                    return None
                payload = f.read(n)
        except OSError:
            return None
        if hashlib.sha256(payload).digest() != head[-32:]:
            return None
        try:
            doc = json.loads(payload)
        except ValueError:
            return None
        return doc if isinstance(doc, dict) else None

    def clear(self) -> None:
        """Empty it (in place: the blocks stay the journal's)."""
        with records_io(self.path, "clear the journal"):
            fd = os.open(self.path, os.O_WRONLY)
            try:
                os.pwrite(fd, bytes(_HEADER), 0)
                os.fsync(fd)
            finally:
                os.close(fd)


def _encode(doc: dict[str, Any]) -> bytes:
    return json.dumps(doc, separators=(",", ":"), default=str).encode("utf-8")
