"""How a station config is read: each section a frozen dataclass, each key checked
against its field (unknown keys, types, choices, ranges in the field's metadata), every
error naming the file, the key path and what was expected; and written back as TOML.

A field's metadata: ``bounds(lo, hi)`` for a range, ``"check"`` for a value with its own
structure (called with the value, its key path and the file), ``"secret"`` to mask it when
written, ``"internal"`` for a field no file sets, and ``driver_table(group)`` for the
driver's own table of a device section (``[probe.NAME]``, validated by the driver's schema).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import math
import re
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from rig.devices import SERIAL_PATTERN
from rig.errors import ConfigError


def bounds(lo: float | None = None, hi: float | None = None) -> dict[str, float | None]:
    return {"min": lo, "max": hi}


def driver_table(group: str) -> dict[str, Any]:
    """The metadata of a device section's ``settings`` field: the section has a ``driver``
    key, and that driver's own table ([probe.NAME], [stand.NAME]) is validated by the
    schema of the driver of that entry-point ``group`` (rig.plugins)."""
    return {"internal": True, "driver_table": group}


def driver_name(value: str, path: str, where: str) -> None:
    if not re.fullmatch(r"[a-z][a-z0-9_-]{0,31}", value):
        raise ConfigError(
            where, path, f"expected a driver name (lower-case letters, digits, - and _), "
            f"got {value!r}"
        )


def probe_serial(value: str, path: str, where: str) -> None:
    if not SERIAL_PATTERN.fullmatch(value):
        raise ConfigError(where, path, f"expected a probe serial number PR-nnnnnn, got {value!r}")


def components(n: int) -> Any:
    """A check that an array has exactly ``n`` components (a vector of the simulator)."""

    def check(value: tuple, path: str, where: str) -> None:
        if len(value) != n:
            raise ConfigError(where, path, f"expected {n} components, got {len(value)}")

    return check


def section(cls: type, table: Mapping[str, Any], path: str, where: str = "command line") -> Any:
    """Validate ``table`` as the section dataclass ``cls``, as the loader would (for
    command-line options that override a section: errors name ``path`` and ``where``)."""
    return _build(cls, table, path, where)


def _build(cls: type, table: Any, path: str, where: str) -> Any:
    if not isinstance(table, Mapping):
        raise ConfigError(where, path, f"expected a table, got {_kind(table)}")
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    known = {f.name: f for f in fields if not f.metadata.get("internal")}
    driver_table = next((f for f in fields if f.metadata.get("driver_table")), None)
    if driver_table is not None:
        group = driver_table.metadata["driver_table"]
        table, settings = _driver_settings(cls, group, table, path, where)
    for key in table:
        if key not in known:
            raise ConfigError(
                where, _join(path, key), f"unknown key (expected one of: {', '.join(known)})"
            )
    kwargs = {
        name: _value(hints[name], table[name], _join(path, name), where, f.metadata)
        for name, f in known.items()
        if name in table
    }
    for name, value in kwargs.items():
        if check := known[name].metadata.get("check"):  # a value with its own structure
            check(value, _join(path, name), where)
    if driver_table is not None:
        kwargs[driver_table.name] = settings
    return cls(**kwargs)


def _driver_settings(
    cls: type, group: str, table: Mapping[str, Any], path: str, where: str
) -> tuple[Mapping[str, Any], Any]:
    """Split the driver's own table off ``table`` and validate it by the driver's schema
    (the driver is loaded through its entry point only when the section names one)."""
    from rig import plugins

    if "driver" not in table:
        return table, None
    name = table["driver"]
    key = _join(path, "driver")
    if not isinstance(name, str):
        raise ConfigError(where, key, f"expected a string, got {_kind(name)}")
    driver_name(name, key, where)
    try:
        plugin = plugins.find(group, name, f"{where}: {key}")
    except plugins.DriverMissing as exc:
        raise ConfigError(where, key, str(exc).removeprefix(f"{where}: {key}: ")) from None
    own = {f.name for f in dataclasses.fields(cls)}
    if name in own:
        raise ConfigError(where, key, f"a driver cannot be called {name!r}: that is a key")
    rest = {k: v for k, v in table.items() if k != name}
    if plugin.settings is None:
        if name in table:
            raise ConfigError(
                where, _join(path, name), f"driver {name!r} has no settings table of its own"
            )
        return rest, None
    return rest, _build(plugin.settings, table.get(name, {}), _join(path, name), where)


def _value(hint: Any, value: Any, path: str, where: str, meta: Mapping[str, Any]) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        # TOML has no null: an optional key is simply left out. Try each alternative.
        alternatives = [a for a in args if a is not type(None)]
        errors = []
        for alt in alternatives:
            try:
                return _value(alt, value, path, where, meta)
            except ConfigError as exc:
                errors.append(exc.problem)
        raise ConfigError(where, path, " or ".join(errors))
    if origin is Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(where, path, f"expected one of {choices}, got {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, path, where)
    if origin is tuple and args[1:] == (...,):
        # a TOML array, or the tuple a validated section already holds (revalidated)
        if not isinstance(value, list | tuple):
            raise ConfigError(where, path, f"expected an array, got {_kind(value)}")
        return tuple(_value(args[0], v, f"{path}[{i}]", where, meta) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(where, path, f"expected a table, got {_kind(value)}")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(where, path, f"expected true or false, got {_kind(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(where, path, f"expected an integer, got {_kind(value)}")
        return _check_range(value, path, where, meta)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(where, path, f"expected a number, got {_kind(value)}")
        if isinstance(value, int) and abs(value) > 2**53:  # float() would round or overflow
            raise ConfigError(where, path, f"expected a number, got {value} (too large)")
        if not math.isfinite(value):
            raise ConfigError(where, path, f"expected a finite number, got {value}")
        return _check_range(float(value), path, where, meta)
    if hint is datetime.date:
        if isinstance(value, datetime.date) and not isinstance(value, datetime.datetime):
            return value
        if isinstance(value, str):
            with contextlib.suppress(ValueError):
                return datetime.date.fromisoformat(value)
        raise ConfigError(where, path, f"expected a date YYYY-MM-DD, got {_kind(value)}")
    if hint in (str, Path):
        if not isinstance(value, str):
            raise ConfigError(where, path, f"expected a string, got {_kind(value)}")
        return hint(value)
    raise TypeError(f"config field {path} has an unsupported type {hint!r}")  # a bug, not input


def _check_range(value: float, path: str, where: str, meta: Mapping[str, Any]) -> Any:
    lo, hi = meta.get("min"), meta.get("max")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(where, path, f"expected a value in {lo} … {hi}, got {value}")
    return value


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return f"{type(value).__name__} {value!r}"


def to_toml(config: Any) -> str:
    """The effective configuration as station.toml text (unset optional keys commented
    out, secrets masked), so a user sees every setting and its current value; ``loads``
    reads it back."""
    lines: list[str] = []
    _emit(config, "", lines)
    return "\n".join(lines).strip() + "\n"


def _emit(section: Any, path: str, lines: list[str]) -> None:
    tables = []
    if path:
        lines += ["", f"[{path}]"]
    for f in dataclasses.fields(section):
        if f.metadata.get("driver_table") and getattr(section, f.name) is not None:
            tables.append((section.driver, getattr(section, f.name)))  # [probe.NAME]
            continue
        if f.metadata.get("internal"):
            continue
        value = getattr(section, f.name)
        if dataclasses.is_dataclass(value) or isinstance(value, dict):
            tables.append((f.name, value))
        elif value is None:
            lines.append(f"# {f.name} =  (not set)")
        elif mask := f.metadata.get("secret"):  # shown, never its credentials
            lines.append(f"{f.name} = {_toml_value(mask(value))}")
        else:
            lines.append(f"{f.name} = {_toml_value(value)}")
    for name, value in tables:
        sub = _join(path, name)
        if isinstance(value, dict):
            lines += ["", f"[{sub}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in value.items()]
        else:
            _emit(value, sub, lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, datetime.date):
        return value.isoformat()  # a TOML date
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'
