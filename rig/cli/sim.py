"""``rig sim``: run the simulated bench on its own until Ctrl-C (or SIGTERM).

It prints its endpoints, one per line (``modbus-tcp 127.0.0.1:PORT``, with ``--rtu`` also
``modbus-rtu /dev/pts/N``: one bus, the stand and the thermal sleeve on it by device id;
then the probe's: ``probe-serial /dev/pts/M`` or
``probe-can INTERFACE:CHANNEL``), or one JSON line with ``--json``, so that any client — the
station on another machine, mbpoll, a few lines of pymodbus or pyserial — can drive it.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import tomllib
from pathlib import Path
from typing import Any

import typer

from rig import config as station_config
from rig.cli.common import JSON_OPTION, STATION_OPTION, exits_on_error, load_station, say
from rig.clock import ScaledClock
from rig.config import ProbeFaults, StandFaults, StationConfig
from rig.devices import validate_serial
from rig.sim.bench import SimBench

AXES = ("azimuth", "inclination", "toolface")
PROBE_FAULT_OPTION = typer.Option(
    None,
    "--probe-fault",
    metavar="KEY=VALUE",
    help="Fault of the simulated probe, repeatable: drop_rate=0.01, corrupt_rate=0.01, "
    "reboot_after_samples=N, torn_write_bytes=K, power_off_s=S, busy_requests=N, "
    "serial_number=N (what 0x1018:04 reports), calibrated_offset_g=G (0x2001 off by G).",
)


def sim(
    modbus_port: int = typer.Option(
        0, "--modbus-port", min=0, max=65535, help="Modbus TCP port on 127.0.0.1 (0: a free one)."
    ),
    rtu: bool = typer.Option(False, "--rtu", help="Also serve Modbus RTU on a pty (8N1)."),
    time_scale: float = typer.Option(
        1.0,
        "--time-scale",
        min=0.01,
        max=1000,
        help="Clock seconds per wall second (1: real time, as external clients expect).",
    ),
    seed: int = typer.Option(
        None, "--seed", help="Power-up positions and repeatability errors (default: fresh)."
    ),
    no_reply_every: int = typer.Option(
        None, "--no-reply-every", metavar="N", help="Fault: lose the reply to every Nth request."
    ),
    exception_every: int = typer.Option(
        None,
        "--exception-every",
        metavar="N",
        help="Fault: answer every Nth request with an exception instead of executing it.",
    ),
    exception_code: int = typer.Option(
        None, "--exception-code", metavar="CODE", help="…with this exception (default 6, busy)."
    ),
    stall: str = typer.Option(
        None,
        "--stall",
        metavar="AXIS:DEG",
        help="Fault: the axis jams whenever it reaches this angle (alarm 2), e.g. azimuth:120.",
    ),
    alarm: str = typer.Option(
        None,
        "--alarm",
        metavar="AXIS:CODE[:MOVE]",
        help="Fault: alarm CODE (1 over-travel, 2 stall, 3 drive fault) on AXIS during move "
        "MOVE (default the first), e.g. inclination:3:5.",
    ),
    estop_on_move: int = typer.Option(
        None, "--estop-on-move", metavar="N", help="Fault: the emergency stop during move N."
    ),
    at_fraction: float = typer.Option(
        None, "--at-fraction", help="How far through that move the alarm or e-stop comes (0.5)."
    ),
    probe_interface: str = typer.Option(
        None,
        "--probe-interface",
        metavar="can|serial",
        help="The simulated probe's line (default: the config's probe.interface).",
    ),
    probe_serial: str = typer.Option(
        None,
        "--probe-serial",
        metavar="PR-nnnnnn",
        help="The simulated probe's serial number (its sensor errors are drawn from it).",
    ),
    probe_can_interface: str = typer.Option(
        "virtual",
        "--probe-can-interface",
        help="python-can interface of the probe on CAN: virtual is in-process only; "
        "socketcan with a vcan channel reaches other processes.",
    ),
    probe_can_channel: str = typer.Option(
        None, "--probe-can-channel", help="CAN channel (default: a fresh virtual one)."
    ),
    probe_fault: list[str] = PROBE_FAULT_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Run the simulated bench (the RS-3 stand and the thermal sleeve on one Modbus bus,
    the INC-3AM probe) until Ctrl-C, printing its endpoints."""
    config = load_station(station)
    if probe_interface not in (None, "can", "serial"):
        raise typer.BadParameter(
            f"expected can or serial, got {probe_interface!r}", param_hint="--probe-interface"
        )
    overrides: dict[str, Any] = {
        "no_reply_every": no_reply_every,
        "exception_every": exception_every,
        "exception_code": exception_code,
        "estop_on_move": estop_on_move,
        "at_fraction": at_fraction,
    }
    if stall is not None:
        overrides["stall_axis"], overrides["stall_at_deg"] = _stall(stall)
    if alarm is not None:
        overrides.update(
            zip(("alarm_axis", "alarm_code", "alarm_on_move"), _alarm(alarm), strict=True)
        )
    if seed is not None:
        config = dataclasses.replace(
            config,
            sim=dataclasses.replace(
                config.sim, stand=dataclasses.replace(config.sim.stand, seed=seed)
            ),
        )
    with exits_on_error():
        faults = station_config.section(
            StandFaults,
            {
                **dataclasses.asdict(config.sim.stand.faults),
                **{k: v for k, v in overrides.items() if v is not None},
            },
            "sim.stand.faults",
        )
        if probe_serial is not None:
            validate_serial(probe_serial, "--probe-serial")
        probe_faults = station_config.section(
            ProbeFaults,
            {
                **{
                    k: v
                    for k, v in dataclasses.asdict(config.sim.probe.faults).items()
                    if v is not None
                },
                **_probe_faults(probe_fault or []),
            },
            "sim.probe.faults",
        )
        bench = SimBench(
            config,
            modbus_port=modbus_port,
            rtu=rtu,
            clock=ScaledClock(time_scale),  # other processes keep their own clocks: wall time
            stand_faults=faults,
            probe_interface=probe_interface,
            probe_serial=probe_serial,
            probe_faults=probe_faults,
            can_interface=probe_can_interface,
            can_channel=probe_can_channel,
        )
    # SIGTERM ends it as Ctrl-C does (set before the endpoints are out: a script may stop
    # the bench the moment it has read them)
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        with exits_on_error(), bench:
            _announce(bench, config, faults, as_json)
            while not stop.wait(0.2):
                pass
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)


