"""The as-left check's arithmetic (calib.as_left) against synthetic truth: a probe that
applies the written coefficients passes exactly; one that applies them to other counts, or
whose output is off, fails naming the pose; the poses chosen see every sensor axis."""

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


def test_the_poses_chosen_see_every_axis_of_both_sensors():
    chosen = as_left.choose_poses(POSES, DIP)
    assert len(chosen) == 2 and len(set(chosen)) == 2
    r = frames.rotation_matrix(*POSES[list(chosen)].T)
    g = r[:, 2, :]
    b = np.einsum("nji,j->ni", r, frames.reference_field(DIP, 1.0))
    for v in (g, b):
        assert np.min(np.max(np.abs(v), axis=0)) > 0.3  # each axis well along one of them
        assert np.linalg.norm(np.cross(v[0], v[1])) > 0.5  # far from parallel
    # level poses alone see no gravity on x or y: any other pair does better
    level = np.array([[0, 0, 0], [90, 0, 0], [180, 0, 0]], dtype=float)
    assert as_left._seen(frames.rotation_matrix(*level[[0, 1]].T)[:, 2, :]) == 0.0
