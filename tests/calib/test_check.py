"""calib.check: the station's state from a check standard's captures, judged against the
qualification's — against synthetic truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import check, design, frames, stand
from calib.errors import InputDataError
from calib.information import Noise
from calib.refine import PoseNoise
from calib.seat import Certificate, swing_twist
from calib.stand import StandGeometry
from calib.synthetic import draw_probe_truth
from rig.stand.map import RS3, kinematics

DIP, FIELD = 58.0, 52.0
# a check's tour (as calib.check.design_check chose it for the RS-3 at 100 samples)
POSES = np.array([
    [0, 0, 0], [0, 15, 0], [330, 30, 0], [330, 45, 0], [330, 75, 330], [0, 30, 330],
    [0, 15, 330], [0, 0, 330], [330, -30, 330], [330, -90, 0], [0, -60, 30], [240, 75, 150],
], dtype=float)
LIMITS = {"seat_field": 50.0, "seat_tilt": 0.02, "stand_azimuth_zero": 1.0,
          "stand_inclination_zero": 0.25, "stand_axis_tilt": 0.02, "stand_encoder_scale": 222.0}
GEOMETRY = StandGeometry(0.01, -0.02, (100.0, -50.0, 30.0))
SEAT = Rotation.from_rotvec(np.radians([0.05, 0.1, -0.07])).as_matrix()
FIELD_UT = np.array([0.3, -0.1, 0.2])  # the seat's, in the probe's frame


def _standard(seed=1):
    truth = draw_probe_truth(np.random.default_rng(seed))
    c = truth.coefficients(DIP, FIELD)
    return truth, Certificate(c.accelerometer.matrix, c.accelerometer.bias,
                              c.magnetometer.matrix, c.magnetometer.bias)


def _readings(truth, field_ut=FIELD_UT, seat=SEAT, geometry=GEOMETRY, az0=0.3, inc0=-0.05):
    """What the standard reads seated (noise-free): the stand, the seat and its field."""
    r = stand.rotation(POSES, geometry, az0, inc0) @ seat
    b = np.einsum("nji,j->ni", r, frames.reference_field(DIP, FIELD)) + field_ut
    return truth.raw(r[:, 2, :], b)


def _truth_terms(field_ut=FIELD_UT, seat=SEAT, geometry=GEOMETRY, az0=0.3, inc0=-0.05):
    tilt, twist = swing_twist(seat)
    g = geometry
    return np.array([*(field_ut * 1e3), *np.degrees(tilt), np.degrees(twist), az0, inc0,
                     g.inclination_axis_tilt_deg, g.toolface_axis_tilt_deg,
                     *g.encoder_scale_ppm])


def test_without_noise_the_check_gives_the_station_exactly():
    truth, standard = _standard()
    acc, mag = _readings(truth)
    fit = check.fit_check(POSES, acc, mag, PoseNoise.of(len(POSES), 1.0, 1.0), standard)
    assert fit.chi2 < 1e-12
    assert fit.dip_deg == pytest.approx(DIP, abs=1e-9)
    assert fit.total_field_ut == pytest.approx(FIELD, rel=1e-12)
    np.testing.assert_allclose(check.estimate(fit).values, _truth_terms(), atol=1e-7)


def test_with_noise_the_errors_are_as_large_as_the_standard_errors_say():
    truth, standard = _standard(2)
    rng = np.random.default_rng(7)
    clean = np.hstack(_readings(truth))
    sigma = np.array([2.0] * 3 + [1.5] * 3)  # counts: a 100-sample mean's
    z = []
    for _ in range(30):
        noisy = clean + sigma * rng.standard_normal(clean.shape)
        fit = check.fit_check(POSES, noisy[:, :3], noisy[:, 3:],
                              PoseNoise.of(len(POSES), 2.0, 1.5), standard)
        est = check.estimate(fit)
        z.append((est.values - _truth_terms()) / est.se())
    z = np.array(z)
    # 30 × 13 standardised errors: their rms is 1 within its statistical error
    assert 0.8 < np.sqrt(np.mean(z**2)) < 1.2
    assert np.all(np.abs(z.mean(axis=0)) < 4 / np.sqrt(len(z)))


def test_the_earths_field_changing_is_not_taken_for_the_seats():
    # the site's field 40 nT stronger and 0.05° steeper than at the qualification: the
    # check estimates both, the seat's field stays where it is
    truth, standard = _standard(3)
    r = stand.rotation(POSES, GEOMETRY, 0.3, -0.05) @ SEAT
    b = np.einsum("nji,j->ni", r, frames.reference_field(DIP + 0.05, FIELD + 0.04)) + FIELD_UT
    acc, mag = truth.raw(r[:, 2, :], b)
    fit = check.fit_check(POSES, acc, mag, PoseNoise.of(len(POSES), 1.0, 1.0), standard)
    np.testing.assert_allclose(check.estimate(fit).values[:3], FIELD_UT * 1e3, atol=1e-6)
    assert fit.total_field_ut == pytest.approx(FIELD + 0.04, abs=1e-9)


def test_too_few_poses_are_refused():
    truth, standard = _standard()
    acc, mag = _readings(truth)
    with pytest.raises(InputDataError, match="more than 2 poses"):
        check.fit_check(POSES[:2], acc[:2], mag[:2], PoseNoise.of(2, 1.0, 1.0), standard)


def _estimate(values, se):
    return check.Estimate(np.asarray(values, float), np.diag(np.asarray(se, float) ** 2))


def test_a_group_fails_only_beyond_its_limit_and_beyond_its_noise():
    se = np.full(check.N_QUANTITIES, 1e-4)
    se[:3] = 3.0  # nT
    then = _estimate(np.zeros(check.N_QUANTITIES), se)
    same = check.judge(then, then, LIMITS, 0.01)
    assert not any(r.failed for r in same)
    field = np.zeros(check.N_QUANTITIES)
    field[:3] = [60.0, 0.0, 80.0]  # 100 nT
    found = {r.key: r for r in check.judge(_estimate(field, se), then, LIMITS, 0.01)}
    assert found["seat_field"].failed and found["seat_field"].size == pytest.approx(100.0)
    assert found["seat_field"].change == pytest.approx((60.0, 0.0, 80.0))
    assert found["seat_field"].change_se == pytest.approx((3 * 2**0.5,) * 3)
    assert not found["seat_tilt"].failed
    # significant, but within the limit: a check does not fail on what does no harm
    small = np.zeros(check.N_QUANTITIES)
    small[0] = 40.0
    r = check.judge(_estimate(small, se), then, LIMITS, 0.01)[0]
    assert r.significant and not r.beyond_limit and not r.failed
    # beyond the limit, but within the noise of a poor check: not significant, no fail
    noisy = se.copy()
    noisy[:3] = 60.0
    r = check.judge(_estimate(small * 1.5, noisy), _estimate(np.zeros(13), noisy), LIMITS,
                    0.01)[0]
    assert r.beyond_limit and not r.significant and not r.failed
    # a group without a limit is reported, never judged
    twist = np.zeros(check.N_QUANTITIES)
    twist[5] = 5.0
    r = {r.key: r for r in check.judge(_estimate(twist, se), then, LIMITS, 0.01)}
    assert r["toolface_zero"].limit is None and not r["toolface_zero"].failed


def test_the_smallest_change_a_check_detects():
    # worst direction σ = 4 nT: beyond the limit (50) by z(0.99) = 2.326 σ
    threshold = 16.0
    assert check.detectable(np.diag([4.0, 1.0, 1.0]) ** 2, "magnitude", 50.0, threshold) == (
        pytest.approx(50.0 + 2.326348 * 4.0, rel=1e-6))
    # a noisy check: the significance threshold (√16 σ) is the floor, not the limit
    assert check.detectable(np.diag([20.0, 1.0]) ** 2, "largest", 50.0, threshold) == (
        pytest.approx(80.0 + 2.326348 * 20.0, rel=1e-6))


def test_an_estimate_is_filed_and_read_back_checked():
    est = _estimate(np.arange(13.0), np.ones(13))
    again = check.Estimate.from_dict(est.to_dict())
    np.testing.assert_array_equal(again.values, est.values)
    doc = est.to_dict()
    doc["values"] = doc["values"][:5]
    with pytest.raises(InputDataError, match="13 values"):
        check.Estimate.from_dict(doc, "check_baseline")
    doc = est.to_dict() | {"names": ["x"]}
    with pytest.raises(InputDataError, match="check_baseline: expected the check's"):
        check.Estimate.from_dict(doc, "check_baseline")


def test_a_check_design_fits_its_budget_and_sees_every_judged_term():
    kin = kinematics(RS3)
    found = check.design_check(kin, Noise(), LIMITS, poses=8, samples=50, step_deg=90.0,
                               starts=2)
    assert len(found.poses_deg) == 8 and np.all(kin.reachable(found.poses_deg))
    # its tour is the least-time order of its poses, from home
    assert found.time.moves_s == pytest.approx(
        design.tour.best_order(found.poses_deg, kin).moves_s, rel=1e-9)
    se = found.bound.se()
    assert se[:3].max() < LIMITS["seat_field"] / 5  # every judged term well determined
    assert se[3:5].max() < LIMITS["seat_tilt"] / 5
    with pytest.raises(design.BudgetError, match="fits 5 s"):
        check.design_check(kin, Noise(), LIMITS, poses=8, samples=50, step_deg=90.0,
                           starts=1, budget_s=5.0)
