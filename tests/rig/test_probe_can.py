"""The probe driver over CANopen on python-can's virtual bus, against the simulated
INC-3AM (a canopen LocalNode) — and byte-exact SDO frames as a third node sees them."""

import copy
import dataclasses
import itertools
import threading
import time

import can
import numpy as np
import pytest

from calib.frames import Pose
from rig.clock import VirtualClock
from rig.config import CanConfig, ProbeConfig, ProbeFaults, SimProbeConfig
from rig.errors import BadInput
from rig.probe import ProbeError, ProbeRebooted, ProbeTimeout, SdoAbort, WriteBackError
from rig.probe import od as odm
from rig.probe.block import BlockError, decode_block, encode_block
from rig.probe.can_transport import CanTransport
from rig.probe.driver import open_probe
from rig.sim.probe import SimCanProbe
from rig.sim.world import FixedPose, World
from tests.helpers import assert_window_accounted

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load

POSE = Pose(30.0, 10.0, 45.0)


def fast(config: ProbeConfig) -> ProbeConfig:
    """Short SDO timeouts so that fault tests fail quickly (wall time)."""
    can_config = dataclasses.replace(
        config.can, sdo_timeout_s=0.2, retries=1, heartbeat_timeout_s=1.5
    )
    return dataclasses.replace(config, can=can_config)


class Bench:
    """One simulated probe and one driver for the whole module; each test gets a fresh
    probe by plugging in one with a new serial (its own truth and an empty EEPROM)."""

    serials = itertools.count(100_001)

    def __init__(self, state_dir):
        self.clock = VirtualClock()
        self.world = World(self.clock.devices, source=FixedPose(POSE))
        self.settings = SimProbeConfig(state_dir=state_dir, warmup_c=5.0, warmup_tau_s=60.0)
        self.sim = SimCanProbe(self.world, self.settings).start()
        self.probe = open_probe(fast(self.sim.probe_config()), self.clock)

    def fresh(self, faults=None, counter_start=0, serial=None):
        self.sim.inject(faults or ProbeFaults())
        self.sim.counter_start = counter_start
        self.sim.insert(serial or f"PR-{next(self.serials):06d}")
        assert self.probe.present(2.0)
        return self.sim, self.probe


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    b = Bench(tmp_path_factory.mktemp("sim-can"))
    yield b
    b.probe.close()
    b.sim.close()


@pytest.fixture
def clock(bench):
    return bench.clock


@pytest.fixture
def sim(bench):
    return bench.fresh()[0]


@pytest.fixture
def probe(bench, sim):
    return bench.probe


def truth_coefficients(sim, **changes):
    c = sim.truth.coefficients(58.0, 52.0, serial=sim.serial)
    return dataclasses.replace(c, **changes)


def drain(bus: can.BusABC) -> list[tuple[int, bytes]]:
    frames = []
    while (msg := bus.recv(timeout=0.05)) is not None:
        frames.append((msg.arbitration_id, bytes(msg.data)))
    return frames


def sdo_frames(frames, node_id=0x21):
    return [f for f in frames if f[0] in (0x600 + node_id, 0x580 + node_id)]


# ---------------------------------------------------------------- the bus and the dictionary


def test_a_frame_the_virtual_bus_copies_has_its_own_data():
    """python-can's virtual bus deep-copies each frame for each receiver, and the simulator
    registers a quicker deep copy of a bytearray: still a copy, equal and not shared."""
    frame = can.Message(arbitration_id=0x1A1, data=[1, 2, 3, 4, 5, 6, 7, 8], is_extended_id=False)
    copied = copy.deepcopy(frame)
    assert copied.data == frame.data and copied.data is not frame.data
    copied.data[0] = 0xFF
    assert frame.data[0] == 1


def test_each_object_dictionary_is_its_own():
    """The EDS is parsed once; every load is a copy that a driver or a simulated probe may
    change without changing another's."""
    first, second = odm.load_od(), odm.load_od()
    assert first is not second and set(first.keys()) == set(second.keys())
    heartbeat = first[odm.HEARTBEAT_TIME]
    assert heartbeat is not second[odm.HEARTBEAT_TIME]
    default = second[odm.HEARTBEAT_TIME].default
    heartbeat.default = default + 1
    assert second[odm.HEARTBEAT_TIME].default == default
    # $NODEID resolved for the node asked for, whichever was parsed first
    tpdo1_cob_id = [odm.load_od(n)[0x1800][1].default & 0x7FF for n in (0x22, 0x21, 0x22)]
    assert tpdo1_cob_id == [0x1A2, 0x1A1, 0x1A2]


# ---------------------------------------------------------------- identity


