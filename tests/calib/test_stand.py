"""The stand's geometry (calib.stand) in the joint model, against synthetic truth."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calib import bench, frames
from calib.errors import InputDataError, ProbeMovedError, StandGeometryError
from calib.faults import readings
from calib.fit import KnownGeometry, fit
from calib.refine import N_PARAMS, PoseNoise, RawModel, refine
from calib.stand import IDEAL, StandGeometry, rotation
from calib.synthetic import draw_probe_truth

DIP, FIELD = 58.0, 52.0
SIGMA_ACC, SIGMA_MAG = 2.0, 2.08
OFF = StandGeometry(0.1, -0.15, (300.0, -400.0, 500.0))
small = st.floats(-0.3, 0.3)


def _sim_rotation(poses_deg, inc_tilt, tf_tilt, scale_ppm, a0=0.0, i0=0.0):
    """The simulator's chain: each joint a rotation vector with both components, as
    [sim.stand.geometry] gives them, the scale on the read-back."""
    p = np.asarray(poses_deg, float)
    k = 1.0 + 1e-6 * np.asarray(scale_ppm)
    j1 = Rotation.from_rotvec(np.radians([inc_tilt[0], 0.0, inc_tilt[1]])).as_matrix()
    j2 = Rotation.from_rotvec(np.radians([0.0, tf_tilt[0], tf_tilt[1]])).as_matrix()
    a, i, t = np.radians(p * k).T
    return (frames.rot_z(a + np.radians(a0)) @ j1 @ frames.rot_y(i + np.radians(i0)) @ j2
            @ frames.rot_x(t))


def test_the_ideal_stand_is_the_frames_rotation(poses):
    np.testing.assert_allclose(rotation(poses), frames.rotation_matrix(*poses.T), atol=1e-15)


@settings(max_examples=30, deadline=None)
@given(small, small, small, small)
def test_the_joints_other_components_are_zero_offsets_and_the_seat(x1, z1, y2, z2):
    """Joint 1 about z is the azimuth zero, joint 2 about y the inclination zero and
    its remainder about x a fixed turn about the tool axis: the five numbers are the rest."""
    poses = bench.random_poses(np.random.default_rng(3), 40)
    true = _sim_rotation(poses, (x1, z1), (y2, z2), (0.0, 0.0, 0.0))
    # the equivalent: J₁ = Rz(α)·Rx(β)·Ry(γ), J₂ = Ry(α')·Rz(β')·Rx(γ') exactly
    j1 = Rotation.from_rotvec(np.radians([x1, 0.0, z1]))
    j2 = Rotation.from_rotvec(np.radians([0.0, y2, z2]))
    a1, b1, c1 = j1.as_euler("ZXY", degrees=True)
    a2, b2, c2 = j2.as_euler("YZX", degrees=True)
    model = rotation(poses, StandGeometry(b1, b2), a1, c1 + a2) @ frames.rot_x(np.radians(c2))
    np.testing.assert_allclose(model, true, atol=1e-12)


def _theta(truth, geometry=IDEAL, extra=()):
    th = bench.truth_theta(truth, DIP, FIELD, 0.4, -0.1)
    return np.concatenate([th, *extra, geometry.vector()])


def test_the_jacobian_of_the_geometry_and_the_seat_field_is_the_derivative(rng):
    truth = draw_probe_truth(rng)
    poses = bench.random_poses(rng, 16)
    model = replace(RawModel.for_poses(poses, FIELD).with_slip(np.arange(16) >= 8),
                    fit_geometry=True, seat_field=True)
    th = np.concatenate([_theta(truth, OFF, ([3.1, 0.02, -0.01],)), [0.3, -0.2, 0.1]])
    assert len(th) == model.n_params
    jac = model.jacobian(th)
    for k in range(N_PARAMS, len(th)):  # the offsets' and the coefficients' are tested already
        h = 1e-7
        up, down = th.copy(), th.copy()
        up[k] += h
        down[k] -= h
        numeric = (model.predict(up) - model.predict(down)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, k], numeric, atol=1e-5 * np.abs(numeric).max())


def _captures(truth, poses, geometry, rng=None, settings_=None):
    r = rotation(poses, geometry, 0.4, -0.1)
    s = settings_ or bench.BenchSettings(acc_noise_g=0.0, mag_noise_fraction=0.0)
    return readings(truth, r, s, np.zeros((len(poses), 3)), rng or np.random.default_rng(0))


def test_the_joint_model_recovers_the_geometry_exactly_without_noise(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag = _captures(truth, poses, OFF)
    model = replace(RawModel.for_poses(poses, FIELD), fit_geometry=True)
    start = _theta(truth)  # from the ideal stand
    noise = PoseNoise.of(len(poses), SIGMA_ACC, SIGMA_MAG)
    r = refine(model, start, np.hstack([acc, mag]), noise)
    np.testing.assert_allclose(r.theta[model.geometry_params], OFF.vector(), atol=1e-10)
    np.testing.assert_allclose(r.theta[:N_PARAMS], _theta(truth)[:N_PARAMS], rtol=1e-8,
                               atol=1e-8)
    assert r.chi2 < 1e-12


def _noisy(truth, poses, geometry, rng):
    s = bench.BenchSettings(stand_repeatability_deg=0.0)
    acc, mag = _captures(truth, poses, geometry, rng, s)
    n = len(poses)
    return acc, mag, {
        "total_field_ut": FIELD,
        "acc_sigma_counts": np.full((n, 3), s.acc_sigma_counts),
        "mag_sigma_counts": np.full((n, 3), s.mag_sigma_counts),
    }


def test_a_fit_holding_the_true_geometry_is_exact_without_noise(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag = _captures(truth, poses, OFF)
    c = fit(poses, acc, mag, total_field_ut=FIELD, stand=KnownGeometry(OFF, qualified=True))
    exact = truth.coefficients(DIP, FIELD)
    np.testing.assert_allclose(c.accelerometer.matrix, exact.accelerometer.matrix, rtol=1e-9)
    np.testing.assert_allclose(c.magnetometer.matrix, exact.magnetometer.matrix, rtol=1e-9)
    assert c.fit["stand"]["geometry"]["held"] == OFF.to_dict()


@pytest.mark.parametrize("geometry", [
    StandGeometry(inclination_axis_tilt_deg=0.05),
    StandGeometry(toolface_axis_tilt_deg=0.05),
    StandGeometry(encoder_scale_ppm=(0.0, 500.0, 0.0)),
])
def test_an_unqualified_stand_off_its_geometry_is_named_never_the_seat(rng, poses, geometry):
    truth = draw_probe_truth(rng)
    acc, mag, options = _noisy(truth, poses, geometry, rng)
    with pytest.raises(StandGeometryError) as caught:
        fit(poses, acc, mag, **options)
    message = str(caught.value)
    assert "qualify the station" in message and "reseat" not in message
    test = caught.value.details["consistency"]["stand_geometry"]
    assert test["significant"] and not test["qualified"]
    # the same captures on the station that measured that geometry: accepted
    c = fit(poses, acc, mag, stand=KnownGeometry(geometry, qualified=True), **options)
    assert c.fit["stand"]["geometry"]["test"]["significant"] is False


def test_a_stand_that_changed_since_its_qualification_says_so(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag, options = _noisy(truth, poses, StandGeometry(0.1), rng)
    with pytest.raises(StandGeometryError, match="no longer matches its qualification"):
        fit(poses, acc, mag, stand=KnownGeometry(StandGeometry(0.0, 0.0, (0, 0, 300)),
                                                 qualified=True), **options)


def test_a_turn_in_the_seat_is_still_a_turn_in_the_seat(rng, poses):
    truth = draw_probe_truth(rng)
    n = len(poses)
    r = rotation(poses, IDEAL, 0.4, -0.1)
    r[n // 2:] = r[n // 2:] @ Rotation.from_rotvec(np.radians([0.0, 0.3, 0.2])).as_matrix()
    s = bench.BenchSettings()
    acc, mag = readings(truth, r, s, np.zeros((n, 3)), rng)
    with pytest.raises(ProbeMovedError):
        fit(poses, acc, mag, total_field_ut=FIELD, acc_sigma_counts=np.full((n, 3), 2.0),
            mag_sigma_counts=np.full((n, 3), 2.08))


def test_geometry_documents_round_trip_and_bad_ones_are_named():
    assert StandGeometry.from_dict(OFF.to_dict()) == OFF
    np.testing.assert_allclose(StandGeometry.of_vector(OFF.vector()).vector(), OFF.vector())
    with pytest.raises(InputDataError, match="toolface_axis_tilt_deg"):
        StandGeometry.from_dict({"toolface_axis_tilt_deg": "0.1"})
    with pytest.raises(InputDataError, match=r"encoder_scale_ppm\.azimuth"):
        StandGeometry.from_dict({"encoder_scale_ppm": {"azimuth": float("nan")}})
    with pytest.raises(InputDataError, match="inclination_axis_tilt_deg"):
        StandGeometry.from_dict({"inclination_axis_tilt_deg": 45.0})


def test_pose_set_design_can_count_the_geometry_as_estimated(poses):
    from calib import information

    noise = information.Noise()
    plain = information.information(poses, 50, noise, information.JointModel())
    model = information.JointModel(stand_geometry=True)
    info = information.information(poses, 50, noise, model)
    assert model.n_params == plain.shape[0] + 5 and info.shape == (model.n_params,) * 2
    np.testing.assert_allclose(info[:-5, :-5], plain, rtol=1e-12, atol=1e-9)
    # the ring poses determine the geometry: the joint problem stays regular
    assert np.all(np.linalg.eigvalsh(info) > 0)
    # estimating more can only lose information about the coefficients
    cov_plain = np.linalg.inv(plain)[:24, :24]
    cov_geometry = np.linalg.inv(info)[:24, :24]
    assert np.all(np.diag(cov_geometry) >= np.diag(cov_plain) * (1 - 1e-9))


def test_the_fault_campaign_shows_a_magnetised_seat_passing_silently_and_a_stand_named():
    """What only a qualification can see (a field fixed to the seat) passes an EOL with
    bad coefficients; a stand off its geometry is refused as the stand on a station
    without qualification and accepted, accurate, on one with."""
    from calib import fault_campaign, faults

    poses = np.array([
        ((r * 90 + k * 60) % 360, inc, (k * 60 + r * 30) % 360)
        for r, inc in enumerate((-60, -20, 20, 60)) for k in range(6)
    ], float)
    s = bench.BenchSettings(stand_repeatability_deg=0.003)
    rng = np.random.default_rng(1)
    seat = fault_campaign.run_case(poses, faults.Fault("seat", 1.0), 2, s, rng).to_dict()
    assert seat["accepted"] == 2 and seat["silently_bad"] == 2
    tilt = StandGeometry(inclination_axis_tilt_deg=0.2)
    off = fault_campaign.run_case(poses, faults.Fault("stand", geometry=tilt), 2, s, rng).to_dict()
    assert off["refusal_rate_after_recapture"] == 1.0 and off["cause_right"] == 2
    fine = fault_campaign.run_case(
        poses, faults.Fault("stand", geometry=tilt, qualified=True), 2, s, rng).to_dict()
    assert fine["accepted"] == 2 and fine["silently_bad"] == 0
