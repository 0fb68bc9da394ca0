"""The line's central store: PostgreSQL (psycopg 3), fed by every station's sync.

What lives here: the connection (a libpq URL or ``key=value`` string, its credentials
never shown: ``mask_url``; libpq's own options, TLS included, pass through untouched), the
schema and its versioned migrations (SQL files in ``migrations/``, one per version, applied
by `rig records migrate`; a station never writes to a schema newer than it knows), the
push of runs (one call of the schema's ``rig_push_run`` per run, pipelined, a batch per
transaction), and the reads of `rig runs list/show --central` and `rig probes show`.

Nothing here is on a calibration's path: the sync (``rig.records.sync``) calls it from a
background thread or process, and every network wait is bounded (``connect_timeout``,
``statement_timeout``).
"""

from __future__ import annotations

import json
import math
import re
import socket
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from importlib import resources
from typing import Any

import psycopg
from psycopg import conninfo as libpq_conninfo
from psycopg.rows import dict_row
from psycopg.types.json import Jsonb

from rig import __version__
from rig.config import DATABASE_URL_ENV, StationConfig
from rig.errors import BadInput, ConfigError, RigError
from rig.records.record import BadRecord
from rig.records.url import check_url_shape, mask_url

SCHEMA_TABLE = "rig_schema"
_MIGRATION_FILE = re.compile(r"(\d{4})_([a-z0-9_]+)\.sql")
_MIGRATE_LOCK = 0x72696753  # pg_advisory_xact_lock key: one migrator at a time ("rigS")


class CentralUnavailable(RigError):
    """The central store cannot be reached or refused the work; the backlog waits."""

    exit_code = 3


class SchemaMismatch(BadInput):
    """The central store's schema is not the one this rig writes."""


# ------------------------------------------------------------------ the connection


def check_url(value: str, path: str, where: str) -> None:
    """Refuse a central-store URL libpq cannot parse (naming the key, never the password)."""
    check_url_shape(value, path, where)
    try:
        libpq_conninfo.conninfo_to_dict(value)
    except psycopg.Error as exc:
        raise ConfigError(
            where, path, f"not a valid PostgreSQL URL: {_libpq_message(exc)}"
        ) from None


def _libpq_message(exc: BaseException) -> str:
    return mask_url(" ".join(str(exc).split()) or type(exc).__name__)


@dataclass(frozen=True)
class Settings:
    """How to reach the central store (from ``[records]``)."""

    url: str
    connect_timeout_s: int = 5
    statement_timeout_s: float = 15.0
    application_name: str = "rig"

    def conninfo(self) -> str:
        """The URL with the station's defaults for what it leaves out (a timeout set in
        the URL itself wins); TLS and every other libpq option pass through."""
        params = libpq_conninfo.conninfo_to_dict(self.url)
        params.setdefault("connect_timeout", str(self.connect_timeout_s))
        params.setdefault("application_name", self.application_name)
        # a dead peer is noticed within ~30 s even mid-statement, not after TCP's 2 h
        for key, value in (
            ("keepalives_idle", "10"), ("keepalives_interval", "5"), ("keepalives_count", "3"),
            ("tcp_user_timeout", "30000"),
        ):  # fmt: skip
            params.setdefault(key, value)
        ms = max(1, round(self.statement_timeout_s * 1000))
        # synchronous_commit: a commit the store acknowledged survives its crash, whatever
        # the server's default, for the outbox forgets a run once it is acknowledged
        ours = (
            f"-c statement_timeout={ms} -c idle_in_transaction_session_timeout={4 * ms}"
            " -c synchronous_commit=on"
        )
        params["options"] = f"{params['options']} {ours}" if params.get("options") else ours
        return libpq_conninfo.make_conninfo(**params)

    @property
    def shown(self) -> str:
        return mask_url(self.url)

    @classmethod
    def of(cls, config: StationConfig) -> Settings:
        """The station's central store (``BadInput`` if it has none)."""
        r = config.records
        if not r.central:
            raise BadInput(
                f"station {config.name!r} has no central store: set [records] central in its "
                f"station.toml, or {DATABASE_URL_ENV}"
            )
        check_url(r.central, "records.central", r.central_from or config.source)
        return cls(r.central, r.connect_timeout_s, r.statement_timeout_s, f"rig {config.name}"[:63])


