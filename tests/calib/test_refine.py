import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import bench, frames
from calib.refine import (
    AZIMUTH_ZERO_PARAM,
    N_PARAMS,
    PARAMETER_NAMES,
    PoseNoise,
    RawModel,
    direct_start,
    fisher_information,
    refine,
    whitening,
)
from calib.synthetic import draw_probe_truth

DIP, FIELD = 58.0, 52.0


def _numeric_jacobian(model: RawModel, theta: np.ndarray) -> np.ndarray:
    jac = np.zeros((len(model), 6, len(theta)))
    for k in range(len(theta)):
        h = 1e-7 * abs(theta[k]) + 1e-9
        up, down = theta.copy(), theta.copy()
        up[k] += h
        down[k] -= h
        jac[:, :, k] = (model.predict(up) - model.predict(down)) / (2 * h)
    return jac


@pytest.mark.parametrize("slip", [False, True])
def test_jacobian_is_the_derivative_of_the_model(rng, poses, slip):
    theta = bench.truth_theta(draw_probe_truth(rng), DIP, FIELD, 0.7, -0.2)
    model = RawModel.for_poses(poses, FIELD)
    if slip:
        model = model.with_slip(np.arange(len(poses)) >= 10)
        theta = np.concatenate([theta, [0.02, -0.01, 0.03]])
    jac = model.jacobian(theta)
    scale = np.abs(jac).max(axis=(0, 1))
    np.testing.assert_allclose(jac / scale, _numeric_jacobian(model, theta) / scale, atol=2e-7)


def test_the_model_is_a_stand_with_zero_offsets_exactly(rng, poses):
    # the probe truly sits at the read-back plus the offsets: the model predicts its
    # readings from the read-back alone, to rounding
    truth = draw_probe_truth(rng)
    true = poses + np.array([0.5, 0.1, 0.0])
    acc, mag = bench.simulate(truth, true, DIP, FIELD)
    theta = bench.truth_theta(truth, DIP, FIELD, 0.5, 0.1)
    pred = RawModel.for_poses(poses, FIELD).predict(theta)
    np.testing.assert_allclose(pred, np.hstack([acc, mag]), atol=1e-9)


def test_a_model_asked_at_one_theta_then_another_answers_each_as_a_fresh_one(rng, poses):
    """The model keeps the last θ's rotations for the solver's repeated questions: a new
    zero offset or stand geometry is computed anew, the same θ gets the same answer."""
    model = RawModel.for_poses(poses, FIELD, geometry=[1e-3, -2e-3, 0.0, 0.0, 0.0])
    base = bench.truth_theta(draw_probe_truth(rng), DIP, FIELD, 0.7, -0.2)
    other = base.copy()
    other[AZIMUTH_ZERO_PARAM] += 0.01  # other rotations
    for theta in (base, other, base, other):
        fresh = RawModel.for_poses(poses, FIELD, geometry=model.geometry)
        np.testing.assert_array_equal(model.predict(theta), fresh.predict(theta))
        np.testing.assert_array_equal(model.jacobian(theta), fresh.jacobian(theta))
    assert not np.array_equal(model.predict(base), model.predict(other))


def test_a_turn_in_the_seat_is_a_rotation_of_the_later_poses(rng, poses):
    truth = draw_probe_truth(rng)
    turn = np.radians([0.3, -0.2, 0.1])
    after = np.arange(len(poses)) >= 12
    r = frames.rotation_matrix(*poses.T)
    r[after] = r[after] @ Rotation.from_rotvec(turn).as_matrix()
    acc, mag = truth.raw(r[:, 2, :], np.einsum("nji,j->ni", r, frames.reference_field(DIP, FIELD)))
    theta = np.concatenate([bench.truth_theta(truth, DIP, FIELD), turn])
    pred = RawModel.for_poses(poses, FIELD).with_slip(after).predict(theta)
    np.testing.assert_allclose(pred, np.hstack([acc, mag]), atol=1e-9)


