"""``rig records``: the station's records and the line's central store — push the backlog
(``sync``), see what is owed and how the last sync went (``status``), and bring the central
store's schema up to date (``migrate``)."""

from __future__ import annotations

import contextlib
import dataclasses
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import typer

from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    command_group,
    exits_on_error,
    load_station,
    plural,
    print_json,
    say,
)
from rig.config import StationConfig
from rig.devices import validate_serial
from rig.errors import BadInput
from rig.records import RecordStore, RunSummary, validate_run_id
from rig.records.outbox import Outbox
from rig.records.record import check_record

app = command_group("The station's records and the line's central store (PostgreSQL).")



def central_only(station_name: str | None, central: bool) -> None:
    """``--station-name`` picks a station of the line: it means nothing without --central
    (the local records are this station's)."""
    if station_name is not None and not central:
        raise typer.BadParameter("needs --central (the local records are this station's "
                                 "own)", param_hint="--station-name")


def central_settings(config: StationConfig) -> Any:
    from rig.records.central import Settings  # psycopg is loaded by these commands only

    with exits_on_error():
        return Settings.of(config)


@app.command("sync")
def sync(
    station: Path = STATION_OPTION,
    every_run: bool = typer.Option(
        False, "--all", help="Push every run again (a new or restored central store)."
    ),
    budget_s: float = typer.Option(
        None, "--budget", min=1.0, help="Stop after this many seconds (default: sync_budget_s)."
    ),
    as_json: bool = JSON_OPTION,
) -> None:
    """Push the runs the central store has not acknowledged yet. Exit 0 when nothing is
    left, 3 when the store could not be reached or refused runs (they stay queued), 2 for
    a schema this rig cannot write to."""
    config = load_station(station)
    settings = central_settings(config)
    from rig.records import sync as records_sync

    budget = config.records.sync_budget_s if budget_s is None else budget_s
    store = RecordStore.of(config)
    with exits_on_error():
        if every_run:
            Outbox(store.root).requeue_all()
        store.sync()  # the index follows the files, so catch_up sees every run
        store.catch_up()
    result = records_sync.sync(config, budget_s=budget)
    if as_json:
        print_json({"central": settings.shown, **result.to_dict()})
    else:
        colour = "red" if result.error or result.failed else "green"
        say(
            f"[{colour}]pushed {{}}[/] ({{}} new, {{}} updated, {{}} unchanged) in {{}} s; "
            "{} still queued",
            plural(result.pushed, "run"), result.inserted, result.updated, result.unchanged,
            f"{result.seconds:.1f}", result.backlog,
        )  # fmt: skip
        for run_id, why in result.failed:
            say("[red]run {} refused:[/] {}", run_id, why, err=True, soft_wrap=True)
        if result.dropped:
            say("{} had no files any more (forgotten)", plural(result.dropped, "queued run"))
        if result.error:
            say("[bold red]error:[/] {}", result.error, err=True, soft_wrap=True)
    if result.error:
        raise typer.Exit(result.error_exit_code)
    raise typer.Exit(3 if result.failed else 0)


@app.command("status")
def status(
    station: Path = STATION_OPTION,
    check: bool = typer.Option(
        False, "--check", help="Also connect to the central store: its schema and this "
        "station's runs there.",
    ),
    as_json: bool = JSON_OPTION,
) -> None:
    """What the station still owes the central store and how the last sync went (from the
    station's own outbox; no network unless --check)."""
    config = load_station(station)
    with exits_on_error():
        found = Outbox(Path(config.records_dir)).status()
    doc: dict[str, Any] = {
        "station": config.name,
        "central": None,
        "backlog": found.backlog,
        "failing": found.failing,
        "oldest_queued_at": found.oldest_queued_at,
        "pushed": found.pushed,
        "last_success_at": found.last_success_at,
        "last_success_age_s": _age_s(found.last_success_at),
        "last_attempt_at": found.last_attempt_at,
        "last_error": found.last_error,
        "errors": [{"run_id": r, "error": e} for r, e in found.errors],
    }
    if config.records.central:
        settings = central_settings(config)
        doc["central"] = settings.shown
        if check:
            doc["check"] = _check(config, settings)
    if as_json:
        print_json(doc)
        return
    if doc["central"] is None:
        say("[yellow]no central store[/] ({} central or RIG_DATABASE_URL not set)", "[records]")
    else:
        say("central store {}", doc["central"])
    say(
        "backlog [bold]{}[/] ({} refused), oldest queued {}; {} acknowledged",
        plural(found.backlog, "run"), found.failing, found.oldest_queued_at or "—",
        plural(found.pushed, "run"),
    )  # fmt: skip
    age = doc["last_success_age_s"]
    say("last sync that reached the store: {}", "never" if age is None else
        f"{found.last_success_at} ({_ago(age)} ago)")  # fmt: skip
    if found.last_error:
        say("[red]last attempt {} failed:[/] {}", found.last_attempt_at, found.last_error,
            soft_wrap=True)  # fmt: skip
    for r, e in found.errors:
        say("[red]run {} refused:[/] {}", r, e, soft_wrap=True)
    if "check" in doc:
        c = doc["check"]
        if c.get("error"):
            say("[red]check:[/] {}", c["error"], soft_wrap=True)
        else:
            say("schema version {} (this rig writes {}); {} of {} there",
                c["schema_version"], c["rig_schema_version"],
                "no runs" if c["station_runs"] is None else plural(c["station_runs"], "run"),
                config.name)