@contextmanager
def connect(settings: Settings) -> Iterator[psycopg.Connection[Any]]:
    """A connection to the central store, closed on exit. ``CentralUnavailable`` (with a
    message that never holds the password) when it cannot be had."""
    try:
        conn = psycopg.connect(settings.conninfo(), autocommit=False, prepare_threshold=None)
    except psycopg.Error as exc:
        raise CentralUnavailable(
            f"central store {settings.shown}: cannot connect ({_libpq_message(exc)})"
        ) from None
    try:
        yield conn
    finally:
        conn.close()


def unavailable(settings: Settings, exc: BaseException, doing: str) -> CentralUnavailable:
    return CentralUnavailable(f"central store {settings.shown}: {doing}: {db_message(exc)}")


def db_message(exc: BaseException) -> str:
    """What the server or libpq said, in one line, credentials masked."""
    diag = getattr(exc, "diag", None)
    primary = getattr(diag, "message_primary", None)
    return mask_url(primary) if primary else _libpq_message(exc)


# ------------------------------------------------------------------ the schema


@dataclass(frozen=True)
class Migration:
    version: int
    name: str
    sql: str


def migrations() -> list[Migration]:
    """The schema's migrations, in order (the SQL files beside this module)."""
    found = []
    for entry in resources.files("rig.records").joinpath("migrations").iterdir():
        m = _MIGRATION_FILE.fullmatch(entry.name)
        if m:
            found.append(Migration(int(m[1]), m[2], entry.read_text(encoding="utf-8")))
    found.sort(key=lambda m: m.version)
    if [m.version for m in found] != list(range(1, len(found) + 1)):
        raise RuntimeError(f"migrations are not numbered 1, 2, …: {[m.version for m in found]}")
    return found


SCHEMA_VERSION = len(migrations())


def schema_version(conn: psycopg.Connection[Any]) -> int:
    """The central store's schema version (0: never migrated)."""
    with conn.cursor() as cur:
        cur.execute("SELECT to_regclass(%s) IS NOT NULL", (SCHEMA_TABLE,))
        row = cur.fetchone()
        if not row or not row[0]:
            conn.rollback()
            return 0
        cur.execute(f"SELECT coalesce(max(version), 0) FROM {SCHEMA_TABLE}")
        row = cur.fetchone()
    conn.rollback()
    return int(row[0]) if row else 0


def check_schema(conn: psycopg.Connection[Any], shown: str, *, writing: bool) -> int:
    """The schema version, refused for writing unless it is exactly this rig's (older:
    `rig records migrate` first; newer: this rig must be upgraded, never write to it)."""
    version = schema_version(conn)
    if version > SCHEMA_VERSION:
        raise SchemaMismatch(
            f"central store {shown} has schema version {version}, newer than the {SCHEMA_VERSION} "
            f"this rig ({__version__}) knows: upgrade rig on this station; nothing was written"
        )
    if writing and version < SCHEMA_VERSION:
        raise SchemaMismatch(
            f"central store {shown} has schema version {version}, this rig writes version "
            f"{SCHEMA_VERSION}: run `rig records migrate` first; nothing was written"
        )
    if version == 0:
        raise SchemaMismatch(f"central store {shown} has no rig schema: run `rig records migrate`")
    return version


@dataclass(frozen=True)
class MigrateResult:
    before: int
    after: int
    applied: tuple[str, ...]


def migrate(conn: psycopg.Connection[Any], shown: str, applied_by: str) -> MigrateResult:
    """Apply the migrations the store lacks, each in its own transaction with its version
    row, one migrator at a time (an advisory lock). A newer schema is refused untouched."""
    with conn.transaction():
        conn.execute(f"SELECT pg_advisory_xact_lock({_MIGRATE_LOCK})")
        conn.execute(
            f"CREATE TABLE IF NOT EXISTS {SCHEMA_TABLE} (version integer PRIMARY KEY,"
            " name text NOT NULL, applied_at timestamptz NOT NULL DEFAULT now(),"
            " applied_by text, rig_version text)"
        )
    before = schema_version(conn)
    if before > SCHEMA_VERSION:
        check_schema(conn, shown, writing=False)
    applied = []
    for m in migrations():
        with conn.transaction():
            conn.execute(f"SELECT pg_advisory_xact_lock({_MIGRATE_LOCK})")
            cur = conn.execute(f"SELECT 1 FROM {SCHEMA_TABLE} WHERE version = %s", (m.version,))
            if cur.fetchone():
                continue  # another migrator was first
            conn.execute(m.sql.encode())  # type: ignore[call-overload]
            conn.execute(
                f"INSERT INTO {SCHEMA_TABLE} (version, name, applied_by, rig_version)"
                " VALUES (%s, %s, %s, %s)",
                (m.version, m.name, applied_by, __version__),
            )
            applied.append(f"{m.version:04d}_{m.name}")
    return MigrateResult(before, schema_version(conn), tuple(applied))


