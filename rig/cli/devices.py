"""``rig devices``: check that the station's devices answer, and in what state they are."""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import typer
from rich.progress import Progress
from rich.table import Table

from calib.frames import Pose, wrap_deg
from rig import plugins
from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    cell,
    command_group,
    console,
    err_console,
    exits_on_error,
    load_station,
    print_json,
    say,
    text,
)
from rig.clock import Clock, WallClock
from rig.config import StationConfig
from rig.errors import BadInput, DeviceError
from rig.sim.bench import SimBench
from rig.sleeve import SleeveError, open_sleeve
from rig.stand.driver import ModbusStand
from rig.stand.driver import endpoint as stand_modbus_endpoint
from rig.stand.driver import open_stand as open_modbus_stand
from rig.stand.map import StandMap
from rig.station import open_probe, open_stand, probe_endpoint, stand_endpoint

app = command_group("Check and exercise the station's devices.")

SIM_OPTION = typer.Option(
    False, "--sim", help="Check a simulated bench started for the purpose (no hardware)."
)


@app.command("check")
def check(
    sim: bool = SIM_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Connect to each device and report its state. Exit 0 if every device answers and none
    is in alarm, 3 otherwise."""
    config = load_station(station)
    with exits_on_error(), contextlib.ExitStack() as stack:
        clock: Clock = WallClock()
        if sim:
            bench = stack.enter_context(SimBench(config))
            config, clock = bench.config, bench.clock
        # one section per device; each reports {"ok": …, …} and never raises
        report: dict[str, Any] = {
            "stand": check_stand(config, clock),
            "probe": check_probe(config, clock),
        }
        if config.sleeve.present:
            report["sleeve"] = check_sleeve(config, clock)
    ok = all(section["ok"] for section in report.values())
    if as_json:
        print_json({"ok": ok, **report})
    else:
        print_stand(report["stand"])
        print_probe(report["probe"])
        if "sleeve" in report:
            print_sleeve(report["sleeve"])
    if not ok:
        raise typer.Exit(DeviceError.exit_code)


def check_stand(config: StationConfig, clock: Clock) -> dict[str, Any]:
    """The stand's identity and state, or why it could not be read."""
    section: dict[str, Any] = {"endpoint": stand_endpoint(config)}
    try:
        with contextlib.closing(open_stand(config, clock)) as stand:
            status = stand.status()
            ticking = True  # a stand without a heartbeat register answers or fails
            # the built-in Modbus stand's register map, read through the driver boundary
            stand_map = getattr(stand, "map", None)
            if isinstance(stand_map, StandMap):
                beat = stand.heartbeat()
                clock.sleep(3 * stand_map.heartbeat_period_s)
                ticking = stand.heartbeat() != beat
            section.update(
                map=stand_map.name if isinstance(stand_map, StandMap) else config.stand.driver,
                firmware=status.firmware,
                heartbeat="ticking" if ticking else "stopped",
                ready=status.ready,
                moving=status.moving,
                alarm=status.alarm,
                estop=status.estop,
                axes=[dataclasses.asdict(a) for a in status.axes],
            )
            section["ok"] = ticking and not (status.alarm or status.estop)
    except DeviceError as exc:
        section.update(ok=False, error=str(exc))
    return section


def print_stand(s: dict[str, Any]) -> None:
    if "error" in s:
        say("[bold]stand[/]  {}  [red]{}[/]", s["endpoint"], s["error"])
        return
    state = ", ".join(  # our own markup only
        [
            "ready" if s["ready"] else "[red]not ready[/]",
            "moving" if s["moving"] else "not moving",
            "[red]emergency stop[/]"
            if s["estop"]
            else ("[red]alarm[/]" if s["alarm"] else "no alarm"),
            "heartbeat ticking" if s["heartbeat"] == "ticking" else "[red]heartbeat stopped[/]",
        ]
    )
    say(f"[bold]stand[/]  {{}}  map {{}}  firmware {{}}  {state}", s["endpoint"], s["map"],
        s["firmware"])
    table = Table("axis", "position", "homed", "in position", "moving", "limits", "alarm")
    for a in s["axes"]:
        limits = " ".join(n for n, on in (("+", a["limit_pos"]), ("−", a["limit_neg"])) if on)
        alarm = (
            text("[red]{} {}[/]", a["alarm_code"], a["alarm"])
            if a["alarm_code"] or a["alarm"] else cell("—")
        )
        table.add_row(
            *map(cell, (a["name"], f"{a['position_deg']:.3f}°", _yes(a["homed"]),
                        _yes(a["in_position"]), _yes(a["moving"]), limits or "—")),
            alarm,
        )
    console.print(table)


def check_probe(config: StationConfig, clock: Clock) -> dict[str, Any]:
    """The probe's identity, firmware and active calibration, or why they could not be read
    (an invalid identity, such as a serial number that is not PR-nnnnnn, included)."""
    section: dict[str, Any] = {"endpoint": probe_endpoint(config)}
    try:
        with contextlib.closing(open_probe(config, clock)) as probe:
            identity = probe.identify()
            active = probe.read_active_calibration()
            section.update(
                serial=identity.serial,
                device_name=identity.device_name,
                firmware=identity.firmware,
                sample_rate_hz=probe.sample_rate_hz,
                calibration={
                    "slot": probe.capabilities.slot_name(active.slot),
                    "sequence": active.sequence,
                    "crc": f"0x{active.crc:08X}",
                    "layout": 2 if active.thermal is not None else 1 if active.slot else None,
                    "temperature": None if active.thermal is None else {
                        "reference_c": active.thermal.reference_c,
                        "min_c": active.thermal.min_c,
                        "max_c": active.thermal.max_c,
                        "order": active.thermal.order,
                    },
                },
                layouts_accepted=[
                    layout for layout in probe.capabilities.layouts
                    if probe.accepts_layout(layout)
                ],
                ok=True,
            )
    except (DeviceError, BadInput) as exc:
        section.update(ok=False, error=str(exc))
    return section


def check_sleeve(config: StationConfig, clock: Clock) -> dict[str, Any]:
    """The thermal sleeve's firmware, limits and state, or why they could not be read; ok
    when it answers, holds no alarm and stands closed."""
    section: dict[str, Any] = {"endpoint": sleeve_endpoint(config)}
    try:
        with open_sleeve(config, clock) as sleeve:
            status = sleeve.status()
            section.update(status.to_dict())
            section["ok"] = not status.alarm and not status.open
    except DeviceError as exc:
        section.update(ok=False, error=str(exc))
    return section


def sleeve_endpoint(config: StationConfig) -> str:
    return f"{stand_modbus_endpoint(config.sleeve)} device {config.sleeve.device_id}"


def print_sleeve(s: dict[str, Any]) -> None:
    if "error" in s:
        say("[bold]sleeve[/]  {}  [red]{}[/]", s["endpoint"], s["error"])
        return
    state = text(
        "air {} °C, setpoint {} °C, {}{}{}", f"{s['air_c']:.2f}", f"{s['setpoint_c']:.2f}",
        "running" if s["running"] else "held off",
        ", at setpoint" if s["at_setpoint"] else "", ", OPEN" if s["open"] else "",
    )
    alarm = (
        text("  [red]alarm {} ({})[/]", s["alarm"], s["alarm_text"]) if s["alarm"] else text("")
    )
    line = text("[bold]sleeve[/]  {}  TS-150 firmware {}  heats {} °C/min, cools {} °C/min  ",
                s["endpoint"], s["firmware"], f"{s['max_heat_c_per_min']:g}",
                f"{s['max_cool_c_per_min']:g}")
    console.print(line.append_text(state).append_text(alarm), highlight=False)


def print_probe(p: dict[str, Any]) -> None:
    if "error" in p:
        say("[bold]probe[/]  {}  [red]{}[/]", p["endpoint"], p["error"])
        return
    c = p["calibration"]
    calibration = (
        text("calibration slot {}, sequence {}, CRC {}", c["slot"], c["sequence"], c["crc"])
        if c["slot"] != "none"
        else text("[yellow]no calibration[/]")
    )
    t = c.get("temperature")
    if t is not None:
        calibration.append_text(text(
            ", layout 2: order {} in temperature about {} °C over {} … {} °C", t["order"],
            f"{t['reference_c']:g}", f"{t['min_c']:g}", f"{t['max_c']:g}",
        ))
    line = text("[bold]probe[/]  {}  {}  {} firmware {}  {} Hz  ", p["endpoint"], p["serial"],
                p["device_name"], p["firmware"], p["sample_rate_hz"])
    console.print(line.append_text(calibration), highlight=False)


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


@app.command("exercise")
def exercise(
    moves: int = typer.Option(40, "--moves", min=1, max=100_000, help="How many moves."),
    sim: bool = SIM_OPTION,
    time_scale: float = typer.Option(
        None,
        "--time-scale",
        min=0,
        max=1000,
        help="With --sim: clock seconds per wall second at most, 0 unpaced (default: the "
        "config's sim.time_scale).",
    ),
    sleeve_step: float = typer.Option(
        None, "--sleeve", min=1, max=100,
        help="Exercise the thermal sleeve instead: up by this many °C from its air and back "
        "down, reporting its heating and cooling rates and times to setpoint; it is held "
        "off at the end whatever happens.",
    ),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Exercise the stand: home it, move it through a spread of poses over its travel, and
    report move times, read-back errors and Modbus requests per move (with --sim also the
    true positioning error, which only the simulator knows). With --sleeve, the sleeve."""
    config = load_station(station)
    if sleeve_step is not None:
        _exercise_sleeve(config, sleeve_step, sim, time_scale, as_json)
        return
    with exits_on_error(), contextlib.ExitStack() as stack:
        clock: Clock = WallClock()
        truth = None
        if sim:
            bench = stack.enter_context(SimBench(config, time_scale=time_scale))
            config, clock, truth = bench.config, bench.clock, bench.stand.true_pose
        stand = stack.enter_context(open_modbus_stand(config, clock))
        stack.callback(stand.stop)  # whatever happens (Ctrl-C too), the stand ends at rest
        result = run_exercise(stand, exercise_poses(moves, stand.map), truth)
    if as_json:
        print_json(result)
        return
    s = result
    say(
        "[bold]stand[/]  {}  {} moves in {} s (clock; {} s wall), homing {} s", s["endpoint"],
        s["moves"], f"{s['clock_s']:.1f}", f"{s['wall_s']:.1f}", f"{s['homing_s']:.1f}",
    )
    rows = [
        ("move time, s", f"{s['move_s']['mean']:.2f}", f"{s['move_s']['max']:.2f}"),
        ("requests per move", f"{s['requests_per_move']['mean']:.1f}",
         f"{s['requests_per_move']['max']}"),
        ("read-back − target, mdeg", f"{s['readback_error_mdeg']['mean']:.1f}",
         f"{s['readback_error_mdeg']['max']:.1f}"),
    ]
    if "true_error_mdeg" in s:
        rows.append(("true − target, mdeg (sim)", f"{s['true_error_mdeg']['mean']:.1f}",
                     f"{s['true_error_mdeg']['max']:.1f}"))
    table = Table("", "mean", "max")
    for row in rows:
        table.add_row(*map(cell, row))
    console.print(table)


def _exercise_sleeve(
    config: StationConfig, step_c: float, sim: bool, time_scale: float | None, as_json: bool
) -> None:
    with exits_on_error(), contextlib.ExitStack() as stack:
        clock: Clock = WallClock()
        if sim:  # unpaced unless asked: a sleeve takes minutes of clock time per degree
            bench = stack.enter_context(SimBench(config, time_scale=time_scale or 0.0))
            config, clock = bench.config, bench.clock
        sleeve = stack.enter_context(open_sleeve(config, clock))
        stack.callback(sleeve.hold_off)  # whatever happens (Ctrl-C too), the sleeve ends off
        result = run_sleeve_exercise(sleeve, clock, step_c, config.thermal.band_c)
    if as_json:
        print_json(result)
        return
    say("[bold]sleeve[/]  {}  TS-150 firmware {}", result["endpoint"], result["firmware"])
    table = Table("", "from °C", "to °C", "to setpoint, s", "mean rate °C/min", "rated °C/min")
    for leg in result["legs"]:
        table.add_row(*map(cell, (leg["leg"], f"{leg['from_c']:.2f}", f"{leg['to_c']:.2f}",
                                  f"{leg['to_setpoint_s']:.0f}", f"{leg['rate_c_per_min']:.2f}",
                                  f"{leg['rated_c_per_min']:g}")))
    console.print(table)
    say("held off at the end: {}", _yes(not result["running_at_end"]))


def run_sleeve_exercise(sleeve: Any, clock: Clock, step_c: float, band_c: float,
                        poll_s: float = 5.0, limit_s: float = 7200.0) -> dict[str, Any]:
    """Up by ``step_c`` and back, each leg until the sleeve says "at setpoint" (its air:
    within BAND for 60 s); the sleeve is held off at the end."""
    start = sleeve.check("exercise the sleeve").air_c
    sleeve.set_band(band_c)
    sleeve.set_ramp(0.0)
    legs = []
    try:
        for leg, target, rated in (("heat", start + step_c, sleeve.max_heat_c_per_min),
                                   ("cool", start, sleeve.max_cool_c_per_min)):
            from_c, t0 = sleeve.air_c(), clock.now()
            sleeve.set_setpoint(target)
            sleeve.run()
            reached = None
            while clock.now() - t0 < limit_s:
                s = sleeve.check(f"exercise the sleeve ({leg} to {target:g} °C)")
                if reached is None and abs(s.air_c - target) <= band_c:
                    reached = clock.now() - t0
                if s.at_setpoint:
                    break
                clock.sleep(poll_s)
            else:
                raise SleeveError(
                    f"exercise the sleeve: not at {target:g} °C within {limit_s:g} s"
                )
            legs.append({
                "leg": leg, "from_c": from_c, "to_c": s.air_c,
                "to_setpoint_s": round(clock.now() - t0, 1),
                "rate_c_per_min": abs(s.air_c - from_c) / max(reached or 1.0, 1.0) * 60.0,
                "rated_c_per_min": rated,
            })
    finally:
        sleeve.hold_off()
    return {
        "endpoint": sleeve.endpoint, "firmware": sleeve.firmware, "legs": legs,
        "running_at_end": sleeve.status().running,
    }


def exercise_poses(n: int, stand_map: StandMap) -> list[Pose]:
    """``n`` poses spread over the travel (golden-ratio steps, so any ``n`` covers it)."""
    travel = stand_map.axis("inclination").travel_deg or (-90.0, 90.0)
    lo, hi = max(travel[0], -85.0), min(travel[1], 85.0)
    phi = (np.sqrt(5.0) - 1.0) / 2.0
    return [
        Pose(
            round((k * 137.508) % 360.0, 3),
            round(lo + (hi - lo) * ((k * phi) % 1.0), 3),
            round((k * 222.49) % 360.0, 3),
        )
        for k in range(1, n + 1)
    ]


def run_exercise(
    stand: ModbusStand, poses: list[Pose], truth: Callable[[], Pose] | None = None
) -> dict[str, Any]:
    clock = stand.clock
    wall0, t0 = time.monotonic(), clock.now()
    stand.home()
    homing_s = clock.now() - t0
    move_s, requests, readback, true_error = [], [], [], []
    with Progress(console=err_console, transient=True) as progress:
        task = progress.add_task("exercising the stand", total=len(poses))
        for pose in poses:
            t, n = clock.now(), stand.requests
            got = stand.move_to(pose)
            move_s.append(clock.now() - t)
            requests.append(stand.requests - n)
            readback.append(_error_mdeg(got, pose))
            if truth is not None:
                true_error.append(_error_mdeg(truth(), pose))
            progress.advance(task)
    result: dict[str, Any] = {
        "endpoint": stand.endpoint,
        "moves": len(poses),
        "homing_s": round(homing_s, 3),
        "clock_s": round(clock.now() - t0, 3),
        "wall_s": round(time.monotonic() - wall0, 3),
        "move_s": _stats(move_s),
        "requests_per_move": _stats(requests),
        "readback_error_mdeg": _stats(readback),
    }
    if truth is not None:
        result["true_error_mdeg"] = _stats(true_error)
    return result


def _error_mdeg(a: Pose, b: Pose) -> float:
    d = [
        wrap_deg(a.azimuth_deg - b.azimuth_deg),
        a.inclination_deg - b.inclination_deg,
        wrap_deg(a.toolface_deg - b.toolface_deg),
    ]
    return float(np.max(np.abs(d)) * 1000.0)


def _stats(values: list[float]) -> dict[str, float]:
    return {"mean": round(float(np.mean(values)), 3), "max": round(float(np.max(values)), 3)}


@app.command("drivers")
def list_drivers(as_json: bool = JSON_OPTION) -> None:
    """The probe and stand drivers installed (entry points rig.probes and rig.stands), the
    package and version each comes from, and whether it loads. Exit 2 if one fails."""
    rows = []
    for group in (plugins.PROBE_GROUP, plugins.STAND_GROUP):
        for name, entry in sorted(plugins.installed(group).items()):
            row: dict[str, Any] = {
                "kind": plugins.KIND[group], "name": name, "package": entry.package,
                "version": entry.version, "entry_point": entry.value, "ok": True,
            }
            try:
                plugin = plugins.find(group, name, "rig devices drivers")
                # the Modbus stand's simulator is the bench's own RS-3
                simulated = hasattr(plugin, "simulate") or (
                    group == plugins.STAND_GROUP and name == plugins.DEFAULT_STAND
                )
                row.update(title=plugin.title, simulator=simulated)
            except BadInput as exc:
                row.update(ok=False, error=str(exc))
            if entry.note:
                row["note"] = entry.note
            rows.append(row)
    ok = all(r["ok"] for r in rows)
    if as_json:
        print_json({"ok": ok, "drivers": rows})
    else:
        table = Table("kind", "name", "package", "version", "simulator", "what")
        for r in rows:
            what = (text("[red]{}[/]", r["error"]) if not r["ok"]
                    else cell(r["title"] + (f" ({r['note']})" if "note" in r else "")))
            table.add_row(*map(cell, (r["kind"], r["name"], r["package"], r["version"],
                                      _yes(r.get("simulator", False)))), what)
        console.print(table)
    if not ok:
        raise typer.Exit(BadInput.exit_code)


CLAUSE_OPTION = typer.Option(
    None, "--clause", help="Run only this clause (P0 … P12, S1 … S5); repeatable."
)


@app.command("conform")
def conform(
    sim: bool = typer.Option(
        False, "--sim", help="Run the kit against the driver's own simulator (no hardware)."
    ),
    probe_driver: str = typer.Option(
        None, "--probe-driver", help="The probe driver to check (default: the config's)."
    ),
    stand_driver: str = typer.Option(
        None, "--stand-driver", help="The stand driver to check (default: the config's)."
    ),
    allow_write: bool = typer.Option(
        False, "--allow-write",
        help="On hardware: also run the clauses that write a calibration (each undone).",
    ),
    clauses: list[str] = CLAUSE_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Run the driver contract (rig.devices) against a probe driver and a stand driver and
    report each clause with its evidence. With only --probe-driver (or --stand-driver) just
    that one. On hardware nothing is written unless --allow-write, but the stand moves: it is
    homed and holds the probe level, and the stand's own clauses move it through its
    travel. Exit 0 if every clause passes, 1 if one fails."""
    from rig import conform as kit

    config = load_station(station)
    targets = []
    if probe_driver or not stand_driver:
        targets.append(("probe", probe_driver or config.probe.driver))
    if stand_driver or not probe_driver:
        targets.append(("stand", stand_driver or config.stand.driver))
    reports = []
    with exits_on_error():
        for kind, name in targets:
            plugin = plugins.find(
                plugins.PROBE_GROUP if kind == "probe" else plugins.STAND_GROUP, name,
                f"--{kind}-driver",
            )
            cfg = _with_driver(config, kind, name, plugin)
            run = kit.conform_probe if kind == "probe" else kit.conform_stand
            only = {c.upper() for c in clauses} if clauses else None
            reports.append(run(plugin, cfg, sim=sim, allow_write=allow_write, only=only))
    ok = all(r.ok for r in reports)
    if as_json:
        print_json({"ok": ok, "reports": [r.to_dict() for r in reports]})
    else:
        for r in reports:
            verdict = "[green]conforms[/]" if r.ok else "[red]does not conform[/]"
            say(f"[bold]{{}} driver {{}}[/] on {{}}: {verdict}", r.kind, r.driver, r.target)
            table = Table("clause", "", "evidence")
            colour = {"pass": "green", "fail": "red", "skip": "yellow"}
            for c in r.clauses:
                table.add_row(cell(f"{c.id} {c.title}"),
                              text(f"[{colour[c.status]}]{{}}[/]", c.status), cell(c.evidence))
            console.print(table)
    if not ok:
        raise typer.Exit(1)


def _with_driver(config: StationConfig, kind: str, name: str, plugin: Any) -> StationConfig:
    """The config with ``name`` as its probe (stand) driver; the driver's own settings as
    the config gives them when it names that driver, else the driver's defaults."""
    section = config.probe if kind == "probe" else config.stand
    if section.driver == name:
        return config
    settings = plugin.settings() if plugin.settings is not None else None
    section = dataclasses.replace(section, driver=name, settings=settings)
    return dataclasses.replace(config, **{kind: section})