def test_stand_repeatability_in_the_pose_covariance(rng, poses):
    # many captures of one pose whose true angles scatter by σ per axis: the sample
    # covariance of the readings is the model's, both sensors moving together
    truth = draw_probe_truth(rng)
    theta = bench.truth_theta(truth, DIP, FIELD)
    pose = poses[5]
    sigma_deg = 0.05
    true = pose + rng.normal(0.0, sigma_deg, (4000, 3))
    acc, mag = bench.simulate(truth, true, DIP, FIELD)
    sample = np.cov(np.hstack([acc, mag]), rowvar=False)
    model = RawModel.for_poses(pose[None, :], FIELD)
    cov = model.covariance(theta, PoseNoise.of(1, 0.0, 0.0, sigma_deg))[0]
    scale = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    np.testing.assert_allclose(sample / scale, cov / scale, atol=0.08)  # ≈ 4/√4000 each
    assert abs(cov[0, 3]) > 0.1 * scale[0, 3]  # the sensors are correlated, not independent


def test_fisher_information_is_the_inverse_of_the_fit_covariance(rng, poses):
    truth = draw_probe_truth(rng)
    theta = bench.truth_theta(truth, DIP, FIELD, 0.5, 0.1)
    noise = PoseNoise.of(len(poses), 2.0, 2.08, 0.003)
    info = fisher_information(poses, theta, FIELD, noise)
    assert info.shape == (N_PARAMS, N_PARAMS) and len(PARAMETER_NAMES) == N_PARAMS
    model = RawModel.for_poses(poses, FIELD)
    exact = model.predict(theta)  # noise-free: χ² = 0, the covariance is the bound itself
    r = refine(model, theta, exact, noise)
    np.testing.assert_allclose(r.theta, theta, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(r.covariance @ info, np.eye(N_PARAMS), atol=1e-6)
    # brute force: Σ Jᵢᵀ·Σᵢ⁻¹·Jᵢ
    jac = model.jacobian(theta)
    cov = model.covariance(theta, noise)
    brute = sum(jac[i].T @ np.linalg.inv(cov[i]) @ jac[i] for i in range(len(poses)))
    np.testing.assert_allclose(info, brute, rtol=1e-8)
    # held parameters: their rows and columns left out
    free = np.ones(N_PARAMS, bool)
    free[25:] = False
    np.testing.assert_allclose(
        fisher_information(poses, theta, FIELD, noise, free), info[:25, :25], rtol=1e-12
    )


def test_whitening_gives_unit_covariance(rng):
    a = rng.normal(size=(4, 6, 6))
    cov = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(6)
    w = whitening(cov)
    unit = np.broadcast_to(np.eye(6), cov.shape)
    np.testing.assert_allclose(w @ cov @ np.swapaxes(w, 1, 2), unit, atol=1e-9)


def test_direct_start_needs_no_ellipsoid_and_the_fit_from_it_is_exact(rng):
    # toolfaces at 0/90/180/270° only: not an ellipsoid problem, but a linear one
    poses = np.array(
        [(a, i, t) for i in (-60, -20, 20, 60) for a in (0, 120, 240) for t in (0, 90, 180, 270)],
        float,
    )
    truth = draw_probe_truth(rng)
    acc, mag = bench.simulate(truth, poses + np.array([0.4, -0.1, 0.0]), DIP, FIELD)
    theta0 = direct_start(poses, acc, mag, FIELD)
    exact = bench.truth_theta(truth, DIP, FIELD, 0.4, -0.1)
    assert abs(np.degrees(theta0[24]) - DIP) < 2.0  # the dip grid's step, about
    model = RawModel.for_poses(poses, FIELD)
    r = refine(model, theta0, np.hstack([acc, mag]), PoseNoise.of(len(poses), 1.0, 1.0))
    np.testing.assert_allclose(r.theta[:24], exact[:24], rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(np.degrees(r.theta[24:]), [DIP, 0.4, -0.1], atol=1e-9)
