"""``rig qualify``: qualify the station with its master probe (procedure ``qualify``), or run
a gauge study (``--repeat N``: procedure ``gauge``); ``rig qualify status``: what the
station's qualification allows now; ``rig qualify bench``: seat tilts on the simulated
bench, recovered and corrected."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.table import Table

from rig import config as station_config
from rig.cli.common import (
    JSON_OPTION,
    OPERATOR_OPTION,
    PROBE_OPTION,
    SIM_OPTION,
    STATION_OPTION,
    RigTyper,
    cell,
    console,
    exits_on_error,
    load_station,
    print_json,
    say,
)
from rig.cli.run import (
    _launch,
    _refusals,
    _with_probe_interface,
    cancel_on_signals,
)
from rig.config import StationConfig
from rig.records import qualification as station_qualification
from rig.runner import RunOptions

_STATE_STYLES = {"valid": "green", "stale": "yellow", "failed": "red", "none": "yellow"}

app = RigTyper(
    help="Qualify the station with its master probe; its state; a gauge study.",
    invoke_without_command=True,
)


@app.callback()
def qualify(
    ctx: typer.Context,
    sim: bool = SIM_OPTION,
    station: Path = STATION_OPTION,
    repeat: int = typer.Option(
        None, "--repeat", min=2, max=100,
        help="Gauge study: the master probe's EOL N times, nothing written; the "
             "repeatability of each verification measurement against its tolerance (%GRR).",
    ),
    probe: str = PROBE_OPTION,
    operator: str = OPERATOR_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Qualify the station with its master probe ([qualification] master_serial and its
    certificate; --sim: the simulator's): the seat's tilt by roll reversal (the probe is
    turned 180° in its seat half-way, the operator is asked), the stand's zero offsets and
    repeatability, the master probe against its certificate — each against its limit. A
    passing qualification becomes the station's correction for every later EOL. With --sim
    and standard input not a terminal, the simulated operator answers (unattended)."""
    if ctx.invoked_subcommand is not None:
        return
    procedure = "qualify" if repeat is None else "gauge"
    with cancel_on_signals() as cancel:  # from the start: an attempt is always answered
        with _refusals(procedure, as_json):
            config = _with_probe_interface(station_config.load(station), probe)
        options = RunOptions(procedure, repeat=repeat, requested_by=operator)
        # on the simulated bench without a person at a terminal (a script, CI, a pipe) the
        # simulated operator turns the master; at a terminal the person is asked
        unattended = sim and not sys.stdin.isatty()
        _launch(options, config, sim, as_json, station, cancel, unattended=unattended)


@app.command("status")
def status(station: Path = STATION_OPTION, as_json: bool = JSON_OPTION) -> None:
    """What the station's qualification allows now (exit 0 valid, 1 otherwise), its
    correction and its latest qualifications."""
    from rig.records.checks import check_state
    from rig.records.seat_watch import seat_shift

    config = load_station(station)
    with exits_on_error():
        state = station_qualification.station_state(config)
        found, _ = station_qualification.history(config.records_dir)
        shift = seat_shift(config)
        checks = check_state(config, seat_since_run=None if shift is None else shift.since_run)
    own = [q for q in found if q.station == config.name]
    if as_json:
        print_json(state.to_dict() | {
            "history": [q.summary() for q in own],
            "skipped": [{"file": f, "problem": p} for f, p in state.skipped],
            "checks": checks.to_dict(),
        })
    else:
        _print_status(config, state, own)
        _print_checks(checks)
    raise typer.Exit(0 if state.state == "valid" else 1)


def _print_checks(checks) -> None:
    """The station's intermediate checks: why one is due, or when the next one is."""
    if not checks.enabled:
        return
    doc = checks.to_dict()
    if checks.state == "none":
        say("checks: none before the station is qualified")
        return
    colour = {"ok": "green", "due": "yellow", "failed": "red"}[checks.state]
    say(f"[bold {colour}]check {{}}[/]{{}}", {"ok": "not due", "due": "DUE",
                                              "failed": "FAILED"}[checks.state],
        f" — {checks.reason}" if checks.reason else "", soft_wrap=True)
    if checks.state == "ok":
        parts = []
        if doc["runs_left"] is not None:
            parts.append(f"after {doc['runs_left']} more EOLs")
        if doc["next_due_at"]:
            parts.append(f"at {doc['next_due_at']}")
        say("next check due {} (since {} run {})", " or ".join(parts) or "when one is asked for",
            checks.since.what, checks.since.run_id, soft_wrap=True)
    if checks.last is not None:
        say("last check: run {} {} at {}", checks.last.run_id, checks.last.verdict,
            doc["last"]["checked_at"])


