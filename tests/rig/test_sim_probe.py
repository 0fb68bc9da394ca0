"""The simulated INC-3AM itself: physics against its truth, EEPROM slots in a file,
power-up slot choice, torn writes, serial-number safety, presence."""

import dataclasses
import threading

import numpy as np
import pytest

from calib import frames
from calib.frames import Pose
from rig import config
from rig.clock import VirtualClock
from rig.config import ProbeFaults, SimProbeConfig
from rig.devices import validate_serial
from rig.errors import BadInput, ConfigError
from rig.probe import od as odm
from rig.probe.block import block_crc_field, encode_block
from rig.probe.driver import open_probe
from rig.sim.probe import SimCanProbe, SimSerialProbe
from rig.sim.world import FixedPose, World

POSE = Pose(75.0, 20.0, 130.0)


class ManualClock:
    """A clock the test moves by hand (the probe samples exactly up to ``t``)."""

    scale = 1.0
    virtual = False

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(min(seconds, 0.005))


class RecordingPose(FixedPose):
    """A fixed pose that remembers the clock times the probe asked about."""

    def __init__(self, pose: Pose) -> None:
        super().__init__(pose)
        self.times: list[float] = []

    def true_rotation(self, t):
        self.times.append(t)
        return super().true_rotation(t)


def settings(tmp_path, **changes):
    return dataclasses.replace(SimProbeConfig(state_dir=tmp_path), **changes)


def wait_for_samples(sim, n):
    """The samples due by a ManualClock that was moved, taken as a read takes them (with the
    stream off the sampling thread sleeps: nobody sees a sample until it is read)."""
    read(sim, odm.RAW, 8)
    assert sim.stats.samples_taken >= n, f"{sim.stats.samples_taken} samples taken, expected {n}"


def read(sim, index, sub=0):
    fw = sim.firmware
    return odm.variable(fw.od, index, sub).decode_raw(fw.read_object(index, sub))


def block_for(sim, sequence, written=1_700_000_000):
    c = sim.truth.coefficients(58.0, 52.0, serial=sim.serial)
    return encode_block(c, sequence, sim.serial_number, written)


# ---------------------------------------------------------------- serial numbers


def test_a_user_serial_that_is_not_pr_nnnnnn_is_refused():
    with pytest.raises(BadInput, match=r"'\.\./\.\./x' is not a probe serial number"):
        validate_serial("../../x")


def test_simulated_probe_refuses_a_path_like_serial_before_touching_files(tmp_path):
    state = tmp_path / "state"
    with pytest.raises(BadInput, match=r"\[sim.probe\] serial: '../../x'"):
        SimSerialProbe(World(ManualClock()), settings(state, serial="../../x"))
    assert list(tmp_path.rglob("*")) == []


def test_insert_refuses_an_invalid_serial_and_keeps_the_probe(tmp_path):
    with SimSerialProbe(World(ManualClock()), settings(tmp_path)) as sim:
        with pytest.raises(BadInput):
            sim.insert("PR-12345")
        assert sim.serial == "PR-000123"


# ---------------------------------------------------------------- physics


@pytest.mark.parametrize("kind", ["can", "serial"])
def test_captured_raw_data_at_a_known_pose_agrees_with_the_truth(tmp_path, kind):
    clock = VirtualClock()
    world = World(clock.devices, source=FixedPose(POSE))
    make = SimCanProbe if kind == "can" else SimSerialProbe
    with make(world, settings(tmp_path)) as sim, open_probe(sim.probe_config(), clock) as p:
        block = p.capture(400)
    g, b = world.probe_vectors()
    expected_acc, expected_mag = sim.truth.raw(g, b)
    sigma_acc = 0.5e-3 * 10_000  # 0.5 mg in counts
    sigma_mag = 0.05 * 200  # 0.05 µT in counts
    n = len(block)
    assert np.all(np.abs(block.acc.mean(0) - expected_acc) < 5 * sigma_acc / np.sqrt(n) + 0.1)
    assert np.all(np.abs(block.mag.mean(0) - expected_mag) < 5 * sigma_mag / np.sqrt(n) + 0.1)
    assert np.allclose(block.acc.std(0), sigma_acc, rtol=0.25)
    assert np.allclose(block.mag.std(0), sigma_mag, rtol=0.25)
    # And the exact coefficients give the pose back from the averages.
    c = sim.truth.coefficients(58.0, 52.0)
    gc, bc = c.accelerometer.apply(block.acc.mean(0)), c.magnetometer.apply(block.mag.mean(0))
    att = frames.attitude(gc, bc)
    assert float(att.inclination_deg) == pytest.approx(POSE.inclination_deg, abs=0.02)
    assert float(att.azimuth_deg) == pytest.approx(POSE.azimuth_deg, abs=0.1)


