"""The calibration write-back's rollback, against the simulated INC-3AM on CANopen: every
way a write can fail leaves the previous calibration active — and still active after a
power cycle, since at power-up the probe activates the valid slot with the highest
sequence. Each test power-cycles the probe after the failure and looks again."""

import dataclasses
import itertools

import numpy as np
import pytest

from calib.frames import Pose
from rig.clock import VirtualClock
from rig.config import ProbeFaults, SimProbeConfig
from rig.probe import ProbeError, WriteBackError
from rig.probe import od as odm
from rig.probe.block import decode_block, encode_block, power_up_slot
from rig.probe.driver import open_probe
from rig.sim.probe import SimCanProbe
from rig.sim.world import FixedPose, World

POSE = Pose(30.0, 10.0, 45.0)


class Flaky:
    """The driver's transport, with one request made to fail: ``fail = (op, index, after,
    nth)`` fails the nth such request; ``after`` True lets it reach the probe first (its
    answer is lost), False fails it before."""

    def __init__(self, transport):
        self._inner = transport
        self.fail: tuple[str, int, bool, int] | None = None

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def _maybe(self, op, index, after):
        if self.fail is None or self.fail[:3] != (op, index, after):
            return
        if self.fail[3] > 1:
            self.fail = (*self.fail[:3], self.fail[3] - 1)
            return
        self.fail = None
        raise ProbeError(f"injected: no answer to {op} 0x{index:04X}")

    def read_object(self, index, subindex):
        self._maybe("read", index, False)
        data = self._inner.read_object(index, subindex)
        self._maybe("read", index, True)
        return data

    def write_object(self, index, subindex, data):
        self._maybe("write", index, False)
        self._inner.write_object(index, subindex, data)
        self._maybe("write", index, True)


class Bench:
    serials = itertools.count(200_001)

    def __init__(self, state_dir, acc_noise_mg=0.5):
        self.clock = VirtualClock()
        self.world = World(self.clock.devices, source=FixedPose(POSE))
        settings = SimProbeConfig(state_dir=state_dir, acc_noise_mg=acc_noise_mg)
        self.sim = SimCanProbe(self.world, settings).start()
        config = self.sim.probe_config()
        # short SDO timeouts: the test of an unreachable probe fails quickly (wall time)
        can = dataclasses.replace(config.can, sdo_timeout_s=0.2, retries=1)
        self.probe = open_probe(dataclasses.replace(config, can=can), self.clock)
        self.flaky = self.probe.transport = Flaky(self.probe.transport)

    def fresh(self):
        self.sim.inject(ProbeFaults())
        self.sim.insert(f"PR-{next(self.serials):06d}")
        assert self.probe.present(2.0)
        return self.sim, self.probe


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    b = Bench(tmp_path_factory.mktemp("writeback"))
    yield b
    b.probe.close()
    b.sim.close()


def good(sim):
    return sim.truth.coefficients(58.0, 52.0, serial=sim.serial)


def doubled(sim):
    c = good(sim)
    return dataclasses.replace(
        c, accelerometer=dataclasses.replace(c.accelerometer, matrix=c.accelerometer.matrix * 2)
    )


def state(probe):
    a = probe.read_active_calibration()
    slots = {s: probe.read_bytes(odm.SLOT_INDEX[s]) for s in (1, 2)}
    return (a.slot, a.crc, a.sequence), slots


def power_cycle(sim, probe):
    sim.reboot()
    assert probe.present(2.0)
    return state(probe)


def test_a_rejected_block_does_not_come_back_at_power_up(bench):
    sim, probe = bench.fresh()
    first = probe.write_calibration(good(sim))
    with pytest.raises(WriteBackError) as info:
        probe.write_calibration(doubled(sim))
    rollback = info.value.rollback
    assert info.value.step == "sanity check" and rollback.ok and rollback.changed
    assert "one sequence lower" in rollback.action and "also after a power-up" in str(info.value)
    expected = (1, first.crc, 1)
    assert state(probe)[0] == expected
    after, slots = power_cycle(sim, probe)
    assert after == expected
    assert decode_block(slots[2]).sequence == 0  # B holds A's block, demoted
    assert np.array_equal(decode_block(slots[2]).acc_matrix, decode_block(slots[1]).acc_matrix)
    # and the next calibration still goes ahead normally
    second = probe.write_calibration(good(sim))
    assert (second.slot, second.sequence) == (2, 2)


def test_an_older_block_is_given_back_byte_for_byte(bench):
    sim, probe = bench.fresh()
    probe.write_calibration(good(sim))  # A, sequence 1
    second = probe.write_calibration(good(sim))  # B, sequence 2; A (seq 1) will be displaced
    (_, before) = state(probe)
    with pytest.raises(WriteBackError) as info:
        probe.write_calibration(doubled(sim))  # to A, sequence 3
    assert "given back the block it held" in info.value.rollback.action
    after, slots = power_cycle(sim, probe)
    assert after == (2, second.crc, 2) and slots == before  # the EEPROM as it was


