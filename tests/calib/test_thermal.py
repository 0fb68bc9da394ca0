"""calib.thermal against synthetic truth: polynomial coefficients in temperature."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib import frames, thermal
from calib.errors import DegenerateGeometryError, InputDataError
from calib.model import CoefficientsFormatError, ReferenceField
from calib.synthetic import draw_probe_truth, draw_thermal_truth

DIP, FIELD = 58.0, 52.0
POSES = np.array(
    [(a, i, t) for a in (0.0, 120.0, 240.0) for i in (-60.0, 0.0, 60.0) for t in (0, 120, 240)]
)
PLATEAUS = (-10.0, 25.0, 60.0, 95.0, 130.0, 150.0)


def tour(plateaus=PLATEAUS, spread_c=0.05, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.vstack([POSES] * len(plateaus))
    temps = np.repeat(plateaus, len(POSES)) + rng.normal(0.0, spread_c, len(poses))
    return poses, temps


def polynomial_truth(order: int, seed: int = 3) -> thermal.ThermalCoefficients:
    """Coefficients that are exactly polynomials of ``order`` in T (the model's own form)."""
    rng = np.random.default_rng(seed)
    probe = draw_probe_truth(rng)
    c = probe.coefficients(DIP, FIELD)
    a, m = c.accelerometer, c.magnetometer
    c0 = np.concatenate([a.matrix.ravel(), a.bias, m.matrix.ravel(), m.bias])
    terms = [c0]
    for k in range(1, order + 1):
        # matrices by up to 150 ppm/°C of their size, biases by up to 0.5 count/°C, the
        # higher terms as much over 60 °C
        size = np.repeat([np.abs(a.matrix).max(), 0.0, np.abs(m.matrix).max(), 0.0], [9, 3, 9, 3])
        step = (size * 1.5e-4 + np.repeat([0.0, 0.5, 0.0, 0.5], [9, 3, 9, 3])) / 60.0 ** (k - 1)
        terms.append(rng.uniform(-1.0, 1.0, 24) * step)
    return thermal.ThermalCoefficients(
        np.array(terms), 70.0, -20.0, 160.0, ReferenceField(DIP, FIELD)
    )


def raw_of(truth: thermal.ThermalCoefficients, poses, temps, az0=0.0, inc0=0.0):
    """Noise-free raw readings: raw = S(T)⁻¹·v + b(T) at the true (offset) poses."""
    true = poses + np.array([az0, inc0, 0.0])
    g = frames.gravity_vector(*true.T)
    b = frames.field_vector(*true.T, DIP, FIELD)
    c = truth.numbers_at(temps)
    wa = np.linalg.inv(c[:, 0:9].reshape(-1, 3, 3))
    wm = np.linalg.inv(c[:, 12:21].reshape(-1, 3, 3))
    return (
        np.einsum("nij,nj->ni", wa, g) + c[:, 9:12],
        np.einsum("nij,nj->ni", wm, b) + c[:, 21:24],
    )


def test_exact_without_noise_and_the_order_found():
    truth = polynomial_truth(2)
    poses, temps = tour()
    acc, mag = raw_of(truth, poses, temps, az0=0.4, inc0=-0.1)
    fit = thermal.fit_thermal(poses, acc, mag, temps, "auto", total_field_ut=FIELD,
                              reference_c=70.0)
    assert fit.order == 2
    assert fit.fit["order_selection"]["mode"] == "auto"
    np.testing.assert_allclose(fit.terms, truth.terms, rtol=1e-6, atol=1e-9)
    assert fit.reference.dip_deg == pytest.approx(DIP, abs=1e-7)
    assert fit.fit["stand"]["azimuth_zero_deg"] == pytest.approx(0.4, abs=1e-7)
    assert fit.fit["stand"]["inclination_zero_deg"] == pytest.approx(-0.1, abs=1e-7)
    assert fit.fit["residuals"]["max_inc_err_deg"] < 1e-6


def test_fixed_order_and_what_the_plateaus_support():
    truth = polynomial_truth(1)
    poses, temps = tour(plateaus=(0.0, 50.0))
    acc, mag = raw_of(truth, poses, temps)
    fit = thermal.fit_thermal(poses, acc, mag, temps, 1, total_field_ut=FIELD)
    assert fit.order == 1 and fit.fit["order_selection"]["mode"] == "fixed"
    # the same numbers whatever T0 the fit chose: compare at two temperatures
    for t in (0.0, 50.0):
        np.testing.assert_allclose(fit.numbers_at(t), truth.numbers_at(t), rtol=1e-7, atol=1e-8)
    with pytest.raises(InputDataError, match=r"2 plateau.*at most 1"):
        thermal.fit_thermal(poses, acc, mag, temps, 2, total_field_ut=FIELD)
    auto = thermal.fit_thermal(poses, acc, mag, temps, "auto", total_field_ut=FIELD)
    assert [c["order"] for c in auto.fit["order_selection"]["candidates"]] == [0, 1]


def test_noise_order_auto_within_statistics():
    truth = polynomial_truth(1, seed=5)
    poses, temps = tour()
    acc, mag = raw_of(truth, poses, temps)
    rng = np.random.default_rng(11)
    sigma = 2.0
    acc = acc + rng.normal(0.0, sigma, acc.shape)
    mag = mag + rng.normal(0.0, sigma, mag.shape)
    fit = thermal.fit_thermal(poses, acc, mag, temps, "auto", total_field_ut=FIELD,
                              acc_sigma_counts=sigma, mag_sigma_counts=sigma)
    assert fit.order == 1  # the data show a slope and nothing more
    p = {c["order"]: c["p_against_highest"] for c in fit.fit["order_selection"]["candidates"]}
    assert p[0] < thermal.ORDER_SIGNIFICANCE < p[1]
    assert fit.fit["refinement"]["reduced_chi2"] == pytest.approx(1.0, abs=0.15)
    se = fit.fit["standard_errors"]
    t0 = fit.reference_c
    c_truth = np.vstack([truth.numbers_at(t0), truth.terms[1]])
    se_terms = np.vstack([
        np.concatenate([np.ravel(se[s]["matrix"]), se[s]["bias"]])
        for s in ("accelerometer", "magnetometer")
    ]).reshape(-1)
    se_tc = np.concatenate([
        np.concatenate([np.ravel(se[s]["matrix_tc"][0]), se[s]["bias_tc"][0]])
        for s in ("accelerometer", "magnetometer")
    ])
    z0 = (fit.terms[0] - c_truth[0]) / se_terms
    z1 = (fit.terms[1] - c_truth[1]) / se_tc
    assert np.all(np.abs(np.concatenate([z0, z1])) < 4.5)
    assert 0.5 < np.sqrt(np.mean(np.concatenate([z0, z1]) ** 2)) < 1.6


def test_physical_drift_order_3_beats_room_temperature():
    truth = draw_thermal_truth(np.random.default_rng(2))
    poses, temps = tour()
    g = frames.gravity_vector(*poses.T)
    b = frames.field_vector(*poses.T, DIP, FIELD)
    acc, mag = truth.raw(g, b, temps)
    fitted = thermal.fit_thermal(poses, acc, mag, temps, "auto", total_field_ut=FIELD)
    flat = thermal.fit_thermal(poses, acc, mag, temps, 0, total_field_ut=FIELD)
    assert fitted.order >= 2
    best, worst = fitted.fit["residuals"], flat.fit["residuals"]
    assert best["max_inc_err_deg"] < 0.01 < worst["max_inc_err_deg"]
    rows = fitted.fit["residuals_vs_temperature"]
    assert [round(r["temperature_c"]) for r in rows] == [-10, 25, 60, 95, 130, 150]


def test_check_at_each_rows_temperature():
    truth = draw_thermal_truth(np.random.default_rng(4))
    poses, temps = tour()
    g = frames.gravity_vector(*poses.T)
    b = frames.field_vector(*poses.T, DIP, FIELD)
    acc, mag = truth.raw(g, b, temps)
    fit = thermal.fit_thermal(poses, acc, mag, temps, "auto", total_field_ut=FIELD)
    ok = thermal.check_thermal(fit, poses, acc, mag, temps)
    assert ok.passed
    assert len(ok.per_temperature()) == len(PLATEAUS)
    assert ok.to_dict()["poses"][0]["temperature_c"] == pytest.approx(temps[0])
    # the same readings claimed at room temperature: the drift shows, and fails
    wrong = thermal.check_thermal(fit, poses, acc, mag, np.full(len(temps), 25.0))
    assert not wrong.passed


def test_clamped_outside_the_range():
    truth = polynomial_truth(2)
    np.testing.assert_array_equal(truth.numbers_at(200.0), truth.numbers_at(160.0))
    np.testing.assert_array_equal(truth.numbers_at(-40.0), truth.numbers_at(-20.0))


def test_rig_coefficients_2_round_trip_and_refusals():
    truth = polynomial_truth(3)
    doc = truth.to_dict()
    assert doc["format"] == "rig-coefficients/2"
    assert doc["temperature"] == {"reference_c": 70.0, "min_c": -20.0, "max_c": 160.0,
                                  "order": 3}
    assert len(doc["accelerometer"]["matrix_tc"]) == 3
    back = thermal.ThermalCoefficients.from_json(truth.to_json())
    np.testing.assert_array_equal(back.terms, truth.terms)
    assert isinstance(thermal.load_coefficients(truth.to_json()), thermal.ThermalCoefficients)
    # matrix(T) = matrix + Σ matrix_tc[k−1]·(T − T0)^k, as DESIGN.md says
    t = 101.0
    m = np.array(doc["accelerometer"]["matrix"]) + sum(
        np.array(doc["accelerometer"]["matrix_tc"][k - 1]) * (t - 70.0) ** k for k in (1, 2, 3)
    )
    np.testing.assert_allclose(back.at(t).accelerometer.matrix, m, rtol=1e-12)

    def bad(change, match):
        d = json.loads(truth.to_json())
        change(d)
        with pytest.raises(CoefficientsFormatError, match=match):
            thermal.ThermalCoefficients.from_dict(d)

    bad(lambda d: d["temperature"].update(order=4), "temperature.order")
    bad(lambda d: d["temperature"].update(min_c=160.0), "min < max")
    bad(lambda d: d["magnetometer"]["bias_tc"].pop(), "magnetometer.bias_tc")
    bad(lambda d: d["accelerometer"]["matrix_tc"][0][0].__setitem__(0, True), "matrix_tc")
    bad(lambda d: d.pop("temperature"), "temperature: expected an object")
    bad(lambda d: d.update(format="rig-coefficients/3"), "format")


def test_a_plateau_that_is_no_calibration_is_named():
    truth = polynomial_truth(1)
    poses, temps = tour(plateaus=(0.0, 60.0))
    poses = poses.copy()
    poses[: len(POSES), 2] = 0.0  # the 0 °C plateau at one toolface and one azimuth only
    poses[: len(POSES), 0] = 0.0
    acc, mag = raw_of(truth, poses, temps)
    with pytest.raises(DegenerateGeometryError, match=r"plateau at -?0\.0 °C"):
        thermal.fit_thermal(poses, acc, mag, temps, "auto", total_field_ut=FIELD)


def test_bad_temperatures_are_refused():
    poses, temps = tour(plateaus=(0.0, 60.0))
    acc, mag = raw_of(polynomial_truth(1), poses, temps)
    temps[3] = np.nan
    with pytest.raises(InputDataError, match="temperature_c"):
        thermal.fit_thermal(poses, acc, mag, temps, "auto", total_field_ut=FIELD)
    with pytest.raises(InputDataError, match="temperature order"):
        thermal.fit_thermal(poses, acc, mag, np.zeros(len(poses)), 7, total_field_ut=FIELD)


def test_rows_outside_the_valid_range_are_refused_and_u_is_given_per_temperature():
    truth = draw_thermal_truth(np.random.default_rng(4))
    poses, temps = tour()
    g = frames.gravity_vector(*poses.T)
    b = frames.field_vector(*poses.T, DIP, FIELD)
    acc, mag = truth.raw(g, b, temps)
    fit = thermal.fit_thermal(poses, acc, mag, temps, "auto", total_field_ut=FIELD)
    assert (fit.min_c, fit.max_c) == (pytest.approx(temps.min()), pytest.approx(temps.max()))
    hot = temps.copy()
    hot[[3, 40]] = fit.max_c + 5.0
    with pytest.raises(InputDataError, match=r"2 row\(s\) outside the temperature range"):
        thermal.check_thermal(fit, poses, acc, mag, hot)
    cold = temps.copy()
    cold[0] = fit.min_c - 0.01  # by a hair: still not where it was made
    with pytest.raises(InputDataError, match="valid for"):
        thermal.check_thermal(fit, poses, acc, mag, cold)
    # with the stand's repeatability as the only source, U (k = 2) of INC at every
    # temperature is at least twice its 1σ (the sensors add to it, nothing takes away)
    rows = thermal.check_thermal(fit, poses, acc, mag, temps,
                                 stand_repeatability_deg=0.01).per_temperature()
    assert len(rows) == len(PLATEAUS)
    for row in rows:
        assert row["max_u"]["inc"] >= 2 * 0.01 * 0.999 and row["max_u"]["az"] > 0