def test_identity(bench):
    _, probe = bench.fresh(serial="PR-000123")
    ident = probe.identify()
    assert ident.serial == "PR-000123"
    assert ident.device_name == "INC-3AM" and ident.firmware == "2.5.0"
    assert ident.device_type == 0x19A
    assert (ident.acc_counts_per_g, ident.mag_counts_per_ut) == (10000, 200)
    assert (ident.vendor_id, ident.product_code, ident.revision) == (0x4D2, 3, 0x00020004)


def test_sdo_frames_are_byte_exact(bench):
    sim, probe = bench.fresh(serial="PR-000124")
    sniffer = can.Bus(interface="virtual", channel=sim.channel)
    try:
        assert probe.read(odm.IDENTITY, 4) == 124
        assert probe.read_bytes(odm.SLOT_A) == b"\xff" * 120  # erased
        with pytest.raises(SdoAbort):
            probe.write(odm.ACTIVE_SLOT, 0, 2)
        frames = sdo_frames(drain(sniffer))
    finally:
        sniffer.shutdown()
    h = bytes.fromhex
    # Expedited upload of 0x1018:04 = 123.
    assert frames[:2] == [
        (0x621, h("40 18 10 04 00 00 00 00")),
        (0x5A1, h("43 18 10 04 7c 00 00 00")),
    ]
    # Segmented upload of 0x2300: 120 bytes in 18 segments, toggle bit alternating.
    segmented = frames[2:40]
    assert segmented[:2] == [
        (0x621, h("40 00 23 00 00 00 00 00")),
        (0x5A1, h("41 00 23 00 78 00 00 00")),
    ]
    assert segmented[2:6] == [
        (0x621, h("60 00 00 00 00 00 00 00")),
        (0x5A1, h("00 ff ff ff ff ff ff ff")),
        (0x621, h("70 00 00 00 00 00 00 00")),
        (0x5A1, h("10 ff ff ff ff ff ff ff")),
    ]
    assert segmented[-1] == (0x5A1, h("1d ff 00 00 00 00 00 00"))  # 1 byte, last, toggle 1
    # Expedited download 0x2302 = 2 refused: slot B holds no valid block (0x08000022).
    assert frames[40:] == [
        (0x621, h("2f 02 23 00 02 00 00 00")),
        (0x5A1, h("80 02 23 00 22 00 00 08")),
    ]


def _stale_answer_first(sdo, monkeypatch) -> list[bytes]:
    """Make the next request meet a stale answer (an upload of 0x2200:00) queued before its
    own: what canopen's resend of a late request leaves behind on a slow host. Returns the
    requests sent from then on."""
    send = sdo.send_request
    stale = [bytes([0x43, 0x00, 0x22, 0x00, 1, 2, 3, 4])]
    sent = []

    def send_after_the_stale_answer(request):
        if stale:
            sdo.responses.put(stale.pop())
        sent.append(bytes(request))
        send(request)

    monkeypatch.setattr(sdo, "send_request", send_after_the_stale_answer)
    return sent


def test_a_stale_sdo_answer_is_drained_and_a_read_taken_again(bench, monkeypatch):
    _, probe = bench.fresh()
    _stale_answer_first(probe.transport._node.sdo, monkeypatch)
    vendor = probe.transport.read_object(0x1018, 1)
    assert int.from_bytes(vendor, "little") == 0x4D2


def test_a_write_that_meets_a_stale_answer_is_not_repeated_and_the_next_read_is_right(
    bench, monkeypatch
):
    _, probe = bench.fresh()
    sent = _stale_answer_first(probe.transport._node.sdo, monkeypatch)
    with pytest.raises(ProbeError, match=r"SDO 0x1017:00"):
        probe.transport.write_object(0x1017, 0, (1000).to_bytes(2, "little"))
    downloads = [r for r in sent if r[0] == 0x2B and r[1:3] == bytes([0x17, 0x10])]
    assert len(downloads) == 1  # the write's effect is unknown: never sent twice
    assert int.from_bytes(probe.transport.read_object(0x1018, 1), "little") == 0x4D2


def test_abort_from_a_scripted_node_has_code_and_meaning(clock):
    """A scripted node (not the simulator) answers every request with an abort."""
    channel = "test-scripted-abort"
    node = can.Bus(interface="virtual", channel=channel)
    requests = []
    done = threading.Event()

    def answer():
        while not done.is_set():
            msg = node.recv(timeout=0.05)
            if msg is None:
                continue
            requests.append(bytes(msg.data))
            node.send(
                can.Message(
                    arbitration_id=0x5A1,
                    data=bytes.fromhex("80 18 10 04 00 00 02 06"),
                    is_extended_id=False,
                )
            )

    thread = threading.Thread(target=answer)
    thread.start()
    transport = CanTransport(
        CanConfig(interface="virtual", channel=channel, sdo_timeout_s=0.3), clock
    )
    try:
        with pytest.raises(SdoAbort) as info:
            transport.read_object(0x1018, 4)
    finally:
        transport.close()
        done.set()
        thread.join()
        node.shutdown()
    assert requests == [bytes.fromhex("40 18 10 04 00 00 00 00")]
    assert info.value.code == 0x06020000 and info.value.meaning == "Object does not exist"
    assert "0x1018:04" in str(info.value)