def test_each_sample_is_taken_at_its_own_clock_time(tmp_path):
    clock = ManualClock()
    source = RecordingPose(POSE)
    with SimSerialProbe(World(clock, source=source), settings(tmp_path)) as sim:
        fw = sim.firmware
        with fw._lock:  # streaming: every sample is taken (off, only the latest is)
            fw.set_streaming(True)
            source.times.clear()
            clock.t = 0.505
            fw.catch_up()
            fw.set_streaming(False)
        times = sorted(set(source.times))
    # Gravity and field are both asked for at every sample time, 10 ms apart (100 Hz).
    assert len(times) == 50 and np.allclose(np.diff(times), 0.01)
    assert times[-1] == pytest.approx(0.5)


def test_a_sample_taken_while_the_stream_was_off_is_never_sent_however_late_the_thread(
    tmp_path,
):
    clock = VirtualClock()
    with SimSerialProbe(World(clock.devices, source=FixedPose(POSE)), settings(tmp_path)) as sim:
        fw = sim.firmware
        with fw._lock:  # the sampling thread stalls (a loaded host) …
            clock.sleep(1.0)  # … while 100 samples fall due with the stream off
            on_at = clock.now()
            fw.set_streaming(True)
        clock.sleep(0.2)
        with fw._lock:
            fw.catch_up()
            fw.set_streaming(False)
        times = [s.t for s in sim.history]
    assert len(times) == 20 and min(times) > on_at  # only the stream's own 0.2 s


def test_the_streamed_samples_are_the_same_however_the_thread_ran_while_the_stream_was_off(
    tmp_path,
):
    # with the stream off the sampling thread takes only the latest of the samples due when
    # it wakes, so how many it takes depends on the host; the streamed samples draw their
    # noise (and vibration) from a generator of their own, the latest sample with the stream
    # off (what 0x2000 and 0x2001 read) from one of its time: a dry run is the same run
    streamed, counted, latest = [], [], []
    for wakes in (1, 50):
        clock = VirtualClock()
        state = tmp_path / f"wakes-{wakes}"
        state.mkdir()
        probe = settings(state, vibration_mg=0.5, vibration_correlation_s=0.05)
        with SimSerialProbe(World(clock.devices, source=FixedPose(POSE)), probe) as sim:
            fw = sim.firmware
            with fw._lock:  # the test is the sampling thread here
                for _ in range(wakes):
                    clock.sleep(1.0 / wakes)
                    fw.catch_up()
                taken_off = sim.stats.samples_taken
                latest.append(fw.latest)
                fw.set_streaming(True)
                clock.sleep(0.2)
                fw.catch_up()
                fw.set_streaming(False)
            streamed.append([(s.t, s.acc, s.mag) for s in sim.history if s.t > 1.0 + 1e-9])
            counted.append(taken_off)
    assert counted[0] == counted[1] == 100  # 1 s at 100 Hz, each counted, taken or skipped
    assert len(streamed[0]) == 20 and streamed[0] == streamed[1]
    assert latest[0].t == pytest.approx(1.0) and latest[0] == latest[1]


