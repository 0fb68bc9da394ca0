"""Device drivers as plugins: found by entry point, the built-in ones included.

A probe driver is an object registered in the entry-point group ``rig.probes``, a stand
driver one in ``rig.stands`` (``importlib.metadata``); ``[probe] driver = "NAME"`` and
``[stand] driver = "NAME"`` in station.toml choose one. The built-in INC-3AM and Modbus
drivers are registered the same way, in rig's own ``pyproject.toml``::

    [project.entry-points."rig.probes"]
    inc3am = "rig.probe.plugin:DRIVER"

What the object must offer is ``ProbePlugin`` / ``StandPlugin`` below; the device it opens
implements ``rig.devices.Probe`` / ``Stand`` (the contract, written down there), and
``rig devices conform`` checks that it does. Loading a plugin object must be cheap and
import nothing heavy: the station config loads it to validate the driver's own table.
"""

from __future__ import annotations

import importlib.metadata as md
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from rig.errors import BadInput

if TYPE_CHECKING:
    from rig.clock import Clock
    from rig.config import ProbeConfig, StandConfig, StationConfig
    from rig.devices import Probe, Stand
    from rig.sim.world import World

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


class SimDevice(Protocol):
    """A driver's simulator, as the simulated bench runs it (``SimBench``): started with
    the bench, stopped with it, on a real line (a pty, a socket, a virtual CAN bus)."""

    interface: str  # what kind of line: "serial", "can", "tcp"
    endpoint: str  # where it is once started: "/dev/pts/7"

    def start(self) -> Any: ...

    def stop(self) -> None: ...


class SimProbeDevice(SimDevice, Protocol):
    def probe_config(self, base: ProbeConfig) -> ProbeConfig:
        """The station's probe config pointed at this simulator (``base`` otherwise)."""

    def remove(self) -> None:
        """Take the probe off the line: from now on it is silent (the conformance kit's
        "no probe" case)."""

    def insert(self, serial: str | None = None) -> None:
        """Put it back (it boots)."""

    def fail_writes(self, on: bool) -> None:
        """While on, a calibration write is stored but then fails its check, so that the
        driver must roll it back (the conformance kit's rollback case)."""


class ProbePlugin(Protocol):
    """What a ``rig.probes`` entry point loads."""

    name: str  # as in [probe] driver = "…"; its table is [probe.<name>]
    title: str  # one line for `rig devices drivers`: "INC-3AM (CANopen or framed serial)"
    # the frozen dataclass [probe.<name>] is validated as (rig.config rules: defaults,
    # ranges in field metadata); None: the driver has no table of its own
    settings: type | None

    def endpoint(self, config: ProbeConfig) -> str:
        """Where the config says the probe is, for messages: "serial /dev/ttyUSB1"."""

    def detect_timeout_s(self, config: ProbeConfig) -> float:
        """Wall seconds to listen before a probe counts as absent."""

    def open(self, config: ProbeConfig, clock: Clock, *, require_present: bool = True) -> Probe:
        """A connected driver; ``ProbeTimeout`` if no probe answers (unless
        ``require_present`` is False: the line is opened and ``present()`` tells)."""

    def simulate(self, world: World, config: StationConfig, **options: Any) -> SimProbeDevice:
        """Its simulator on ``world`` (optional: without it, no ``--sim``). ``options``
        are the bench's extras a driver may use or ignore (``can_interface``…)."""


class StandPlugin(Protocol):
    """What a ``rig.stands`` entry point loads."""

    name: str
    title: str
    settings: type | None

    def endpoint(self, config: StandConfig) -> str: ...

    def open(self, config: StationConfig, clock: Clock) -> Stand: ...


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


def installed(group: str) -> dict[str, Installed]:
    """The drivers of ``group`` installed, by name (a name two packages claim is refused
    when it is used, naming both)."""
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


def probe(name: str, where: str = "station config") -> ProbePlugin:
    return find(PROBE_GROUP, name, where)


def stand(name: str, where: str = "station config") -> StandPlugin:
    return find(STAND_GROUP, name, where)


def simulator(plugin: Any, kind: str) -> Callable[..., Any]:
    """The plugin's ``simulate``, or a clear refusal: this driver cannot run ``--sim``."""
    simulate = getattr(plugin, "simulate", None)
    if simulate is None:
        raise BadInput(
            f"{kind} driver {plugin.name!r} brings no simulator (its plugin has no "
            "simulate()): run it on hardware, without --sim"
        )
    return simulate
