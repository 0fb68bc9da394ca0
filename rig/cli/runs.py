"""``rig runs``: list and show the run records."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import typer
from rich import box
from rich.table import Table

from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    cell,
    command_group,
    console,
    exits_on_error,
    load_station,
    print_json,
    say,
    text,
)
from rig.records import RecordStore
from rig.runner import RUN_STATUSES

app = command_group("List and show run records.")


_COLOURS = {
    "pass": "green", "fail": "red", "error": "red", "aborted": "yellow", "interrupted": "yellow",
}  # fmt: skip


def _fmt(value: float | None, digits: int = 3) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


@app.command("list")
def list_runs(
    serial: str = typer.Option(None, "--serial", help="Only this probe (PR-nnnnnn)."),
    verdict: str = typer.Option(
        None, "--verdict", help=f"Only runs with this outcome: {', '.join(RUN_STATUSES)}."
    ),
    limit: int = typer.Option(50, "--limit", min=1, help="At most this many, newest first."),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """List runs, newest first."""
    if verdict is not None and verdict not in RUN_STATUSES:
        expected = ", ".join(RUN_STATUSES)
        raise typer.BadParameter(f"expected one of {expected}", param_hint="--verdict")
    config = load_station(station)
    store = RecordStore(config.records_dir)
    with exits_on_error():
        rows = store.list(serial=serial, status=verdict, limit=limit)
    for _, reason in store.skipped():  # named every time until someone deals with it
        say("[yellow]record skipped: {}[/]", reason, err=True, soft_wrap=True)
    if as_json:
        print_json([dataclasses.asdict(r) for r in rows])
        return
    # the run id starts with its UTC date and time, so it is the "started" column too
    table = Table(
        title=text("runs in {}", config.records_dir),
        box=box.SIMPLE_HEAD,
        pad_edge=False,
        collapse_padding=True,
    )
    for name, width in (("run", 22), ("probe", 9), ("procedure", 9), ("verdict", 7)):
        table.add_column(name, no_wrap=True, min_width=width)
    for name in ("INC°", "AZ°", "cycle s"):
        table.add_column(name, justify="right", no_wrap=True, min_width=5)
    for r in rows:
        colour = _COLOURS.get(r.status, "default")
        table.add_row(
            cell(r.run_id), cell(r.serial or "—"), cell(r.procedure),
            text(f"[{colour}]{{}}[/]", r.status),
            *map(cell, (_fmt(r.max_inc_err_deg), _fmt(r.max_az_err_deg),
                        _fmt(r.cycle_time_s, 1))),
        )
    console.print(table)


@app.command("show")
def show_run(
    run_id: str = typer.Argument(..., help="The run id (see `rig runs list`)."),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Show one run: its steps, measurements against limits, and its files."""
    config = load_station(station)
    store = RecordStore(config.records_dir)
    with exits_on_error():
        run_dir = store.find(run_id)
        record = store.load(run_id)
    if as_json:
        print_json({**record, "run_dir": str(run_dir)})
        return
    probe = (record.get("probe") or {}).get("serial", "unidentified")
    say("[bold]{}[/]  {}  probe {}  [bold]{}[/]", record["run_id"], record["procedure"], probe,
        str(record["status"]).upper())
    if record.get("parent_run"):
        say("from run {}", record["parent_run"])
    if record.get("error"):
        say("[red]{}: {}[/]", record["error"].get("type"), record["error"].get("message"))
    table = Table("step", "status", "s")
    table.add_column("measurement", no_wrap=True)
    for name in ("value", "limits", ""):
        table.add_column(name, no_wrap=True)
    for step in record["steps"]:
        measurements = step.get("measurements") or [None]
        for i, m in enumerate(measurements):
            first = i == 0
            limits = "" if m is None or (m["low"] is None and m["high"] is None) else (
                f"{_fmt(m['low'], 4)} … {_fmt(m['high'], 4)}")
            table.add_row(*map(cell, (
                step["name"] if first else "", step["status"] if first else "",
                _fmt(step.get("duration_s"), 1) if first else "",
                "" if m is None else m["name"],
                "" if m is None else (f"{m['value']:.4g}" if isinstance(m["value"], float)
                                      else str(m["value"])),
                limits, "" if m is None or m["outcome"] == "info" else m["outcome"],
            )))
    console.print(table)
    for name in sorted(p.name for p in run_dir.iterdir()):
        say("  {}", run_dir / name)
