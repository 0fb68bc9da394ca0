import numpy as np
import pytest

from calib import bench, frames, qc
from calib import seat as calib_seat
from calib.errors import (
    CalibrationError,
    DegenerateGeometryError,
    FieldMismatchError,
    FitFailedError,
    InconsistentPoseError,
    InputDataError,
    LeftHandedSensorError,
    SaturatedReadingError,
)
from calib.fit import Nominal, fit
from calib.model import ProbeCoefficients
from calib.synthetic import (
    ACC_COUNTS_PER_G,
    MAG_COUNTS_PER_UT,
    ProbeTruth,
    SensorErrors,
    draw_probe_truth,
)

DIP, FIELD = 58.0, 52.0
SIGMA_ACC, SIGMA_MAG = 2.0, 2.08  # counts: 0.2 mg and 0.02 % of 52 µT per pose mean


def _errors(c: ProbeCoefficients, truth: ProbeTruth, poses, total=FIELD) -> qc.PoseErrors:
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    r = frames.rotation_matrix(*np.asarray(poses).T)
    return qc.pose_errors(
        c.accelerometer.apply(acc), c.magnetometer.apply(mag), r, c.reference.dip_deg, total
    )


def _max_angle_error(e: qc.PoseErrors) -> float:
    return float(np.nanmax(np.abs([e.inc_err_deg, e.tf_err_deg, e.az_err_deg])))


@pytest.mark.parametrize("misalignment_deg", [3.0, 10.0])
def test_noise_free_fit_recovers_the_truth_exactly(rng, poses, validation, misalignment_deg):
    truth = draw_probe_truth(rng, misalignment_deg=misalignment_deg)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    c = fit(poses, acc, mag, total_field_ut=FIELD)
    exact = truth.coefficients(DIP, FIELD)
    np.testing.assert_allclose(c.accelerometer.matrix, exact.accelerometer.matrix, rtol=1e-9)
    np.testing.assert_allclose(c.accelerometer.bias, exact.accelerometer.bias, atol=1e-6)
    np.testing.assert_allclose(c.magnetometer.matrix, exact.magnetometer.matrix, rtol=1e-9)
    np.testing.assert_allclose(c.magnetometer.bias, exact.magnetometer.bias, atol=1e-6)
    assert c.reference.dip_deg == pytest.approx(DIP, abs=1e-9)
    assert _max_angle_error(_errors(c, truth, validation)) <= 1e-6  # target: 0.001°
    d = c.accelerometer.decompose()
    np.testing.assert_allclose(d.misalignment_deg, truth.accelerometer.misalignment_deg, atol=1e-7)


def test_stage_two_alone_is_exact_without_noise(rng, poses, validation):
    truth = draw_probe_truth(rng)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    c = fit(poses, acc, mag, total_field_ut=FIELD, refine=False)
    # the joint fit still screens the data, but its covariance is not of these numbers
    assert c.fit["refined"] is False and "stage2" in c.fit and "covariance" not in c.fit
    assert _max_angle_error(_errors(c, truth, validation)) <= 1e-6


