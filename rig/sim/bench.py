"""The simulated bench: everything a dry run needs, started together and torn down
together (a context manager: whatever happens inside, every server stops).

One clock, one ``World``, and the components
that serve the simulated devices on real protocols: the stand and the thermal sleeve as
devices 1 and 2 of one Modbus bus (``[stand] device_id``, ``[sleeve] device_id``) — RTU
on a pty pair, and/or Modbus TCP on 127.0.0.1 as a gateway to that bus: one port, both
devices behind it — and the probe (CANopen on a python-can bus — ``virtual``, in-process,
by default — or the serial protocol on a pty, as ``probe.interface`` says). A component
is anything with ``start()`` and ``stop()``; they start in list order and stop in
reverse. ``bench.config`` is the station config pointed at the bench's endpoints, so the
real drivers connect to it unchanged.

A stand other than the built-in RS-3 (``[stand] driver``) brings its own simulator
(``rig.drivers.SimStandDevice``, its plugin's ``simulate``), as a probe does; the sleeve
is then on a bus of its own.

The clock: in-process (``rig eol --sim``, ``rig serve --sim``, the tests) a
``VirtualClock`` paced by ``config.sim.time_scale`` (0: unpaced), whose time passes only
while the station waits; the station uses ``bench.clock``, the simulated devices its
``devices`` view. A bench served to other processes (``rig sim``) is given a
``ScaledClock``: those processes keep their own clocks, so it has to run on wall time.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from rig import drivers, plugins
from rig.clock import Clock, VirtualClock
from rig.config import ProbeFaults, StandFaults, StationConfig
from rig.errors import ConfigError
from rig.prompts import Prompt
from rig.sim.bus_server import BusServer
from rig.sim.sleeve import SimSleeve
from rig.sim.stand import SimStand
from rig.sim.world import EarthField, World
from rig.stand.map import parse_map


class Component(Protocol):
    def start(self) -> None: ...

    def stop(self) -> None: ...


@dataclass(frozen=True)
class Endpoint:
    kind: str  # "modbus-tcp", "modbus-rtu", "probe-can", "probe-serial"
    address: str  # "127.0.0.1:5020", "/dev/pts/4"

    def __str__(self) -> str:
        return f"{self.kind} {self.address}"


class SimBench:
    def __init__(
        self,
        config: StationConfig | None = None,
        *,
        modbus_port: int | None = 0,
        rtu: bool = False,
        time_scale: float | None = None,
        stand_faults: StandFaults | None = None,
        probe_interface: str | None = None,
        probe_serial: str | None = None,
        probe_faults: ProbeFaults | None = None,
        can_interface: str = "virtual",
        can_channel: str | None = None,
        clock: Clock | None = None,
    ) -> None:
        """``modbus_port``: the TCP port (0: a free one; None: no TCP); ``rtu``: also serve
        RTU on a pty; ``time_scale`` and ``stand_faults`` override the config's ``[sim]``.
        The probe: ``probe_interface`` ("can" or "serial") overrides ``probe.interface``,
        ``probe_serial`` and ``probe_faults`` the config's ``[sim.probe]``; on CAN it is
        served on ``can_interface`` (a python-can interface) and ``can_channel``. ``clock``:
        the bench's clock (default: a ``VirtualClock`` paced by the time scale)."""
        self.base_config = config = config or StationConfig()
        if clock is None:
            clock = VirtualClock(config.sim.time_scale if time_scale is None else time_scale)
        self.clock = clock
        # the devices follow the station's time; on a wall-time clock they share it
        devices_clock = clock.devices if isinstance(clock, VirtualClock) else clock
        site = config.earth  # the simulated site is the station's reference field, when given
        earth = {
            k: v for k in ("dip_deg", "total_field_ut") if (v := getattr(site, k)) is not None
        }
        self.world = World(devices_clock, earth=EarthField(**earth))
        self.stand_plugin: object | None = None  # a stand plugin's, when not the RS-3
        if config.stand.driver != plugins.DEFAULT_STAND:
            # another stand's simulator is its driver's (the plugin's simulate()), as a probe's
            plugin = drivers.stand(config.stand.driver)
            self.stand = drivers.simulator(plugin, "stand")(self.world, config, devices_clock)
            self.stand_plugin = plugin
        else:
            settings = config.sim.stand
            if stand_faults is not None:
                settings = dataclasses.replace(settings, faults=stand_faults)
            self.stand = SimStand(devices_clock, settings,
                                  parse_map(config.stand.map, config.source))
            self.stand.attach_to(self.world)
        probe_settings = config.sim.probe
        if probe_serial is not None:
            probe_settings = dataclasses.replace(probe_settings, serial=probe_serial)
        if probe_faults is not None:
            probe_settings = dataclasses.replace(probe_settings, faults=probe_faults)
        self._probe_config = config.probe
        if probe_interface is not None:
            self._probe_config = dataclasses.replace(config.probe, interface=probe_interface)
        # the probe's simulator is its driver's (rig.drivers: the plugin's simulate())
        plugin = drivers.probe(self._probe_config.driver)
        simulate = drivers.simulator(plugin, "probe")
        sim_config = dataclasses.replace(
            config, probe=self._probe_config,
            sim=dataclasses.replace(config.sim, probe=probe_settings),
        )
        self.probe = simulate(
            self.world, sim_config, can_interface=can_interface, can_channel=can_channel
        )
        # the thermal sleeve around the probe's seat (its air is what the probe feels)
        self.sleeve = SimSleeve(devices_clock, config.sim.sleeve, config.sim.probe.ambient_c)
        self.sleeve.attach_to(self.world)
        if self.stand_plugin is not None:
            # the plugin's stand is its own device: the sleeve gets a bus of its own
            self.sleeve_server = BusServer({config.sleeve.device_id: self.sleeve}, tcp_port=0)
            self.stand_server = self.stand  # started, stopped (and stopped by the kit) as one
            self.components: list[Component] = [self.stand, self.sleeve_server, self.probe]
        else:
            if config.sleeve.device_id == config.stand.device_id:
                raise ConfigError(
                    config.source, "sleeve.device_id",
                    f"{config.sleeve.device_id} is stand.device_id too: the simulated bench "
                    "serves both on one bus, where each needs its own id",
                )
            # the stand's server is its bus's: the sleeve is on it too
            self.stand_server = self.sleeve_server = BusServer(
                {config.stand.device_id: self.stand, config.sleeve.device_id: self.sleeve},
                tcp_port=modbus_port,
                rtu=rtu,
                baudrate=config.stand.baudrate,
            )
            self.components = [self.stand_server, self.probe]
        self._started: list[Component] = []
        # what the operator's hands do when a prompt with this key is confirmed (answered
        # with its first choice): e.g. qualification asks to turn the probe in its seat
        self.fixture_actions: dict[str, Callable[[], None]] = {
            "turn-probe-180": lambda: self.stand.turn_probe_in_seat(180.0),
        }
        self.actions_done: list[str] = []

    def prompt_answered(self, prompt: Prompt, answer: str) -> None:
        """The runner's answer hook: a confirmed prompt runs its fixture action."""
        action = self.fixture_actions.get(prompt.key)
        if action is not None and prompt.choices and answer == prompt.choices[0]:
            action()
            self.actions_done.append(prompt.key)

    def start(self) -> SimBench:
        try:
            for component in self.components:
                component.start()
                self._started.append(component)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        while self._started:
            self._started.pop().stop()

    def __enter__(self) -> SimBench:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def endpoints(self) -> list[Endpoint]:
        out = []
        if self.stand_plugin is not None:
            out.append(Endpoint(f"stand-{self.stand.interface}", self.stand.endpoint))
            return out
        if self.stand_server.tcp_port is not None:
            out.append(
                Endpoint("modbus-tcp", f"{self.stand_server.host}:{self.stand_server.tcp_port}")
            )
        if self.stand_server.rtu_path is not None:
            out.append(Endpoint("modbus-rtu", self.stand_server.rtu_path))
        return out

    @property
    def probe_endpoint(self) -> Endpoint:
        """Where the simulated probe is: ``probe-can virtual:<channel>`` (a python-can
        interface and channel) or ``probe-serial /dev/pts/N``."""
        return Endpoint(f"probe-{self.probe.interface}", self.probe.endpoint)

    @property
    def config(self) -> StationConfig:
        """The station config pointed at this bench (Modbus TCP if served, else RTU): the
        stand and the sleeve on its one bus."""
        tcp = getattr(self.stand_server, "tcp_port", None) is not None
        return self.station_config("tcp" if tcp else "rtu")

    def station_config(self, transport: str) -> StationConfig:
        base, server = self.base_config, self.stand_server
        if self.stand_plugin is not None:  # a plugin's simulator points the config itself
            sleeve_bus = self.sleeve_server
            return dataclasses.replace(
                base, stand=self.stand.stand_config(base.stand),
                probe=self.probe.probe_config(self._probe_config),
                sleeve=dataclasses.replace(base.sleeve, present=True, transport="tcp",
                                           host=sleeve_bus.host, port=sleeve_bus.tcp_port),
            )
        if transport == "tcp":
            if server.tcp_port is None:
                raise ValueError("this bench serves no Modbus TCP")
            stand = dataclasses.replace(
                base.stand, transport="tcp", host=server.host, port=server.tcp_port
            )
        elif transport == "rtu":
            if server.rtu_path is None:
                raise ValueError("this bench serves no Modbus RTU")
            # a pty takes no parity on some kernels: the simulated line runs 8N1
            stand = dataclasses.replace(
                base.stand, transport="rtu", serial_port=server.rtu_path, parity="N", stopbits=1
            )
        else:
            raise ValueError(f"unknown transport {transport!r}")
        probe = self.probe.probe_config(self._probe_config)
        link = ("transport", "host", "port", "serial_port", "baudrate", "parity", "stopbits")
        sleeve = dataclasses.replace(
            base.sleeve, present=True, **{key: getattr(stand, key) for key in link}
        )
        return dataclasses.replace(base, stand=stand, probe=probe, sleeve=sleeve)
