"""The stand's repeatability from a whole fit (calib.repeatability.stand_scatter), against
reversals captured on a stand of known repeatability with the probe's noise."""

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import frames, repeatability, seat
from calib.refine import PoseNoise
from calib.synthetic import draw_probe_truth
from procedures.posesets import load_pose_set

DIP, FIELD = 58.0, 52.0
# a qualification's captures: the default set and its first six again, both halves, the
# simulated probe's noise over 200 samples
POSES = load_pose_set("default").as_array()
POSES = np.vstack([POSES, POSES[:6]])
ACC, MAG = 0.5e-3 * 10000 / np.sqrt(200), 0.05 * 200 / np.sqrt(200)


def _reversal(rng, stand_deg):
    truth = draw_probe_truth(rng)
    halves = []
    for turn in (0.0, 180.0):
        moved = POSES + rng.normal(0.0, stand_deg, POSES.shape)
        r = frames.rotation_matrix(*moved.T) @ frames.rot_x(np.radians(turn))
        acc, mag = truth.raw(r[:, 2, :], np.einsum("nji,j->ni", r,
                                                   frames.reference_field(DIP, FIELD)))
        halves.append((acc + ACC * rng.standard_normal(acc.shape),
                       mag + MAG * rng.standard_normal(mag.shape)))
    acc, mag = np.vstack([h[0] for h in halves]), np.vstack([h[1] for h in halves])
    turned = np.repeat([False, True], len(POSES))
    noise = PoseNoise.of(2 * len(POSES), ACC, MAG, 0.003)
    rev = seat.roll_reversal(np.vstack([POSES, POSES]), acc, mag, turned, FIELD, noise)
    return rev, np.hstack([acc, mag]), noise


def test_the_stands_scatter_is_told_from_the_probes_noise_with_its_uncertainty():
    rng = np.random.default_rng(5)
    stand = np.array([0.003, 0.004, 0.002])
    reads, covered = [], 0
    for _ in range(3):
        rev, observed, noise = _reversal(rng, stand)
        found = repeatability.stand_scatter(rev.model, rev.theta, observed, noise,
                                            rev.refinement.free)
        assert found.poses == len(observed)
        assert np.all(found.interval_deg[:, 0] <= found.sigma_deg)
        assert np.all(found.sigma_deg <= found.interval_deg[:, 1])
        assert np.all(found.interval_deg[:, 1] <= found.upper_deg)
        covered += int(np.sum((found.interval_deg[:, 0] <= stand)
                              & (stand <= found.interval_deg[:, 1])))
        reads.append(found.sigma_deg)
    reads = np.array(reads)
    # inclination is seen by both sensors: to a few tenths of a mdeg; azimuth by the
    # magnetometer alone, along one direction per pose, whose noise is 7 mdeg: to ±2 mdeg
    assert np.mean(reads[:, 1]) == pytest.approx(0.004, abs=0.0008)
    assert np.mean(reads[:, 2]) == pytest.approx(0.002, abs=0.0008)
    assert found.se_deg[0] > found.se_deg[1]
    assert covered >= 5  # of 9 intervals of 68 %


def test_no_scatter_reads_as_none_within_its_bound():
    rng = np.random.default_rng(8)
    rev, observed, noise = _reversal(rng, np.zeros(3))
    found = repeatability.stand_scatter(rev.model, rev.theta, observed, noise,
                                        rev.refinement.free)
    # none is read as scatter beyond what its own uncertainty allows, and the bounds are
    # those of what the probe's noise can hide (azimuth the most, along one direction)
    assert np.all(found.sigma_deg <= 2.5 * found.se_deg)
    assert np.all(found.upper_deg < [0.006, 0.0025, 0.0025])


# ---------------------------------------------------------------- against synthetic truth
# One qualification's design with the stand's scatter and the probe's noise drawn afresh
# each time, at the probe's true coefficients: the estimate takes what the fit's
# parameters absorb out itself, whatever the fit's weights, so no refit is needed here.

TRUE_DEG = np.full(3, 0.003)


