"""``rig qualify``: qualify the station with its master probe (procedure ``qualify``), run a
gauge study (``--repeat N``: procedure ``gauge``), or say what the station's qualification
allows now (``--status``)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    cell,
    console,
    load_station,
    print_json,
    say,
)
from rig.cli.run import (
    OPERATOR_OPTION,
    PROBE_OPTION,
    SIM_OPTION,
    _launch,
    _with_probe_interface,
)
from rig.records import qualification as station_qualification
from rig.runner import RunOptions

_STATE_STYLES = {"valid": "green", "stale": "yellow", "failed": "red", "none": "yellow"}


def qualify(
    sim: bool = SIM_OPTION,
    station: Path = STATION_OPTION,
    repeat: int = typer.Option(
        None, "--repeat", min=2, max=100,
        help="Gauge study: the master probe's EOL N times, nothing written; the "
             "repeatability of each verification measurement against its tolerance (%GRR).",
    ),
    status: bool = typer.Option(
        False, "--status", help="Say what the station's qualification allows now; run nothing."
    ),
    probe: str = PROBE_OPTION,
    operator: str = OPERATOR_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Qualify the station with its master probe ([qualification] master_serial and its
    certificate; --sim: the simulator's): the seat's tilt by roll reversal (the probe is
    turned 180° in its seat half-way, the operator is asked), the stand's zero offsets and
    repeatability, the master probe against its certificate — each against its limit. A
    passing qualification becomes the station's correction for every later EOL."""
    config = _with_probe_interface(load_station(station), probe)
    if status:
        _status(config, as_json)
        return
    if repeat is not None:
        options = RunOptions("gauge", repeat=repeat, requested_by=operator)
    else:
        options = RunOptions("qualify", requested_by=operator)
    _launch(options, config, sim, as_json, station)


def _status(config, as_json: bool) -> None:
    state = station_qualification.station_state(config)
    found, _ = station_qualification.history(config.records_dir)
    own = [q for q in found if q.station == config.name]
    if as_json:
        print_json(state.to_dict() | {
            "history": [q.summary() for q in own],
            "skipped": [{"file": f, "problem": p} for f, p in state.skipped],
        })
    else:
        colour = _STATE_STYLES[state.state]
        required = "required" if state.required else "not required (no [qualification] master)"
        say(f"[bold {colour}]{{}}[/]  station {{}}: qualification {{}}", state.state.upper(),
            config.name, required)
        if state.reason:
            say(f"[{colour}]{{}}[/]", state.reason, soft_wrap=True)
        if state.applied is not None:
            tilt = state.applied.seat_tilt_deg
            say("correction: seat tilt {} / {} (about y / z), from run {}",
                f"{tilt[0]:+.4f}°", f"{tilt[1]:+.4f}°", state.applied.run_id)
        if own:
            table = Table("run", "qualified at", "verdict", "master", "tilt y", "tilt z")
            for q in own[-10:]:
                table.add_row(*map(cell, (
                    q.run_id, q.summary()["qualified_at"], q.verdict, q.master_serial,
                    f"{q.seat_tilt_deg[0]:+.4f}°", f"{q.seat_tilt_deg[1]:+.4f}°",
                )))
            console.print(table)
        for path, problem in state.skipped:
            say("[yellow]skipped {}: {}[/]", path, problem, err=True)
    raise typer.Exit(0 if state.state == "valid" else 1)
