"""The cause a refusal names, against captures whose fault is known (calib.faults), fitted
as ``rig calib fit --json`` fits them with the station's recapture rule
(calib.fault_campaign.run_case): magnetic faults named magnetic, a nonlinear or partly
stuck sensor named as such, noise the windows cannot see carried instead of refused, and
no refusal without a cause and poses, nor any exception."""

import json

import numpy as np
import pytest

from calib import bench, fault_campaign, faults
from calib.errors import CAUSES, CalibrationError, FitFailedError, MagneticFieldError
from calib.fit import fit
from calib.synthetic import draw_probe_truth
from procedures.posesets import load_pose_set

POSES = load_pose_set("default", "calibration").as_array()
VALIDATION = load_pose_set("default", "validation").as_array()
# the simulated probe's noise over the default 50 samples per pose, the stand 3 mdeg
SETTINGS = bench.BenchSettings(
    stand_repeatability_deg=0.003, acc_noise_g=0.5e-3 / 50**0.5,
    mag_noise_fraction=0.05 / 52 / 50**0.5,
)
IDS = [f"P{i + 1:02d}" for i in range(len(POSES))]


def _case(fault, probes=2, seed=3, validation=None):
    rng = np.random.default_rng(seed)
    return fault_campaign.run_case(POSES, fault, probes, SETTINGS, rng,
                                   validation_deg=validation).to_dict()


@pytest.mark.parametrize("fault", [
    faults.Fault("tool", 0.3), faults.Fault("fixture", 0.3), faults.Fault("jump", 0.2),
    faults.Fault("nonlinear", 0.001), faults.Fault("stuck", axis="mag_y", poses=3),
], ids=lambda f: f.kind)
def test_each_fault_is_named_by_its_own_cause(fault):
    r = _case(fault)
    expected = fault_campaign.EXPECTED_CAUSE[fault.kind]
    assert r["named_causes"] == {expected: 2}, r["examples"]
    assert r["exceptions"] == r["refusals_naming_no_cause"] == r["refusals_naming_no_pose"] == 0
    assert r["unprintable_refusals"] == 0 and expected in CAUSES


def _refusal(fault, seed=1):
    rng = np.random.default_rng(seed)
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, POSES, fault, SETTINGS, rng)
    options = bench.fit_options(SETTINGS, len(POSES)) | fault_campaign.noise_options(cap)
    with pytest.raises(CalibrationError) as e:
        fit(cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS, **options)
    return e.value, cap


def test_a_magnetic_misfit_is_magnetic_and_says_where_and_what():
    exc, cap = _refusal(faults.Fault("jump", 0.2))
    assert isinstance(exc, MagneticFieldError) and exc.cause == "magnetisation jump"
    # the poses from the jump on, in capture order, and the step's size in nT
    assert exc.poses == tuple(IDS[cap.where:])
    assert "between poses " + IDS[cap.where - 1] + " and " + IDS[cap.where] in str(exc)
    step = float(str(exc).split("stepped by ")[1].split(" nT")[0])
    assert step == pytest.approx(200.0, rel=0.15)
    doc = exc.to_dict()
    assert doc["action"].startswith("the probe's own magnetisation changed")
    json.dumps(doc, default=lambda x: np.asarray(x).tolist())
    explanations = doc["consistency"]["explanations"]
    assert min(explanations, key=explanations.get) == "magnetisation jump"
    exc, cap = _refusal(faults.Fault("fixture", 0.3))
    assert exc.cause == "magnetic fixture"
    size = float(str(exc).split("a field of ")[1].split(" nT")[0])
    assert size == pytest.approx(300.0, rel=0.15)  # the field across the tool axis


def test_slow_vibration_is_accepted_with_the_excess_in_its_uncertainty():
    r = _case(faults.Fault("slow", 1.5), probes=3, validation=VALIDATION)
    assert r["accepted"] == 3 and r["refusals"] == {}
    assert r["u_covers_true_error"]["inc"] >= 0.95 and r["u_covers_true_error"]["az"] >= 0.95
    rng = np.random.default_rng(2)
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, POSES, faults.Fault("slow", 1.5), SETTINGS, rng)
    c = fit(cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS,
            **bench.fit_options(SETTINGS, len(POSES)) | fault_campaign.noise_options(cap))
    excess = c.fit["excess_variance"]
    assert excess["applied"] and excess["birge_ratio"] > 1.3
    # each sensor's readings scatter √(1 + 1.5²) = 1.8 times their stated noise
    for sensor in ("accelerometer", "magnetometer"):
        assert 1.2 < excess["ratio"][sensor] < 2.6
    assert "vibration" in c.fit["covariance"]["parts"]


def test_a_warm_up_enters_the_covariance_and_the_grid_is_covered():
    warm = faults.Fault("temperature", 5.0, drift_mg_per_c=0.05, drift_nt_per_c=5.0)
    r = _case(warm, probes=3)
    assert r["accepted"] == 3
    assert r["grid_within_2sigma"]["inc"] >= 0.9 and r["grid_within_2sigma"]["az"] >= 0.9
    rng = np.random.default_rng(4)
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, POSES, warm, SETTINGS, rng)
    c = fit(cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS,
            **bench.fit_options(SETTINGS, len(POSES)) | fault_campaign.noise_options(cap))
    assert c.fit["warm_up"]["span_c"] == pytest.approx(5.0)
    part = np.asarray(c.fit["covariance"]["parts"]["warm-up"])
    assert np.all(np.linalg.eigvalsh(part) > -1e-9 * np.abs(part).max())


def test_a_numerical_failure_is_a_named_refusal_of_every_pose(monkeypatch):
    from calib import causes

    def broken(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(causes, "judge", broken)
    rng = np.random.default_rng(1)
    cap = faults.faulty_capture(draw_probe_truth(rng), POSES, faults.Fault(), SETTINGS, rng)
    with pytest.raises(FitFailedError, match=r"failed numerically \(LinAlgError: SVD") as e:
        fit(cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS,
            **bench.fit_options(SETTINGS, len(POSES)))
    assert e.value.cause == "fit failed" and e.value.poses == tuple(IDS)
    assert e.value.to_dict()["action"] == CAUSES["fit failed"]


def test_a_refusal_of_the_whole_set_names_every_pose_and_its_cause():
    rng = np.random.default_rng(1)
    cap = faults.faulty_capture(draw_probe_truth(rng), POSES, faults.Fault(), SETTINGS, rng)
    options = bench.fit_options(SETTINGS, len(POSES))
    with pytest.raises(CalibrationError) as e:  # the site's dip given 1° wrong
        fit(cap.readback_deg, cap.acc, cap.mag, pose_ids=IDS, dip_deg=59.0, **options)
    assert e.value.cause == "reference field" and e.value.poses == tuple(IDS)
