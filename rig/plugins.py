"""Where the installed device drivers are found: entry points in the groups ``rig.probes``
and ``rig.stands`` (``importlib.metadata``), the built-in drivers registered the same way.

What a driver must offer is ``rig.drivers``; this module knows only names and entry points,
so the station config can validate a driver's own table without importing the devices.
"""

from __future__ import annotations

import contextlib
import importlib.metadata as md
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from rig.errors import BadInput

PROBE_GROUP = "rig.probes"


STAND_GROUP = "rig.stands"


DEFAULT_PROBE = "inc3am"


DEFAULT_STAND = "modbus"


# where the built-in drivers are, should an install's metadata predate their entry points
# (an editable install made before they were added: `pip install -e .` again fixes it)
BUILT_IN = {
    PROBE_GROUP: {DEFAULT_PROBE: "rig.probe.plugin:DRIVER"},
    STAND_GROUP: {DEFAULT_STAND: "rig.stand.plugin:DRIVER"},
}


KIND = {PROBE_GROUP: "probe", STAND_GROUP: "stand"}


class DriverMissing(BadInput):
    """No installed driver has that name, or it failed to load."""


@dataclass(frozen=True)
class Installed:
    """One driver as installed: where it comes from and the package that provides it."""

    group: str
    name: str
    value: str  # "module:object"
    package: str  # the distribution, "bench-rig"
    version: str
    load: Callable[[], Any]
    note: str = ""  # why it is not loaded from its entry point, if it is not

    def describe(self) -> str:
        kind = KIND[self.group]
        return f"{kind} driver {self.name!r} ({self.value} from {self.package} {self.version})"


# drivers known to this process only (``registered``), by group: name → "module:object"
_REGISTERED: dict[str, dict[str, str]] = {PROBE_GROUP: {}, STAND_GROUP: {}}


@contextlib.contextmanager
def registered(group: str, drivers: Mapping[str, str]) -> Iterator[None]:
    """While the context lasts, ``drivers`` (name → "module:object", the module
    importable) are drivers of ``group`` in this process, as if installed: a driver in
    development tried without an install, the tests' drivers broken on purpose
    (``tests/plugins/rig-probe-broken``). A name an installed package has is refused."""
    clash = sorted(set(drivers) & set(installed(group)))
    if clash:
        raise ValueError(f"{KIND[group]} driver(s) {', '.join(clash)} are installed already")
    _REGISTERED[group].update(drivers)
    try:
        yield
    finally:
        for name in drivers:
            _REGISTERED[group].pop(name, None)


def installed(group: str) -> dict[str, Installed]:
    """The drivers of ``group`` installed, by name (a name two packages claim is refused
    when it is used, naming both), and those ``registered`` in this process."""
    found: dict[str, Installed] = {}
    clashes: dict[str, list[str]] = {}
    for ep in md.entry_points(group=group):
        dist = ep.dist
        package = dist.name if dist is not None else "?"
        version = dist.version if dist is not None else "?"
        entry = Installed(group, ep.name, ep.value, package, version, ep.load)
        if ep.name in found and found[ep.name].value != ep.value:
            clashes.setdefault(ep.name, [found[ep.name].package]).append(package)
        found[ep.name] = entry
    for name, packages in clashes.items():
        found[name] = Installed(
            group, name, "", " and ".join(packages), "?", _clash(group, name, packages)
        )
    for name, value in _REGISTERED[group].items():
        found.setdefault(name, Installed(group, name, value, "(registered in this process)",
                                         "-", _import(value)))
    for name, value in BUILT_IN[group].items():
        if name not in found:
            from rig import __version__

            found[name] = Installed(
                group, name, value, "bench-rig", __version__, _import(value),
                note="entry point missing from the install's metadata: pip install -e . again",
            )
    return found


def _import(value: str) -> Callable[[], Any]:
    def load() -> Any:
        return md.EntryPoint("", value, "").load()

    return load


def _clash(group: str, name: str, packages: list[str]) -> Callable[[], Any]:
    def load() -> Any:
        raise DriverMissing(
            f"{KIND[group]} driver {name!r} is registered by more than one package "
            f"({', '.join(packages)}): uninstall all but one"
        )

    return load


_LOADED: dict[tuple[str, str, str], Any] = {}


def find(group: str, name: str, where: str = "station config") -> Any:
    """The plugin object of driver ``name`` in ``group``; ``DriverMissing`` naming the
    package to install (``rig-probe-<name>`` by convention) or the failure to load it."""
    kind = KIND[group]
    drivers = installed(group)
    entry = drivers.get(name)
    if entry is None:
        have = ", ".join(sorted(drivers)) or "none"
        raise DriverMissing(
            f"{where}: no {kind} driver {name!r} is installed (installed: {have}); install "
            f"the package that provides it (by convention `pip install rig-{kind}-{name}`)"
        )
    key = (group, name, entry.value)
    if key in _LOADED:
        return _LOADED[key]
    try:
        plugin = entry.load()
    except DriverMissing:
        raise
    except Exception as exc:  # an import error, a syntax error: the plugin's, said whose
        raise DriverMissing(
            f"{where}: {entry.describe()} failed to load: {type(exc).__name__}: {exc}; "
            f"reinstall {entry.package} or remove it"
        ) from exc
    problems = [a for a in ("name", "title", "settings", "open", "endpoint")
                if not hasattr(plugin, a)]
    if problems or getattr(plugin, "name", name) != name:
        why = (f"lacks {', '.join(problems)}" if problems
               else f"calls itself {plugin.name!r}, not {name!r}")
        raise DriverMissing(
            f"{where}: {entry.describe()} is not a rig {kind} driver: it {why}; see "
            "rig.drivers for what the entry point must load"
        )
    _LOADED[key] = plugin
    return plugin
