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
from rig import drivers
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
from rig.stand.driver import ModbusStand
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
    ok = all(section["ok"] for section in report.values())
    if as_json:
        print_json({"ok": ok, **report})
    else:
        print_stand(report["stand"])
        print_probe(report["probe"])
    if not ok:
        raise typer.Exit(DeviceError.exit_code)


def check_stand(config: StationConfig, clock: Clock) -> dict[str, Any]:
    """The stand's identity and state, or why it could not be read."""
    section: dict[str, Any] = {"endpoint": stand_endpoint(config)}
    try:
        with contextlib.closing(open_stand(config, clock)) as stand:
            status = stand.status()
            ticking = True  # a stand without a heartbeat register answers or fails
            if isinstance(stand, ModbusStand):
                beat = stand.heartbeat()
                clock.sleep(3 * stand.map.heartbeat_period_s)
                ticking = stand.heartbeat() != beat
            section.update(
                map=stand.map.name if isinstance(stand, ModbusStand) else config.stand.driver,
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
                },
                ok=True,
            )
    except (DeviceError, BadInput) as exc:
        section.update(ok=False, error=str(exc))
    return section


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
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Exercise the stand: home it, move it through a spread of poses over its travel, and
    report move times, read-back errors and Modbus requests per move (with --sim also the
    true positioning error, which only the simulator knows)."""
    config = load_station(station)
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
    for group in (drivers.PROBE_GROUP, drivers.STAND_GROUP):
        for name, entry in sorted(drivers.installed(group).items()):
            row: dict[str, Any] = {
                "kind": drivers.KIND[group], "name": name, "package": entry.package,
                "version": entry.version, "entry_point": entry.value, "ok": True,
            }
            try:
                plugin = drivers.find(group, name, "rig devices drivers")
                # the Modbus stand's simulator is the bench's own RS-3
                simulated = hasattr(plugin, "simulate") or (
                    group == drivers.STAND_GROUP and name == drivers.DEFAULT_STAND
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