def test_outputs_are_rounded_and_clipped_to_integer16(tmp_path):
    world = World(ManualClock(), source=FixedPose(POSE), disturbance_ut=np.array([0, 0, 400.0]))
    with SimSerialProbe(world, settings(tmp_path, acc_noise_mg=0, mag_noise_ut=0)) as sim:
        raw_mag = np.array([read(sim, odm.RAW, i) for i in (4, 5, 6)])
        _, expected = sim.truth.raw(*world.probe_vectors(0.0))
    assert np.any(np.abs(expected) > 32767)
    assert np.array_equal(raw_mag, np.clip(np.rint(expected), -32768, 32767))


def test_temperature_warms_up_and_drags_the_biases(tmp_path):
    clock = ManualClock()
    s = settings(
        tmp_path,
        acc_noise_mg=0,
        mag_noise_ut=0,
        warmup_c=10.0,
        warmup_tau_s=5.0,
        acc_drift_mg_per_c=1.0,
        acc_scale_ppm_per_c=0.0,  # the bias alone moves
        misalignment_mdeg_per_c=0.0,
        drift_curvature=0.0,
        thermometer_lag_s=0.0,
    )
    with SimSerialProbe(World(clock, source=FixedPose(POSE)), s) as sim:
        acc0 = np.array([read(sim, odm.RAW, i) for i in (1, 2, 3)])
        assert read(sim, odm.RAW, 7) == 2500
        clock.t = 10.0
        wait_for_samples(sim, 1000)
        warm_c = read(sim, odm.RAW, 7) / 100
        acc1 = np.array([read(sim, odm.RAW, i) for i in (1, 2, 3)])
        drift = sim.acc_drift_counts_per_c
    assert warm_c == pytest.approx(25 + 10 * (1 - np.exp(-2)), abs=0.01)
    assert np.allclose(acc1 - acc0, drift * (warm_c - 25), atol=1.0)
    assert np.all(np.abs(drift) <= 10.0) and np.any(np.abs(drift) > 1.0)  # 1 mg/°C per axis


@pytest.mark.parametrize("lag_s", [2.0, 5.0])  # 5: the lag equal to the warm-up's tau
def test_the_thermometer_lags_the_sensors_dies(tmp_path, lag_s):
    clock = ManualClock()
    s = settings(
        tmp_path, acc_noise_mg=0, mag_noise_ut=0, warmup_c=10.0, warmup_tau_s=5.0,
        acc_drift_mg_per_c=1.0, acc_scale_ppm_per_c=0.0, misalignment_mdeg_per_c=0.0,
        drift_curvature=0.0, thermometer_lag_s=lag_s,
    )
    with SimSerialProbe(World(clock, source=FixedPose(POSE)), s) as sim:
        acc0 = np.array([read(sim, odm.RAW, i) for i in (1, 2, 3)])
        clock.t = 4.0
        wait_for_samples(sim, 400)
        read_c = read(sim, odm.RAW, 7) / 100
        acc1 = np.array([read(sim, odm.RAW, i) for i in (1, 2, 3)])
        drift = sim.acc_drift_counts_per_c
    t = sim.firmware.latest.t if sim.firmware else 4.0
    die_c = 25 + 10 * (1 - np.exp(-t / 5))
    if lag_s == 5.0:
        lagged = 25 + 10 * (1 - np.exp(-t / 5) * (1 + t / 5))
    else:
        lagged = 25 + 10 * (1 - (5 * np.exp(-t / 5) - lag_s * np.exp(-t / lag_s)) / (5 - lag_s))
    assert read_c == pytest.approx(lagged, abs=0.01) and read_c < die_c - 0.5
    assert np.allclose(acc1 - acc0, drift * (die_c - 25), atol=1.0)  # the dies' temperature


