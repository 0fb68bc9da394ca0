"""The file-level rules every record follows: names, ids, UTC timestamps, atomic writes.

Run ids and artifact names become path components only after these checks; every file of
a record is written whole (temp file, fsync, rename, fsync of the directory), so a reader
or a crash sees the old content or the new, never a mix.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import tempfile
from datetime import UTC, datetime
from pathlib import Path

from rig.errors import BadInput

RUN_FORMAT = "rig-run/1"
RUN_ID_PATTERN = re.compile(r"[0-9]{8}-[0-9]{6}-[0-9a-f]{6}")  # ASCII: \d takes "１"
ARTIFACT_PATTERN = re.compile(r"[a-z0-9][a-z0-9_.-]{0,63}")
UNIDENTIFIED = "unidentified"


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
        os.fchmod(fd, 0o644)  # records are read by other people (mkstemp makes 0600)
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
