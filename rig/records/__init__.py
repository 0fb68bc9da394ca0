"""Run records (DESIGN.md, "Run records"): the station's own files are the source of truth.

- ``files``: names, run ids, UTC timestamps and atomic writes every record file follows;
- ``record``: reading a run.json that may be damaged (``read_run``, ``BadRecord``);
- ``store``: the local store, one directory per run and the SQLite index (``runs.db``)
  that follows the files;
- ``reconcile``: at start, under the station lock, runs left ``running`` by a process that
  died become ``interrupted`` and the index catches up with the files.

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
from rig.records.reconcile import Interrupted, Reconciliation, check_probe, reconcile
from rig.records.record import RUN_STATUSES, BadRecord, read_run
from rig.records.store import IndexSync, RecordStore, RunFiles, RunSummary

__all__ = [
    "ARTIFACT_PATTERN",
    "RUN_FORMAT",
    "RUN_ID_PATTERN",
    "RUN_STATUSES",
    "UNIDENTIFIED",
    "BadRecord",
    "IndexSync",
    "Interrupted",
    "Reconciliation",
    "RecordStore",
    "RunFiles",
    "RunSummary",
    "check_artifact_name",
    "check_probe",
    "fsync_dir",
    "new_run_id",
    "read_run",
    "reconcile",
    "utc_now",
    "validate_run_id",
    "write_atomic",
]