def test_no_heartbeat_no_probe(clock):
    config = ProbeConfig(
        can=CanConfig(interface="virtual", channel="test-empty-bus", heartbeat_timeout_s=0.3)
    )
    with pytest.raises(ProbeTimeout, match=r"no heartbeat within 0\.3 s"):
        open_probe(config, clock)


def test_a_presence_look_on_a_line_just_opened_ends_when_the_driver_is_closed(clock):
    """The daemon stopping with an empty fixture: its watcher still listens for a first
    heartbeat (a minute here) and the close from the daemon's thread ends that look."""
    config = ProbeConfig(
        can=CanConfig(interface="virtual", channel="test-closed-bus", heartbeat_timeout_s=60.0)
    )
    probe = open_probe(config, clock, require_present=False)
    answers = []
    looking = threading.Thread(target=lambda: answers.append(probe.present(60.0)))
    looking.start()
    probe.close()
    looking.join(30.0)  # far below the look's own minute
    assert not looking.is_alive() and answers == [False]


def test_invalid_serial_from_the_probe_is_refused_before_use(bench):
    sim, probe = bench.fresh(ProbeFaults(serial_number=1_234_567))
    with pytest.raises(BadInput, match="1234567 is outside 0 … 999999"):
        probe.identify()
    with pytest.raises(BadInput, match="1234567"):
        probe.write_calibration(truth_coefficients(sim))
    assert not sim.eeprom.path.exists()  # nothing was written


# ---------------------------------------------------------------- streaming


def test_streaming_pairs_tpdos_by_counter(sim, probe):
    block = probe.capture(300)
    assert len(block) == 300 and block.dropped == 0
    assert np.array_equal(np.diff(block.counter), np.ones(299))
    sent = {s.counter: s for s in sim.history}
    for counter, acc, mag, temperature in zip(
        block.counter, block.acc, block.mag, block.temperature_c, strict=True
    ):
        s = sent[int(counter) % 65536]
        assert tuple(acc) == s.acc and tuple(mag) == s.mag
        assert temperature == pytest.approx(s.temperature_raw / 100)
    assert len({float(t) for t in block.temperature_c}) > 1  # warming up: pairing matters
    assert np.all(np.diff(block.host_time_s) >= 0)


def test_streams_only_while_operational(sim, probe):
    probe.capture(20)
    sim.world.clock.sleep(0.2)  # NMT "enter pre-operational" is on its way
    streamed = sim.stats.samples_streamed
    sim.world.clock.sleep(0.5)  # 50 samples' time
    assert sim.stats.samples_streamed == streamed
    assert sim.stats.samples_taken > streamed


def test_counter_wraps_and_is_unwrapped(bench):
    # The counter wraps 300 samples (0.15 s of wall time) after the boot.
    _, probe = bench.fresh(counter_start=65536 - 300)
    block = probe.capture(1000)
    assert block.dropped == 0
    assert np.array_equal(np.diff(block.counter), np.ones(999))
    assert block.counter[-1] >= 65536 > block.counter[0]


def test_dropped_frames_are_detected_from_counter_gaps(bench):
    sim, probe = bench.fresh(ProbeFaults(drop_rate=0.05))
    block = probe.capture(400)
    assert_window_accounted(block, 400, probe, sim)
    assert block.dropped > 0
    assert sim.stats.frames_dropped > block.dropped  # some were TPDO3s: samples still whole


def test_reboot_mid_capture_is_reported_and_the_probe_recovers(bench):
    sim, probe = bench.fresh(ProbeFaults(reboot_after_samples=50))
    boots = sim.stats.boots
    with pytest.raises(ProbeRebooted, match="rebooted"):
        probe.capture(200)
    assert probe.present(2.0)
    assert sim.stats.boots == boots + 1
    assert len(probe.capture(50)) == 50


def test_busy_probe_is_retried(bench):
    sim, probe = bench.fresh(ProbeFaults(busy_requests=1))
    assert probe.identify().serial == sim.serial  # one refusal, one retry
    sim.inject(ProbeFaults(busy_requests=10))
    with pytest.raises(SdoAbort) as info:
        probe.read(odm.IDENTITY, 4)
    assert info.value.code == 0x08000021 and "local control" in info.value.meaning


# ---------------------------------------------------------------- calibration


