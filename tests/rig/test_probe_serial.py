"""The probe driver over the framed serial protocol on a pty: against the simulated
INC-3AM, and byte-exact (request bytes → reply bytes) on both sides of the line."""

import dataclasses
import itertools
import os
import select
import threading
import time
import tty

import numpy as np
import pytest
import serial

from calib.frames import Pose
from rig.clock import ScaledClock, VirtualClock, WallClock
from rig.config import ProbeConfig, ProbeFaults, SerialConfig, SimProbeConfig
from rig.errors import BadInput
from rig.probe import ProbeDriver, ProbeTimeout, SdoAbort, WriteBackError
from rig.probe import framing as fr
from rig.probe import od as odm
from rig.probe.block import encode_block
from rig.probe.driver import open_probe
from rig.probe.serial_transport import REPLY_QUEUE_SIZE, SerialTransport
from rig.sim.probe import SimSerialProbe
from rig.sim.ptypair import PtyPair
from rig.sim.world import FixedPose, World
from tests.helpers import assert_window_accounted

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load

POSE = Pose(120.0, -35.0, 200.0)
h = bytes.fromhex

# Hand-built frames (COBS of type · seq · payload · CRC-16/CCITT-FALSE LE, then 0x00).
READ_SERIAL_SEQ1 = h("08 01 01 18 10 04 dc 64 00")  # READ 0x1018:04
READ_OK_SERIAL_123 = h("07 81 01 18 10 04 7b 01 01 03 0e 60 00")  # = 123
WRITE_ACTIVE_B_SEQ2 = h("05 02 02 02 23 04 02 6f d3 00")  # WRITE 0x2302 = 2
ERROR_INVALID_SLOT_SEQ2 = h("05 ff 02 02 23 02 22 01 04 08 cc db 00")  # abort 0x08000022
STREAM_ON_SEQ4 = h("06 03 04 01 29 49 00")
STREAM_OK_ON_SEQ4 = h("06 83 04 01 73 72 00")


def fast(config: ProbeConfig) -> ProbeConfig:
    return dataclasses.replace(
        config, serial=dataclasses.replace(config.serial, timeout_s=0.15, retries=2)
    )




class Bench:
    """One simulated probe and one driver for the module; fresh probes by serial."""

    serials = itertools.count(200_001)

    def __init__(self, state_dir):
        self.clock = VirtualClock()
        self.world = World(self.clock.devices, source=FixedPose(POSE))
        self.settings = SimProbeConfig(state_dir=state_dir, warmup_c=5.0, warmup_tau_s=60.0)
        self.sim = SimSerialProbe(self.world, self.settings).start()
        self.probe = open_probe(fast(self.sim.probe_config()), self.clock)

    def fresh(self, faults=None, serial=None):
        self.sim.inject(faults or ProbeFaults())
        self.sim.insert(serial or f"PR-{next(self.serials):06d}")
        assert self.probe.present(1.0)
        return self.sim, self.probe


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    b = Bench(tmp_path_factory.mktemp("sim-serial"))
    yield b
    b.probe.close()
    b.sim.close()


def truth_coefficients(sim):
    return sim.truth.coefficients(58.0, 52.0, serial=sim.serial)


class Line:
    """The other end of a serial line, for byte-exact tests."""

    def __init__(self, port: str) -> None:
        self.port = serial.Serial(port, 115200, timeout=0.05)

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def frame(self, timeout_s: float = 1.0) -> bytes:
        """The bytes up to and including the next 0x00."""
        out = bytearray()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            out += self.port.read(1)
            if out.endswith(b"\x00"):
                return bytes(out)
        raise AssertionError(f"no frame, got {out.hex(' ')}")

    def close(self) -> None:
        self.port.close()


# ---------------------------------------------------------------- the simulated probe's side


@pytest.fixture
def sim_line(tmp_path):
    world = World(VirtualClock().devices, source=FixedPose(POSE))
    with SimSerialProbe(world, SimProbeConfig(state_dir=tmp_path)) as sim:
        line = Line(sim.endpoint)
        yield sim, line
        line.close()


def test_sim_answers_byte_exact(sim_line):
    sim, line = sim_line
    line.send(READ_SERIAL_SEQ1)
    assert line.frame() == READ_OK_SERIAL_123
    line.send(WRITE_ACTIVE_B_SEQ2)
    assert line.frame() == ERROR_INVALID_SLOT_SEQ2
    line.send(STREAM_ON_SEQ4)
    assert line.frame() == STREAM_OK_ON_SEQ4
    sim.world.clock.sleep(0.01)  # the test is the station: one sample period passes
    sample = fr.decode_frame(line.frame()[:-1])
    assert (sample.type, sample.seq, len(sample.payload)) == (fr.SAMPLE, 0, 16)