def test_a_first_calibration_that_fails_leaves_the_nominal_block(bench):
    sim, probe = bench.fresh()
    with pytest.raises(WriteBackError) as info:
        probe.write_calibration(doubled(sim))
    rollback = info.value.rollback
    assert rollback.ok and "nominal block" in rollback.action
    assert "FAILED" not in str(info.value) and "NOT" not in str(info.value)
    now, _ = state(probe)
    after, slots = power_cycle(sim, probe)
    assert after == now and after[0] == 1 and after[2] == 0
    nominal = probe.read_active_calibration().coefficients
    assert np.allclose(nominal.accelerometer.matrix, np.eye(3) / 10_000)
    assert np.allclose(nominal.magnetometer.bias, 0.0)
    assert decode_block(slots[1]).sequence == 0
    written = probe.write_calibration(good(sim))  # a real calibration supersedes it
    assert (written.slot, written.sequence) == (2, 1)
    assert power_cycle(sim, probe)[0] == (2, written.crc, 1)


@pytest.mark.parametrize(
    ("fail", "step"),
    [
        (("write", odm.SLOT_B, True, 1), "write slot B"),  # written, the answer lost
        (("read", odm.SLOT_B, False, 2), "read back slot B"),  # the 1st: before writing
        (("write", odm.ACTIVE_SLOT, True, 1), "activate slot B"),  # activated, answer lost
        (("read", odm.ACTIVE_CRC, False, 2), "confirm active CRC"),
    ],
)
def test_every_step_after_the_first_byte_is_rolled_back(bench, fail, step):
    sim, probe = bench.fresh()
    first = probe.write_calibration(good(sim))
    bench.flaky.fail = fail
    with pytest.raises(WriteBackError) as info:
        probe.write_calibration(good(sim))
    assert info.value.step == step and info.value.rollback.ok, info.value
    assert state(probe)[0] == (1, first.crc, 1)
    assert power_cycle(sim, probe)[0] == (1, first.crc, 1)


def test_a_refused_write_changes_nothing(bench):
    sim, probe = bench.fresh()
    first = probe.write_calibration(good(sim))
    bench.flaky.fail = ("write", odm.SLOT_B, False, 1)
    with pytest.raises(WriteBackError) as info:
        probe.write_calibration(good(sim))
    assert not info.value.rollback.changed and "nothing had changed" in str(info.value)
    assert power_cycle(sim, probe)[0] == (1, first.crc, 1)


def test_a_rollback_that_cannot_reach_the_probe_says_so(bench):
    sim, probe = bench.fresh()
    probe.write_calibration(good(sim))
    sim.inject(ProbeFaults(torn_write_bytes=60, power_off_s=0))
    with pytest.raises(WriteBackError) as info:
        probe.write_calibration(good(sim))
    assert not info.value.rollback.ok and "could NOT be confirmed" in str(info.value)
    sim.insert()  # the power comes back: the torn block is not valid, A stays
    assert probe.present(2.0)
    assert state(probe)[0][0] == 1


def test_the_sanity_check_reads_raw_and_calibrated_output_of_one_sample(tmp_path):
    # the noisy probe of issue 12's repro (10 mg per sample): twelve separate reads of
    # 0x2000 and 0x2001 from different samples differed by more than the tolerance
    noisy = Bench(tmp_path, acc_noise_mg=10.0)
    try:
        sim, probe = noisy.fresh()
        for _ in range(5):
            report = probe.write_calibration(good(sim))
            assert 0.9 < np.linalg.norm(report.check_gravity_g) < 1.1
        assert probe.read(odm.SAMPLE_RATE) == 100  # its rate is given back
    finally:
        noisy.probe.close()
        noisy.sim.close()


def test_power_up_slot_follows_the_datasheet(bench):
    sim, _ = bench.fresh()
    c, n = good(sim), sim.serial_number
    a, b = encode_block(c, 3, n, 1), encode_block(c, 4, n, 1)
    assert power_up_slot({1: a, 2: b}) == 2
    assert power_up_slot({1: a, 2: b"\xff" * 120}) == 1
    assert power_up_slot({1: b"\xff" * 120, 2: b[:60] + b"\xff" * 60}) == 0
    assert power_up_slot({1: a, 2: encode_block(c, 3, n, 2)}) is None  # a tie, different
    assert power_up_slot({1: a, 2: a}) == 1


def test_undoing_a_first_calibration_leaves_only_the_nominal_block(bench, monkeypatch):
    """The as-left check's undo of a probe's first calibration, after a rejected write left
    a copy of it in the other slot: every slot that would win at power-up gets the one
    nominal block, however much time passes between the two slots' writes."""
    sim, probe = bench.fresh()
    first = probe.write_calibration(good(sim))  # A, sequence 1
    with pytest.raises(WriteBackError):
        probe.write_calibration(doubled(sim))  # rolled back: B holds A's block, sequence 0
    seconds = itertools.count(1_700_000_000)
    monkeypatch.setattr(probe, "_unix_time", lambda: next(seconds))  # a second per block
    rollback = probe.undo_write(first)
    assert rollback.ok and rollback.changed, rollback.action
    after, slots = power_cycle(sim, probe)
    assert slots[1] == slots[2] and decode_block(slots[1]).sequence == 0
    assert after[1] == rollback.active_crc != first.crc
    np.testing.assert_allclose(decode_block(slots[1]).acc_matrix,
                               np.eye(3) / probe.identify().acc_counts_per_g, rtol=1e-6)
