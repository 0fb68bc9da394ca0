"""The file-level rules every record follows: names, ids, UTC timestamps, atomic writes,
free space and the simulated disk of the fault campaign. The bottom room: it imports
nothing of rig but its errors, so the captures, the records and the reports all use it.

Run ids and artifact names become path components only after these checks; every file of
a record is written whole (temp file, fsync, rename, fsync of the directory), so a reader
or a crash sees the old content or the new, never a mix.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from rig.errors import BadInput, RecordsError, quoted

RUN_FORMAT = "rig-run/1"
RUN_ID_PATTERN = re.compile(r"[0-9]{8}-[0-9]{6}-[0-9a-f]{6}")  # ASCII: \d takes "１"
ARTIFACT_PATTERN = re.compile(r"[a-z0-9][a-z0-9_.-]{0,63}")
UNIDENTIFIED = "unidentified"


# the simulated bench's wall-clock step (``[sim.records] clock_step_s``): the records'
# clock as a station whose clock was set wrong (NTP, a dead RTC battery) sees it
_clock_step = timedelta(0)


def wall_now() -> datetime:
    return datetime.now(UTC) + _clock_step


def utc_now() -> str:
    return wall_now().isoformat(timespec="milliseconds").replace("+00:00", "Z")


def new_run_id() -> str:
    return f"{wall_now():%Y%m%d-%H%M%S}-{secrets.token_hex(3)}"


def validate_run_id(text: str) -> str:
    if not isinstance(text, str) or not RUN_ID_PATTERN.fullmatch(text):
        raise BadInput(f"run id {quoted(text)} is not of the form YYYYMMDD-HHMMSS-xxxxxx")
    return text


def fsync_dir(directory: Path) -> None:
    """Make a rename or a new file in ``directory`` survive a power cut."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def records_io(path: Path, what: str = "write") -> Iterator[None]:
    """The records' file operations: an ``OSError`` (a full disk, no inodes, a read-only
    file system) becomes a ``RecordsError`` naming the file, which ends a run as a station
    error (exit 3) rather than a traceback."""
    try:
        yield
    except RecordsError:
        raise
    except OSError as exc:
        raise RecordsError(
            exc.errno or errno.EIO, f"cannot {what} {path}: {exc.strerror or exc}"
        ) from exc


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a whole file so that readers see the old or the new content, never a mix,
    and so that the new content survives a power cut once this returns. A failure is a
    ``RecordsError`` (an ``OSError``) naming the file; the old content stays."""
    payload = data.encode("utf-8") if isinstance(data, str) else data
    with records_io(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        consume(path, len(payload))
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            os.fchmod(fd, 0o644)  # records are read by other people (mkstemp makes 0600)
            with os.fdopen(fd, "wb") as f:
                f.write(payload)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            fsync_dir(path.parent)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise


# ------------------------------------------------------------------ free space

@dataclass(frozen=True)
class FreeSpace:
    free_bytes: int
    free_inodes: int  # a file system without an inode count (some network ones): huge


def free_space(root: Path) -> FreeSpace:
    """What the file system of ``root`` (or of its nearest existing parent) has left for
    an unprivileged writer — less, on a simulated bench whose disk is filling."""
    where = Path(root)
    while not where.exists() and where != where.parent:
        where = where.parent
    st = os.statvfs(where)
    free = FreeSpace(st.f_bavail * st.f_frsize, st.f_favail if st.f_files else 2**62)
    if _disk is not None:
        left = 0 if _disk.report_refused else _disk.free_bytes
        free = FreeSpace(min(free.free_bytes, left), free.free_inodes)
    return free


def check_free_space(root: Path, min_bytes: int, min_inodes: int) -> None:
    """Refuse (``BadInput``, exit 2) a run whose records could not be kept: ``root`` needs
    ``min_bytes`` free and ``min_inodes`` free inodes (``[records] min_free_mb``,
    ``min_free_inodes``)."""
    free = free_space(root)
    short = []
    if free.free_bytes < min_bytes:
        short.append(f"{free.free_bytes / 1e6:.1f} MB free, a run needs {min_bytes / 1e6:g} MB")
    if free.free_inodes < min_inodes:
        short.append(f"{free.free_inodes} inodes free, a run needs {min_inodes}")
    if short:
        raise BadInput(
            f"records_dir {root}: not enough room for the run's records ({'; '.join(short)} — "
            "[records] min_free_mb, min_free_inodes): free some space first; nothing was done"
        )


@dataclass
class SimulatedDisk:
    """The records' file system of a simulated bench that fills up (``[sim.records]``):
    it has ``free_bytes`` left, and none from the moment a step named ``full_at`` starts
    (``"capture"``) or ends (``"capture:end"``), or the run's report is written
    (``"report"``: the report does not fit, the record after it does, and the disk then
    has less room than a run needs). Every write of the records goes through ``consume``,
    so a full disk fails where a real one would, with ENOSPC."""

    free_bytes: int
    full_at: str | None = None
    report_refused: bool = False  # "report": refused, less room left than a run needs


    def before_save(self, record: Mapping[str, Any]) -> None:
        steps = record.get("steps") or []
        if self.full_at is None or not steps:
            return
        name, _, when = self.full_at.partition(":")
        last = steps[-1]
        running = last.get("status") == "running"
        if last.get("name") == name and running == (when != "end"):
            self.free_bytes = 0


_disk: SimulatedDisk | None = None


def simulate_disk(disk: SimulatedDisk | None) -> None:
    """Put the simulated disk under the records (None: the real one only)."""
    global _disk
    _disk = disk


def simulate_clock_step(seconds: float) -> None:
    """Step the records' wall clock by ``seconds`` (negative: back), as a simulated
    station whose clock is wrong."""
    global _clock_step
    _clock_step = timedelta(seconds=seconds)


REPORT_FILES = ("report.html", "certificate.pdf")


def consume(path: Path, nbytes: int) -> None:
    """Account ``nbytes`` about to be written to ``path`` (the simulated disk refuses
    them once it is full, as a real one does)."""
    if _disk is None:
        return
    if _disk.full_at == "report" and path.name in REPORT_FILES:
        _disk.report_refused = True
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    if nbytes > _disk.free_bytes:
        _disk.free_bytes = 0
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    _disk.free_bytes -= nbytes


def before_save(record: Mapping[str, Any]) -> None:
    if _disk is not None:
        _disk.before_save(record)


def check_artifact_name(name: str) -> str:
    if not ARTIFACT_PATTERN.fullmatch(name):
        raise ValueError(f"artifact name {quoted(name)} is not a plain file name")
    return name


# ------------------------------------------------------------------ damaged index files

def sqlite_damaged(path: Path) -> str | None:
    """Why the SQLite file at ``path`` cannot be used (garbage, truncated, malformed), or
    None if it can (or does not exist). A busy or locked one is not damaged."""
    import sqlite3

    if not path.exists():
        return None
    try:
        con = sqlite3.connect(path, timeout=10)
        try:
            rows = con.execute("PRAGMA quick_check(1)").fetchall()
        finally:
            con.close()
    except sqlite3.OperationalError as exc:
        # locked, busy, or not openable now (no descriptors left, no permission): not damage
        if any(word in str(exc) for word in ("locked", "busy", "unable to open")):
            return None
        return str(exc)
    except sqlite3.DatabaseError as exc:
        return str(exc)
    return None if rows == [("ok",)] else "; ".join(str(r[0]) for r in rows)


def set_aside(path: Path, why: str) -> Path:
    """Move a damaged file (and its SQLite -wal/-shm files) out of the way, beside it
    with the time in its name; returns where it went."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    target = path.with_name(f"{path.name}.damaged-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}.damaged-{stamp}-{n}")
    with records_io(path, "move aside"):
        os.replace(path, target)
        for suffix in ("-wal", "-shm", "-journal"):
            side = path.with_name(path.name + suffix)
            if side.exists():
                os.replace(side, target.with_name(target.name + suffix))
        fsync_dir(path.parent)
    return target