# ------------------------------------------------------------------ pushing runs


def station_payload(
    name: str, versions: Mapping[str, str], qualification: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The pushing station as the ``stations`` table holds it (as it is now):
    ``qualification`` is its state (rig.records.qualification, ``to_dict``), null while it
    has never been qualified."""
    return {
        "name": name,
        "host": socket.gethostname(),
        "rig_version": __version__,
        "software": dict(versions),
        "qualification": dict(qualification) if qualification else None,
    }


def run_payload(
    record: Mapping[str, Any],
    path: str,
    station: Mapping[str, Any],
    coefficients: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """One run as ``rig_push_run`` takes it: the record (already checked by
    ``read_run``) flattened into the rows of runs, steps, measurements, coefficients."""
    run_id = record["run_id"]
    for name in ("started_at", "ended_at"):
        if record.get(name) is not None and _time(record[name]) is None:
            raise BadRecord(f"run {run_id}: {name} {record[name]!r} is not an ISO 8601 time")
    summary = record.get("summary") or {}
    probe = record.get("probe") or {}
    error = record.get("error") or {}
    serial = probe.get("serial")
    run = {
        "run_id": run_id,
        "revision": _int(record.get("revision")) or 0,
        "station": station["name"],
        "path": path,
        "host": _text(record.get("host")),
        "serial": serial,
        "procedure": record["procedure"],
        "status": record["status"],
        "parent_run": record.get("parent_run"),
        "operator": _text(record.get("operator")),
        "started_at": record["started_at"],
        "ended_at": record.get("ended_at"),
        "cycle_time_s": _float(summary.get("cycle_time_s")),
        "max_inc_err_deg": _float(summary.get("max_inc_err_deg")),
        "max_tf_err_deg": _float(summary.get("max_tf_err_deg")),
        "max_az_err_deg": _float(summary.get("max_az_err_deg")),
        "coefficients_written": summary.get("coefficients_written") is True,
        "coefficients_crc": summary.get("coefficients_crc"),
        "error_type": _text(error.get("type")),
        "error_message": _text(error.get("message")),
        "versions": record.get("versions") if isinstance(record.get("versions"), dict) else None,
    }
    steps, measurements = [], []
    for i, step in enumerate(record["steps"]):
        step_error = step.get("error") if isinstance(step.get("error"), dict) else {}
        steps.append({
            "run_id": run_id, "position": i, "name": step["name"], "status": step["status"],
            "started_at": _time(step.get("started_at")), "ended_at": _time(step.get("ended_at")),
            "duration_s": _float(step.get("duration_s")),
            "error_type": _text(step_error.get("type")),
            "error_message": _text(step_error.get("message")),
        })  # fmt: skip
        for j, m in enumerate(step.get("measurements") or []):
            value = m.get("value")
            number = _float(value) if not isinstance(value, bool) else None
            measurements.append({
                "run_id": run_id, "step_position": i, "position": j, "step": step["name"],
                "name": m["name"], "value": number,
                "value_text": None if number is not None or value is None else _scalar(value),
                "unit": m.get("unit"), "low": _float(m.get("low")), "high": _float(m.get("high")),
                "outcome": m["outcome"],
            })  # fmt: skip
    payload: dict[str, Any] = {
        "station": dict(station),
        "probe": None,
        "run": run,
        "steps": steps,
        "measurements": measurements,
        "coefficients": None,
        "record": record,
    }
    if serial is not None:
        payload["probe"] = {
            "serial": serial,
            "firmware": _text(probe.get("firmware")),
            "device_name": _text(probe.get("device_name")),
            "first_seen_at": record["started_at"],
            "last_seen_at": record["started_at"],
            "last_station": station["name"],
        }
    if coefficients is not None:
        payload["coefficients"] = _coefficient_row(
            run_id, serial, coefficients, run["coefficients_written"], run["coefficients_crc"]
        )
    return payload


def _coefficient_row(
    run_id: str, serial: str | None, doc: Mapping[str, Any], written: bool, crc: int | None
) -> dict[str, Any]:
    """``doc`` is a coefficients document ``calib.model.ProbeCoefficients`` accepted."""
    acc, mag = doc["accelerometer"], doc["magnetometer"]
    ref = doc.get("reference") or {}
    return {
        "run_id": run_id,
        "serial": serial,
        "method": doc.get("method"),
        "acc_matrix": [float(v) for row in acc["matrix"] for v in row],
        "acc_bias": [float(v) for v in acc["bias"]],
        "mag_matrix": [float(v) for row in mag["matrix"] for v in row],
        "mag_bias": [float(v) for v in mag["bias"]],
        "dip_deg": _float(ref.get("dip_deg")),
        "total_field_ut": _float(ref.get("total_field_ut")),
        "written": written,
        "eeprom_crc": crc if written else None,
        "document": doc,
    }


@dataclass(frozen=True)
class Pushed:
    run_id: str
    revision: int
    outcome: str  # inserted, updated or unchanged


def push(conn: psycopg.Connection[Any], payloads: Sequence[Mapping[str, Any]]) -> list[Pushed]:
    """Push runs in one transaction, pipelined (one round trip for the batch, not one per
    statement). All or nothing: on an error nothing of the batch is kept."""
    # probes in a fixed order, so that two stations' batches lock them in the same order
    ordered = sorted(payloads, key=lambda p: (p["run"]["serial"] or "", p["run"]["run_id"]))
    with conn.transaction(), conn.cursor() as cur:
        cur.executemany(
            "SELECT rig_push_run(%s)", [(Jsonb(p, dumps=_dumps),) for p in ordered], returning=True
        )
        outcomes = []
        for p in ordered:
            row = cur.fetchone()
            outcomes.append(
                Pushed(p["run"]["run_id"], p["run"]["revision"], row[0] if row else "?")
            )
            cur.nextset()
    return outcomes


def _dumps(value: Any) -> str:
    """JSON PostgreSQL's jsonb accepts. Most runs are already (one pass, in C); a run with
    a NaN, a NUL or a lone surrogate somewhere is cleaned first."""
    try:
        text = json.dumps(value, allow_nan=False, ensure_ascii=False, separators=(",", ":"))
        text.encode("utf-8")  # a lone surrogate cannot be sent
    except (ValueError, UnicodeEncodeError):
        text = ""
    if not text or "\\u0000" in text:
        text = json.dumps(_clean(value), allow_nan=False, ensure_ascii=False,
                          separators=(",", ":"))  # fmt: skip
    return text


def _clean(value: Any) -> Any:
    """JSON PostgreSQL accepts: no NUL or lone surrogates in text (jsonb refuses them), no
    NaN or infinity (JSON has none: null)."""
    if isinstance(value, str):
        value = value.replace("\x00", "\ufffd")
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            value = value.encode("utf-8", "replace").decode("utf-8")
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {_clean(str(k)): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def _float(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        f = float(value)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def _int(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _text(value: Any) -> str | None:
    return value if isinstance(value, str) else None


def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _time(value: Any) -> str | None:
    """A step's timestamp as PostgreSQL will take it, else None (it stays in ``record``)."""
    if not isinstance(value, str):
        return None
    try:
        datetime.fromisoformat(value)
    except ValueError:
        return None
    return value


# ------------------------------------------------------------------ reading the line

_RUN_COLUMNS = (
    "run_id, serial, procedure, status, record->>'started_at' AS started_at,"
    " record->>'ended_at' AS ended_at, station, parent_run, path, max_inc_err_deg,"
    " max_tf_err_deg, max_az_err_deg, cycle_time_s, coefficients_crc, coefficients_written,"
    " record->'summary' AS summary"
)


def list_runs(
    conn: psycopg.Connection[Any],
    *,
    serial: str | None = None,
    status: str | None = None,
    station: str | None = None,
    limit: int = 100,
) -> list[dict[str, Any]]:
    """Runs of the whole line, newest first, as rows (dicts)."""
    where, args = [], []
    for column, value in (("serial", serial), ("status", status), ("station", station)):
        if value is not None:
            where.append(f"{column} = %s")
            args.append(value)
    query = f"SELECT {_RUN_COLUMNS} FROM runs"
    if where:
        query += " WHERE " + " AND ".join(where)
    query += " ORDER BY started_at DESC, run_id DESC LIMIT %s"
    with conn.cursor(row_factory=dict_row) as cur:
        cur.execute(query, [*args, limit])
        rows = cur.fetchall()
    conn.rollback()
    return rows


def load_run(
    conn: psycopg.Connection[Any], run_id: str
) -> tuple[dict[str, Any], str, str | None] | None:
    """A run's record as its station filed it, the station's name and the directory."""
    with conn.cursor() as cur:
        cur.execute("SELECT record, station, path FROM runs WHERE run_id = %s", (run_id,))
        row = cur.fetchone()
    conn.rollback()
    return None if row is None else (row[0], row[1], row[2])


def probe_history(conn: psycopg.Connection[Any], serial: str) -> dict[str, Any] | None:
    """A probe across the line: its row, and every run of it with the coefficients each
    wrote (oldest first)."""
    with conn.cursor(row_factory=dict_row) as cur:
        cur.execute("SELECT * FROM probes WHERE serial = %s", (serial,))
        probe = cur.fetchone()
        if probe is None:
            conn.rollback()
            return None
        cur.execute(
            "SELECT r.run_id, r.station, r.procedure, r.status, r.record->>'started_at'"
            " AS started_at, r.operator, r.max_inc_err_deg, r.max_tf_err_deg, r.max_az_err_deg,"
            " r.cycle_time_s, r.coefficients_written, r.coefficients_crc, r.parent_run,"
            " c.method, c.written AS coefficients_in_run"
            " FROM runs r LEFT JOIN coefficients c USING (run_id)"
            " WHERE r.serial = %s ORDER BY r.started_at, r.run_id",
            (serial,),
        )
        runs = cur.fetchall()
    conn.rollback()
    return {**probe, "runs": runs}


def previous_calibration(
    conn: psycopg.Connection[Any], serial: str, before: str
) -> dict[str, Any] | None:
    """The latest calibration written to ``serial`` anywhere on the line before ``before``
    (an ISO time): its run, station, start and coefficients.json; None when there is none."""
    with conn.cursor(row_factory=dict_row) as cur:
        cur.execute(
            "SELECT c.run_id, r.station, r.record->>'started_at' AS started_at, c.document"
            " FROM coefficients c JOIN runs r USING (run_id)"
            " WHERE c.serial = %s AND c.written AND r.started_at < %s::timestamptz"
            " ORDER BY r.started_at DESC, r.run_id DESC LIMIT 1",
            (serial, before),
        )
        row = cur.fetchone()
    conn.rollback()
    return row


def eol_runs(
    conn: psycopg.Connection[Any],
    since: str | None = None,
    serial_prefix: str | None = None,
    station: str | None = None,
) -> list[tuple[dict[str, Any], dict[str, Any] | None]]:
    """The line's EOL runs (of one station, when named) as the trends take them
    (``rig.records.stats.run_point``): (run.json, coefficients.json or None), oldest
    first; as ``RecordStore.eol_runs``."""
    query = (
        "SELECT r.record, c.document FROM runs r LEFT JOIN coefficients c USING (run_id)"
        " WHERE r.procedure = 'eol'"
    )
    args: list[Any] = []
    if since is not None:
        query += " AND r.started_at >= %s::timestamp AT TIME ZONE 'UTC'"
        args.append(since)
    if serial_prefix:
        query += " AND starts_with(r.serial, %s)"
        args.append(serial_prefix)
    if station is not None:
        query += " AND r.station = %s"
        args.append(station)
    query += " ORDER BY r.started_at, r.run_id"
    with conn.cursor() as cur:
        cur.execute(query, args)
        rows = cur.fetchall()
    conn.rollback()
    return [(record, document) for record, document in rows]
