"""A thermal sweep against synthetic truth: the plan's control, and calib.thermal on rows at
their own temperatures with a thermometer that lags the sensors."""

from __future__ import annotations

import numpy as np
import pytest

from calib import frames, qc, thermal_bench, thermal_sweep
from calib.synthetic import draw_thermal_truth
from calib.thermal import fit_thermal, plateau_labels
from calib.thermal_rows import lag_identifiable, temperature_rates
from tests.calib.design_sets import CALIBRATION

pytestmark = pytest.mark.long(10)  # wall seconds of a worker: handed out first

FIELD, DIP = 52.0, 58.0
PLANT = thermal_sweep.Plant(5.0, 2.0, 420.0)


def _sweep(rate: float = 5.0):
    sp = thermal_sweep.setpoints(-10.0, 150.0, 40.0, rate, PLANT, (-40.0, 175.0))
    return thermal_sweep.trajectory(25.0, -10.0, 150.0, sp, PLANT)


def test_the_sweep_turns_before_each_end_so_the_probe_reaches_it_without_a_soak():
    tr = _sweep()
    probe, air = np.array(tr.probe_c), np.array(tr.air_c)
    assert -10.6 < probe.min() <= -10.0 and 150.0 <= probe.max() < 150.6
    assert air.max() < 175.0 and air.min() > -40.0  # within what the sleeve takes
    bound = thermal_sweep.bound_s(25.0, -10.0, 150.0, PLANT)
    assert bound == pytest.approx(60 * (35 / 2 + 160 / 5))
    assert bound < tr.end_s < 1.5 * 3600  # the target, on the plant model
    assert _sweep(3.0).end_s > tr.end_s  # slower heating, longer sweep


def test_the_rate_is_the_tightest_of_the_tour_the_lag_and_the_sleeve():
    assert thermal_sweep.choose_rate(PLANT, 60.0, 5.0, 0.5, 30.0) == 5.0  # the sleeve
    assert thermal_sweep.choose_rate(PLANT, 120.0, 5.0, 0.5, 30.0) == pytest.approx(2.5)
    assert thermal_sweep.choose_rate(PLANT, 60.0, 5.0, 0.5, 90.0) == pytest.approx(
        60 * 0.5 / (thermal_sweep.LAG_UNCERTAINTY_FRACTION * 90))


def test_a_sweep_is_cut_into_bins_and_rates_are_slopes_in_time():
    t = np.linspace(-10, 150, 161)
    labels = plateau_labels(t)
    assert labels.max() + 1 == 8 and np.all(np.diff(labels) >= 0)
    plateaus = np.repeat([-10.0, 25.0, 60.0], 5) + 0.01 * np.arange(15)
    assert list(plateau_labels(plateaus)) == [0] * 5 + [1] * 5 + [2] * 5
    time = np.arange(161) * 12.0  # 5 °C/min
    assert np.allclose(temperature_rates(t, time), 1 / 12)
    assert not lag_identifiable(t, temperature_rates(t, time))
    down = np.concatenate([t[::-1][:80], t[80:]])  # down to 70 °C and up again
    assert lag_identifiable(down, temperature_rates(down, time))


def _captures(lag_s: float, noise: bool, pose_s: float = 6.0):
    settings = thermal_bench.ThermalBenchSettings(thermometer_lag_s=lag_s, pose_s=pose_s)
    times, die, thermometer, _ = thermal_bench.sweep_rows(settings)
    rng = np.random.default_rng(5)
    truth = draw_thermal_truth(rng, reference_c=25.0)
    poses = CALIBRATION[np.arange(len(times)) % len(CALIBRATION)]
    acc, mag = truth.raw(frames.gravity_vector(*poses.T),
                         frames.field_vector(*poses.T, DIP, FIELD), die)
    if noise:
        acc = acc + rng.normal(0, settings.acc_sigma_counts, acc.shape)
        mag = mag + rng.normal(0, settings.mag_sigma_counts, mag.shape)
    sigma = {"acc_sigma_counts": np.full((len(times), 3), settings.acc_sigma_counts),
             "mag_sigma_counts": np.full((len(times), 3), settings.mag_sigma_counts)}
    return truth, poses, acc, mag, thermometer, times, sigma


def _worst(truth, c, temps=(-10.0, 5.0, 80.0, 140.0, 150.0)):
    grid = thermal_bench.score_grid()
    g = np.tile(frames.gravity_vector(*grid.T), (len(temps), 1))
    b = np.tile(frames.field_vector(*grid.T, DIP, FIELD), (len(temps), 1))
    t = np.repeat(temps, len(grid))
    va, vm = truth.raw(g, b, t)
    e = qc.pose_errors(*c.apply(va, vm, t), np.tile(frames.rotation_matrix(*grid.T),
                       (len(temps), 1, 1)), DIP, FIELD, qc.Limits())
    return np.nanmax(np.abs(e.inc_err_deg)), np.nanmax(np.abs(e.az_err_deg))


def test_a_sweep_with_a_90_s_thermometer_lag_at_5_c_per_min_calibrates_within_the_targets():
    truth, poses, acc, mag, temps, times, sigma = _captures(90.0, noise=True)
    c = fit_thermal(poses, acc, mag, temps, 3, total_field_ut=FIELD, time_s=times, **sigma)
    lag = c.fit["thermometer_lag"]
    assert lag["mode"] == "estimated"
    assert lag["lag_s"] == pytest.approx(90.0, abs=max(3 * lag["se_s"], 2.0))
    assert lag["hysteresis_c"] == pytest.approx(90.0 * (5 + 2) / 60, rel=0.15)
    assert c.min_c < -9.9 and c.max_c > 149.9  # the range of the corrected temperatures
    inc, az = _worst(truth, c)
    assert inc <= 0.03 and az <= 0.15
    # the same rows without their times: the lag is not undone, and it shows
    uncorrected = fit_thermal(poses, acc, mag, temps, 3, total_field_ut=FIELD, **sigma)
    assert uncorrected.fit["thermometer_lag"]["mode"] == "no row times"
    assert max(_worst(truth, uncorrected)[0] / 0.03, _worst(truth, uncorrected)[1] / 0.15) > 1


def test_one_ramp_cannot_show_the_lag_and_says_how_much_it_could_shift():
    _, poses, acc, mag, temps, times, sigma = _captures(30.0, noise=False)
    up = times > 1800  # the heating only: one direction, about one rate
    up &= temps < 110  # before the turn at the hot end
    c = fit_thermal(poses[up], acc[up], mag[up], temps[up], 2, total_field_ut=FIELD,
                    time_s=times[up], **{k: v[up] for k, v in sigma.items()})
    lag = c.fit["thermometer_lag"]
    assert lag["mode"] == "not identifiable" and lag["lag_s"] == 0.0
    assert lag["shift_c_per_lag_s"] == pytest.approx(5 / 60, rel=0.05)
    assert "up and down ramps" in lag["note"]
    given = fit_thermal(poses[up], acc[up], mag[up], temps[up], 2, total_field_ut=FIELD,
                        time_s=times[up], thermometer_lag_s=30.0,
                        **{k: v[up] for k, v in sigma.items()})
    assert given.fit["thermometer_lag"]["mode"] == "given"
    assert given.max_c > c.max_c + 2.0  # a row at 5 °C/min: 30 s × 5 °C/min warmer than it read
