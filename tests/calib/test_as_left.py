"""The as-left check's arithmetic (calib.as_left) against synthetic truth: a probe that
applies the written coefficients passes exactly; one that applies them to other counts, or
whose output is off, fails naming the pose; one whose true error is at a limit does not
fail on its window's noise."""

import dataclasses

import numpy as np
import pytest

from calib import as_left, frames, qc
from calib.model import SensorCalibration
from calib.synthetic import draw_probe_truth

DIP, FIELD = 58.0, 50.0
POSES = np.array([[0, 0, 0], [90, 0, 90], [30, -20, 330], [90, 60, 270], [200, 45, 30],
                  [300, -60, 10], [0, 90, 0], [120, 10, 180]], dtype=float)


def _truth():
    return draw_probe_truth(np.random.default_rng(7))


def _outputs(truth, coefficients, poses, mag_factor=1.0, offset_g=0.0):
    """Per pose, 5 noise-free samples: raw counts from the truth, and the probe's output —
    the coefficients applied to its counts (``mag_factor`` × the driver's)."""
    g_true = frames.gravity_vector(*poses.T)
    b_true = frames.field_vector(*poses.T, DIP, FIELD)
    acc, mag = truth.raw(g_true, b_true)
    rows = {k: [] for k in ("g", "b", "acc", "mag", "t")}
    for i in range(len(poses)):
        a, m = np.tile(acc[i], (5, 1)), np.tile(mag[i], (5, 1))
        rows["acc"].append(a)
        rows["mag"].append(m)
        rows["g"].append(coefficients.accelerometer.apply(a) + np.array([offset_g, 0, 0]))
        rows["b"].append(coefficients.magnetometer.apply(m * mag_factor))
        rows["t"].append(np.full(5, 25.0))
    return rows


def _judge(coefficients, poses, rows):
    return as_left.judge(coefficients, [f"V{i}" for i in range(len(poses))], poses,
                         rows["g"], rows["b"], rows["acc"], rows["mag"], rows["t"], qc.Limits())


def test_a_probe_that_applies_the_written_coefficients_passes_exactly():
    truth = _truth()
    exact = truth.coefficients(DIP, FIELD)
    result = _judge(exact, POSES[:2], _outputs(truth, exact, POSES[:2]))
    assert result.passed and result.applies and not result.failures
    doc = result.to_dict()
    assert doc["verdict"] == "pass"
    assert doc["max_inc_err_deg"] == pytest.approx(0.0, abs=1e-9)
    assert doc["max_field_err_fraction"] == pytest.approx(0.0, abs=1e-12)
    assert doc["max_gravity_disagreement_g"] == 0.0


def test_coefficients_applied_to_other_counts_fail_as_not_applied():
    truth = _truth()
    exact = truth.coefficients(DIP, FIELD)
    # the driver reported 1/5 of the probe's magnetometer counts: coefficients fitted to
    # them are 5 × too large for the probe's own counts
    m = exact.magnetometer
    fitted = dataclasses.replace(exact, magnetometer=SensorCalibration(m.matrix * 5, m.bias / 5,
                                                                       "uT"))
    rows = _outputs(truth, fitted, POSES[:2])  # the probe applies them to its counts
    rows["mag"] = [x / 5 for x in rows["mag"]]  # the driver's counts of the same samples
    result = _judge(fitted, POSES[:2], rows)
    assert not result.applies and not result.passed
    assert 3 < result.to_dict()["max_field_err_fraction"] < 5  # |B| some 5 × the field
    # what the written coefficients give the driver's counts is the field itself
    assert result.failures[0].startswith("pose V0: the probe's own output differs from the "
                                         "written coefficients applied to the same samples")


def test_an_output_off_by_more_than_a_limit_fails_naming_the_pose_and_quantity():
    truth = _truth()
    exact = truth.coefficients(DIP, FIELD)
    rows = _outputs(truth, exact, POSES[:2], offset_g=0.02)  # the firmware adds 20 mg to x
    result = _judge(exact, POSES[:2], rows)
    assert not result.applies  # 20 mg from what the coefficients give
    # level: 20 mg along the tool axis is 1.15° of inclination
    assert "pose V0: the probe's own INC error -1.146° outside ±0.1°" in result.failures


def _off_by(coefficients, offset_g):
    """The coefficients with every calibrated gravity moved by ``offset_g`` (3,): a
    calibration whose error is known."""
    a = coefficients.accelerometer
    bias = a.bias - np.linalg.solve(a.matrix, np.asarray(offset_g, float))
    return dataclasses.replace(coefficients, accelerometer=SensorCalibration(a.matrix, bias, "g"))


def _noisy_windows(truth, coefficients, pose, n_windows, rng, samples=10):
    """``n_windows`` windows at ``pose`` of a probe that applies ``coefficients`` to its
    noisy counts (0.25 ‰ of each vector a sample and axis)."""
    g_true = frames.gravity_vector(*pose)
    b_true = frames.field_vector(*pose, DIP, FIELD)
    acc0, mag0 = truth.raw(g_true, b_true)
    for _ in range(n_windows):
        acc = acc0 + rng.normal(0.0, 2.5e-4 * np.linalg.norm(acc0), (samples, 3))
        mag = mag0 + rng.normal(0.0, 2.5e-4 * np.linalg.norm(mag0), (samples, 3))
        yield as_left.judge(coefficients, ["V0"], [pose], [coefficients.accelerometer.apply(acc)],
                            [coefficients.magnetometer.apply(mag)], [acc], [mag],
                            [np.full(samples, 25.0)], qc.Limits())


def test_a_probe_at_a_limit_is_not_failed_on_the_windows_noise_one_past_it_is():
    truth = _truth()
    exact = truth.coefficients(DIP, FIELD)
    level = np.array([0.0, 0.0, 0.0])  # x along the tool axis: its offset is INC error
    rng = np.random.default_rng(3)
    limit = qc.Limits().inclination_deg
    at_limit = _off_by(exact, [-np.sin(np.radians(limit)), 0, 0])
    results = list(_noisy_windows(truth, at_limit, level, 200, rng))
    inc = np.array([r.errors.inc_err_deg[0] for r in results])
    assert np.mean(inc) == pytest.approx(limit, abs=0.003)  # at the limit, half of them past
    assert np.mean(inc > limit) > 0.3
    assert all(r.applies for r in results)
    # NOISE_FALSE_FAIL: 1e-3 of the windows expected to fail, 0.2 of 200
    assert sum(not r.passed for r in results) <= 2
    allowance = results[0].to_dict()["poses"][0]["noise_allowance"]["inc_err_deg"]
    assert 0.005 < allowance < 0.05
    past = _off_by(exact, [-np.sin(np.radians(limit + 0.06)), 0, 0])  # 0.06° past it
    failed = [not r.passed for r in _noisy_windows(truth, past, level, 50, rng)]
    assert all(failed)
