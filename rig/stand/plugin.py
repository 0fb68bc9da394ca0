"""The Modbus stand driver as a ``rig.stands`` plugin (entry point ``modbus``, registered
in rig's ``pyproject.toml``). Its settings are ``[stand]``'s own keys and ``[stand.map]``
(any register map); it has no ``[stand.modbus]`` table. Its simulator is the bench's
simulated RS-3 (``rig.sim.bench``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rig.clock import Clock
    from rig.config import StandConfig, StationConfig
    from rig.stand.driver import ModbusStand


class ModbusPlugin:
    name = "modbus"
    title = "Modbus TCP / RTU / RTU over TCP, any register map ([stand.map])"
    settings = None

    def endpoint(self, config: StandConfig) -> str:
        from rig.stand.driver import endpoint

        return endpoint(config)

    def open(self, config: StationConfig, clock: Clock) -> ModbusStand:
        from rig.stand.driver import open_stand

        return open_stand(config, clock)


DRIVER = ModbusPlugin()
