"""The devices' sections: how to reach the stand, the thermal sleeve and the probe."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from rig.config.schema import bounds, driver_name, driver_table
from rig.plugins import PROBE_GROUP, STAND_GROUP


def _check_stand_map(value: Any, path: str, where: str) -> None:
    from rig.stand.map import parse_map  # the map's own parser names the exact key path

    parse_map(value, where, path)


@dataclass(frozen=True)
class StandConfig:
    """How to reach the calibration stand: the driver (``rig.stands``), by default the
    built-in Modbus one, whose settings are the keys below."""

    driver: str = field(default="modbus", metadata={"check": driver_name})
    transport: Literal["tcp", "rtu", "rtu-over-tcp"] = "tcp"
    host: str = "127.0.0.1"
    port: int = field(default=502, metadata=bounds(0, 65535))
    serial_port: str = ""  # rtu: e.g. /dev/ttyUSB0
    baudrate: int = field(default=115200, metadata=bounds(1200, 4_000_000))
    parity: Literal["N", "E", "O"] = "E"
    stopbits: int = field(default=1, metadata=bounds(1, 2))
    device_id: int = field(default=1, metadata=bounds(0, 247))
    timeout_s: float = field(default=1.0, metadata=bounds(0.01, 60))  # per request, wall time
    retries: int = field(default=3, metadata=bounds(0, 20))  # for transient faults only
    retry_backoff_s: float = field(default=0.05, metadata=bounds(0, 10))
    # more failed requests than this fraction of the last 50 ends the run: a limping stand
    max_error_rate: float = field(default=0.2, metadata=bounds(0, 1))
    poll_interval_s: float = field(default=0.05, metadata=bounds(0.001, 5))  # clock time
    # a move may take its trapezoid time + 10 % + INPOS_TIME + this (clock time)
    settle_timeout_s: float = field(default=3.0, metadata=bounds(0, 600))
    # The register map: "RS-3" (built in) or a table describing another stand.
    map: str | dict[str, Any] = field(default="RS-3", metadata={"check": _check_stand_map})
    # a plugin driver's [stand.NAME], validated by its schema (None: it has none)
    settings: Any = field(default=None, metadata=driver_table(STAND_GROUP))


@dataclass(frozen=True)
class SleeveConfig:
    """How to reach the thermal sleeve TS-150 (thermal-sleeve-modbus.md): on the stand's
    RS-485 bus as device 2, or Modbus TCP. ``present = false``: the station has none."""

    present: bool = False
    transport: Literal["tcp", "rtu", "rtu-over-tcp"] = "tcp"
    host: str = "127.0.0.1"
    port: int = field(default=502, metadata=bounds(0, 65535))
    serial_port: str = ""  # rtu: the stand's RS-485 port, e.g. /dev/ttyUSB0
    baudrate: int = field(default=115200, metadata=bounds(1200, 4_000_000))
    parity: Literal["N", "E", "O"] = "E"
    stopbits: int = field(default=1, metadata=bounds(1, 2))
    device_id: int = field(default=2, metadata=bounds(0, 247))
    timeout_s: float = field(default=1.0, metadata=bounds(0.01, 60))  # per request, wall time
    retries: int = field(default=3, metadata=bounds(0, 20))  # no answer, busy
    retry_backoff_s: float = field(default=0.05, metadata=bounds(0, 10))
    # the station talks to the sleeve at least this often while it runs (clock time): well
    # inside the sleeve's own 30 s watchdog, which holds it off when the station is silent
    keepalive_s: float = field(default=10.0, metadata=bounds(0.1, 25))


@dataclass(frozen=True)
class CanConfig:
    interface: str = "socketcan"  # any python-can interface: socketcan, pcan, kvaser, virtual…
    channel: str = "can0"
    bitrate: int = field(default=250_000, metadata=bounds(10_000, 1_000_000))
    node_id: int = field(default=0x21, metadata=bounds(1, 127))
    sdo_timeout_s: float = field(default=1.0, metadata=bounds(0.01, 30))
    heartbeat_timeout_s: float = field(default=2.0, metadata=bounds(0.1, 60))
    retries: int = field(default=3, metadata=bounds(0, 20))  # SDO timeouts and a busy probe


@dataclass(frozen=True)
class SerialConfig:
    port: str = ""  # e.g. /dev/ttyUSB1
    baudrate: int = field(default=115200, metadata=bounds(1200, 4_000_000))
    timeout_s: float = field(default=0.5, metadata=bounds(0.01, 30))
    retries: int = field(default=3, metadata=bounds(0, 20))


@dataclass(frozen=True)
class ProbeConfig:
    """The probe: its driver (``rig.probes``), by default the built-in INC-3AM, whose
    settings are ``interface`` (CANopen on CAN, or the framed serial protocol), ``can`` and
    ``serial``; a plugin driver's settings are its own table, ``[probe.NAME]``."""

    driver: str = field(default="inc3am", metadata={"check": driver_name})
    interface: Literal["can", "serial"] = "can"
    sample_rate_hz: int = field(default=100, metadata=bounds(10, 200))
    can: CanConfig = field(default_factory=CanConfig)
    serial: SerialConfig = field(default_factory=SerialConfig)
    settings: Any = field(default=None, metadata=driver_table(PROBE_GROUP))
