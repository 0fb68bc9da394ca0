"""Run records (DESIGN.md, "Run records"): the station's own files are the source of truth.

- (``rig.files``, below every room: names, run ids, UTC timestamps and atomic writes
  every record file follows; re-exported here);
- ``record``: reading a run.json that may be damaged (``read_run``, ``BadRecord``);
- ``store``: the local store, one directory per run and the SQLite index (``runs.db``)
  that follows the files;
- ``reconcile``: at start, under the station lock, runs left ``running`` by a process that
  died become ``interrupted`` and the index catches up with the files;
- ``stats``: the trends across units (SPC), pure functions of run data;
- ``qualification``: the station's qualifications beside the runs, and what the latest
  allows (the correction an EOL applies, or why it is refused);

and the line's central store (PostgreSQL), store and forward:
- ``outbox``: what the station owes the central store (``outbox.db``), queued at every save;
- ``url``: the store's URL, masked for showing and checked without loading psycopg;
- ``central``: the connection, the schema and its ``migrations/`` (SQL data files), the
  push of runs and the reads of the line;
- ``sync``: pushing the outbox, off every calibration's path (the daemon's thread, the
  detached ``python -m rig.records.sync`` after `rig eol`);
- ``pgcluster``, ``synthetic``: a throwaway PostgreSQL and runs made fast, for the tests
  and the benchmarks (``rig.bench.records`` measures the sync).

The names below are importable from ``rig.records`` itself; the central-store modules
are imported by name (they load psycopg, which a calibration never needs).
"""

from rig.files import (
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
