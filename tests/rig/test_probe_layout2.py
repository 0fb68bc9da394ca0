"""Layout-2 (temperature) calibration blocks: the codec, the simulated probe applying them
at its own temperature (firmware 2.5), and older firmware refusing them."""

import dataclasses

import numpy as np
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from calib.frames import Pose
from calib.model import ReferenceField
from calib.thermal import ThermalCoefficients
from rig.clock import VirtualClock
from rig.config import SimProbeConfig
from rig.devices import LAYOUT_TEMPERATURE_POLYNOMIAL
from rig.errors import BadInput
from rig.probe import od as odm
from rig.probe.block import (
    MAX_BLOCK_SIZE,
    BlockError,
    crc32,
    decode_block,
    encode_block,
    layout2_size,
)
from rig.probe.driver import open_probe
from rig.sim.probe import SimCanProbe
from rig.sim.world import FixedPose, World

POSE = Pose(30.0, 10.0, 45.0)


def fitted(sim, order=3, lo=-10.0, hi=150.0):
    """The probe's exact coefficients at 9 temperatures, as polynomials of ``order``."""
    temps = np.linspace(lo, hi, 9)
    t0 = 0.5 * (lo + hi)
    rows = []
    for t in temps:
        c = sim.thermal_truth.coefficients_at(t)
        a, m = c.accelerometer, c.magnetometer
        rows.append(np.concatenate([a.matrix.ravel(), a.bias, m.matrix.ravel(), m.bias]))
    vander = (temps - t0)[:, None] ** np.arange(order + 1)
    terms, *_ = np.linalg.lstsq(vander, np.array(rows), rcond=None)
    return ThermalCoefficients(terms, t0, lo, hi, ReferenceField(58.0, 52.0), serial=sim.serial)


class Bench:
    def __init__(self, state_dir, **settings):
        self.clock = VirtualClock()
        world = World(self.clock.devices, source=FixedPose(POSE))
        s = SimProbeConfig(state_dir=state_dir, acc_noise_mg=0.0, mag_noise_ut=0.0, **settings)
        self.sim = SimCanProbe(world, s).start()
        config = self.sim.probe_config()
        can = dataclasses.replace(config.can, sdo_timeout_s=0.5, retries=1)
        self.probe = open_probe(dataclasses.replace(config, can=can), self.clock)

    def close(self):
        self.probe.close()
        self.sim.close()


@pytest.fixture
def hot(tmp_path):
    b = Bench(tmp_path, ambient_c=25.0, warmup_c=95.0, warmup_tau_s=1.0)  # at 120 °C soon
    yield b
    b.close()


def test_codec_round_trip_and_sizes():
    rng = np.random.default_rng(1)
    for order in range(4):
        terms = np.vstack([np.concatenate([np.eye(3).ravel() * 1e-4, [10, -20, 30],
                                           np.eye(3).ravel() * 5e-3, [1, 2, 3]])]
                          + [rng.normal(0, 1e-6, 24) for _ in range(order)])
        c = ThermalCoefficients(terms, 70.0, -10.0, 150.0, ReferenceField(58.0, 52.0))
        data = encode_block(c, 7, 123, 1_700_000_000)
        assert len(data) == layout2_size(order) == 36 + 96 * (order + 1) + 4
        b = decode_block(data)
        assert (b.layout, b.order, b.sequence) == (2, order, 7)
        assert b.temperature_c == (70.0, -10.0, 150.0)
        np.testing.assert_array_equal(b.terms, terms.astype(np.float32))
        np.testing.assert_array_equal(b.numbers_at(500.0), b.numbers_at(150.0))  # clamped
    assert MAX_BLOCK_SIZE == 424