def test_write_read_back_and_alternate_slots(sim, probe):
    assert probe.read_active_calibration().slot == 0
    coefficients = truth_coefficients(sim)
    first = probe.write_calibration(coefficients)
    assert (first.slot, first.sequence, first.previous_slot, first.previous_crc) == (1, 1, 0, 0)
    assert np.linalg.norm(first.check_gravity_g) == pytest.approx(1.0, abs=0.005)
    assert np.linalg.norm(first.check_field_ut) == pytest.approx(52.0, abs=0.5)
    second = probe.write_calibration(coefficients)
    assert (second.slot, second.sequence, second.previous_slot) == (2, 2, 1)
    assert second.previous_crc == first.crc
    active = probe.read_active_calibration()
    assert (active.slot, active.crc, active.sequence) == (2, second.crc, 2)
    assert active.coefficients.serial == sim.serial
    acc = active.coefficients.accelerometer
    assert np.allclose(acc.matrix, coefficients.accelerometer.matrix, rtol=1e-6, atol=0)
    assert np.allclose(acc.bias, coefficients.accelerometer.bias, rtol=1e-6)
    sim.reboot()  # power-up activates the valid slot with the highest sequence
    assert probe.present(2.0)
    again = probe.read_active_calibration()
    assert (again.slot, again.crc, again.sequence) == (2, second.crc, 2)


def test_block_with_bad_crc_or_wrong_serial_is_refused(sim, probe):
    good = encode_block(truth_coefficients(sim), 1, sim.serial_number, 1_700_000_000)
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    for block in (
        bad_crc,
        encode_block(truth_coefficients(sim), 1, sim.serial_number + 1, 1_700_000_000),
        good[:100],
    ):
        with pytest.raises(SdoAbort) as info:
            probe.transport.write_object(odm.SLOT_A, 0, block)
        assert info.value.code == 0x08000020
    assert probe.read_bytes(odm.SLOT_A) == b"\xff" * 120  # left as it was


def test_coefficients_for_another_probe_are_refused(sim, probe):
    with pytest.raises(BadInput, match=f"'check serial'.*PR-000001, the probe is {sim.serial}"):
        probe.write_calibration(truth_coefficients(sim, serial="PR-000001"))
    with pytest.raises(BadInput, match="no probe serial"):
        probe.write_calibration(truth_coefficients(sim, serial=None))
    assert not sim.eeprom.path.exists()


def test_torn_write_then_reboot_keeps_the_old_calibration(sim, probe):
    old = probe.write_calibration(truth_coefficients(sim))
    sim.inject(ProbeFaults(torn_write_bytes=60, power_off_s=0))
    with pytest.raises(WriteBackError) as info:
        probe.write_calibration(truth_coefficients(sim))
    assert info.value.step == "write slot B" and not info.value.rollback.ok  # unreachable
    assert isinstance(info.value.__cause__, ProbeTimeout)
    assert not sim.present  # the power is gone
    sim.insert()  # power back: boot, the valid slot with the highest sequence
    assert probe.present(1.5)
    active = probe.read_active_calibration()
    assert (active.slot, active.crc, active.sequence) == (1, old.crc, 1)
    torn = probe.read_bytes(odm.SLOT_B)
    with pytest.raises(BlockError):
        decode_block(torn)
    written = int.from_bytes(torn[16:20], "little")
    new = encode_block(truth_coefficients(sim), 2, sim.serial_number, written)
    assert torn == new[:60] + b"\xff" * 60


def test_activating_an_invalid_slot_is_refused(sim, probe):
    probe.write_calibration(truth_coefficients(sim))
    with pytest.raises(SdoAbort) as info:
        probe.write(odm.ACTIVE_SLOT, 0, 2)
    assert info.value.code == 0x08000022
    assert probe.read(odm.ACTIVE_SLOT) == 1


# ---------------------------------------------------------------- presence


def test_removed_probe_is_silent_and_another_can_be_inserted(sim, probe):
    sim.remove()
    assert not sim.present
    time.sleep(0.6)  # longer than the heartbeat period: the last one is old now
    assert not probe.present(0.5)
    with pytest.raises(ProbeTimeout):
        probe.read(odm.DEVICE_TYPE)
    sim.insert("PR-000456")
    assert probe.present(1.5)
    assert probe.identify().serial == "PR-000456"
    assert sim.eeprom.path.name == "PR-000456.eeprom"


def test_nmt_stopped_probe_does_not_answer_sdo(sim, probe):
    node = probe.transport._node
    node.nmt.send_command(0x02)  # NMT stop
    with pytest.raises(ProbeTimeout, match=r"no answer within 0\.2 s"):
        probe.read(odm.DEVICE_TYPE)
    node.nmt.send_command(0x80)  # back to pre-operational
    assert probe.read(odm.DEVICE_TYPE) == 0x19A
