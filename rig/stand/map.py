"""The stand's Modbus register map, as data.

``RS3`` is the built-in default: the reference stand of ``stand-modbus-map.md``. Another
stand is described in the station config by a ``[stand.map]`` table with the same
structure (see ``parse_map``); every key left out keeps the RS-3's value, so a stand that
differs in a few registers needs only a few lines. The driver and the simulated stand
both read everything from a ``StandMap``: addresses, word order, scaling, status bits,
command codes, and what alarm and exception codes mean on this stand.

Register addresses are protocol addresses (0-based, as on the wire). Axis registers are
offsets from the axis's block base.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from calib import tour
from rig.errors import ConfigError

AXIS_NAMES = ("azimuth", "inclination", "toolface")

# What the standard says the exception codes mean; a map adds what they mean on its stand.
MODBUS_EXCEPTIONS = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    5: "acknowledge (request accepted, still processing)",
    6: "server device busy",
    7: "negative acknowledge",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target device failed to respond",
}


@dataclass(frozen=True)
class AxisMap:
    name: str  # one of AXIS_NAMES: which pose angle the axis turns
    base: int  # block base address, holding and input registers alike
    continuous: bool  # wraps at 360°, takes targets modulo 360° and moves the shorter way
    travel_deg: tuple[float, float] | None = None  # limited axes only: (lowest, highest)


@dataclass(frozen=True)
class StandRegisters:
    stand_status: int = 0x0000  # input
    heartbeat: int = 0x0001  # input
    firmware: int = 0x0002  # input, major × 256 + minor
    global_command: int = 0x0010  # holding


@dataclass(frozen=True)
class AxisRegisters:
    """Offsets from the axis base. 32-bit values take two registers."""

    target: int = 0x00  # holding, int32 position
    speed: int = 0x02  # holding, uint32 position/s
    accel: int = 0x04  # holding, uint32 position/s²
    command: int = 0x06  # holding
    inpos_window: int = 0x07  # holding, position counts
    inpos_time: int = 0x08  # holding, ms
    actual: int = 0x00  # input, int32 position
    status: int = 0x02  # input
    alarm_code: int = 0x03  # input
    velocity: int = 0x04  # input, int32 position/s


@dataclass(frozen=True)
class AxisCommands:
    move: int = 1
    home: int = 2
    stop: int = 3
    reset: int = 4


@dataclass(frozen=True)
class GlobalCommands:
    start: int = 1  # start all axes' moves at once
    stop: int = 3
    reset: int = 4
    estop: int = 5


@dataclass(frozen=True)
class StatusBits:
    """Bit numbers of an axis's STATUS register."""

    ready: int = 0
    moving: int = 1
    in_position: int = 2
    homed: int = 3
    alarm: int = 4
    limit_pos: int = 5
    limit_neg: int = 6
    estop: int = 7


@dataclass(frozen=True)
class StandStatusBits:
    """Bit numbers of STAND_STATUS."""

    ready: int = 0
    moving: int = 1
    alarm: int = 4
    estop: int = 7


# Registers of each kind: (name, width in registers).
_HOLDING_32 = ("target", "speed", "accel")
_INPUT_32 = ("actual", "velocity")
HOLDING_AXIS_REGISTERS = ("target", "speed", "accel", "command", "inpos_window", "inpos_time")
INPUT_AXIS_REGISTERS = ("actual", "status", "alarm_code", "velocity")
MAX_READ = 125  # registers per FC03/FC04 request (Modbus limit)

RS3_ALARMS = {1: "over-travel", 2: "stall (following error)", 3: "drive fault", 4: "emergency stop"}
RS3_EXCEPTIONS = {
    2: "unknown register address",
    3: "value out of range (a TARGET outside the travel of a limited axis, or an unknown "
    "command code)",
    6: "busy: a command while an alarm is active, or a move of an axis that is not homed",
}


