"""Byte-exact: what the driver puts on the wire and how it reads the stand's answers.

A raw socket plays the stand from a script of (expected request bytes, reply bytes), as in
pymeasure's protocol tests: Modbus TCP (MBAP header) and RTU framing over TCP (CRC)."""

import socket
import threading

import pytest

from calib.frames import Pose
from rig.clock import WallClock
from rig.config import StandConfig
from rig.stand.driver import ModbusStand
from rig.stand.errors import NoAnswer, StandAlarm

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load


class ScriptedStand:
    """Expects each request exactly and answers it with the prepared bytes (None: silence)."""

    def __init__(self, script: list[tuple[str, str | None]]) -> None:
        self.script = [(_hex(q), None if r is None else _hex(r)) for q, r in script]
        self.received: list[bytes] = []
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._conn: socket.socket | None = None
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        self._listener.settimeout(5)
        conn, _ = self._listener.accept()
        self._conn = conn
        conn.settimeout(5)
        for request, reply in self.script:
            data = b""
            while len(data) < len(request):
                chunk = conn.recv(len(request) - len(data))
                if not chunk:
                    return
                data += chunk
            self.received.append(data)
            if reply is not None:
                conn.sendall(reply)

    def close(self) -> None:
        self._thread.join(timeout=5)
        if self._conn is not None:
            self._conn.close()
        self._listener.close()

    @property
    def expected(self) -> list[bytes]:
        return [q for q, _ in self.script]


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def mbap(tid: int, pdu: str) -> str:
    """An MBAP header (transaction, protocol 0, length, unit 1) and the PDU."""
    body = _hex("01" + pdu)
    return f"{tid:04x}0000{len(body):04x}" + body.hex()


def crc(frame: str) -> str:
    """CRC-16/MODBUS, bit by bit (independent of pymodbus's table), low byte first."""
    c = 0xFFFF
    for b in _hex(frame):
        c ^= b
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
    return f"{frame}{c & 0xFF:02x}{c >> 8:02x}"


def axis_block(actual: int, status: int, alarm: int = 0) -> str:
    """FC04 reply data of an axis block: ACTUAL (int32), STATUS, ALARM_CODE, VELOCITY 0."""
    return f"040c{actual & 0xFFFFFFFF:08x}{status:04x}{alarm:04x}00000000"


READY_HOMED_INPOS = 0b1101
# FC03 reply of an axis's holding block: TARGET 0, SPEED 30000, ACCEL 60000, COMMAND 0,
# INPOS_WINDOW 10, INPOS_TIME 200 (the driver reads it once, for its move timeouts)
HOLDING = "03 12 00000000 00007530 0000ea60 0000 000a 00c8"
# FC04 FIRMWARE (0x0002, 1 register) → 0x0203, version 2.3: the first thing the driver asks
FIRMWARE = ("0001 0000 0006 01 04 0002 0001", "0001 0000 0005 01 04 02 0203")


def driver(stand: ScriptedStand, transport: str = "tcp", retries: int = 0) -> ModbusStand:
    config = StandConfig(transport=transport, host="127.0.0.1", port=stand.port, timeout_s=0.2,
                         retries=retries, retry_backoff_s=0.0, poll_interval_s=0.001)
    return ModbusStand(config, WallClock())


def test_a_move_on_the_wire_tcp():
    script = [
        FIRMWARE,
        # the whole azimuth block in one FC04: 0x0100, 6 registers
        ("0002 0000 0006 01 04 0100 0006",
         "0002 0000 000f 01 04 0c 00000000 000d 0000 00000000"),
        (mbap(3, "0402000006"), mbap(3, axis_block(0, READY_HOMED_INPOS))),
        (mbap(4, "0403000006"), mbap(4, axis_block(0, READY_HOMED_INPOS))),
    ]
    script += [(mbap(5 + i, f"03{base:04x}0009"), mbap(5 + i, HOLDING))
               for i, base in enumerate((0x0100, 0x0200, 0x0300))]
    script += [
        # FC16 TARGET azimuth 90000 = 0x00015F90, upper word first
        ("0008 0000 000b 01 10 0100 0002 04 0001 5f90", "0008 0000 0006 01 10 0100 0002"),
        # inclination −30000 = 0xFFFF8AD0
        (mbap(9, "10 0200 0002 04 ffff 8ad0"), mbap(9, "10 0200 0002")),
        (mbap(10, "10 0300 0002 04 0000 0000"), mbap(10, "10 0300 0002")),
        # FC06 GLOBAL_COMMAND (0x0010) = 1: start all axes at once; the reply echoes it
        ("000b 0000 0006 01 06 0010 0001", "000b 0000 0006 01 06 0010 0001"),
        # poll STAND_STATUS: ready, nothing moving
        (mbap(12, "0400000001"), mbap(12, "04020001")),
        (mbap(13, "0401000006"), mbap(13, axis_block(90_000, READY_HOMED_INPOS))),
        (mbap(14, "0402000006"), mbap(14, axis_block(-30_000, READY_HOMED_INPOS))),
        (mbap(15, "0403000006"), mbap(15, axis_block(0, READY_HOMED_INPOS))),
    ]
    stand = ScriptedStand(script)
    try:
        with driver(stand) as d:
            assert d.firmware == "2.3"
            pose = d.move_to(Pose(90.0, -30.0, 360.0))  # continuous: modulo 360° → 0
    finally:
        stand.close()
    assert stand.received == stand.expected
    assert pose == Pose(90.0, -30.0, 0.0)