def test_a_full_line_waits_for_a_host_late_in_wall_time_on_the_virtual_clock(sim_line):
    sim, line = sim_line
    junk = b"\x01" * 4096  # fill the line as a burst of samples does that nobody reads yet
    with sim._write_lock:
        while True:
            try:
                os.write(sim._master, junk)
            except BlockingIOError:
                break
    sent = []
    frame = fr.encode_frame(fr.Frame(fr.SAMPLE, 0, bytes(16)))
    writer = threading.Thread(target=lambda: sent.append(sim._send(frame)))
    writer.start()
    time.sleep(1.0)  # a loaded host that reads nothing for a second of wall time
    got, deadline = b"", time.monotonic() + 60.0  # far above the work
    while (writer.is_alive() or not got.endswith(frame)) and time.monotonic() < deadline:
        got += line.port.read(65536)
    writer.join()
    assert sent == [True] and sim.stats.line_overflows == 0


def test_sim_resynchronises_after_garbage(sim_line):
    sim, line = sim_line
    line.send(b"\x13\x37\x00\x42 noise" + READ_SERIAL_SEQ1[:4] + b"\x00" + READ_SERIAL_SEQ1)
    assert line.frame() == READ_OK_SERIAL_123
    assert sim.bad_frames == 2


def test_sim_refuses_a_block_with_a_bad_crc(sim_line):
    sim, line = sim_line
    block = encode_block(truth_coefficients(sim), 1, 123, 1_700_000_000)
    bad = block[:-1] + bytes([block[-1] ^ 1])
    line.send(fr.encode_frame(fr.Frame(fr.WRITE, 7, h("00 23 00") + bad)))
    reply = fr.decode_frame(line.frame()[:-1])
    assert reply == fr.Frame(fr.ERROR, 7, h("00 23 00 20 00 00 08"))  # abort 0x08000020
    line.send(fr.encode_frame(fr.Frame(fr.READ, 8, h("00 23 00"))))
    assert fr.decode_frame(line.frame()[:-1]).payload[3:] == b"\xff" * 120  # unchanged


# ---------------------------------------------------------------- the station's side


@pytest.fixture
def probe_line():
    """A pty whose far end the test plays, and the station's transport on its near end."""
    master, slave = os.openpty()
    tty.setraw(slave)
    config = SerialConfig(port=os.ttyname(slave), timeout_s=0.1, retries=2)
    transport = SerialTransport(config, ScaledClock(1.0))
    yield master, transport
    transport.close()
    os.close(master)
    os.close(slave)


def read_frame(fd: int, timeout_s: float = 1.0) -> bytes:
    out = bytearray()
    deadline = time.monotonic() + timeout_s
    while not out.endswith(b"\x00"):
        remaining = deadline - time.monotonic()
        if remaining <= 0 or not select.select([fd], [], [], remaining)[0]:
            raise AssertionError(f"no frame, got {out.hex(' ')}")
        out += os.read(fd, 1)
    return bytes(out)


def play(fd: int, script: list[tuple[bytes, bytes]], received: list[bytes]):
    """For each expected request, reply with the scripted bytes (in a thread)."""

    def run():
        for _expected, reply in script:
            received.append(read_frame(fd))
            os.write(fd, reply)

    thread = threading.Thread(target=run)
    thread.start()
    return thread


def test_station_request_and_reply_bytes(probe_line):
    fd, transport = probe_line
    received = []
    # Garbage and a stale answer (sequence 9) before the real one are ignored.
    stale = fr.encode_frame(fr.Frame(fr.READ_OK, 9, h("18 10 04 01 00 00 00")))
    thread = play(fd, [(READ_SERIAL_SEQ1, b"\x55\xaa\x00" + stale + READ_OK_SERIAL_123)], received)
    assert transport.read_object(0x1018, 4) == h("7b 00 00 00")
    thread.join()
    assert received == [READ_SERIAL_SEQ1]
    assert (transport.bad_frames, transport.stale_replies) == (1, 1)


def test_station_turns_an_error_frame_into_an_sdo_abort(probe_line):
    fd, transport = probe_line
    received = []
    transport._seq = 1  # the next request is sequence 2
    thread = play(fd, [(WRITE_ACTIVE_B_SEQ2, ERROR_INVALID_SLOT_SEQ2)], received)
    with pytest.raises(SdoAbort) as info:
        transport.write_object(0x2302, 0, b"\x02")
    thread.join()
    assert received == [WRITE_ACTIVE_B_SEQ2]
    assert info.value.code == 0x08000022 and "present device state" in info.value.meaning


def test_station_retries_with_the_same_sequence_then_times_out(probe_line):
    fd, transport = probe_line
    with pytest.raises(ProbeTimeout, match=r"READ 0x1018:04: no answer in 3 attempt"):
        transport.read_object(0x1018, 4)
    sent = os.read(fd, 4096)
    assert sent == READ_SERIAL_SEQ1 * 3


# ---------------------------------------------------------------- against the simulator


def test_identity(bench):
    _, probe = bench.fresh(serial="PR-000123")
    ident = probe.identify()
    assert (ident.serial, ident.firmware, ident.device_name) == ("PR-000123", "2.5.0", "INC-3AM")