@dataclass(frozen=True)
class StandMap:
    name: str
    axes: tuple[AxisMap, ...]
    word_order: Literal["big", "little"] = "big"  # big: upper word first
    unit_deg: float = 0.001  # one count of position; speeds in counts/s, accelerations counts/s²
    heartbeat_period_s: float = 0.1
    registers: StandRegisters = field(default_factory=StandRegisters)
    axis_registers: AxisRegisters = field(default_factory=AxisRegisters)
    commands: AxisCommands = field(default_factory=AxisCommands)
    global_commands: GlobalCommands = field(default_factory=GlobalCommands)
    status_bits: StatusBits = field(default_factory=StatusBits)
    stand_status_bits: StandStatusBits = field(default_factory=StandStatusBits)
    alarms: Mapping[int, str] = field(default_factory=lambda: dict(RS3_ALARMS))
    exceptions: Mapping[int, str] = field(default_factory=lambda: dict(RS3_EXCEPTIONS))

    # ---- lookups

    def axis(self, name: str) -> AxisMap:
        for axis in self.axes:
            if axis.name == name:
                return axis
        raise KeyError(name)

    def alarm_meaning(self, code: int) -> str:
        if code == 0:
            return ""
        return self.alarms.get(code, f"alarm code {code} (not in the {self.name} map)")

    def exception_meaning(self, code: int) -> str:
        standard = MODBUS_EXCEPTIONS.get(code, "unknown exception code")
        own = self.exceptions.get(code)
        return f"{standard}: {own}" if own else standard

    # ---- scaling

    @property
    def counts_per_turn(self) -> int:
        return round(360.0 / self.unit_deg)

    def to_counts(self, degrees: float) -> int:
        return round(degrees / self.unit_deg)

    def to_deg(self, counts: float) -> float:
        # rounded to the unit's decimals, so 0.001° steps read back as 12.345, not 12.3450001
        return round(counts * self.unit_deg, _decimals(self.unit_deg))

    def travel_counts(self, axis: AxisMap) -> tuple[int, int] | None:
        if axis.travel_deg is None:
            return None
        return self.to_counts(axis.travel_deg[0]), self.to_counts(axis.travel_deg[1])

    # ---- 32-bit values

    def words(self, value: int, signed: bool = True) -> list[int]:
        """A 32-bit value as two registers in the map's word order."""
        lo_limit, hi_limit = (-(2**31), 2**31 - 1) if signed else (0, 2**32 - 1)
        if not lo_limit <= value <= hi_limit:
            raise ValueError(f"{value} does not fit a {'signed' if signed else 'unsigned'} 32-bit")
        raw = value & 0xFFFFFFFF
        hi, lo = raw >> 16, raw & 0xFFFF
        return [hi, lo] if self.word_order == "big" else [lo, hi]

    def value(self, words: Iterable[int], signed: bool = True) -> int:
        first, second = words
        hi, lo = (first, second) if self.word_order == "big" else (second, first)
        raw = (hi << 16) | lo
        return raw - (1 << 32) if signed and raw & 0x80000000 else raw

    # ---- register layout

    def holding_offsets(self) -> dict[str, tuple[int, int]]:
        """Axis holding registers: name → (offset, width)."""
        r = self.axis_registers
        return {n: (getattr(r, n), 2 if n in _HOLDING_32 else 1) for n in HOLDING_AXIS_REGISTERS}

    def input_offsets(self) -> dict[str, tuple[int, int]]:
        r = self.axis_registers
        return {n: (getattr(r, n), 2 if n in _INPUT_32 else 1) for n in INPUT_AXIS_REGISTERS}

    def input_span(self) -> tuple[int, int]:
        """(first offset, count): one FC04 request that reads an axis's whole input block."""
        return _span(self.input_offsets().values())

    def holding_span(self) -> tuple[int, int]:
        return _span(self.holding_offsets().values())


def _span(ranges: Iterable[tuple[int, int]]) -> tuple[int, int]:
    ranges = list(ranges)
    first = min(o for o, _ in ranges)
    last = max(o + w for o, w in ranges)
    return first, last - first


def _decimals(unit: float) -> int:
    """Decimals that show every multiple of ``unit`` exactly (0.001 → 3, 0.0025 → 4)."""
    for d in range(13):
        scaled = unit * 10**d
        if abs(scaled - round(scaled)) < 1e-9 * max(1.0, scaled):
            return d
    return 12


RS3 = StandMap(
    name="RS-3",
    axes=(
        AxisMap("azimuth", 0x0100, continuous=True),
        AxisMap("inclination", 0x0200, continuous=False, travel_deg=(-95.0, 95.0)),
        AxisMap("toolface", 0x0300, continuous=True),
    ),
)
BUILT_IN = {"RS-3": RS3}


@dataclass(frozen=True)
class AxisSettings:
    """An axis's SPEED, ACCEL, INPOS_WINDOW and INPOS_TIME in degrees and seconds."""

    speed_deg_s: float = 30.0
    accel_deg_s2: float = 60.0
    inpos_window_deg: float = 0.010
    inpos_time_s: float = 0.2


RS3_SETTINGS = AxisSettings()  # the datasheet's power-up values, every axis