def _announce(bench: SimBench, config: StationConfig, faults: StandFaults, as_json: bool) -> None:
    if as_json:
        doc = {
            "endpoints": {e.kind: e.address for e in [*bench.endpoints, bench.probe_endpoint]},
            "time_scale": bench.clock.scale,
            "stand_map": bench.stand.map.name,
            "device_id": config.stand.device_id,
            "sleeve_device_id": config.sleeve.device_id,
            "probe": {"serial": bench.probe.serial,
                      "node_id": getattr(bench.probe, "node_id", None)},
        }
        sys.stdout.write(json.dumps(doc) + "\n")
    else:
        for endpoint in [*bench.endpoints, bench.probe_endpoint]:
            sys.stdout.write(f"{endpoint}\n")
    sys.stdout.flush()
    probe = bench.probe
    in_process = getattr(probe, "can_interface", None) == "virtual"
    say(
        "{}",
        f"simulated bench: {bench.stand.map.name} stand, device id "
        f"{config.stand.device_id}, thermal sleeve device id {config.sleeve.device_id}, "
        f"time scale {bench.clock.scale:g}"
        + (f", faults {_describe(faults)}" if faults != StandFaults() else "")
        + f"; probe {probe.serial} on {probe.interface} {probe.endpoint}"
        + (" (in this process only)" if in_process else "")
        + (f", faults {_describe(probe.faults)}"
           if getattr(probe, "faults", ProbeFaults()) != ProbeFaults() else "")
        + "; Ctrl-C stops it",
        err=True,
    )


def _stall(text: str) -> tuple[str, float]:
    axis, _, angle = text.partition(":")
    if axis not in AXES or not angle:
        raise typer.BadParameter(
            f"expected AXIS:DEG with AXIS one of {', '.join(AXES)}, got {text!r}",
            param_hint="--stall",
        )
    try:
        return axis, float(angle)
    except ValueError:
        raise typer.BadParameter(f"{angle!r} is not an angle", param_hint="--stall") from None


def _alarm(text: str) -> tuple[str, int, int]:
    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[0] not in AXES:
        raise typer.BadParameter(
            f"expected AXIS:CODE[:MOVE] with AXIS one of {', '.join(AXES)}, got {text!r}",
            param_hint="--alarm",
        )
    try:
        numbers = [int(p) for p in parts[1:]]
    except ValueError:
        raise typer.BadParameter(
            f"CODE and MOVE must be integers, got {text!r}", param_hint="--alarm"
        ) from None
    return parts[0], numbers[0], numbers[1] if len(numbers) > 1 else 1


def _probe_faults(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` options as a table; the values are TOML values (0.01, 40, true)."""
    table: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        try:
            if not sep or not key.strip():
                raise ValueError
            table[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except (ValueError, tomllib.TOMLDecodeError):
            raise typer.BadParameter(
                f"expected KEY=VALUE, got {item!r}", param_hint="--probe-fault"
            ) from None
    return table


def _describe(faults: StandFaults | ProbeFaults) -> str:
    default = type(faults)()
    return ", ".join(
        f"{f.name}={getattr(faults, f.name)}"
        for f in dataclasses.fields(faults)
        if getattr(faults, f.name) != getattr(default, f.name)
    )
