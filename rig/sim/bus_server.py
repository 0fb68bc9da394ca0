"""The simulated bus on the wire: pymodbus servers for the devices on it by their ids (the
stand as device 1, the thermal sleeve as device 2, as the sleeve's datasheet puts it on
the stand's RS-485 bus), Modbus RTU on a pty pair and/or Modbus TCP (a gateway to that
bus: one port, the devices behind it by id).

A pymodbus ``SimDevice`` per device id holds a register block for every address of its
map; its action hook passes each request to that device (``SimStand``, ``SimSleeve``,
which answer unknown addresses with exception 2 themselves), at the clock time of the
request. A request for an id no device has goes unanswered, as on a bus. The request
faults happen here: an exception reply instead of the execution, or a reply lost on its
way back.
"""

from __future__ import annotations

import asyncio
import functools
import threading
from typing import Protocol

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from rig.errors import DeviceError
from rig.sim.ptypair import PtyPair


class SimRegisters(Protocol):
    """A simulated Modbus device as the server serves it (``SimStand``, ``SimSleeve``)."""

    def register_extents(self) -> tuple[int, int]: ...
    def reply_delay(self) -> None: ...
    def request_fate(self) -> tuple[int, bool]: ...
    def read_input(self, address: int, count: int) -> list[int] | int: ...
    def read_holding(self, address: int, count: int) -> list[int] | int: ...
    def write(self, address: int, values: list[int]) -> int | None: ...


class _Wire:
    """One server's hooks into its devices: a SimDevice per device id, whose action passes
    each request to that device, and the reply filter."""

    def __init__(self, devices: dict[int, SimRegisters]) -> None:
        self.drop_reply = False
        self.devices = [self._device(device_id, sim) for device_id, sim in devices.items()]

    def _device(self, device_id: int, sim: SimRegisters) -> SimDevice:
        holding_end, input_end = sim.register_extents()
        bits = [SimData(0, values=[False] * 16, datatype=DataType.BITS)]
        # every address the map uses exists; the action answers the unknown ones with
        # exception 2 itself, so every request passes through it
        return SimDevice(
            id=device_id,
            simdata=(
                bits,
                list(bits),
                [SimData(0, count=holding_end, datatype=DataType.REGISTERS)],
                [SimData(0, count=input_end, datatype=DataType.REGISTERS)],
            ),
            action=functools.partial(self.action, sim),
        )

    async def action(
        self,
        sim: SimRegisters,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if values is None and function_code in (6, 16):
            return None  # pymodbus reads back what FC06 wrote, to echo it: leave it be
        sim.reply_delay()
        code, self.drop_reply = sim.request_fate()
        if code:
            return ExcCodes(code)
        if function_code == 4:
            result = sim.read_input(address, count)
        elif function_code == 3:
            result = sim.read_holding(address, count)
        elif function_code in (6, 16) and values is not None:
            result = sim.write(address, [int(v) for v in values])
        else:
            return ExcCodes.ILLEGAL_FUNCTION
        if isinstance(result, int):
            return ExcCodes(result)
        if result is not None:
            offset = address - start_address
            registers[offset : offset + count] = result
        return None

    def trace_packet(self, sending: bool, data: bytes) -> bytes:
        if sending and self.drop_reply:
            self.drop_reply = False
            return b""  # the reply is lost on the way (the request was executed)
        return data


class BusServer:
    """The devices on the wire by id (``devices``: id → device): Modbus TCP on ``host``
    (``tcp_port`` 0: a free port) and/or Modbus RTU on a pty pair, served from a background
    thread with its own event loop."""

    def __init__(
        self,
        devices: dict[int, SimRegisters],
        *,
        host: str = "127.0.0.1",
        tcp_port: int | None = 0,
        rtu: bool = False,
        baudrate: int = 115200,
    ) -> None:
        self.devices, self.host, self.baudrate = dict(devices), host, baudrate
        self._want_tcp, self._want_rtu, self._tcp_port = tcp_port is not None, rtu, tcp_port or 0
        self.tcp_port: int | None = None
        self.rtu_path: str | None = None  # the client's end of the pty pair
        self._pty: PtyPair | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    def start(self) -> None:
        if self._want_rtu:
            self._pty = PtyPair("sim-bus-pty")
        self._thread = threading.Thread(target=self._run, name="sim-bus-server", daemon=True)
        self._thread.start()
        self._ready.wait(timeout=30)
        if self._error is not None or not self._ready.is_set():
            self.stop()
            raise DeviceError(f"the simulated bus's server did not start: {self._error}")

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        finally:
            loop.close()

    async def _serve(self) -> None:
        self._stopping = asyncio.Event()
        servers = []
        try:
            if self._want_tcp:
                wire = _Wire(self.devices)
                tcp = ModbusTcpServer(
                    wire.devices,
                    address=(self.host, self._tcp_port),
                    ignore_missing_devices=True,
                    trace_packet=wire.trace_packet,
                )
                await tcp.serve_forever(background=True)
                servers.append(tcp)
                self.tcp_port = tcp.transport.sockets[0].getsockname()[1]  # type: ignore[union-attr]
            if self._pty is not None:
                wire = _Wire(self.devices)
                rtu = ModbusSerialServer(
                    wire.devices,
                    port=self._pty.device_path,
                    baudrate=self.baudrate,
                    parity="N",
                    stopbits=1,
                    ignore_missing_devices=True,
                    trace_packet=wire.trace_packet,
                )
                await rtu.serve_forever(background=True)
                servers.append(rtu)
                self.rtu_path = self._pty.client_path
        except Exception as exc:
            self._error = exc
        self._ready.set()
        if self._error is None:
            await self._stopping.wait()
        for server in servers:
            await server.shutdown()

    def stop(self) -> None:
        loop, stopping, thread = self._loop, self._stopping, self._thread
        if loop is not None and stopping is not None and thread is not None and thread.is_alive():
            loop.call_soon_threadsafe(stopping.set)
        if self._thread is not None:
            self._thread.join(timeout=10)
        if self._pty is not None:
            self._pty.close()
            self._pty = None

    def __enter__(self) -> BusServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
