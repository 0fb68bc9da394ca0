"""``rig devices``: check that the station's devices answer, and in what state they are."""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    console,
    exits_on_error,
    load_station,
    print_json,
)
from rig.clock import Clock, WallClock
from rig.config import StationConfig
from rig.errors import DeviceError
from rig.sim.bench import SimBench
from rig.stand.driver import endpoint, open_stand

app = typer.Typer(help="Check the station's devices.", no_args_is_help=True)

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
        report: dict[str, Any] = {"stand": check_stand(config, clock)}
    ok = all(section["ok"] for section in report.values())
    if as_json:
        print_json({"ok": ok, **report})
    else:
        print_stand(report["stand"])
    if not ok:
        raise typer.Exit(DeviceError.exit_code)


def check_stand(config: StationConfig, clock: Clock) -> dict[str, Any]:
    """The stand's identity and state, or why it could not be read."""
    section: dict[str, Any] = {"endpoint": endpoint(config.stand)}
    try:
        with open_stand(config, clock) as stand:
            status = stand.status()
            beat = stand.heartbeat()
            clock.sleep(3 * stand.map.heartbeat_period_s)
            ticking = stand.heartbeat() != beat
            section.update(
                map=stand.map.name,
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
        console.print(f"[bold]stand[/]  {s['endpoint']}  [red]{s['error']}[/]", highlight=False)
        return
    state = ", ".join(
        [
            "ready" if s["ready"] else "[red]not ready[/]",
            "moving" if s["moving"] else "not moving",
            "[red]emergency stop[/]"
            if s["estop"]
            else ("[red]alarm[/]" if s["alarm"] else "no alarm"),
            "heartbeat ticking" if s["heartbeat"] == "ticking" else "[red]heartbeat stopped[/]",
        ]
    )
    console.print(
        f"[bold]stand[/]  {s['endpoint']}  map {s['map']}  firmware {s['firmware']}  {state}",
        highlight=False,
    )
    table = Table("axis", "position", "homed", "in position", "moving", "limits", "alarm")
    for a in s["axes"]:
        limits = " ".join(n for n, on in (("+", a["limit_pos"]), ("−", a["limit_neg"])) if on)
        alarm = f"[red]{a['alarm_code']} {a['alarm']}[/]" if a["alarm_code"] or a["alarm"] else "—"
        table.add_row(
            a["name"],
            f"{a['position_deg']:.3f}°",
            _yes(a["homed"]),
            _yes(a["in_position"]),
            _yes(a["moving"]),
            limits or "—",
            alarm,
        )
    console.print(table)


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"
