"""``rig check``: the station's intermediate check with its check standard (procedure
``check``); ``rig check bench``: what a check detects on the simulated bench."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.table import Table

from rig import config as station_config
from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    RigTyper,
    cell,
    console,
    exits_on_error,
    print_json,
    say,
)
from rig.cli.run import (
    OPERATOR_OPTION,
    PROBE_OPTION,
    SIM_OPTION,
    _launch,
    _refusals,
    _with_probe_interface,
    cancel_on_signals,
)
from rig.runner import RunOptions

app = RigTyper(
    help="Check the station with its check standard between qualifications; what a check "
    "detects.",
    invoke_without_command=True,
)


@app.callback()
def check(
    ctx: typer.Context,
    sim: bool = SIM_OPTION,
    station: Path = STATION_OPTION,
    probe: str = PROBE_OPTION,
    operator: str = OPERATOR_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Check the station with its check standard ([checks] standard_serial, else the master
    probe; --sim: the simulator's) on the check's short pose set: the seat's magnetic field
    and tilt, the stand's zero offsets and geometry, each judged against the station's
    qualification with both standard errors and its [checks] limit. Exit 0 pass, 1 fail:
    then EOLs are refused until a check passes, and when the seat or the stand changed the
    calibrations since the last passing check are put under review (rig runs suspects)."""
    if ctx.invoked_subcommand is not None:
        return
    with cancel_on_signals() as cancel:  # from the start: an attempt is always answered
        with _refusals("check", as_json):
            config = _with_probe_interface(station_config.load(station), probe)
        options = RunOptions("check", requested_by=operator)
        _launch(options, config, sim, as_json, station, cancel,
                unattended=sim and not sys.stdin.isatty())


def _floats(text: str, option: str) -> list[float]:
    from rig.errors import BadInput

    try:
        return [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise BadInput(f"{option}: expected numbers separated by commas, got {text!r}") from None


@app.command("bench")
def bench(
    fields: str = typer.Option(
        "0,0.1", "--fields", help="Seat fields that appear after the qualification, µT "
        "(comma-separated; each points a random way in each trial)."),
    axis_tilts: str = typer.Option(
        "", "--axis-tilts", help="Changes of the stand's inclination axis tilt after the "
        "qualification, degrees (comma-separated)."),
    trials: int = typer.Option(20, "--trials", min=1, max=10_000,
                               help="Checks of each change, per qualification."),
    qualifications: int = typer.Option(2, "--qualifications", min=1, max=100,
                                       help="Clean stands qualified, each checked --trials times."),
    seed: int = typer.Option(0, "--seed", help="The directions and the stands' draws."),
    as_json: bool = JSON_OPTION,
) -> None:
    """On the simulated bench: qualify clean stands, then check each after a seat field
    (or a stand drift) appears — how often a check fails and names it (the detection rate;
    at no change: the false-alarm rate), with 95 % Clopper–Pearson intervals, the field it
    measured against the truth, the smallest change a check sees (from its own covariance)
    and its stand time."""
    from rig.bench.check import run_bench  # the CLI is where rig meets procedures

    with exits_on_error():
        rows = run_bench(_floats(fields, "--fields"), _floats(axis_tilts, "--axis-tilts"),
                         trials, qualifications, seed,
                         lambda line: say("{}", line, err=True, soft_wrap=True))
    if as_json:
        print_json({"changes": rows})
        return
    table = Table("change", "checks", "failed", "rate", "95 % interval", "named", "field z rms",
                  "sees (99 %)", "stand time s")
    for r in rows:
        table.add_row(*map(cell, (
            r["change"], r["checks"], r["failed"], f"{100 * r['rate']:.1f} %",
            f"{100 * r['rate_low']:.1f} … {100 * r['rate_high']:.1f} %", r["named"],
            "—" if r["field_z_rms"] is None else f"{r['field_z_rms']:.2f}",
            r["detectable"], f"{r['stand_time_s']['median']:.1f} (max "
            f"{r['stand_time_s']['max']:.1f})",
        )))
    console.print(table)
    say("qualification stand time {} s each; wall {} s", f"{rows[0]['qualify_stand_time_s']:.0f}",
        f"{rows[0]['wall_s']:.0f}")
    for line in rows[0]["runs_without_verdict"]:
        say("[yellow]run again (no verdict): {}[/]", line, soft_wrap=True)
