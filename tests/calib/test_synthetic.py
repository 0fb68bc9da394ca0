import numpy as np
import pytest

from calib import frames
from calib.synthetic import (
    SensorErrors,
    draw_probe_truth,
    draw_sensor_errors,
    nonorthogonality_matrix,
)


def test_sensitive_axes_are_unit_vectors_at_the_stated_angles():
    t = nonorthogonality_matrix(2.0, -1.0, 1.5)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0)
    # angle between x and y axes is 90° − α
    assert np.degrees(np.arccos(t[0] @ t[1])) == pytest.approx(88.0)
    assert np.degrees(np.arcsin(t[2, 0])) == pytest.approx(1.5)


def test_ideal_sensor_is_nominal_sensitivity():
    e = SensorErrors((0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    np.testing.assert_allclose(e.matrix(10_000), 10_000 * np.eye(3))


def test_exact_coefficients_invert_the_truth():
    truth = draw_probe_truth(np.random.default_rng(3))
    g = frames.gravity_vector([0, 30, 200], [10, -45, 80], [5, 100, 300])
    b = frames.field_vector([0, 30, 200], [10, -45, 80], [5, 100, 300], 58.0, 52.0)
    acc, mag = truth.raw(g, b)
    c = truth.coefficients(58.0, 52.0)
    np.testing.assert_allclose(c.accelerometer.apply(acc), g, atol=1e-12)
    np.testing.assert_allclose(c.magnetometer.apply(mag), b, atol=1e-9)


def test_drawn_errors_respect_their_bounds():
    rng = np.random.default_rng(0)
    for _ in range(200):
        e = draw_sensor_errors(rng)
        assert np.all(np.abs(e.scale) <= 0.05)
        assert np.all(np.abs(e.nonorthogonality_deg) <= 2.0)
        assert np.all(np.abs(e.misalignment_deg) <= 3.0)
        assert np.all(np.abs(e.bias_counts) <= 0.05 * 32_767)