def test_noisy_fit_is_right_within_its_own_standard_errors(rng, poses):
    # Over many probes the coefficient errors divided by the reported standard errors
    # must look like unit normal deviates: the standard errors are honest, not decoration.
    z = []
    for _ in range(30):
        truth = draw_probe_truth(rng)
        acc, mag = bench.simulate(truth, poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
        c = fit(poses, acc, mag, total_field_ut=FIELD)
        exact = truth.coefficients(DIP, FIELD)
        se = c.fit["standard_errors"]
        for sensor in ("accelerometer", "magnetometer"):
            got, want = getattr(c, sensor), getattr(exact, sensor)
            z.append((got.matrix - want.matrix).ravel() / np.ravel(se[sensor]["matrix"]))
            z.append((got.bias - want.bias) / np.asarray(se[sensor]["bias"]))
        z.append([(c.reference.dip_deg - DIP) / c.fit["dip"]["se_deg"]])
    z = np.concatenate(z)
    assert 0.8 < np.std(z) < 1.25
    assert np.max(np.abs(z)) < 5.5


def test_noisy_fit_meets_the_accuracy_targets_on_unseen_poses(rng, poses, validation):
    worst = np.zeros(3)
    for _ in range(10):
        truth = draw_probe_truth(rng)
        acc, mag = bench.simulate(truth, poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
        e = _errors(fit(poses, acc, mag, total_field_ut=FIELD), truth, validation)
        keep = np.abs(validation[:, 1]) <= 80
        worst = np.maximum(
            worst,
            [
                np.nanmax(np.abs(e.inc_err_deg)),
                np.nanmax(np.abs(e.tf_err_deg[keep])),
                np.nanmax(np.abs(e.az_err_deg[keep])),
            ],
        )
    assert worst[0] <= 0.03 and worst[1] <= 0.15 and worst[2] <= 0.15


def test_weights_from_the_captured_noise_give_a_reduced_chi2_near_one(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
    c = fit(
        poses,
        acc,
        mag,
        total_field_ut=FIELD,
        acc_sigma_counts=np.full((24, 3), SIGMA_ACC),
        mag_sigma_counts=np.full((24, 3), SIGMA_MAG),
    )
    chi2 = c.fit["refinement"]["reduced_chi2"]
    assert 0.4 < chi2["accelerometer"] < 2.0 and 0.4 < chi2["magnetometer"] < 2.0
    assert c.fit["refinement"]["weighted"] == {"accelerometer": True, "magnetometer": True}


def test_given_dip_is_a_check_and_unknown_field_is_normalised(rng, poses, validation):
    truth = draw_probe_truth(rng)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    c = fit(poses, acc, mag, dip_deg=DIP + 0.2)  # within the ±0.25° tolerance
    assert c.reference.dip_deg == pytest.approx(DIP, abs=1e-9)  # estimated all the same
    assert c.reference.total_field_ut is None
    assert c.magnetometer.unit == "normalised"
    d = c.fit["dip"]
    assert d["source"] == "estimated" and d["reference_deg"] == DIP + 0.2
    assert d["difference_deg"] == pytest.approx(-0.2, abs=1e-9)
    b = c.magnetometer.apply(mag)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, rtol=1e-9)
    assert _max_angle_error(_errors(c, truth, validation, total=FIELD)) <= 1e-6


def test_fit_block_and_json_round_trip(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
    c = fit(
        poses,
        acc,
        mag,
        total_field_ut=FIELD,
        serial="PR-000042",
        pose_ids=list("ABCDEFGHIJKLMNOPQRSTUVWX"),
    )
    for key in (
        "method",
        "poses",
        "dip",
        "geometry",
        "residuals",
        "per_pose",
        "refinement",
        "standard_errors",
        "covariance",
        "consistency",
        "stand",
        "field",
    ):
        assert key in c.fit
    assert c.fit["per_pose"]["pose"][0] == "A"
    back = ProbeCoefficients.from_json(c.to_json())
    assert back.accelerometer == c.accelerometer and back.magnetometer == c.magnetometer
    assert back.serial == "PR-000042" and back.method == "two-stage"
    assert back.fit["refinement"]["iterations"] == c.fit["refinement"]["iterations"]


# ---------------------------------------------------------------- refusals


def test_nan_names_the_pose_and_the_column(rng, poses):
    acc, mag = bench.simulate(draw_probe_truth(rng), poses, DIP, FIELD)
    mag[4, 1] = np.nan
    with pytest.raises(InputDataError, match=r"pose 'P5' \(row 5\): mag_y is nan"):
        fit(poses, acc, mag, pose_ids=[f"P{i + 1}" for i in range(24)])


def test_saturated_reading_is_refused(rng, poses):
    acc, mag = bench.simulate(draw_probe_truth(rng), poses, DIP, FIELD)
    acc[7, 2] = -32768.0
    with pytest.raises(SaturatedReadingError, match=r"row 8\): acc_z = -32768 counts .*saturated"):
        fit(poses, acc, mag)


def test_shapes_must_agree(rng, poses):
    acc, mag = bench.simulate(draw_probe_truth(rng), poses, DIP, FIELD)
    with pytest.raises(InputDataError, match="24 poses but 23 accelerometer"):
        fit(poses, acc[:-1], mag)
    with pytest.raises(InputDataError, match="method"):
        fit(poses, acc, mag, method="magic")  # type: ignore[arg-type]


def test_fewer_poses_than_the_model_needs(rng, poses):
    acc, mag = bench.simulate(draw_probe_truth(rng), poses[:6], DIP, FIELD)
    with pytest.raises(InputDataError, match="needs at least 9"):
        fit(poses[:6], acc, mag)


def test_one_toolface_refused_however_many_poses(rng):
    poses = np.array([(a, i, 90.0) for a in range(0, 360, 30) for i in range(-75, 76, 15)], float)
    acc, mag = bench.simulate(draw_probe_truth(rng), poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
    with pytest.raises(
        DegenerateGeometryError,
        match=r"do not determine the accelerometer's calibration.*gravity through one plane",
    ):
        fit(poses, acc, mag)
    for method in ("paper", "two-stage"):
        with pytest.raises(DegenerateGeometryError):
            fit(poses, acc, mag, method=method, refine=False)  # type: ignore[arg-type]


def test_one_inclination_ring_refused_naming_what_is_missing(rng):
    poses = np.array([(a, 20.0, t) for a in range(0, 360, 30) for t in range(0, 360, 45)], float)
    acc, mag = bench.simulate(draw_probe_truth(rng), poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
    with pytest.raises(DegenerateGeometryError, match="accelerometer's calibration"):
        fit(poses, acc, mag, total_field_ut=FIELD)


def test_the_90_degree_toolface_grid_fits_exactly(rng, validation):
    # toolfaces only at 0/90/180/270°: gravity lies on the quadric gy·gz = 0 for every
    # pose, so no ellipsoid fit can resolve it, but the poses determine the joint model
    poses = np.array(
        [(a, i, t) for i in (-60, -20, 20, 60) for a in (0, 120, 240) for t in (0, 90, 180, 270)],
        float,
    )
    truth = draw_probe_truth(rng)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    c = fit(poses, acc, mag, total_field_ut=FIELD)
    assert c.fit["start"] == "direct" and "geometry" not in c.fit
    assert _max_angle_error(_errors(c, truth, validation)) <= 1e-6
    with pytest.raises(DegenerateGeometryError, match="ellipsoid"):
        fit(poses, acc, mag, total_field_ut=FIELD, method="paper")


def test_a_pose_whose_read_back_is_wrong_is_named(rng, poses):
    acc, mag = bench.simulate(draw_probe_truth(rng), poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
    lying = poses.copy()
    lying[10, 2] += 3.0  # the stand reported toolface 3° off what the probe saw
    ids = [f"C{i + 1:02d}" for i in range(24)]
    with pytest.raises(InconsistentPoseError, match=r"pose C11: .* toolface read-back") as e:
        fit(lying, acc, mag, total_field_ut=FIELD, pose_ids=ids)
    assert [f.pose for f in e.value.findings] == ["C11"]
    # an engineer may refit without it
    c = fit(lying, acc, mag, total_field_ut=FIELD, pose_ids=ids, exclude=["C11"])
    assert c.fit["poses"] == 23 and c.fit["excluded"] == ["C11"]
    with pytest.raises(InputDataError, match="no pose 'C99'"):
        fit(lying, acc, mag, pose_ids=ids, exclude=["C99"])


def test_a_dip_that_disagrees_with_the_data_is_refused(rng, poses):
    acc, mag = bench.simulate(draw_probe_truth(rng), poses, DIP, FIELD)
    with pytest.raises(FieldMismatchError, match=r"dip of 58.00° but the reference dip is 58.30°"):
        fit(poses, acc, mag, dip_deg=58.3)
    with pytest.raises(FieldMismatchError, match="dip"):
        fit(poses, acc, mag, dip_deg=58.3, method="paper")


def test_a_total_field_that_disagrees_with_the_nominal_sensitivity_is_refused(rng, poses):
    truth = draw_probe_truth(rng, scale_fraction=0.03)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    nominal = Nominal(ACC_COUNTS_PER_G, MAG_COUNTS_PER_UT)
    c = fit(poses, acc, mag, total_field_ut=FIELD, nominal=nominal)  # the right field passes
    assert c.fit["field"]["from_nominal_sensitivity_ut"] == pytest.approx(FIELD, rel=0.03)
    with pytest.raises(
        FieldMismatchError,
        match=r"magnetometer: .* total field of 5\d\.\d µT but the reference total field is 33.8",
    ):
        fit(poses, acc, mag, total_field_ut=FIELD * 0.65, nominal=nominal)  # 35 % wrong
    # without a reference the field the probe shows is reported
    c = fit(poses, acc, mag, nominal=nominal)
    assert c.fit["field"]["from_nominal_sensitivity_ut"] == pytest.approx(FIELD, rel=0.03)


@pytest.mark.parametrize("sensor", ["accelerometer", "magnetometer"])
def test_a_left_handed_sensor_is_refused(rng, poses, sensor):
    good = draw_probe_truth(rng)
    # a negative sensitivity inverts all three axes: a reflection, not a rotation
    flipped = (
        {"acc_counts_per_g": -10_000.0}
        if sensor == "accelerometer"
        else {"mag_counts_per_ut": -200.0}
    )
    truth = ProbeTruth(good.accelerometer, good.magnetometer, **flipped)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    for method in ("two-stage", "paper"):
        with pytest.raises(LeftHandedSensorError, match=f"{sensor}: the axes form a left-handed"):
            fit(poses, acc, mag, method=method)  # type: ignore[arg-type]


def test_every_refusal_is_a_value_error():
    assert issubclass(CalibrationError, ValueError)


# ---------------------------------------------------------------- the paper's method


def test_paper_method_on_small_errors_behaves_as_the_seed_reports(rng):
    # The seed's table 1: after calibration INC within 0.1° and AZ within 0.5° at its
    # poses. With small errors (its assumption) its method does that here too.
    poses = np.array(
        [
            (a, i, t)
            for i in (-60, -20, 20, 60)
            for a, t in zip(range(0, 360, 60), range(0, 360, 60), strict=True)
        ],
        float,
    )
    table1 = np.array(
        [
            (0, -90, 0),
            (90, -60, 0),
            (180, -30, 0),
            (270, 0, 0),
            (0, 0, 0),
            (90, 30, 0),
            (180, 60, 0),
            (270, 90, 0),
        ],
        float,
    )
    small = {"misalignment_deg": 0.5, "nonorthogonality_deg": 0.5}
    for _ in range(5):
        truth = draw_probe_truth(rng, **small)
        acc, mag = bench.simulate(truth, poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
        c = fit(poses, acc, mag, method="paper", total_field_ut=FIELD)
        e = _errors(c, truth, table1)
        assert np.nanmax(np.abs(e.inc_err_deg)) <= 0.1
        assert np.nanmax(np.abs(e.az_err_deg)) <= 0.5
        assert c.method == "paper" and "paper" in c.fit


def test_paper_method_refuses_a_magnetometer_mounted_half_a_turn_round(rng, poses, validation):
    # a proper rotation (det +1) of 180° about the tool axis: the two-stage method
    # calibrates it in; the paper's small angles cannot, so it is refused, not accepted
    # with a 180° azimuth error
    good = draw_probe_truth(rng)
    m = good.magnetometer
    turned = SensorErrors(m.scale, m.nonorthogonality_deg, (180.0, 0.0, 0.0), m.bias_counts)
    truth = ProbeTruth(good.accelerometer, turned)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
    c = fit(poses, acc, mag, total_field_ut=FIELD)
    assert np.nanmax(np.abs(_errors(c, truth, validation).az_err_deg)) < 0.2
    with pytest.raises(FitFailedError, match=r"magnetometer: the paper's method leaves an? az"):
        fit(poses, acc, mag, total_field_ut=FIELD, method="paper")


def test_paper_method_gets_the_same_consistency_refusals(rng, poses):
    acc, mag = bench.simulate(draw_probe_truth(rng), poses, DIP, FIELD, SIGMA_ACC, SIGMA_MAG, rng)
    lying = poses.copy()
    lying[3, 1] += 0.5
    with pytest.raises(InconsistentPoseError, match=r"pose 4: .*inclination read-back"):
        fit(lying, acc, mag, total_field_ut=FIELD, method="paper")


def test_paper_method_cannot_see_a_rotation_about_the_tool_axis(rng, poses, validation):
    # Inclination is blind to a roll of the accelerometer: the paper leaves it in the
    # toolface; the two-stage method (against inclination and toolface) removes it.
    zero = (0.0, 0.0, 0.0)
    acc_err = SensorErrors(zero, zero, (2.0, 0.0, 0.0), zero)
    truth = ProbeTruth(acc_err, SensorErrors(zero, zero, zero, zero))
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    paper_tf = _errors(
        fit(poses, acc, mag, method="paper", total_field_ut=FIELD), truth, validation
    )
    two_stage_tf = _errors(fit(poses, acc, mag, total_field_ut=FIELD), truth, validation)
    assert np.nanmedian(np.abs(paper_tf.tf_err_deg)) > 1.0
    assert np.nanmax(np.abs(two_stage_tf.tf_err_deg)) < 1e-6


def test_paper_method_is_approximate_on_large_errors_where_two_stage_is_exact(rng, poses):
    truth = draw_probe_truth(rng, misalignment_deg=3.0, nonorthogonality_deg=2.0)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    c = fit(poses, acc, mag, method="paper", total_field_ut=FIELD)
    e = _errors(c, truth, bench.random_poses(rng, 500))
    assert np.nanmax(np.abs(e.inc_err_deg)) > 1e-3  # the small-angle approximation shows


def test_a_seat_tilt_is_calibrated_in_unless_the_seat_is_known(rng, poses, validation):
    # The probe sits in a seat tilted 0.2° / -0.3° across its axis and turned 0.5° about it:
    # both sensors see the stand's poses through the same fixed rotation. One mounting
    # cannot tell it from the probe's own misalignment: against the stand the fit absorbs
    # it exactly, and against the probe's housing the probe is then off by the tilt.
    seat = calib_seat.swing(np.radians([0.2, -0.3])) @ frames.rot_x(np.radians(0.5))
    truth = draw_probe_truth(rng)

    def captured(p):
        r = frames.rotation_matrix(*np.asarray(p).T) @ seat  # the probe's true attitude
        return truth.raw(r[:, 2, :], np.einsum("nji,j->ni", r, frames.reference_field(DIP, FIELD)))

    blind = fit(poses, *captured(poses), total_field_ut=FIELD)
    acc, mag = captured(validation)
    e = qc.pose_errors(
        blind.accelerometer.apply(acc),
        blind.magnetometer.apply(mag),
        frames.rotation_matrix(*validation.T),
        blind.reference.dip_deg,
        FIELD,
    )
    assert _max_angle_error(e) <= 1e-6  # every check against the stand passes
    housing = _errors(blind, truth, validation)
    assert np.nanmax(np.abs(housing.inc_err_deg)) > 0.3  # the tilt is in the coefficients

    # The seat known (the station's qualification): the coefficients are against the
    # housing, exactly, up to the seat's turn about the tool axis (a toolface zero)
    known = fit(poses, *captured(poses), total_field_ut=FIELD, seat=calib_seat.swing(
        np.radians([0.2, -0.3])))
    housing = _errors(known, truth, validation)
    assert np.nanmax(np.abs(housing.inc_err_deg)) <= 1e-9
    assert np.nanmax(np.abs(housing.az_err_deg)) <= 1e-8
    # (its toolface is the seat's: the housing's less the seat's turn)
    np.testing.assert_allclose(housing.tf_err_deg[~np.isnan(housing.tf_err_deg)], -0.5,
                               atol=1e-8)
    # verification against the stand corrected by the seat (qc reads fit.seat), passes
    check = qc.check(known, validation, acc, mag, exceedance=False)
    assert check.seat_corrected and check.passed
    assert check.max_abs("inc_err_deg") <= 1e-9 and check.max_abs("az_err_deg") <= 1e-8
    # the standard errors against the housing are the same numbers turned by the seat
    se_blind = np.asarray(blind.fit["standard_errors"]["accelerometer"]["matrix"])
    se_known = np.asarray(known.fit["standard_errors"]["accelerometer"]["matrix"])
    assert np.linalg.norm(se_known) == pytest.approx(np.linalg.norm(se_blind), rel=0.02)


def test_a_seat_that_is_not_a_rotation_is_refused(poses, rng):
    truth = draw_probe_truth(rng)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    with pytest.raises(InputDataError, match="seat: expected a rotation"):
        fit(poses, acc, mag, total_field_ut=FIELD, seat=np.diag([1.0, 1.0, 1.01]))