def kinematics(
    stand_map: StandMap, settings: Mapping[str, AxisSettings] | AxisSettings = RS3_SETTINGS
) -> tour.StandKinematics:
    """The stand as ``calib.tour`` sees it: its axes' settings (one for all, or by axis
    name) and the map's travel; home is 0 on every axis."""
    axes = {}
    for axis in stand_map.axes:
        s = settings if isinstance(settings, AxisSettings) else settings[axis.name]
        axes[axis.name] = tour.AxisKinematics(
            s.speed_deg_s,
            s.accel_deg_s2,
            s.inpos_window_deg,
            s.inpos_time_s,
            axis.continuous,
            axis.travel_deg,
        )
    return tour.StandKinematics(axes["azimuth"], axes["inclination"], axes["toolface"])


# ---------------------------------------------------------------- the config table


def parse_map(value: Any, where: str = "station.toml", path: str = "stand.map") -> StandMap:
    """A map from the station config: a built-in name ("RS-3") or a table.

    In a table every key is optional and defaults to the RS-3's; errors name the key path,
    e.g. ``stand.map.axes.inclination.travel_deg``.
    """
    if isinstance(value, str):
        if value not in BUILT_IN:
            raise ConfigError(
                where,
                path,
                f"unknown stand map {value!r} (built in: {', '.join(BUILT_IN)}; "
                "or describe the stand in a [stand.map] table)",
            )
        return BUILT_IN[value]
    p = _Parser(where)
    table = p.table(value, path, _MAP_KEYS)
    base = RS3
    name = p.string(table.get("name", "custom"), f"{path}.name")
    word_order = table.get("word_order", base.word_order)
    if word_order not in ("big", "little"):
        raise ConfigError(
            where, f"{path}.word_order", f"expected 'big' or 'little', got {word_order!r}"
        )
    unit = p.number(table.get("unit_deg", base.unit_deg), f"{path}.unit_deg", 1e-9, 1.0)
    turn = 360.0 / unit
    if abs(turn - round(turn)) > 1e-6:
        raise ConfigError(
            where, f"{path}.unit_deg", f"360° must be a whole number of units, got {turn:g} units"
        )
    heartbeat = p.number(
        table.get("heartbeat_period_s", base.heartbeat_period_s),
        f"{path}.heartbeat_period_s",
        0.001,
        60.0,
    )
    groups = {}
    # addresses may repeat across groups (checked by _check_layout); codes and bits may not
    for key, lo, hi, unique in (
        ("registers", 0, 0xFFFF, False),
        ("axis_registers", 0, 0xFF, False),
        ("commands", 1, 0xFFFF, True),
        ("global_commands", 1, 0xFFFF, True),
        ("status_bits", 0, 15, True),
        ("stand_status_bits", 0, 15, True),
    ):
        groups[key] = p.group(
            table.get(key, {}), f"{path}.{key}", getattr(base, key), lo, hi, unique
        )
    stand_map = StandMap(
        name=name,
        axes=p.axes(table.get("axes", {}), f"{path}.axes", base),
        word_order=word_order,
        unit_deg=float(unit),
        heartbeat_period_s=float(heartbeat),
        alarms=p.meanings(table["alarms"], f"{path}.alarms")
        if "alarms" in table
        else dict(base.alarms),
        exceptions=p.meanings(table["exceptions"], f"{path}.exceptions")
        if "exceptions" in table
        else dict(base.exceptions),
        **groups,
    )
    _check_layout(stand_map, where, path)
    return stand_map


_MAP_KEYS = (
    "name",
    "word_order",
    "unit_deg",
    "heartbeat_period_s",
    "registers",
    "axis_registers",
    "commands",
    "global_commands",
    "status_bits",
    "stand_status_bits",
    "alarms",
    "exceptions",
    "axes",
)


