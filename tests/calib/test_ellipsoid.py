import numpy as np
import pytest

from calib import frames
from calib.ellipsoid import fit_ellipsoid
from calib.errors import DegenerateGeometryError, InputDataError, NotAnEllipsoidError
from calib.synthetic import draw_probe_truth


def _readings(truth, poses):
    p = np.asarray(poses, float)
    return truth.raw(frames.gravity_vector(*p.T), frames.field_vector(*p.T, 58.0, 52.0))


def test_centre_and_sphere_map_are_exact_without_noise(rng, poses):
    truth = draw_probe_truth(rng, misalignment_deg=10.0, nonorthogonality_deg=5.0)
    acc, _ = _readings(truth, poses)
    ell = fit_ellipsoid(acc, "accelerometer")
    np.testing.assert_allclose(ell.center, truth.accelerometer.bias_counts, atol=1e-7)
    s0 = ell.sphere_map(1.0)
    np.testing.assert_allclose(np.linalg.norm((acc - ell.center) @ s0.T, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(ell.radial_residuals(acc), 0.0, atol=1e-12)
    # S0⁻¹ is lower-triangular: stage 1 leaves only the rotation unknown, and equals the
    # truth's diag(k)·T exactly (no small-angle approximation)
    w = truth.accelerometer.matrix(truth.acc_counts_per_g)
    lower = np.linalg.inv(s0)
    np.testing.assert_allclose(np.triu(lower, 1), 0.0, atol=1e-9)
    _, r = np.linalg.qr(w.T)
    np.testing.assert_allclose(lower, r.T * np.sign(np.diag(r)), rtol=1e-9, atol=1e-6)


def test_radius_scales_the_sphere(rng, poses):
    _, mag = _readings(draw_probe_truth(rng), poses)
    ell = fit_ellipsoid(mag, "magnetometer")
    norms = np.linalg.norm((mag - ell.center) @ ell.sphere_map(52.0).T, axis=1)
    np.testing.assert_allclose(norms, 52.0, rtol=1e-12)


def test_one_toolface_is_refused_from_the_geometry_however_many_poses(rng):
    # 60 poses, all at toolface 0: gravity only sweeps the x–z plane of the probe
    poses = [(a, i, 0.0) for a in range(0, 360, 60) for i in range(-80, 81, 16)]
    acc, mag = _readings(draw_probe_truth(rng), poses)
    with pytest.raises(DegenerateGeometryError, match=r"accelerometer: .*only a plane"):
        fit_ellipsoid(acc + rng.normal(0, 2, acc.shape), "accelerometer")
    fit_ellipsoid(mag, "magnetometer")  # the field directions do spread: that sensor is fine


def test_two_inclinations_are_refused_as_two_circles(rng):
    poses = [(0.0, i, t) for i in (-30.0, 30.0) for t in range(0, 360, 20)]
    acc, _ = _readings(draw_probe_truth(rng), poses)
    with pytest.raises(DegenerateGeometryError, match="more than one quadric"):
        fit_ellipsoid(acc, "accelerometer")


def test_too_few_poses_named(rng, poses):
    acc, _ = _readings(draw_probe_truth(rng), poses[:8])
    with pytest.raises(InputDataError, match="8 poses, but the ellipsoid fit needs at least 9"):
        fit_ellipsoid(acc, "accelerometer")


def test_readings_on_a_hyperboloid_are_not_an_ellipsoid(rng):
    # x² + y² − z² = 1, sampled widely: a quadric, but not an ellipsoid
    u, v = rng.uniform(-1.5, 1.5, 60), rng.uniform(0, 2 * np.pi, 60)
    pts = np.column_stack([np.cosh(u) * np.cos(v), np.cosh(u) * np.sin(v), np.sinh(u)])
    with pytest.raises(NotAnEllipsoidError, match="hyperboloid"):
        fit_ellipsoid(1000 * pts, "magnetometer")


def test_geometry_scores_a_good_pose_set_well(poses, rng):
    acc, mag = _readings(draw_probe_truth(rng), poses)
    for raw in (acc, mag):
        g = fit_ellipsoid(raw, "sensor").geometry
        assert g.spread > 0.3 and g.quadric_margin > 0.3