def test_calibrated_output_uses_the_active_slot(tmp_path):
    clock = ManualClock()
    with SimSerialProbe(World(clock, source=FixedPose(POSE)), settings(tmp_path)) as sim:
        fw = sim.firmware
        with pytest.raises(Exception, match=r"0x08000024|No data"):
            fw.read_object(odm.CALIBRATED, 1)
        fw.write_object(odm.SLOT_A, 0, block_for(sim, 1))
        fw.write_object(odm.ACTIVE_SLOT, 0, b"\x01")
        raw = np.array([read(sim, odm.RAW, i) for i in range(1, 7)], dtype=float)
        out = np.array([read(sim, odm.CALIBRATED, i) for i in range(1, 7)])
    c = sim.truth.coefficients(58.0, 52.0)
    assert np.allclose(out[:3], c.accelerometer.apply(raw[:3]), atol=1e-5)
    assert np.allclose(out[3:], c.magnetometer.apply(raw[3:]), atol=1e-3)
    assert np.linalg.norm(out[:3]) == pytest.approx(1.0, abs=0.005)


# ---------------------------------------------------------------- EEPROM


def test_slots_survive_a_restart_and_power_up_picks_the_highest_sequence(tmp_path):
    world = World(ManualClock())
    with SimSerialProbe(world, settings(tmp_path)) as sim:
        sim.firmware.write_object(odm.SLOT_A, 0, block_for(sim, 5))
        sim.firmware.write_object(odm.SLOT_B, 0, block_for(sim, 3))
        sim.firmware.write_object(odm.ACTIVE_SLOT, 0, b"\x02")
        assert read(sim, odm.ACTIVE_SLOT) == 2
    with SimSerialProbe(world, settings(tmp_path)) as sim:
        assert read(sim, odm.ACTIVE_SLOT) == 1  # sequence 5 beats 3
        assert read(sim, odm.ACTIVE_CRC) == block_crc_field(block_for(sim, 5))
        sim.firmware.write_object(odm.SLOT_B, 0, block_for(sim, 6))
    with SimSerialProbe(world, settings(tmp_path)) as sim:
        assert read(sim, odm.ACTIVE_SLOT) == 2
    assert (tmp_path / "PR-000123.eeprom").stat().st_size == 2 * 424  # two layout-2 slots


def test_torn_write_leaves_a_partial_slot_and_the_old_one_active(tmp_path):
    world = World(ManualClock())
    s = settings(tmp_path, faults=ProbeFaults(power_off_s=0))
    with SimSerialProbe(world, s) as sim:
        old = block_for(sim, 1)
        sim.firmware.write_object(odm.SLOT_A, 0, old)
        sim.inject(ProbeFaults(torn_write_bytes=45, power_off_s=0))
        new = block_for(sim, 2)
        with pytest.raises(Exception, match="power lost after 45 bytes"):
            sim.firmware.write_object(odm.SLOT_B, 0, new)
        image = (tmp_path / "PR-000123.eeprom").read_bytes()
        assert image[:120] == old and image[120:424] == b"\xff" * 304
        assert image[424:] == new[:45] + b"\xff" * (424 - 45)
        for _ in range(200):  # the power-loss thread takes the probe off
            if not sim.present:
                break
            threading.Event().wait(0.005)
        assert not sim.present
        sim.insert()
        assert read(sim, odm.ACTIVE_SLOT) == 1
        assert read(sim, odm.ACTIVE_CRC) == block_crc_field(old)
        with pytest.raises(Exception, match=r"0x08000022|present device state"):
            sim.firmware.write_object(odm.ACTIVE_SLOT, 0, b"\x02")


def test_eeprom_file_of_the_wrong_size_is_refused(tmp_path):
    (tmp_path / "PR-000123.eeprom").write_bytes(b"\x00" * 100)
    with pytest.raises(BadInput, match="100 bytes, expected 848"):
        SimSerialProbe(World(ManualClock()), settings(tmp_path))


