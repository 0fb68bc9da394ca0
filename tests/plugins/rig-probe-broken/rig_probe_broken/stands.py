"""A stand plugin with its own simulator (``--sim``), broken on purpose: an RS-3 over
Modbus TCP whose driver reads its pose back in radians."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from calib.frames import Pose
from rig.sim.bus_server import BusServer
from rig.sim.stand import SimStand
from rig.stand.driver import ModbusStand
from rig.stand.map import parse_map


class SimRS3:
    """A ``rig.drivers.SimStandDevice``: the bench's RS-3 mechanics on its own Modbus TCP
    server, the World's orientation source."""

    interface = "tcp"

    def __init__(self, world: Any, config: Any, clock: Any) -> None:
        self.mechanics = SimStand(clock, config.sim.stand, parse_map(config.stand.map,
                                                                     config.source))
        self.mechanics.attach_to(world)
        self.server = BusServer({config.stand.device_id: self.mechanics}, tcp_port=0)
        self.endpoint = ""

    def start(self) -> SimRS3:
        self.server.start()
        self.endpoint = f"{self.server.host}:{self.server.tcp_port}"
        return self

    def stop(self) -> None:
        self.server.stop()

    def stand_config(self, base: Any) -> Any:
        return dataclasses.replace(base, transport="tcp", host=self.server.host,
                                   port=self.server.tcp_port)

    def true_pose(self) -> Pose:
        return self.mechanics.true_pose()


class _Radians(ModbusStand):
    def _pose(self, axes: Any) -> Pose:
        p = super()._pose(axes)
        return Pose(*(math.radians(a) for a in (p.azimuth_deg, p.inclination_deg,
                                                p.toolface_deg)))


class RadiansPlugin:
    name = "rs3-radians"
    title = "RS-3 over Modbus TCP, broken on purpose: its read-back in radians"
    settings = None

    def endpoint(self, config: Any) -> str:
        return f"modbus tcp {config.host}:{config.port}"

    def open(self, config: Any, clock: Any) -> ModbusStand:
        return _Radians(config.stand, clock)

    def simulate(self, world: Any, config: Any, clock: Any) -> SimRS3:
        return SimRS3(world, config, clock)


RADIANS = RadiansPlugin()
