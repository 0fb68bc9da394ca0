import dataclasses

import numpy as np
import pytest

from calib import bench, qc
from calib.errors import InputDataError
from calib.model import ProbeCoefficients, SensorCalibration
from calib.synthetic import draw_probe_truth
from rig.config import LimitsConfig

DIP, FIELD = 58.0, 52.0


def test_limit_names_and_defaults_match_the_station_config():
    station = dataclasses.asdict(LimitsConfig())
    ours = dataclasses.asdict(qc.Limits())
    assert ours == station  # Limits(**asdict(config.limits)) and back
    assert (ours["inclination_deg"], ours["azimuth_deg"], ours["toolface_deg"]) == (0.1, 1.5, 0.5)
    assert ours["azimuth_max_inclination_deg"] == 80.0


def test_negative_limit_refused():
    with pytest.raises(InputDataError, match="limit azimuth_deg"):
        qc.Limits(azimuth_deg=-1.0)


def _setup(rng):
    truth = draw_probe_truth(rng)
    poses = np.array([(30, 10, 40), (200, -45, 300), (90, 85, 10), (0, -90, 0)], float)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD)
    return truth, poses, acc, mag


def test_exact_coefficients_pass_with_zero_errors(rng):
    truth, poses, acc, mag = _setup(rng)
    r = qc.check(truth.coefficients(DIP, FIELD), poses, acc, mag, pose_ids=list("abcd"))
    assert r.verdict == "pass" and r.passed and not r.failures
    assert r.max_abs("inc_err_deg") < 1e-9 and r.max_abs("az_err_deg") < 1e-9
    assert r.max_abs("gravity_err_g") < 1e-12 and r.max_abs("dip_err_deg") < 1e-9
    # azimuth and toolface are not checked above 80° (the default bound)
    assert np.isnan(r.errors.az_err_deg[2:]).all() and np.isnan(r.errors.tf_err_deg[2:]).all()
    assert not np.isnan(r.errors.az_err_deg[:2]).any()


def test_a_misaligned_calibration_fails_at_the_poses_it_breaks(rng):
    truth, poses, acc, mag = _setup(rng)
    c = truth.coefficients(DIP, FIELD)
    roll = np.radians(1.0)  # rotate the accelerometer 1° about the tool axis
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    bad = dataclasses.replace(
        c,
        accelerometer=SensorCalibration(rx @ c.accelerometer.matrix, c.accelerometer.bias, "g"),
    )
    r = qc.check(bad, poses, acc, mag, pose_ids=list("abcd"))
    assert r.verdict == "fail"
    assert any(f.startswith("pose 'a' (row 1): TF error") for f in r.failures)
    assert r.max_abs("tf_err_deg") == pytest.approx(1.0, abs=0.01)
    assert list(r.pose_pass) == [False, False, True, True]  # TF skipped where it is undefined
    loose = qc.check(
        bad, poses, acc, mag, qc.Limits(toolface_deg=2.0, azimuth_deg=3.0, dip_deg=2.0)
    )
    assert loose.passed


def test_field_and_dip_checks(rng):
    truth, poses, acc, mag = _setup(rng)
    c = truth.coefficients(DIP, FIELD)
    r = qc.check(
        dataclasses.replace(c, reference=type(c.reference)(DIP + 1.0, FIELD)), poses, acc, mag
    )
    assert r.verdict == "fail" and all("dip error -1" in f for f in r.failures)
    r = qc.check(c, poses, acc, mag * 1.0, qc.Limits(field_fraction=0.0))
    assert r.max_abs("field_err") < 1e-9


def test_to_dict_has_the_documented_keys(rng):
    truth, poses, acc, mag = _setup(rng)
    doc = qc.check(truth.coefficients(DIP, FIELD), poses, acc, mag).to_dict()
    for key in (
        "verdict",
        "max_inc_err_deg",
        "max_tf_err_deg",
        "max_az_err_deg",
        "poses",
        "limits",
        "failures",
    ):
        assert key in doc
    pose = doc["poses"][2]
    assert pose["pose"] == "3" and pose["az_err_deg"] is None and pose["tf_err_deg"] is None
    assert set(pose) >= {"inc_err_deg", "gravity_err_g", "field_err_ut", "dip_err_deg", "pass"}


def test_check_validates_its_input(rng):
    truth, poses, acc, mag = _setup(rng)
    mag[1, 0] = 40_000.0
    with pytest.raises(InputDataError, match=r"row 2\): mag_x"):
        qc.check(truth.coefficients(DIP, FIELD), poses, acc, mag)


def test_coefficients_from_json_check_identically(rng):
    truth, poses, acc, mag = _setup(rng)
    c = truth.coefficients(DIP, FIELD)
    back = ProbeCoefficients.from_json(c.to_json())
    a = qc.check(c, poses, acc, mag).to_dict()
    b = qc.check(back, poses, acc, mag).to_dict()
    assert a == b
