"""Device drivers as plugins: what a driver's entry point must load.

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
Where installed drivers are found is ``rig.plugins``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

from rig.errors import BadInput
from rig.plugins import PROBE_GROUP, STAND_GROUP, find

if TYPE_CHECKING:
    from calib.model import ProbeCoefficients
    from rig.clock import Clock
    from rig.config import ProbeConfig, StandConfig, StationConfig
    from rig.devices import Probe, Stand
    from rig.sim.world import World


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

    def set_counter(self, value: int) -> None:
        """Optional: the next sample's counter is ``value`` (modulo the device's own
        counter): the kit's windows past a wrap without streaming a whole counter period
        first (P8; without it the kit streams past one)."""


class SimStandDevice(SimDevice, Protocol):
    """A stand plugin's simulator: the World's orientation source (``World.attach``: the
    simulated probe feels its true angles) on a real line."""

    def stand_config(self, base: StandConfig) -> StandConfig:
        """The station's stand config pointed at this simulator."""

    def true_pose(self) -> Any:
        """Where the simulated stand truly is (a ``calib.frames.Pose``; the kit's S1)."""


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

    def certificate(self, serial: str, dip_deg: float, total_field_ut: float) -> ProbeCoefficients:
        """Optional: the certificate of its simulated probe with this serial — the exact
        coefficients of the simulator's truth, as a calibration lab issues them for a
        master probe — so that ``rig qualify --sim`` can qualify with it."""


class StandPlugin(Protocol):
    """What a ``rig.stands`` entry point loads."""

    name: str
    title: str
    settings: type | None

    def endpoint(self, config: StandConfig) -> str: ...

    def open(self, config: StationConfig, clock: Clock) -> Stand: ...

    def simulate(self, world: World, config: StationConfig, clock: Clock) -> SimStandDevice:
        """Optional: its simulator on ``world`` for ``--sim`` (the built-in Modbus stand's is
        the bench's own RS-3). ``clock`` is the devices' view of the bench's clock."""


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