def test_eeprom_file_of_two_layout_1_slots_is_read(tmp_path):
    world = World(ManualClock())
    with SimSerialProbe(world, settings(tmp_path)) as sim:
        block = block_for(sim, 3)
    (tmp_path / "PR-000123.eeprom").write_bytes(b"\xff" * 120 + block)  # a file from before
    with SimSerialProbe(World(ManualClock()), settings(tmp_path)) as sim:
        assert read(sim, odm.ACTIVE_SLOT) == 2
        assert read(sim, odm.ACTIVE_CRC) == block_crc_field(block)


# ---------------------------------------------------------------- presence


def test_remove_and_insert_another_probe(tmp_path):
    with SimSerialProbe(World(ManualClock()), settings(tmp_path)) as sim:
        truth = sim.truth
        sim.remove()
        assert not sim.present and sim.firmware is None
        sim.insert("PR-000777")
        assert sim.present and sim.stats.boots == 2
        assert read(sim, odm.IDENTITY, 4) == 777
        assert sim.truth != truth  # another probe, other errors
        assert sim.eeprom.path == tmp_path / "PR-000777.eeprom"


def test_truth_is_drawn_from_the_serial_within_the_bench_bounds(tmp_path):
    with SimSerialProbe(World(ManualClock()), settings(tmp_path)) as a:
        b = SimSerialProbe(World(ManualClock()), settings(tmp_path))
        b.close()
        assert a.truth == b.truth  # same serial, same probe
    for sensor in (a.truth.accelerometer, a.truth.magnetometer):
        assert np.all(np.abs(sensor.scale) <= 0.05)
        assert np.all(np.abs(sensor.nonorthogonality_deg) <= 2.0)
        assert np.all(np.abs(sensor.misalignment_deg) <= 3.0)
        assert np.all(np.abs(sensor.bias_counts) <= 0.05 * 32767)


def test_a_path_like_serial_in_the_station_config_is_refused():
    with pytest.raises(ConfigError, match=r"sim\.probe\.serial: expected a probe serial"):
        config.loads('[sim.probe]\nserial = "../../x"\n')


def _samples(sim, n=400, rate=100.0):
    """The raw samples the probe's physics takes at n sample times, as it streams them
    (with the stream off each sample draws its noise afresh: only the latest is read)."""
    sim.firmware._streaming = True  # not sent: only catch_up() sends
    s = [sim.firmware._take(k / rate) for k in range(1, n + 1)]
    return np.array([x.acc for x in s], float), np.array([x.mag for x in s], float)


def test_vibration_stuck_and_noisy_axes_of_the_simulated_probe(tmp_path):
    from calib.noise import variance_factor

    world = World(ManualClock(), source=FixedPose(POSE))
    with SimSerialProbe(world, settings(tmp_path)) as sim:
        acc, _ = _samples(sim)
    assert variance_factor(acc[:50]) == 1.0  # white noise: independent samples
    s = settings(tmp_path, vibration_mg=2.0, vibration_correlation_s=0.05,
                 stuck_axis="mag_y", stuck_counts=1234, noisy_axis="acc_x", noisy_factor=10.0)
    with SimSerialProbe(World(ManualClock(), source=FixedPose(POSE)), s) as sim:
        acc_v, mag_v = _samples(sim)
        noise = sim.acc_noise_counts
    assert np.all(mag_v[:, 1] == 1234) and mag_v[:, 0].std() > 1.0
    # acc x: 10× the white noise (and the vibration); y, z: white and vibration only
    vib = 2e-3 * 10_000 * 1.1  # 2 mg through a sensitivity within ±5 % (and misalignment)
    assert acc_v[:, 0].std() > 8 * noise
    assert acc_v[:, 1].std() < np.hypot(noise, vib) * 1.3
    # time-correlated: ρ = e^(-0.01/0.05) = 0.82 from one sample to the next
    y = acc_v[:, 1] - acc_v[:, 1].mean()
    r1 = float(y[:-1] @ y[1:] / (y @ y))
    assert 0.5 < r1 < 0.9
    assert variance_factor(acc_v[:50, 1:]) > 3.0
