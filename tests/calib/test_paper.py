import numpy as np
import pytest

from calib import bench, frames
from calib.ellipsoid import fit_ellipsoid
from calib.paper import small_angle_shape, small_rotation
from calib.synthetic import SensorErrors


def test_small_angle_shape_formulas_are_exact_for_unit_row_axes(poses):
    # k = √a', α = asin(d'/√(a'b')), γ = asin(e'/√(a'c')) and the β reading are exact for
    # axes of unit rows; the approximation is only in putting them into T_s afterwards.
    e = SensorErrors((0.03, -0.02, 0.04), (1.5, -2.0, 0.7), (2.0, 1.0, -3.0), (100, -50, 20))
    w = e.matrix(10_000.0)
    raw = frames.gravity_vector(*poses.T) @ w.T + np.array(e.bias_counts)
    shape = small_angle_shape(fit_ellipsoid(raw, "accelerometer"), 1.0)
    np.testing.assert_allclose(shape.k, 10_000.0 * (1 + np.array(e.scale)), rtol=1e-9)
    np.testing.assert_allclose(
        np.degrees([shape.alpha, shape.beta, shape.gamma]), e.nonorthogonality_deg, atol=1e-7
    )
    # …while K⁻¹ built from the simplified T_s is off by order angle²
    exact = np.linalg.inv(np.linalg.qr(w.T)[1].T * np.sign(np.diag(np.linalg.qr(w.T)[1])))
    err = np.abs(shape.compensation() - exact).max() / np.abs(exact).max()
    assert 1e-5 < err < 1e-2


def test_small_rotation_is_first_order():
    r = small_rotation(0.01, 0.02, -0.03)
    np.testing.assert_allclose(r + r.T, 2 * np.eye(3))
    assert np.linalg.det(r) == pytest.approx(1 + 0.01**2 + 0.02**2 + 0.03**2)


def test_paper_bench_shows_its_approximation(rng, poses):
    result = bench.run(poses, bench.BenchSettings(probes=2, seed=3), methods=("paper",))
    (m,) = result.methods
    assert m.noise_free_max_deg["inc"] > 1e-3  # not exact, unlike two-stage
    assert m.noise_free_max_deg["tf"] > 0.1  # blind to the roll about the tool axis
