"""One RS-485 bus, two devices: the stand (device 1) and the thermal sleeve (device 2) share
one client on one serial port (rig.bus), one request at a time, and the sleeve's keepalive
gets its turn in the stand's waits.

Byte-exact on a pty played by a script (RTU frames, CRC computed bit by bit); the watchdog
on the simulated bench's one RTU bus, on the virtual clock."""

import dataclasses
import threading

import pytest
import serial

from calib.frames import Pose
from rig import bus
from rig.clock import WallClock
from rig.config import SleeveConfig, StandConfig, StationConfig
from rig.errors import ConfigError
from rig.sim.bench import SimBench
from rig.sim.ptypair import PtyPair
from rig.sleeve import ModbusSleeve
from rig.stand.driver import SUPERVISE_S, ModbusStand, open_stand
from tests.rig.test_stand_wire import crc

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load


class ScriptedBus:
    """The far end of the line: expects each frame exactly and answers it (None: silence).
    ``heard[i]`` is set when the i-th expected frame has arrived."""

    def __init__(self, script: list[tuple[str, str | None]]) -> None:
        self.script = [(_hex(q), None if r is None else _hex(r)) for q, r in script]
        self.received: list[bytes] = []
        self.heard = [threading.Event() for _ in script]
        self.pty = PtyPair("scripted-bus")
        self.line = serial.Serial(self.pty.device_path, 115200, timeout=5)
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        for i, (request, reply) in enumerate(self.script):
            data = self.line.read(len(request))
            self.received.append(data)
            self.heard[i].set()
            if len(data) < len(request):
                return
            if reply is not None:
                self.line.write(reply)

    def close(self) -> None:
        self._thread.join(timeout=10)
        self.line.close()
        self.pty.close()

    @property
    def expected(self) -> list[bytes]:
        return [q for q, _ in self.script]


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def rtu(frame: str) -> str:
    return crc(frame.replace(" ", ""))


STAND_FIRMWARE = (rtu("01 04 0002 0001"), rtu("01 04 02 0203"))
# FIRMWARE, MAX_HEAT, MAX_COOL: 1.3, 5.00 and 2.00 °C/min
SLEEVE_FIRMWARE = (rtu("02 04 0003 0003"), rtu("02 04 06 0103 01f4 00c8"))


def on_the_line(line: ScriptedBus, **stand) -> tuple[StandConfig, SleeveConfig]:
    # a reply takes milliseconds; the lost one costs one timeout of wall time
    link = dict(transport="rtu", serial_port=line.pty.client_path, parity="N", timeout_s=1.0,
                retry_backoff_s=0.0)
    return (StandConfig(**link, **stand),  # type: ignore[arg-type]
            SleeveConfig(present=True, **link))  # type: ignore[arg-type]


def test_a_sleeve_request_between_two_stand_requests_on_one_port():
    line = ScriptedBus([
        STAND_FIRMWARE,
        SLEEVE_FIRMWARE,
        (rtu("01 04 0001 0001"), rtu("01 04 02 002a")),  # the stand's HEARTBEAT: 42
        (rtu("02 04 0000 0001"), rtu("02 04 02 0a28")),  # the sleeve's AIR: 26.00 °C
        (rtu("01 04 0001 0001"), rtu("01 04 02 002b")),
    ])
    stand_config, sleeve_config = on_the_line(line)
    try:
        # pyserial locks the port: a second client on it could not even open it
        with ModbusStand(stand_config, WallClock()) as stand, \
                ModbusSleeve(sleeve_config, WallClock()) as sleeve:
            assert stand._bus is sleeve._bus
            assert (stand.firmware, sleeve.firmware) == ("2.3", "1.3")
            assert (stand.heartbeat(), sleeve.air_c(), stand.heartbeat()) == (42, 26.0, 43)
    finally:
        line.close()
    assert line.received == line.expected


def test_the_stand_keeps_the_line_through_its_retries():
    # the stand's reply is lost; the sleeve asks meanwhile and waits until the stand's
    # retry is answered: never a frame of the other device between an attempt and its retry
    line = ScriptedBus([
        STAND_FIRMWARE,
        SLEEVE_FIRMWARE,
        (rtu("01 04 0001 0001"), None),
        (rtu("01 04 0001 0001"), rtu("01 04 02 0007")),
        (rtu("02 04 0000 0001"), rtu("02 04 02 fc18")),  # −10.00 °C
    ])
    stand_config, sleeve_config = on_the_line(line, retries=1)
    air: list[float] = []
    try:
        with ModbusStand(stand_config, WallClock()) as stand, \
                ModbusSleeve(sleeve_config, WallClock()) as sleeve:
            asks = threading.Thread(target=lambda: (line.heard[2].wait(5),
                                                    air.append(sleeve.air_c())))
            asks.start()
            assert stand.heartbeat() == 7
            asks.join(timeout=10)
    finally:
        line.close()
    assert line.received == line.expected
    assert air == [-10.0]