@functools.cache
def _qualification():
    """The model of a qualification's joint fit at its truth (the probe turned 180° in a
    straight seat): its parameters, its noise-free readings and their derivatives by the
    poses' true angles."""
    truth = draw_probe_truth(np.random.default_rng(11))
    poses = np.vstack([POSES, POSES])
    turned = np.repeat([False, True], len(POSES))
    r = frames.rotation_matrix(*poses.T) @ np.where(turned[:, None, None],
                                                     frames.rot_x(np.pi), np.eye(3))
    acc, mag = truth.raw(r[:, 2, :], np.einsum("nji,j->ni", r,
                                               frames.reference_field(DIP, FIELD)))
    noise = PoseNoise.of(len(poses), ACC, MAG, 0.003)
    rev = seat.roll_reversal(poses, acc, mag, turned, FIELD, noise)  # exact: no noise
    return rev, noise, rev.model.predict(rev.theta), rev.model.pose_derivatives(rev.theta)


def _readings(rng, stand_deg):
    """The qualification's readings: the stand's scatter through each pose plus noise."""
    _, _, clean, d = _qualification()
    n = len(clean)
    moved = np.einsum("na,nai->ni", rng.normal(0.0, 1.0, (n, 3)) * np.radians(stand_deg), d)
    return clean + moved + np.hstack([ACC * rng.standard_normal((n, 3)),
                                      MAG * rng.standard_normal((n, 3))])


def _scatter(observed):
    rev, noise, _, _ = _qualification()
    return repeatability.stand_scatter(rev.model, rev.theta, observed, noise,
                                       rev.refinement.free)


def test_it_reads_a_stand_at_its_true_scatter_within_the_monte_carlo_error():
    rng = np.random.default_rng(12)
    found = [_scatter(_readings(rng, TRUE_DEG)) for _ in range(16)]
    v = np.array([f.sigma_deg for f in found]) ** 2 * 1e6  # mdeg²
    # restricted likelihood: each variance unbiased (the azimuth's, bounded at 0, a little
    # high, so inclination and toolface are judged), within 3 of its Monte-Carlo errors
    mc_se = v.std(axis=0, ddof=1) / np.sqrt(len(v))
    assert np.all(np.abs(v[:, 1:].mean(axis=0) - 9.0) <= 3.0 * mc_se[1:])
    lo = np.array([f.interval_deg[:, 0] for f in found])
    hi = np.array([f.interval_deg[:, 1] for f in found])
    covered = np.mean((lo <= TRUE_DEG) & (hi >= TRUE_DEG))
    # 48 intervals of 68 %: within 3 binomial standard errors (0.20)
    assert 0.48 <= covered <= 0.88


@settings(max_examples=4, deadline=None, derandomize=True)
@given(st.floats(-3.0, 3.0), st.integers(0, 36))
def test_what_the_fit_absorbs_is_no_misfit_whatever_its_weights(step, which):
    # readings moved along a fitted parameter (as a fit weighted otherwise would have
    # left them) read the same scatter: the estimate does not lean on the weights the
    # fit was given (the configured repeatability) — exactly in the linear model, here
    # to the optimiser's tolerance (0.01 mdeg)
    rev, noise, _, _ = _qualification()
    observed = _readings(np.random.default_rng(3), TRUE_DEG)
    free = np.flatnonzero(rev.refinement.free)
    jac = rev.model.jacobian(rev.theta)[:, :, free[which % len(free)]]
    unit = np.sqrt(np.mean(np.hstack([noise.acc_counts, noise.mag_counts]) ** 2)
                   / np.mean(jac**2))
    base, moved = _scatter(observed), _scatter(observed + step * unit * jac)
    np.testing.assert_allclose(moved.sigma_deg, base.sigma_deg, atol=1e-5)
    np.testing.assert_allclose(moved.interval_deg, base.interval_deg, atol=1e-5)


def test_the_configured_repeatability_the_fit_is_weighted_by_does_not_move_the_reading():
    rng = np.random.default_rng(4)
    _, observed, noise = _reversal(rng, TRUE_DEG)
    poses, turned = np.vstack([POSES, POSES]), np.repeat([False, True], len(POSES))
    reads = []
    for weights_deg in (0.001, 0.010):  # a third and three times the truth
        weighted = PoseNoise.of(len(observed), noise.acc_counts, noise.mag_counts, weights_deg)
        rev = seat.roll_reversal(poses, observed[:, :3], observed[:, 3:], turned, FIELD,
                                 weighted)
        reads.append(repeatability.stand_scatter(rev.model, rev.theta, observed, weighted,
                                                 rev.refinement.free).sigma_deg)
    # the two fits differ (their weights do); what the scatter reads of them does not
    # (the fits' own nonlinearity aside: before, they read 0.1–0.9 mdeg apart)
    np.testing.assert_allclose(reads[0], reads[1], atol=1e-5)