class _Parser:
    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, path: str, problem: str) -> ConfigError:
        return ConfigError(self.where, path, problem)

    def table(self, value: Any, path: str, known: Iterable[str]) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.fail(path, f"expected a table or a built-in map name, got {_kind(value)}")
        known = tuple(known)
        for key in value:
            if key not in known:
                raise self.fail(
                    f"{path}.{key}", f"unknown key (expected one of: {', '.join(known)})"
                )
        return value

    def string(self, value: Any, path: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(path, f"expected a non-empty string, got {_kind(value)}")
        return value

    def integer(self, value: Any, path: str, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(path, f"expected an integer, got {_kind(value)}")
        if not lo <= value <= hi:
            raise self.fail(path, f"expected a value in {lo} … {hi}, got {value}")
        return value

    def number(self, value: Any, path: str, lo: float, hi: float) -> float:
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise self.fail(path, f"expected a number, got {_kind(value)}")
        if not lo <= value <= hi:
            raise self.fail(path, f"expected a value in {lo:g} … {hi:g}, got {value}")
        return float(value)

    def boolean(self, value: Any, path: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(path, f"expected true or false, got {_kind(value)}")
        return value

    def group(self, value: Any, path: str, default: Any, lo: int, hi: int, unique: bool) -> Any:
        names = [f.name for f in dataclasses.fields(default)]
        table = self.table(value, path, names)
        changes = {k: self.integer(v, f"{path}.{k}", lo, hi) for k, v in table.items()}
        group = dataclasses.replace(default, **changes)
        seen: dict[int, str] = {}
        for name in names:
            number = getattr(group, name)
            if unique and number in seen:
                raise self.fail(f"{path}.{name}", f"{number} is already {seen[number]}")
            seen[number] = name
        return group

    def meanings(self, value: Any, path: str) -> dict[int, str]:
        if not isinstance(value, Mapping):
            raise self.fail(path, f'expected a table of code = "meaning", got {_kind(value)}')
        out = {}
        for key, text in value.items():
            if not (isinstance(key, str) and re.fullmatch(r"[0-9]{1,5}", key)
                    and 0 < int(key) <= 0xFFFF):
                raise self.fail(f"{path}.{key}", "expected a code 1 … 65535 as the key")
            out[int(key)] = self.string(text, f"{path}.{key}")
        return out

    def axes(self, value: Any, path: str, base: StandMap) -> tuple[AxisMap, ...]:
        table = self.table(value, path, AXIS_NAMES)
        axes = []
        for default in base.axes:
            name = default.name
            sub_path = f"{path}.{name}"
            sub = self.table(table.get(name, {}), sub_path, ("base", "continuous", "travel_deg"))
            axis_base = self.integer(sub.get("base", default.base), f"{sub_path}.base", 0, 0xFFFF)
            continuous = self.boolean(
                sub.get("continuous", default.continuous), f"{sub_path}.continuous"
            )
            travel = None
            if continuous:
                if "travel_deg" in sub:
                    raise self.fail(
                        f"{sub_path}.travel_deg", "a continuous axis has no travel limits"
                    )
            else:
                raw = sub.get("travel_deg", default.travel_deg)
                if raw is None:
                    raise self.fail(
                        f"{sub_path}.travel_deg",
                        "a limited axis needs travel_deg = [lowest, highest]",
                    )
                travel = self.travel(raw, f"{sub_path}.travel_deg")
            axes.append(AxisMap(name, axis_base, continuous, travel))
        return tuple(axes)

    def travel(self, value: Any, path: str) -> tuple[float, float]:
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise self.fail(path, f"expected [lowest, highest] in degrees, got {_kind(value)}")
        lo, hi = (self.number(v, path, -1e6, 1e6) for v in value)
        if not lo < hi:
            raise self.fail(path, f"expected lowest < highest, got [{lo:g}, {hi:g}]")
        return lo, hi


def _check_layout(m: StandMap, where: str, path: str) -> None:
    """Every register address in use once, within range, and each axis block readable in
    one request."""
    for kind, offsets, stand_regs in (
        ("holding", m.holding_offsets(), {"GLOBAL_COMMAND": m.registers.global_command}),
        (
            "input",
            m.input_offsets(),
            {
                "STAND_STATUS": m.registers.stand_status,
                "HEARTBEAT": m.registers.heartbeat,
                "FIRMWARE": m.registers.firmware,
            },
        ),
    ):
        used: dict[int, str] = {}

        def claim(
            address: int, what: str, key: str, used: dict[int, str] = used, kind: str = kind
        ) -> None:
            if address > 0xFFFF:
                raise ConfigError(where, key, f"{what} would be at {address:#06x}, beyond 0xffff")
            if address in used:
                raise ConfigError(
                    where,
                    key,
                    f"{kind} register {address:#06x} would be both {used[address]} and {what}",
                )
            used[address] = what

        for name, address in stand_regs.items():
            claim(address, name, f"{path}.registers.{name.lower()}")
        for axis in m.axes:
            for name, (offset, width) in offsets.items():
                for word in range(width):
                    claim(
                        axis.base + offset + word,
                        f"{axis.name} {name.upper()}",
                        f"{path}.axes.{axis.name}.base",
                    )
        _, count = _span(offsets.values())
        if count > MAX_READ:
            raise ConfigError(
                where,
                f"{path}.axis_registers",
                f"the {kind} registers of an "
                f"axis span {count} registers; one read covers at most {MAX_READ}",
            )


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return f"an array {value!r}"
    return f"{type(value).__name__} {value!r}"