def _check(config: StationConfig, settings: Any) -> dict[str, Any]:
    from rig.errors import RigError
    from rig.records import central

    try:
        with central.connect(settings) as conn:
            version = central.schema_version(conn)
            runs = None
            if version:
                row = conn.execute(
                    "SELECT count(*) FROM runs WHERE station = %s", (config.name,)
                ).fetchone()
                runs = row[0] if row else 0
                conn.rollback()
    except RigError as exc:
        return {"error": str(exc)}
    except Exception as exc:  # the store answered, but not as a rig store does
        return {"error": central.mask_url(str(exc))}
    return {"schema_version": version, "rig_schema_version": central.SCHEMA_VERSION,
            "station_runs": runs}  # fmt: skip


@app.command("migrate")
def migrate(station: Path = STATION_OPTION, as_json: bool = JSON_OPTION) -> None:
    """Bring the central store's schema to this rig's version (the migrations it lacks,
    each in one transaction). A schema newer than this rig is refused untouched."""
    import getpass

    config = load_station(station)
    settings = central_settings(config)
    from rig.records import central

    with exits_on_error(), central.connect(settings) as conn:
        try:
            done = central.migrate(conn, settings.shown, f"{getpass.getuser()} at {config.name}")
        except central.psycopg.Error as exc:
            raise central.unavailable(settings, exc, "migration failed") from None
    if as_json:
        print_json({"central": settings.shown, "before": done.before, "after": done.after,
                    "applied": list(done.applied)})  # fmt: skip
        return
    if done.applied:
        say("[green]schema version {} → {}[/] ({})", done.before, done.after,
            ", ".join(done.applied))  # fmt: skip
    else:
        say("schema version {}: up to date", done.after)


# ------------------------------------------------------------------ reading the line


def central_runs(
    config: StationConfig,
    *,
    serial: str | None,
    status: str | None,
    limit: int,
    station_name: str | None = None,
) -> tuple[list[RunSummary], str]:
    """The line's runs from the central store, as the index's rows; and where they are."""
    from rig.records import central

    settings = central_settings(config)
    with exits_on_error():
        if serial is not None:
            validate_serial(serial, "--serial")
        with central.connect(settings) as conn:
            central.check_schema(conn, settings.shown, writing=False)
            rows = read_central(settings, central.list_runs, conn, serial=serial, status=status,
                                station=station_name, limit=limit)  # fmt: skip
    return [_summary(row) for row in rows], f"the central store {settings.shown}"


def central_record(config: StationConfig, run_id: str) -> tuple[dict[str, Any], str]:
    """A run's record from the central store (checked as a local one is), and where its
    files are: ``<station>:<directory>``."""
    from rig.records import central

    settings = central_settings(config)
    with exits_on_error():
        validate_run_id(run_id)
        with central.connect(settings) as conn:
            central.check_schema(conn, settings.shown, writing=False)
            found = read_central(settings, central.load_run, conn, run_id)
        if found is None:
            raise BadInput(f"no run {run_id} in the central store {settings.shown}")
        record, station, path = found
        checked = check_record(record, f"run {run_id} in the central store")
    return checked, f"{station}:{path}"


def central_eol_runs(
    config: StationConfig,
    since: str | None,
    serial_prefix: str | None,
    station_name: str | None = None,
) -> list[tuple[dict[str, Any], dict[str, Any] | None]]:
    """The line's EOL runs for the trends (as ``RecordStore.eol_runs`` gives the local
    ones); a record the central store holds damaged is left out, as locally."""
    from rig.records import central

    settings = central_settings(config)
    with exits_on_error(), central.connect(settings) as conn:
        central.check_schema(conn, settings.shown, writing=False)
        rows = read_central(settings, central.eol_runs, conn, since, serial_prefix, station_name)
    out = []
    for record, coefficients in rows:
        with contextlib.suppress(BadInput):
            out.append((check_record(record, "the central store"), coefficients))
    return out


def read_central(settings: Any, read: Any, *args: Any, **kwargs: Any) -> Any:
    from rig.records import central

    try:
        return read(*args, **kwargs)
    except central.psycopg.Error as exc:
        raise central.unavailable(settings, exc, "reading failed") from None


def _summary(row: dict[str, Any]) -> RunSummary:
    summary = row.get("summary") if isinstance(row.get("summary"), dict) else {}
    return RunSummary(**{
        f.name: row[f.name] if f.name in row else summary.get(f.name)
        for f in dataclasses.fields(RunSummary)
    })  # fmt: skip


def _age_s(text: str | None) -> float | None:
    if not text:
        return None
    try:
        return round((datetime.now(UTC) - datetime.fromisoformat(text)).total_seconds(), 1)
    except ValueError:
        return None


def _ago(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
