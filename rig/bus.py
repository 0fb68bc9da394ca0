"""One Modbus client per bus, shared by the devices on it.

The thermal sleeve sits on the stand's RS-485 bus as device 2 (thermal-sleeve-modbus.md):
one serial port, one line, so one client and one request at a time — two clients on one
port would be two writers on one line, each able to read the other's replies. ``attach``
gives a device driver the bus its config names: the same ``Bus`` for every device on one
serial port, or behind one TCP gateway (host, port and framing), opened with the first
device and closed with the last. ``Bus.turn`` holds the line for one request and its
retries, with the asking device's own timeout.

The sleeve must be heard within its 30 s watchdog while it runs, whatever the station is
busy with: it registers a keepalive (``keep_alive``) and ``give_turn`` runs every
keepalive that is due. The stand driver calls it in its waits — every look at a move,
every poll of a homing — so a long move gives the sleeve its turn between the stand's
requests instead of starving it.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from pymodbus import FramerType
from pymodbus.client import ModbusSerialClient, ModbusTcpClient

from rig.errors import ConfigError

if TYPE_CHECKING:
    from rig.config import SleeveConfig, StandConfig

    DeviceConfig = StandConfig | SleeveConfig

LINE_SETTINGS = ("baudrate", "parity", "stopbits")  # what the devices on one RS-485 line share


def endpoint(config: DeviceConfig) -> str:
    """How a device is reached, for messages: ``modbus-tcp 127.0.0.1:502``."""
    if config.transport == "rtu":
        frame = f"8{config.parity}{config.stopbits}"
        return f"modbus-rtu {config.serial_port} {config.baudrate} {frame}"
    kind = "modbus-tcp" if config.transport == "tcp" else "modbus-rtu-over-tcp"
    return f"{kind} {config.host}:{config.port}"


def _key(config: DeviceConfig, where: str, section: str) -> tuple:
    if config.transport == "rtu":
        if not config.serial_port:
            raise ConfigError(
                where, f"{section}.serial_port", "transport 'rtu' needs a serial port"
            )
        return ("rtu", config.serial_port)
    return (config.transport, config.host, config.port)


def _client(config: DeviceConfig) -> ModbusTcpClient | ModbusSerialClient:
    # retries=0: the drivers retry themselves, knowing which faults are transient
    common = {"timeout": config.timeout_s, "retries": 0}
    if config.transport == "tcp":
        return ModbusTcpClient(config.host, port=config.port, **common)
    if config.transport == "rtu-over-tcp":
        return ModbusTcpClient(config.host, port=config.port, framer=FramerType.RTU, **common)
    return ModbusSerialClient(
        config.serial_port,
        baudrate=config.baudrate,
        bytesize=8,
        parity=config.parity,
        stopbits=config.stopbits,
        **common,
    )


class Bus:
    """One link and the devices on it (``attach`` makes and shares them)."""

    def __init__(self, key: tuple, config: DeviceConfig, section: str) -> None:
        self.key, self.endpoint = key, endpoint(config)
        self.client = _client(config)
        self._line = {name: getattr(config, name) for name in LINE_SETTINGS}
        self._line_from = section
        self._lock = threading.RLock()  # re-entered by a driver's request inside its own
        self.devices: list[tuple[str, int]] = []  # (config section, device id), one per user

    @contextlib.contextmanager
    def turn(self, timeout_s: float) -> Iterator[ModbusTcpClient | ModbusSerialClient]:
        """The line for one request and its retries, waiting ``timeout_s`` (wall) for each
        reply. pymodbus reads the client's timeout at every receive, so each device's own
        timeout holds on the shared client."""
        with self._lock:
            self.client.comm_params.timeout_connect = timeout_s
            yield self.client

    def connect(self) -> bool:
        with self._lock:
            return bool(self.client.connect())

    def reset(self) -> None:
        """Drop a lost connection; the next request reconnects."""
        with self._lock:
            self.client.close()

    def release(self, section: str, device_id: int) -> None:
        """A device is done with the bus; the last one closes it."""
        with _registry_lock:
            if (section, device_id) in self.devices:
                self.devices.remove((section, device_id))
            if not self.devices and _buses.get(self.key) is self:
                del _buses[self.key]
                with self._lock:
                    self.client.close()

    def _join(self, config: DeviceConfig, where: str, section: str) -> None:
        if config.transport == "rtu":
            for name, value in self._line.items():
                if getattr(config, name) != value:
                    raise ConfigError(
                        where, f"{section}.{name}",
                        f"{getattr(config, name)!r} differs from {self._line_from}.{name} "
                        f"{value!r}: the devices on one RS-485 bus ({config.serial_port}) "
                        "share its line settings",
                    )
        for other, device_id in self.devices:
            if other != section and device_id == config.device_id:
                raise ConfigError(
                    where, f"{section}.device_id",
                    f"{device_id} is {other}.device_id on the same bus ({self.endpoint}): "
                    "each device on a bus needs its own id",
                )
        self.devices.append((section, config.device_id))


_buses: dict[tuple, Bus] = {}
_registry_lock = threading.Lock()


def attach(config: DeviceConfig, where: str, section: str) -> Bus:
    """The bus ``config`` names, shared with the devices already on it (not yet
    connected: ``Bus.connect``). Line settings that differ from theirs, or an id one of
    them has, are config errors naming ``where`` and ``section``."""
    key = _key(config, where, section)
    with _registry_lock:
        bus = _buses.get(key)
        if bus is None:
            bus = _buses[key] = Bus(key, config, section)
        bus._join(config, where, section)
        return bus


_keepalives: list[Callable[[], None]] = []
_keepalive_lock = threading.Lock()
_giving = threading.local()  # a keepalive's own requests never give turns again


def keep_alive(tick: Callable[[], None]) -> None:
    """Run ``tick`` at every ``give_turn`` (it sends only when it is due) until ``forget``."""
    with _keepalive_lock:
        if tick not in _keepalives:
            _keepalives.append(tick)


def forget(tick: Callable[[], None]) -> None:
    with _keepalive_lock:
        if tick in _keepalives:
            _keepalives.remove(tick)


def give_turn() -> None:
    """Let every registered keepalive send what is due (the stand driver's waits)."""
    if getattr(_giving, "active", False):
        return
    with _keepalive_lock:
        ticks = list(_keepalives)
    _giving.active = True
    try:
        for tick in ticks:
            tick()
    finally:
        _giving.active = False