def test_devices_on_one_port_share_its_line_settings_and_need_their_own_ids():
    port = "/dev/ttyUSB-not-opened"
    stand = StandConfig(transport="rtu", serial_port=port)
    line = bus.attach(stand, "station.toml", "stand")
    try:
        with pytest.raises(ConfigError, match=r"station.toml: sleeve.baudrate: 9600 differs "
                           r"from stand.baudrate 115200: the devices on one RS-485 bus"):
            bus.attach(SleeveConfig(transport="rtu", serial_port=port, baudrate=9600),
                       "station.toml", "sleeve")
        with pytest.raises(ConfigError, match=r"sleeve.device_id: 1 is stand.device_id on the "
                           r"same bus"):
            bus.attach(SleeveConfig(transport="rtu", serial_port=port, device_id=1),
                       "station.toml", "sleeve")
        sleeve = bus.attach(SleeveConfig(transport="rtu", serial_port=port), "station.toml",
                            "sleeve")
        assert sleeve is line and line.devices == [("stand", 1), ("sleeve", 2)]
        other = bus.attach(SleeveConfig(transport="rtu", serial_port=port + "2"),
                           "station.toml", "sleeve")
        assert other is not line
        other.release("sleeve", 2)
        line.release("sleeve", 2)
    finally:
        line.release("stand", 1)
    assert bus.attach(stand, "station.toml", "stand") is not line  # the last one closed it
    bus.attach(stand, "station.toml", "stand").release("stand", 1)


def test_the_sleeve_stays_on_through_a_long_stand_move():
    # the bench serves both devices on one RTU bus (its TCP port is a gateway to the same
    # devices: the thermal runs of tests/procedures share it)
    with SimBench(rtu=True, modbus_port=None, time_scale=0.0) as bench:
        config, clock = bench.station_config("rtu"), bench.clock
        with open_stand(config, clock) as stand:
            stand.home()
        # azimuth at 1 °/s from now on (a driver reads SPEED when it opens): minutes a move
        bench.stand.axes[0].speed = round(1.0 / bench.stand.map.unit_deg)
        with open_stand(config, clock) as stand, ModbusSleeve(config.sleeve, clock) as sleeve:
            assert stand._bus is sleeve._bus  # type: ignore[attr-defined]
            sleeve.set_setpoint(60.0)
            sleeve.run()
            start = clock.now()
            stand.move_to(Pose(100.0, 0.0, 0.0))
            moved_s = clock.now() - start
            watchdog_s = bench.sleeve.settings.watchdog_s
            assert moved_s > 3 * watchdog_s
            assert bench.sleeve.running and bench.sleeve.stats.watchdog_trips == 0
            # a keepalive every keepalive_s of the move (at the stand's next look, at most
            # SUPERVISE_S later), none more often
            every_s = config.sleeve.keepalive_s
            assert moved_s // (every_s + SUPERVISE_S) <= sleeve.keepalives <= moved_s / every_s
            # without its keepalive the same move starves it: the watchdog holds it off
            bus.forget(sleeve.keepalive)
            stand.move_to(Pose(50.0, 0.0, 0.0))
            assert not sleeve.status().running and bench.sleeve.stats.watchdog_trips == 1


def test_the_simulated_bench_refuses_one_id_for_both_devices():
    base = StationConfig()
    config = dataclasses.replace(base, sleeve=dataclasses.replace(base.sleeve, device_id=1))
    with pytest.raises(ConfigError, match=r"sleeve.device_id: 1 is stand.device_id too"):
        SimBench(config)


def test_behind_one_tcp_gateway_the_stand_and_the_sleeve_share_one_connection():
    with SimBench(time_scale=0.0) as bench:
        config, clock = bench.config, bench.clock
        assert (config.sleeve.host, config.sleeve.port) == (config.stand.host, config.stand.port)
        with open_stand(config, clock) as stand, ModbusSleeve(config.sleeve, clock) as sleeve:
            assert stand._bus is sleeve._bus  # type: ignore[attr-defined]
            assert sleeve.endpoint == f"modbus-tcp {config.stand.host}:{config.stand.port} device 2"
            assert (sleeve.air_c(), stand.firmware, sleeve.firmware) == (25.0, "2.3", "1.3")
