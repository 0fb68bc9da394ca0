"""calib.seat: the seat's tilt by roll reversal, the master against its certificate, the
stand's repeatability from revisits — against synthetic truth."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calib import frames, repeatability, seat
from calib.errors import DegenerateGeometryError
from calib.refine import PoseNoise
from calib.synthetic import ACC_COUNTS_PER_G, ProbeTruth, draw_probe_truth
from tests.calib.conftest import ring_poses

DIP, FIELD = 58.0, 52.0
small = st.floats(-np.radians(5), np.radians(5))


def _seat(tilt_deg, twist_deg=0.0):
    return seat.swing(np.radians(tilt_deg)) @ frames.rot_x(np.radians(twist_deg))


def _captures(truth: ProbeTruth, poses, mount, az0=0.0, inc0=0.0):
    """What a probe sitting at R_stand · mount reads (noise-free, unrounded)."""
    r = frames.rotation_matrix(poses[:, 0] + az0, poses[:, 1] + inc0, poses[:, 2]) @ mount
    return truth.raw(r[:, 2, :], np.einsum("nji,j->ni", r, frames.reference_field(DIP, FIELD)))


def _reversal(truth, poses, m, turn_deg, az0=0.0, inc0=0.0, acc_sigma=0.0, mag_sigma=0.0,
              rng=None):
    halves = [_captures(truth, poses, m @ frames.rot_x(np.radians(t)), az0, inc0)
              for t in (0.0, turn_deg)]
    acc = np.vstack([h[0] for h in halves])
    mag = np.vstack([h[1] for h in halves])
    if rng is not None:
        acc = acc + acc_sigma * rng.standard_normal(acc.shape)
        mag = mag + mag_sigma * rng.standard_normal(mag.shape)
    turned = np.repeat([False, True], len(poses))
    noise = PoseNoise.of(2 * len(poses), max(acc_sigma, 1e-3), max(mag_sigma, 1e-3))
    return seat.roll_reversal(np.vstack([poses, poses]), acc, mag, turned, FIELD, noise)


# ---------------------------------------------------------------- geometry


# an exact identity of two closed-form maps, which a wrong sign or axis breaks at nearly
# every draw: 50 (and hypothesis' own edge cases: zero tilt, twist near ±π), not 200
@settings(max_examples=50, deadline=None)
@given(small, small, st.floats(-np.pi + 1e-6, np.pi - 1e-6))
def test_swing_twist_takes_a_seat_apart(ty, tz, twist):
    m = seat.swing([ty, tz]) @ frames.rot_x(twist)
    tilt, back = seat.swing_twist(m)
    np.testing.assert_allclose(tilt, [ty, tz], atol=1e-12)
    assert back == pytest.approx(twist, abs=1e-12)
    # the swing moves the tool axis, the twist does not
    np.testing.assert_allclose(m @ seat.X_AXIS, seat.swing(tilt) @ seat.X_AXIS, atol=1e-14)


# an exact identity against scipy's Rotation, broken at nearly every draw by a wrong
# formula: 50 draws (and hypothesis' edge cases: zero, turns past π), not 200
@settings(max_examples=50, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
def test_a_turn_is_told_about_the_axis_along_the_tool(x, y, z):
    rho = np.array([x, y, z]) * 3.0
    u, angle = seat.turn_axis(rho)
    assert u[0] >= 0 and np.linalg.norm(u) == pytest.approx(1.0)
    assert 0 <= angle <= 2 * np.pi
    np.testing.assert_allclose(
        Rotation.from_rotvec(angle * u).as_matrix(), Rotation.from_rotvec(rho).as_matrix(),
        atol=1e-12,
    )


def test_the_tilt_is_the_rotation_vector_of_a_seat_without_twist():
    # the simulated mount's rotation vector (0, y, z) is exactly the tilt the seat has
    tilt, twist = seat.swing_twist(Rotation.from_rotvec(np.radians([0, 0.2, -0.35])).as_matrix())
    np.testing.assert_allclose(np.degrees(tilt), [0.2, -0.35], atol=1e-12)
    assert twist == pytest.approx(0.0, abs=1e-15)


# ---------------------------------------------------------------- the reversal


@settings(max_examples=8, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-2.0, 2.0),
    st.floats(170.0, 190.0), st.floats(-1.0, 1.0), st.floats(-0.3, 0.3),
)
def test_roll_reversal_is_exact_without_noise(seed, ty, tz, twist, turn, az0, inc0):
    truth = draw_probe_truth(np.random.default_rng(seed))
    m = _seat([ty, tz], twist)
    r = _reversal(truth, ring_poses(), m, turn, az0, inc0)
    np.testing.assert_allclose(r.tilt.tilt_deg, [ty, tz], atol=1e-7)
    assert r.turn_deg == pytest.approx(turn, abs=1e-7)
    a, _, i, _ = r.stand_offsets_deg()
    assert (a, i) == pytest.approx((az0, inc0), abs=1e-7)
    # against the housing up to the seat's twist: swingᵀ·S_fit = Rx(twist)·S
    s_a, b_a, s_m, b_m = r.housing_coefficients()
    exact = truth.coefficients(DIP, FIELD)
    rolled = frames.rot_x(np.radians(twist))
    np.testing.assert_allclose(s_a, rolled @ exact.accelerometer.matrix, atol=1e-10)
    np.testing.assert_allclose(s_m, rolled @ exact.magnetometer.matrix, atol=1e-10)
    np.testing.assert_allclose(b_a, exact.accelerometer.bias, atol=1e-6)
    np.testing.assert_allclose(b_m, exact.magnetometer.bias, atol=1e-6)


def test_a_turn_of_a_quarter_still_shows_the_tilt(rng):
    # any turn well away from 0 determines its axis; 180° is merely the best
    truth = draw_probe_truth(rng)
    r = _reversal(truth, ring_poses(), _seat([0.2, -0.1]), 90.0)
    assert r.turn_deg == pytest.approx(90.0, abs=1e-6)
    np.testing.assert_allclose(r.tilt.tilt_deg, [0.2, -0.1], atol=1e-7)


def test_the_tilt_is_within_its_standard_error_with_noise():
    # 20 probes, seats and noise draws: the errors in units of their standard errors
    # must look standard normal (mean of z² about 1 ± 0.22, no |z| beyond 4)
    rng = np.random.default_rng(7)
    z = []
    for _ in range(20):
        truth = draw_probe_truth(rng)
        tilt = rng.uniform(-0.5, 0.5, 2)
        r = _reversal(truth, ring_poses(), _seat(tilt, rng.uniform(-1, 1)),
                      rng.uniform(175, 185), acc_sigma=2.0, mag_sigma=2.0, rng=rng)
        z.extend((r.tilt.tilt_deg - tilt) / r.tilt.se_deg)
    z = np.asarray(z)
    assert np.max(np.abs(z)) < 4.0
    assert 0.45 < np.mean(z**2) < 1.7


def test_the_first_half_alone_must_determine_the_coefficients(rng):
    truth = draw_probe_truth(rng)
    poses = ring_poses()
    acc, mag = _captures(truth, poses, np.eye(3))
    flat = np.zeros((4, 3))  # four identical poses cannot determine anything
    with pytest.raises(DegenerateGeometryError, match="before the turn"):
        seat.roll_reversal(
            np.vstack([flat, poses]), np.vstack([acc[:4] * 0 + acc[0], acc]),
            np.vstack([mag[:4] * 0 + mag[0], mag]), np.r_[np.zeros(4, bool), np.ones(24, bool)],
            FIELD, PoseNoise.of(28, 1.0, 1.0),
        )


# ---------------------------------------------------------------- the certificate


def _certificate(c):
    return seat.Certificate(c.accelerometer.matrix, c.accelerometer.bias,
                            c.magnetometer.matrix, c.magnetometer.bias)


def test_a_probe_as_certified_has_no_drift_and_shows_the_seats_twist(rng):
    truth = draw_probe_truth(rng)
    r = _reversal(truth, ring_poses(), _seat([0.2, -0.1], 0.4), 180.0)
    d = seat.certificate_drift(r.theta, r.refinement.covariance,
                               _certificate(truth.coefficients(DIP, FIELD)), DIP)
    assert d.toolface_zero_deg == pytest.approx(0.4, abs=1e-7)
    assert max(d.max_inc_err_deg, d.max_tf_err_deg, d.max_az_err_deg) < 1e-8
    assert d.acc_matrix_drift < 1e-10 and d.mag_matrix_drift < 1e-10


def test_a_bias_drift_shows_as_the_inclination_error_it_makes(rng):
    truth = draw_probe_truth(rng)
    r = _reversal(truth, ring_poses(), _seat([0.1, 0.1]), 180.0)
    exact = truth.coefficients(DIP, FIELD)
    cert = _certificate(exact)
    # the certificate's x bias 1 mg off (in the probe frame): INC is off by atan(0.001)
    # at level, less elsewhere
    shift = np.linalg.solve(exact.accelerometer.matrix, [1e-3, 0.0, 0.0])
    drifted = seat.Certificate(cert.s_acc, cert.b_acc + shift, cert.s_mag, cert.b_mag)
    d = seat.certificate_drift(r.theta, r.refinement.covariance, drifted, DIP)
    assert d.max_inc_err_deg == pytest.approx(np.degrees(np.arctan(1e-3)), rel=1e-3)
    np.testing.assert_allclose(d.acc_bias_drift_g, [-1e-3, 0, 0], atol=1e-12)


# ---------------------------------------------------------------- repeatability


def test_revisits_measure_the_stands_repeatability_without_the_sensors_noise():
    rng = np.random.default_rng(3)
    k, stand = 4000, np.array([0.003, 0.002, 0.004])
    # each pose's own noise (a steep pose sees azimuth badly), the same at both visits
    noise = rng.uniform(0.5, 3.0, (k, 1)) * np.array([0.002, 0.001, 0.003])
    offset = rng.normal(0, 0.05, (k, 3))  # each pose's error, the same at both visits

    def visit():
        return offset + rng.normal(0, stand, (k, 3)) + rng.normal(0, noise)

    r = repeatability.revisit_repeatability(visit(), visit(), noise, noise)
    np.testing.assert_allclose(r.sigma_deg, stand, rtol=0.1)
    assert np.all(r.sigma_deg < r.upper_deg) and np.all(r.upper_deg < 1.1 * stand)
    assert list(r.pairs) == [k, k, k]


def test_without_noise_the_repeatability_is_the_spread_of_the_revisits():
    d = np.array([[0.004, 0.002, -0.006], [-0.002, 0.002, 0.006]])
    r = repeatability.revisit_repeatability(np.zeros_like(d), d)
    np.testing.assert_allclose(r.sigma_deg, np.sqrt(np.mean(d**2, axis=0) / 2), rtol=1e-6)


def test_the_upper_bound_covers_the_repeatability_at_least_95_percent_of_the_time():
    # 300 small studies of 12 pairs each: the bound is at or above the stand's 3 mdeg in
    # about 95 % of them when the stand dominates, in more when the noise does (the data
    # cannot exclude much then). Each axis of a call is a study of its own (its 12 pairs
    # drawn independently, estimated alone), so 100 calls hold the 300 studies.
    rng = np.random.default_rng(11)
    stand = 0.003
    for noise_deg, low, high in ((0.001, 0.91, 0.99), (0.007, 0.95, 1.0)):
        noise = np.full((12, 3), noise_deg)
        covered = 0
        for _ in range(100):
            d = rng.normal(0, np.sqrt(2 * stand**2 + 2 * noise**2))
            r = repeatability.revisit_repeatability(np.zeros_like(d), d, noise, noise)
            covered += int(np.sum(r.upper_deg >= stand))
        assert low <= covered / 300 <= high, (noise_deg, covered)


def test_an_axis_no_revisit_sees_is_not_measured():
    e = np.array([[np.nan, 0.01, np.nan], [np.nan, 0.02, np.nan]])
    r = repeatability.revisit_repeatability(e, e + 0.001)
    assert np.isnan(r.sigma_deg[0]) and np.isnan(r.sigma_deg[2])
    assert r.sigma_deg[1] == pytest.approx(0.001 / np.sqrt(2), rel=1e-6)
    assert list(r.pairs) == [0, 2, 0]


def test_attitude_noise_is_what_noisy_readings_give(rng):
    truth = draw_probe_truth(rng)
    exact = truth.coefficients(DIP, FIELD)
    poses = np.array([[30.0, 20.0, 60.0], [200.0, -50.0, 300.0]])
    acc, mag = _captures(truth, poses, np.eye(3))
    sigma_a, sigma_m = 3.0, 2.0
    predicted = repeatability.attitude_noise_deg(
        exact.accelerometer.matrix, exact.accelerometer.bias, exact.magnetometer.matrix,
        exact.magnetometer.bias, acc, mag, np.full((2, 3), sigma_a), np.full((2, 3), sigma_m),
    )
    draws = 4000
    noisy_a = acc[None] + sigma_a * rng.standard_normal((draws, 2, 3))
    noisy_m = mag[None] + sigma_m * rng.standard_normal((draws, 2, 3))
    att = frames.attitude(exact.accelerometer.apply(noisy_a.reshape(-1, 3)),
                          exact.magnetometer.apply(noisy_m.reshape(-1, 3)))
    angles = np.stack([att.azimuth_deg, att.inclination_deg, att.toolface_deg], 1)
    measured = angles.reshape(draws, 2, 3).std(axis=0)
    np.testing.assert_allclose(measured, predicted, rtol=0.06)
    assert predicted[0, 1] == pytest.approx(
        np.degrees(sigma_a / ACC_COUNTS_PER_G), rel=0.1)  # INC: about σ / counts per g


def test_a_probe_not_turned_is_refused_with_the_turn_it_had(rng):
    truth = draw_probe_truth(rng)
    with pytest.raises(seat.NotTurnedError, match=r"turned 3\.0°") as caught:
        _reversal(truth, ring_poses(), _seat([0.2, 0.0]), 3.0)
    assert caught.value.turn_deg == pytest.approx(3.0, abs=1e-6)


# ---------------------------------------------------------------- the stand and the seat's field


def test_the_reversal_measures_the_stands_geometry_and_the_seats_field_exactly(rng, poses):
    """A stand off its geometry and a magnetised seat (its field fixed to the seat, so the
    turned probe sees it turned): the joint fit of both halves recovers the geometry, the
    seat's tilt and the field across the tool axis, exactly without noise."""
    from calib.stand import StandGeometry, rotation

    truth = draw_probe_truth(rng)
    geometry = StandGeometry(0.1, -0.08, (400.0, -300.0, 250.0))
    m = _seat([0.3, -0.2], 1.5)
    field_seat = np.array([0.2, 0.3, -0.25])  # µT, in the frame of the stand's last axis
    acc, mag = [], []
    for turn in (0.0, 178.0):
        mount = m @ frames.rot_x(np.radians(turn))
        r_stand = rotation(poses, geometry, 0.3, -0.1)
        r = r_stand @ mount
        b = np.einsum("nji,j->ni", r, frames.reference_field(DIP, FIELD)) + field_seat @ mount
        a_, m_ = truth.raw(r[:, 2, :], b)
        acc.append(a_)
        mag.append(m_)
    turned = np.repeat([False, True], len(poses))
    noise = PoseNoise.of(2 * len(poses), 1e-3, 1e-3)
    rev = seat.roll_reversal(np.vstack([poses, poses]), np.vstack(acc), np.vstack(mag), turned,
                             FIELD, noise)
    np.testing.assert_allclose(rev.geometry, geometry.vector(), atol=1e-10)
    np.testing.assert_allclose(rev.tilt.tilt_deg, [0.3, -0.2], atol=1e-9)
    h, _ = rev.seat_field
    u = m @ seat.X_AXIS  # along the probe's axis the field is not seen by the turn
    np.testing.assert_allclose(rev.axis, u, atol=1e-10)
    np.testing.assert_allclose(h, field_seat - (field_seat @ u) * u, atol=1e-9)
    assert rev.refinement.chi2 < 1e-10
    # without the field in the model the halves disagree
    plain = seat.roll_reversal(np.vstack([poses, poses]), np.vstack(acc), np.vstack(mag), turned,
                               FIELD, noise, seat_field=False)
    assert plain.refinement.chi2 > 1e6