def test_capture_for_a_duration_at_the_configured_rate(bench):
    sim, probe = bench.fresh()
    driver = ProbeDriver(probe.transport, bench.clock, sample_rate_hz=50)
    assert sim.firmware.sample_rate_hz == 50
    block = driver.capture_for(0.8)
    assert len(block) == 40 and block.dropped == 0
    driver.write(odm.SAMPLE_RATE, 0, 100)  # leave the module's probe as it found it
    with pytest.raises(SdoAbort) as info:
        driver.write(odm.SAMPLE_RATE, 0, 201)
    assert info.value.code == 0x06090031  # value too high: 10 … 200 Hz


def test_streaming_delivers_every_sample_with_its_counter(bench):
    sim, probe = bench.fresh()
    block = probe.capture(300)
    assert block.dropped == 0 and np.array_equal(np.diff(block.counter), np.ones(299))
    sent = {s.counter: s for s in sim.history}
    for counter, acc, mag, temperature in zip(
        block.counter, block.acc, block.mag, block.temperature_c, strict=True
    ):
        s = sent[int(counter) % 65536]
        assert (tuple(acc), tuple(mag)) == (s.acc, s.mag)
        assert temperature == pytest.approx(s.temperature_raw / 100)


@pytest.mark.parametrize("faults", [ProbeFaults(drop_rate=0.05), ProbeFaults(corrupt_rate=0.05)])
def test_lost_and_corrupted_samples_are_counted_as_dropped(bench, faults):
    sim, probe = bench.fresh(faults)
    block = probe.capture(400)  # corrupted replies are retried on the way
    assert_window_accounted(block, 400, probe, sim)
    assert block.dropped > 0


def test_samples_lost_at_either_end_of_a_window_are_dropped_from_it(bench):
    """Windows of one sample: every lost sample is its window's first and last (the
    probe's losses are drawn in sample order, so some are lost whatever the timing)."""
    sim, probe = bench.fresh(ProbeFaults(drop_rate=0.05))
    ends_lost = 0
    with probe.stream() as samples:
        for _ in range(120):
            block = samples.read(1)
            assert_window_accounted(block, 1, probe, sim)
            ends_lost += block.dropped
    assert ends_lost > 0


def test_reboot_mid_capture_times_out_and_the_probe_recovers(bench):
    _, probe = bench.fresh(ProbeFaults(reboot_after_samples=50))
    with pytest.raises(ProbeTimeout, match="50 of 200 samples arrived"), probe.stream() as samples:
        samples.read(200, timeout_s=10.0)
    assert probe.present(1.0)
    assert len(probe.capture(30)) == 30


def test_invalid_serial_number_is_refused(bench):
    sim, probe = bench.fresh(ProbeFaults(serial_number=2_000_000))
    with pytest.raises(BadInput, match="2000000 is outside"):
        probe.identify()
    with pytest.raises(BadInput, match="2000000 is outside"):
        probe.write_calibration(truth_coefficients(sim))
    assert not sim.eeprom.path.exists()


def test_write_calibration_and_torn_write(bench):
    sim, probe = bench.fresh()
    old = probe.write_calibration(truth_coefficients(sim))
    assert (old.slot, old.sequence) == (1, 1)
    sim.inject(ProbeFaults(torn_write_bytes=10, power_off_s=0))
    with pytest.raises(WriteBackError) as info:
        probe.write_calibration(truth_coefficients(sim))
    assert info.value.step == "write slot B"
    assert "no answer in 3 attempt" in str(info.value)
    sim.insert()
    assert probe.present(1.0)
    active = probe.read_active_calibration()
    assert (active.slot, active.crc, active.sequence) == (1, old.crc, 1)
    assert probe.read_bytes(odm.SLOT_B)[10:] == b"\xff" * 110


def test_a_flood_of_answers_nobody_asked_for_stays_bounded():
    """A line that streams stale READ_OK frames (a confused probe, a loop-back) costs at
    most REPLY_QUEUE_SIZE frames of memory; the oldest are dropped and counted."""
    flood = 50 * REPLY_QUEUE_SIZE
    frame = fr.encode_frame(fr.Frame(fr.READ_OK, 7, fr.OBJECT_REF.pack(0x1000, 0) + b"\0" * 4))
    with PtyPair() as pair:
        transport = SerialTransport(SerialConfig(port=pair.client_path), WallClock())
        try:
            with open(pair.device_path, "wb", buffering=0) as device:
                data = frame * flood
                while data:  # a tty write interrupted by a signal writes only part
                    data = data[device.write(data):]
            deadline = time.monotonic() + 30
            while transport.stale_replies < flood - REPLY_QUEUE_SIZE:
                assert time.monotonic() < deadline, transport.stale_replies
                time.sleep(0.01)
            assert transport._replies.qsize() <= REPLY_QUEUE_SIZE
        finally:
            transport.close()