@pytest.mark.parametrize(
    ("offset", "value", "problem"),
    [
        (32, b"\x04", "order is 4"),  # K beyond 3 (then the size is wrong too)
        (24, np.float32(200.0).tobytes(), "temperature range"),  # Tmin > Tmax
        (33, b"\x01", "reserved"),
        (40, b"\x7f\xc0\x00\x00"[::-1], "NaN"),
    ],
)
def test_codec_refusals(offset, value, problem):
    terms = np.concatenate([np.eye(3).ravel(), [0, 0, 0], np.eye(3).ravel(), [0, 0, 0]])
    c = ThermalCoefficients(np.vstack([terms, terms * 0]), 25.0, 0.0, 100.0, ReferenceField(58, 52))
    data = bytearray(encode_block(c, 1, 5, 1))
    data[offset : offset + len(value)] = value
    data[-4:] = crc32(bytes(data[:-4])).to_bytes(4, "little")
    with pytest.raises(BlockError, match=problem):
        decode_block(bytes(data))


def test_the_probe_applies_a_layout_2_block_at_its_own_temperature(hot):
    sim, probe = hot.sim, hot.probe
    # warmed through, 120 °C, and its thermometer too: it lags the dies (thermometer_lag_s)
    hot.clock.sleep(30.0 + 10 * SimProbeConfig().thermometer_lag_s)
    assert probe.read(odm.LARGEST_BLOCK) == 424 and probe.accepts_layout(
        LAYOUT_TEMPERATURE_POLYNOMIAL
    )
    c = fitted(sim)
    report = probe.write_calibration(c)  # written, read back, activated, 0x2001 checked
    assert report.sequence == 1
    active = probe.read_active_calibration()
    assert active.thermal is not None and active.thermal.order == 3
    np.testing.assert_allclose(active.thermal.terms, c.terms, rtol=1e-6)
    temperature = probe.read(odm.RAW, 7) / 100
    assert temperature == pytest.approx(120.0, abs=0.1)
    g = np.array([probe.read(odm.CALIBRATED, i) for i in (1, 2, 3)])
    # the true gravity of the pose, within the float32 and polynomial error
    from calib import frames
    want = frames.gravity_vector(POSE.azimuth_deg, POSE.inclination_deg, POSE.toolface_deg)
    assert np.max(np.abs(g - want)) < 2e-4
    # the same block's T0 coefficients alone (layout 1) are off at 120 °C
    flat = encode_block(c.at(c.reference_c), 2, sim.serial_number, 1)
    sim.firmware.write_object(odm.SLOT_A if active.slot == 2 else odm.SLOT_B, 0, flat)
    sim.firmware.write_object(odm.ACTIVE_SLOT, 0, bytes([1 if active.slot == 2 else 2]))
    g_flat = np.array([probe.read(odm.CALIBRATED, i) for i in (1, 2, 3)])
    assert np.max(np.abs(g_flat - want)) > 10 * np.max(np.abs(g - want))


def test_older_firmware_refuses_layout_2_and_keeps_its_calibration(tmp_path):
    b = Bench(tmp_path, firmware="2.4.1")
    try:
        sim, probe = b.sim, b.probe
        assert probe.read(odm.LARGEST_BLOCK) == 120
        assert not probe.accepts_layout(LAYOUT_TEMPERATURE_POLYNOMIAL)
        probe.write_calibration(sim.truth.coefficients(58.0, 52.0, serial=sim.serial))
        before = probe.read_active_calibration()
        slots = [probe.read_bytes(odm.SLOT_INDEX[s]) for s in (1, 2)]
        with pytest.raises(BadInput, match=r"firmware 2\.4\.1 takes blocks of up to 120 bytes"):
            probe.write_calibration(fitted(sim))
        assert probe.read_active_calibration() == before
        assert [probe.read_bytes(odm.SLOT_INDEX[s]) for s in (1, 2)] == slots
        # and the firmware itself: abort 0x06090030, the slot as it was
        with pytest.raises(SdoAbortedError) as exc:
            sim.firmware.write_object(odm.SLOT_B, 0, encode_block(fitted(sim), 9,
                                                                  sim.serial_number, 1))
        assert exc.value.code == 0x06090030
        assert probe.read_bytes(odm.SLOT_B) == slots[1]
    finally:
        b.close()
