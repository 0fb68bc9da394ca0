import re

import numpy as np
import pytest

from calib import bench, consistency, diagnosis, faults
from calib.errors import InconsistentPoseError, MisfitError, ProbeMovedError
from calib.fit import Tolerances, fit
from calib.refine import N_PARAMS, PoseNoise, RawModel, refine
from calib.synthetic import draw_probe_truth

DIP, FIELD = 58.0, 52.0
SETTINGS = bench.BenchSettings(stand_repeatability_deg=0.003)
IDS = [f"C{i + 1:02d}" for i in range(24)]


def _fit(cap: faults.FaultyCapture, **kw):
    return fit(
        cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS, **(bench.fit_options(SETTINGS, 24) | kw)
    )


def test_sigmas_are_normal_deviates():
    assert diagnosis.sigmas(9.0, 1) == pytest.approx(3.0)
    assert diagnosis.sigmas(4.0, 1) == pytest.approx(2.0)
    z = diagnosis.sigmas(np.array([6.0, 60.0, 600.0, 1e5]), 6)
    assert np.all(np.diff(z) > 0) and np.all(np.isfinite(z))
    assert z[-1] == pytest.approx(np.sqrt(1e5), rel=0.05)  # far out, z ≈ √χ²


def test_deletion_statistics_are_chi2_with_six_degrees_of_freedom(rng, poses):
    from scipy import stats  # here, not in every worker's collection (0.6 s)

    # clean captures: each pose's statistic, whatever its leverage, is χ²(6)
    t = []
    for _ in range(40):
        truth = draw_probe_truth(rng)
        acc, mag, _ = bench.capture(truth, poses, SETTINGS, rng)
        model = RawModel.for_poses(poses, FIELD)
        noise = PoseNoise.of(24, SETTINGS.acc_sigma_counts, SETTINGS.mag_sigma_counts, 0.003)
        r = refine(model, bench.truth_theta(truth, DIP, FIELD), np.hstack([acc, mag]), noise)
        t.append(consistency.deletion_statistics(r))
    t = np.concatenate(t)
    assert stats.kstest(t, stats.chi2(6).cdf).pvalue > 1e-3
    assert 5.4 < t.mean() < 6.6


def test_every_inconsistent_pose_is_found_and_explained(rng, poses):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault(), SETTINGS, rng)
    readback = cap.readback_deg.copy()
    readback[4, 1] -= 0.3  # the stand read C05 0.3° too low in inclination
    acc, mag = cap.acc.copy(), cap.mag.copy()
    mag[17] += 100.0 * np.array([0.6, -0.5, 0.62])  # 0.5 µT of disturbance at C18
    acc[9, 2] += 50.0  # 5 mg at C10: the probe was knocked
    with pytest.raises(InconsistentPoseError) as e:
        fit(readback, acc, mag, pose_ids=IDS, **bench.fit_options(SETTINGS, 24))
    found = {f.pose: f for f in e.value.findings}
    assert set(found) == {"C05", "C10", "C18"}
    assert found["C05"].cause == "read-back" and found["C05"].sensor == "both"
    assert found["C05"].readback_error_deg[1] == pytest.approx(0.3, abs=0.02)
    assert re.search(r"inclination read-back were 0\.[23]\d° too low", found["C05"].message)
    assert found["C18"].cause == "magnetic" and found["C18"].sensor == "magnetometer"
    assert found["C10"].cause == "accelerometer" and found["C10"].sensor == "accelerometer"
    assert all(f.sigma > 5 for f in found.values())
    for f in found.values():  # one sentence for the operator each
        assert f.message.startswith(f"pose {f.pose}: ") and f.message.endswith("recapture it")
        assert f.message.count(".") <= 2  # decimals only: no second sentence
    block = e.value.details["consistency"]
    assert [p["pose"] for p in block["inconsistent_poses"]] == ["C05", "C10", "C18"]


def test_an_azimuth_misread_is_told_from_nothing_but_named_as_either_cause(rng, poses):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault(), SETTINGS, rng)
    readback = cap.readback_deg.copy()
    readback[7, 0] += 1.0
    with pytest.raises(InconsistentPoseError, match="pose C08: the magnetometer") as e:
        fit(readback, cap.acc, cap.mag, pose_ids=IDS, **bench.fit_options(SETTINGS, 24))
    (f,) = e.value.findings
    # the accelerometer cannot see a heading error: a disturbance or the read-back
    assert "azimuth read-back was 1.0" in f.message and "magnetic disturbance" in f.message


def test_a_turn_in_the_seat_is_found_where_it_happened(rng, poses):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault("slip", 0.15), SETTINGS, rng)
    with pytest.raises(ProbeMovedError) as e:
        _fit(cap)
    change = e.value.details["consistency"]["change_point"]
    assert change["after"] == IDS[cap.where] and change["before"] == IDS[cap.where - 1]
    assert change["angle_deg"] == pytest.approx(0.15, abs=0.03)
    assert str(e.value).startswith("the probe turned 0.1") and "reseat the probe" in str(e.value)