def test_busy_because_of_an_alarm_is_an_alarm_not_a_retry():
    script = [
        FIRMWARE,
        (mbap(2, "04 0100 0006"), mbap(2, axis_block(0, 0b0001))),
        (mbap(3, "0402000006"), mbap(3, axis_block(0, 0b0001))),
        (mbap(4, "0403000006"), mbap(4, axis_block(0, 0b0001))),
    ]
    script += [(mbap(5 + i, f"03{base:04x}0009"), mbap(5 + i, HOLDING))
               for i, base in enumerate((0x0100, 0x0200, 0x0300))]
    script += [
        # FC06 azimuth COMMAND (0x0106) = 2 home → exception 6 (busy): 0x86 0x06
        ("0008 0000 0006 01 06 0106 0002", "0008 0000 0003 01 86 06"),
        # why busy? the driver looks: inclination is in over-travel alarm, limit switch +
        (mbap(9, "0401000006"), mbap(9, axis_block(0, 0b0001))),
        (mbap(10, "0402000006"), mbap(10, axis_block(96_000, 0b0011_0000, alarm=1))),
        (mbap(11, "0403000006"), mbap(11, axis_block(0, 0b0001))),
        # then it makes sure the stand is stopped: GLOBAL_COMMAND 3 is refused (busy)…
        ("000c 0000 0006 01 06 0010 0003", "000c 0000 0003 01 86 06"),
        # …because of the alarm, which has halted the axes already: nothing more to do
        (mbap(13, "0401000006"), mbap(13, axis_block(0, 0b0001))),
        (mbap(14, "0402000006"), mbap(14, axis_block(96_000, 0b0011_0000, alarm=1))),
        (mbap(15, "0403000006"), mbap(15, axis_block(0, 0b0001))),
    ]
    stand = ScriptedStand(script)
    try:
        with driver(stand, retries=3) as d, pytest.raises(StandAlarm) as err:
            d.home()
    finally:
        stand.close()
    assert stand.received == stand.expected  # no retry of the home command
    assert (err.value.axis, err.value.code, err.value.meaning) == ("inclination", 1,
                                                                   "over-travel")


def test_no_answer_is_retried_with_a_new_transaction():
    script = [
        FIRMWARE,
        (mbap(2, "0401000006"), None),  # silence: the driver times out…
        (mbap(3, "0401000006"), mbap(3, axis_block(359_999, READY_HOMED_INPOS))),  # …asks again
        (mbap(4, "0402000006"), mbap(4, axis_block(0, READY_HOMED_INPOS))),
        (mbap(5, "0403000006"), mbap(5, axis_block(12_345, READY_HOMED_INPOS))),
    ]
    stand = ScriptedStand(script)
    try:
        with driver(stand, retries=1) as d:
            assert d.read_pose() == Pose(359.999, 0.0, 12.345)
    finally:
        stand.close()
    assert stand.received == stand.expected


def test_no_answer_at_all():
    stand = ScriptedStand([FIRMWARE, (mbap(2, "0401000006"), None),
                           (mbap(3, "0401000006"), None)])
    try:
        with driver(stand, retries=1) as d, pytest.raises(NoAnswer) as err:
            d.read_pose()
    finally:
        stand.close()
    assert err.value.attempts == 2
    assert "no answer from the stand (device id 1) at modbus-tcp 127.0.0.1" in str(err.value)


def test_rtu_framing_with_crc():
    script = [
        # FC04 FIRMWARE: 01 04 0002 0001 + CRC 90 0A
        ("01 04 0002 0001 900a", "01 04 02 0203 f851"),
        ("01 04 0100 0006 71f4", crc("01" + axis_block(90_000, READY_HOMED_INPOS))),
        (crc("010402000006"), crc("01" + axis_block(-95_000, READY_HOMED_INPOS))),
        (crc("010403000006"), crc("01" + axis_block(1, READY_HOMED_INPOS))),
        # FC06 GLOBAL_COMMAND = 3, stop: 01 06 0010 0003 + CRC C8 0E, echoed
        ("01 06 0010 0003 c80e", "01 06 0010 0003 c80e"),
    ]
    stand = ScriptedStand(script)
    try:
        with driver(stand, transport="rtu-over-tcp") as d:
            assert d.firmware == "2.3"
            assert d.read_pose() == Pose(90.0, -95.0, 0.001)
            d.stop()
    finally:
        stand.close()
    assert stand.received == stand.expected