def _print_status(
    config: StationConfig,
    state: station_qualification.QualificationState,
    own: list[station_qualification.Qualification],
) -> None:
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
    if state.gauge is not None:
        g = state.gauge
        worst = max((q.get("grr_percent") or 0.0 for q in g["quantities"].values()),
                    default=None)
        say("measurement system (AIAG MSA): [bold]{}[/], worst %GRR {}, from the gauge study "
            "of run {} ({})", g["category"] or "not judged",
            "—" if worst is None else f"{worst:.1f} %", g["run_id"], g["studied_at"])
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


@app.command("bench")
def bench(
    tilts: str = typer.Option(
        "0.05,0.1,0.2,0.35,0.5", "--tilts", help="Seat tilts to try, degrees (comma-separated)."
    ),
    seed: int = typer.Option(0, "--seed", help="Where each tilt points, and the stand's draws."),
    stand: int = typer.Option(
        None, "--stand", min=2, max=1000,
        help="Instead: this many qualifications of one ideal stand; its repeatability as "
        "each reads it (against the simulator's 3 mdeg) and its geometry terms in units of "
        "their standard errors (against their truth, zero).",
    ),
    as_json: bool = JSON_OPTION,
) -> None:
    """On the simulated bench, for each seat tilt (pointing a random way across the tool
    axis): qualify the station with the master probe, and calibrate a probe in that seat
    before and after; the recovered tilt against the simulator's, each EOL's accuracy
    against the probe's housing (its true errors, over 1728 orientations), the stand time.
    With --stand N: how the qualification reads an ideal stand, N times."""
    from rig.bench.qualify import run_bench  # the CLI is where rig meets procedures

    if stand is not None:
        _stand_bench(stand, seed, as_json)
        return
    with exits_on_error():
        values = [float(t) for t in tilts.split(",") if t.strip()]
        rows = run_bench(values, seed)
    if as_json:
        print_json({"tilts": rows})
        return
    table = Table("tilt °", "recovered °", "error °", "se °", "INC before", "INC after",
                  "AZ before", "AZ after", "TF after", "qualify s", "EOL s")
    for r in rows:
        table.add_row(*map(cell, (
            f"{r['tilt_deg']:.3f}", f"{r['recovered_deg']:.4f}", f"{r['tilt_error_deg']:.4f}",
            f"{r['tilt_se_deg']:.4f}", f"{r['before']['max_inc_err_deg']:.4f}",
            f"{r['after']['max_inc_err_deg']:.4f}", f"{r['before']['max_az_err_deg']:.3f}",
            f"{r['after']['max_az_err_deg']:.3f}", f"{r['after']['max_tf_err_deg']:.3f}",
            f"{r['qualify_stand_time_s']:.1f}", f"{r['eol_stand_time_s']:.1f}",
        )))
    console.print(table)


def _stand_bench(qualifications: int, seed: int, as_json: bool) -> None:
    from rig.bench.qualify import run_stand_bench

    with exits_on_error():
        doc = run_stand_bench(qualifications, seed)
    if as_json:
        print_json(doc)
        return
    say("{} qualifications of an ideal simulated stand (repeatability {} mdeg per move, "
        "seed {})", doc["qualifications"], f"{doc['true_repeatability_mdeg']:g}", seed)
    table = Table("axis", "read (mean)", "spread (sd)", "min … max", "stated u (mean)",
                  "68 % interval covers the truth")
    for axis, a in doc["axes"].items():
        table.add_row(*map(cell, (
            axis, f"{a['mean_mdeg']:.2f} mdeg", f"{a['sd_mdeg']:.2f} mdeg",
            f"{a['min_mdeg']:.1f} … {a['max_mdeg']:.1f}", f"{a['mean_stated_se_mdeg']:.2f} mdeg",
            f"{100 * a['interval_covers_truth']:.0f} %",
        )))
    console.print(table)
    table = Table("geometry term", "mean z", "rms z", "largest |z|", "within 1σ", "within 2σ")
    for name, g in doc["geometry"].items():
        table.add_row(*map(cell, (
            name.replace("_", " "), f"{g['mean_z']:+.2f}", f"{g['rms_z']:.2f}",
            f"{g['max_abs_z']:.2f}", f"{100 * g['within_1_sigma']:.0f} %",
            f"{100 * g['within_2_sigma']:.0f} %",
        )))
    console.print(table)