def test_the_change_point_follows_the_capture_order_not_the_rows(rng, poses):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault("slip", 0.2), SETTINGS, rng)
    shuffle = rng.permutation(24)  # the rows of a file in another order than taken
    ids = [IDS[i] for i in shuffle]
    order = np.argsort(shuffle)  # row of the 1st, 2nd, … pose taken
    kwargs = bench.fit_options(SETTINGS, 24) | {"pose_ids": ids}
    with pytest.raises(ProbeMovedError) as e:
        fit(cap.readback_deg[shuffle], cap.acc[shuffle], cap.mag[shuffle], order=order, **kwargs)
    assert e.value.details["consistency"]["change_point"]["after"] == IDS[cap.where]


def test_a_turn_before_the_first_pose_is_invisible_and_harmless(rng, poses):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault("slip", 0.3), SETTINGS, rng)
    cap = faults.FaultyCapture(
        cap.asked_deg, cap.readback_deg, *faults.readings(
            truth, bench.frames.rotation_matrix(*poses.T) @ cap.turn, SETTINGS,
            np.zeros((24, 3)), rng,
        ), cap.offsets_deg, None, np.eye(3),
    )
    c = _fit(cap)  # a turn common to all poses is a misalignment like any other
    assert c.fit["consistency"]["change_point"] is None


def test_without_std_columns_the_noise_is_estimated_and_faults_still_found(rng, poses):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault("misread", 0.3, "toolface"),
                                bench.BenchSettings(), rng)
    with pytest.raises(InconsistentPoseError, match=f"pose {IDS[cap.where]}: "):
        fit(cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS, total_field_ut=FIELD)
    good = faults.recapture(truth, cap, [cap.where], bench.BenchSettings(), rng)
    c = fit(good.readback_deg, good.acc, good.mag, pose_ids=IDS, total_field_ut=FIELD)
    block = c.fit["consistency"]
    assert block["noise"] == "estimated from the residuals" and block["chi2_limit"] is None
    est = block["estimated_sigma_counts"]
    assert est["accelerometer"] == pytest.approx(SETTINGS.acc_sigma_counts, rel=0.5)
    assert est["magnetometer"] == pytest.approx(SETTINGS.mag_sigma_counts, rel=0.5)


def test_noise_the_captures_do_not_state_is_estimated_and_carried_not_refused(rng, poses):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault(), SETTINGS, rng)
    told = _fit(cap)  # told the truth about its noise: nothing in excess
    block = told.fit["consistency"]
    assert block["chi2_passed"] and block["dof"] == 6 * 24 - N_PARAMS
    assert told.fit["excess_variance"] is None
    options = bench.fit_options(SETTINGS, 24)
    options["acc_sigma_counts"] = options["acc_sigma_counts"] / 2.5
    options["mag_sigma_counts"] = options["mag_sigma_counts"] / 2.5
    options["tolerances"] = Tolerances(stand_repeatability_deg=0.0)
    c = fit(cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS, **options)
    excess = c.fit["excess_variance"]
    assert excess["applied"] and excess["birge_ratio"] > 2.0
    for sensor, sigma in (("accelerometer", SETTINGS.acc_sigma_counts),
                          ("magnetometer", SETTINGS.mag_sigma_counts)):
        lo, hi = excess["interval_68_counts"][sensor]
        # the truth: σ² = (σ/2.5)² + τ²; within three of its 68 % half-widths
        tau = sigma * np.sqrt(1 - 1 / 2.5**2)
        assert lo - 2 * (hi - lo) < tau < hi + 2 * (hi - lo), sensor
        assert excess["ratio"][sensor] == pytest.approx(2.5, rel=0.3)
    # the covariance carries it: the standard errors are those of the true noise
    se_told = np.array(told.fit["standard_errors"]["accelerometer"]["bias"])
    se = np.array(c.fit["standard_errors"]["accelerometer"]["bias"])
    assert se == pytest.approx(se_told, rel=0.35)
    assert "vibration" in c.fit["covariance"]["parts"]
    # noise five times what they say: the stand shakes, refused naming vibration
    options["acc_sigma_counts"] = options["acc_sigma_counts"] / 2.0
    options["mag_sigma_counts"] = options["mag_sigma_counts"] / 2.0
    with pytest.raises(MisfitError, match=r"scatter \d\.\d times their stated noise") as e:
        fit(cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS, **options)
    assert e.value.cause == "vibration" and len(e.value.poses) == 3


def test_many_bad_poses_are_all_named_and_too_many_are_refused_as_such(rng, poses):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault(), SETTINGS, rng)
    options = bench.fit_options(SETTINGS, 24)
    mag = cap.mag.copy()
    mag[::4] += rng.normal(0.0, 80.0, mag[::4].shape)  # a quarter of the poses disturbed
    with pytest.raises(InconsistentPoseError) as e:
        fit(cap.readback_deg, cap.acc, mag, pose_ids=IDS, **options)
    assert [f.pose for f in e.value.findings] == IDS[::4] and e.value.recapturable
    mag[2] += 100.0  # and one more
    with pytest.raises(InconsistentPoseError, match=r"more than 6 of 24 poses .* too many") as e:
        fit(cap.readback_deg, cap.acc, mag, pose_ids=IDS, **options)
    assert not e.value.recapturable and e.value.details["consistency"]["too_many"]
