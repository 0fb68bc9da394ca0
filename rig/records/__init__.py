"""Run records (DESIGN.md, "Run records"): the station's own files are the source of truth.

- ``files``: names, run ids, UTC timestamps and atomic writes every record file follows;
- ``store``: the local store, one directory per run and the SQLite index (``runs.db``).

Every public name is importable from ``rig.records`` itself.
"""

from rig.records.files import (
    ARTIFACT_PATTERN,
    RUN_FORMAT,
    RUN_ID_PATTERN,
    UNIDENTIFIED,
    check_artifact_name,
    fsync_dir,
    new_run_id,
    utc_now,
    validate_run_id,
    write_atomic,
)
from rig.records.store import RecordStore, RunFiles, RunSummary

__all__ = [
    "ARTIFACT_PATTERN",
    "RUN_FORMAT",
    "RUN_ID_PATTERN",
    "UNIDENTIFIED",
    "RecordStore",
    "RunFiles",
    "RunSummary",
    "check_artifact_name",
    "fsync_dir",
    "new_run_id",
    "utc_now",
    "validate_run_id",
    "write_atomic",
]
