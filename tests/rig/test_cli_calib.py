import json

import numpy as np
import pytest
from typer.testing import CliRunner

from calib import bench
from calib.frames import Pose
from calib.model import ProbeCoefficients
from calib.synthetic import draw_probe_truth
from procedures.posesets import load_pose_set
from rig.captures import CaptureRow, Captures, write_captures
from rig.cli import app

runner = CliRunner()
DIP, FIELD = 58.0, 52.0


def _captures(path, pose_set, truth, rng, noise=True):
    ps = load_pose_set(pose_set)
    sig = (2.0, 2.08) if noise else (0.0, 0.0)
    acc, mag = bench.simulate(truth, ps.as_array(), DIP, FIELD, *sig, rng)
    rows = [
        CaptureRow(pid, pose, tuple(acc[i]), tuple(mag[i]), 100, (20.0,) * 3, (20.8,) * 3)
        for i, (pid, pose) in enumerate(ps)
    ]
    write_captures(path, Captures.from_rows(rows))
    return path


@pytest.fixture
def files(tmp_path):
    rng = np.random.default_rng(5)
    truth = draw_probe_truth(rng)
    cal = _captures(tmp_path / "cal.csv", "calibration-24", truth, rng)
    val = _captures(tmp_path / "val.csv", "validation-16", truth, rng)
    return tmp_path, cal, val


def test_fit_writes_coefficients_and_prints_a_summary(files):
    tmp, cal, _ = files
    out = tmp / "coefficients.json"
    r = runner.invoke(
        app,
        ["calib", "fit", str(cal), "--out", str(out), "--field-ut", "52", "--serial", "PR-000123"],
    )
    assert r.exit_code == 0, r.output
    c = ProbeCoefficients.from_json(out.read_text())
    assert c.serial == "PR-000123" and c.method == "two-stage"
    assert c.reference.total_field_ut == FIELD and abs(c.reference.dip_deg - DIP) < 0.05
    for text in (
        "accelerometer",
        "magnetometer",
        "misalignment",
        "non-orthogonality",
        "dip",
        "wrote",
    ):
        assert text in r.stdout


def test_fit_json_and_paper_method(files):
    tmp, cal, _ = files
    out = tmp / "paper.json"
    r = runner.invoke(
        app, ["calib", "fit", str(cal), "--out", str(out), "--method", "paper", "--json"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["out"] == str(out) and doc["coefficients"]["method"] == "paper"
    assert set(doc["decomposition"]) == {"accelerometer", "magnetometer"}
    assert json.loads(out.read_text())["format"] == "rig-coefficients/1"


def test_fit_refuses_bad_input_with_exit_2_and_writes_nothing(files):
    tmp, cal, _ = files
    lines = cal.read_text().splitlines()
    cells = lines[3].split(",")
    cells[5] = "oops"
    lines[3] = ",".join(cells)
    bad = tmp / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp / "coefficients.json"
    out.write_text("previous")
    r = runner.invoke(app, ["calib", "fit", str(bad), "--out", str(out)])
    assert r.exit_code == 2
    assert "line 4 (pose 'C03'): acc_y: 'oops' is not a number" in r.stderr
    assert out.read_text() == "previous"


def test_fit_refuses_degenerate_poses_with_exit_2(tmp_path):
    rng = np.random.default_rng(1)
    truth = draw_probe_truth(rng)
    poses = np.array([(a, i, 0.0) for a in range(0, 360, 45) for i in (-60, -20, 20, 60)], float)
    acc, mag = bench.simulate(truth, poses, DIP, FIELD, 2.0, 2.0, rng)
    rows = [
        CaptureRow(f"P{i}", Pose(*map(float, p)), tuple(acc[i]), tuple(mag[i]), 100)
        for i, p in enumerate(poses)
    ]
    path = tmp_path / "flat.csv"
    write_captures(path, Captures.from_rows(rows))
    r = runner.invoke(app, ["calib", "fit", str(path), "--out", str(tmp_path / "c.json")])
    assert r.exit_code == 2 and "gravity through one plane" in r.stderr
    assert not (tmp_path / "c.json").exists()


def test_fit_bad_options(files):
    tmp, cal, _ = files
    r = runner.invoke(
        app, ["calib", "fit", str(cal), "--method", "magic", "--out", str(tmp / "x.json")]
    )
    assert r.exit_code == 2 and "--method" in r.stderr
    r = runner.invoke(
        app, ["calib", "fit", str(cal), "--serial", "../etc", "--out", str(tmp / "x.json")]
    )
    assert r.exit_code == 2 and "PR-nnnnnn" in r.stderr
    r = runner.invoke(app, ["calib", "fit", str(tmp / "none.csv")])
    assert r.exit_code == 2 and "cannot read" in r.stderr
    assert not (tmp / "x.json").exists()


def test_check_passes_then_fails_on_tight_limits(files):
    tmp, cal, val = files
    out = tmp / "c.json"
    assert runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out)]).exit_code == 0
    # 0.2 mg per pose gives INC a U near a quarter of ±0.1°: judged at 2:1
    r = runner.invoke(app, ["calib", "check", str(val), "--coefficients", str(out),
                            "--max-u-fraction", "0.5"])
    assert r.exit_code == 0, r.output
    assert "verdict: PASS" in r.stdout and "V16" in r.stdout
    r = runner.invoke(app, ["calib", "check", str(val), "--coefficients", str(out),
                            "--max-u-fraction", "0.1", "--json"])
    assert r.exit_code == 1
    doc = json.loads(r.stdout)
    assert doc["verdict"] == "too uncertain" and doc["too_uncertain"]
    assert doc["too_uncertain_reasons"][0].startswith("too uncertain to judge: the INC")
    r = runner.invoke(
        app,
        ["calib", "check", str(val), "--coefficients", str(out), "--inc-limit", "0.0001",
         "--max-u-fraction", "0", "--json"],
    )
    assert r.exit_code == 1
    doc = json.loads(r.stdout)
    assert doc["verdict"] == "fail" and doc["limits"]["inclination_deg"] == 0.0001
    for key in ("max_inc_err_deg", "max_tf_err_deg", "max_az_err_deg"):
        assert isinstance(doc[key], float)
    assert len(doc["poses"]) == 16 and doc["poses"][0]["pose"] == "V01"
    assert {"inc_err_deg", "tf_err_deg", "az_err_deg", "pass"} <= set(doc["poses"][0])


def test_check_bad_coefficients_is_exit_2(files):
    tmp, _, val = files
    bad = tmp / "bad.json"
    bad.write_text(json.dumps({"format": "rig-coefficients/9"}))
    r = runner.invoke(app, ["calib", "check", str(val), "--coefficients", str(bad)])
    assert r.exit_code == 2 and "format: expected 'rig-coefficients/1'" in r.stderr
    r = runner.invoke(app, ["calib", "check", str(val), "--coefficients", str(tmp / "no.json")])
    assert r.exit_code == 2 and "cannot read" in r.stderr


def test_bench_runs_small_and_reports_json():
    r = runner.invoke(
        app, ["calib", "bench", "--probes", "1", "--seed", "4", "--timing-captures", "30", "--json"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["settings"]["probes"] == 1 and doc["settings"]["seed"] == 4
    assert [m["method"] for m in doc["methods"]] == ["two-stage", "paper"]
    m = doc["methods"][0]
    assert {
        "inc",
        "tf",
        "az",
        "noise_free_max_deg",
        "crb_inc_rms_deg",
        "crb_az_rms_deg",
        "az_rms_over_crb",
    } <= set(m)
    assert set(doc["timing"]["fit_s"]) == {"two-stage", "paper"}


def test_bench_noise_of_the_simulated_probe_and_stand():
    r = runner.invoke(app, ["calib", "bench", "--probes", "1", "--samples", "50",
                            "--stand-repeatability-mdeg", "3", "--timing-captures", "30",
                            "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)["settings"]
    assert s["acc_noise_g"] == pytest.approx(0.5e-3 / 50**0.5)  # [sim.probe] per sample
    assert s["mag_noise_fraction"] == pytest.approx(0.05 / 52.0 / 50**0.5)
    assert s["stand_repeatability_deg"] == pytest.approx(0.003)


def test_bench_table_output():
    r = runner.invoke(app, ["calib", "bench", "--probes", "1", "--timing-captures", "30"])
    assert r.exit_code == 0, r.output
    assert "two-stage" in r.stdout and "paper" in r.stdout and "CRB" in r.stdout
    assert "fit of 30 captures" in r.stdout


def test_bench_unknown_pose_set_is_exit_2():
    r = runner.invoke(app, ["calib", "bench", "--poses", "nope"])
    assert r.exit_code == 2 and "no such pose set" in r.stderr


def test_fit_names_inconsistent_poses_with_exit_2_and_exclude_refits_without_them(files):
    tmp, cal, _ = files
    lines = cal.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[5].split(",")  # C05
    col = header.index("inclination_deg")
    cells[col] = str(float(cells[col]) + 0.4)  # the stand read it back 0.4° off
    lines[5] = ",".join(cells)
    bad = tmp / "misread.csv"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp / "c.json"
    r = runner.invoke(app, ["calib", "fit", str(bad), "--out", str(out)])
    assert r.exit_code == 2 and not out.exists()
    assert "pose C05: the accelerometer and the magnetometer disagree" in r.stderr
    assert "inclination read-back" in r.stderr and "--exclude C05" in r.stderr
    r = runner.invoke(app, ["calib", "fit", str(bad), "--out", str(out), "--exclude", "C05"])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["fit"]["excluded"] == ["C05"] and doc["fit"]["poses"] == 23
    assert "stand: azimuth zero" in r.stdout and "consistency: χ²" in r.stdout
    r = runner.invoke(app, ["calib", "fit", str(bad), "--out", str(out), "--exclude", "C99"])
    assert r.exit_code == 2 and "no pose 'C99'" in r.stderr


def test_check_reports_uncertainty_and_the_guarded_decision(files, tmp_path):
    tmp, cal, val = files
    out = tmp / "c.json"
    assert runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out)]).exit_code == 0
    args = ["calib", "check", str(val), "--coefficients", str(out), "--max-u-fraction", "0"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "expanded uncertainty (k = 2)" in r.stdout and "simple decision" in r.stdout
    assert "anywhere in orientation space" in r.stdout
    simple = json.loads(runner.invoke(app, [*args, "--json"]).stdout)
    limit = simple["max_inc_err_deg"] + 1e-4  # just outside the worst error
    station = tmp_path / "station.toml"
    station.write_text(f'[limits]\ninclination_deg = {limit}\ndecision = "guarded"\n'
                       "max_u_fraction = 0\n")
    r = runner.invoke(
        app, ["calib", "check", str(val), "--coefficients", str(out), "--station", str(station),
              "--json"],
    )
    doc = json.loads(r.stdout)
    assert doc["decision"] == "guarded"
    # the guarded rule fails a probe whose error is inside the limit but not by U
    assert doc["max_inc_err_deg"] < limit < doc["max_err_plus_u"]["inc"]
    assert r.exit_code == 1 and any("(guarded decision)" in f for f in doc["failures"])


def test_fit_json_prints_one_object_also_on_a_refusal(tmp_path):
    rng = np.random.default_rng(8)
    truth = draw_probe_truth(rng)
    ps = load_pose_set("calibration-24")
    acc, mag = bench.simulate(truth, ps.as_array(), DIP, FIELD, 2.0, 2.08, rng)
    mag_std = np.full((len(ps), 3), 20.8)
    mag_std[:, 1] = 0.0  # the magnetometer's y axis is stuck
    mag[:, 1] = 1234.0
    rows = [CaptureRow(pid, pose, tuple(acc[i]), tuple(mag[i]), 100, (20.0,) * 3,
                       tuple(mag_std[i])) for i, (pid, pose) in enumerate(ps)]
    path = tmp_path / "stuck.csv"
    write_captures(path, Captures.from_rows(rows))
    r = runner.invoke(app, ["calib", "fit", str(path), "--out", str(tmp_path / "c.json"),
                            "--json"])
    assert r.exit_code == 2
    doc = json.loads(r.stdout)  # one object on stdout, and nothing else there
    assert doc["refused"] is True and doc["refusal"] == "SensorAxisError"
    assert doc["cause"] == "stuck axis" and len(doc["poses"]) == len(ps)
    assert "magnetometer y axis is stuck" in doc["reason"] and doc["action"]
    assert "magnetic disturbance" not in doc["reason"]
    assert not (tmp_path / "c.json").exists()
    # a pose the fit names: the object names it, and so does the --exclude hint
    acc, mag = bench.simulate(truth, ps.as_array(), DIP, FIELD, 2.0, 2.08, rng)
    acc[4, 2] += 60.0  # 6 mg at the fifth pose: knocked
    rows = [CaptureRow(pid, pose, tuple(acc[i]), tuple(mag[i]), 100, (20.0,) * 3,
                       (20.8,) * 3) for i, (pid, pose) in enumerate(ps)]
    write_captures(path, Captures.from_rows(rows))
    r = runner.invoke(app, ["calib", "fit", str(path), "--out", str(tmp_path / "c.json"),
                            "--json"])
    assert r.exit_code == 2
    doc = json.loads(r.stdout)
    assert doc["refusal"] == "InconsistentPoseError" and doc["poses"] == [ps.poses[4][0]]
    assert doc["cause"] == "vibration" and f"--exclude {ps.poses[4][0]}" in r.stderr


def test_fit_with_a_qualifications_stand_geometry(tmp_path):
    """Captures on a stand whose inclination axis is 0.1° off perpendicular: refused
    naming the stand, and fitted with --stand, the qualification that measured it."""
    from calib.faults import readings
    from calib.stand import StandGeometry, rotation

    rng = np.random.default_rng(7)
    truth = draw_probe_truth(rng)
    ps = load_pose_set("calibration-24")
    geometry = StandGeometry(inclination_axis_tilt_deg=0.1)
    settings = bench.BenchSettings()
    acc, mag = readings(truth, rotation(ps.as_array(), geometry), settings,
                        np.zeros((len(ps), 3)), rng)
    rows = [
        CaptureRow(pid, pose, tuple(acc[i]), tuple(mag[i]), 100, (20.0,) * 3, (20.8,) * 3)
        for i, (pid, pose) in enumerate(ps)
    ]
    cal = tmp_path / "cal.csv"
    write_captures(cal, Captures.from_rows(rows))
    out = tmp_path / "coefficients.json"
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out), "--field-ut", "52"])
    assert r.exit_code == 2 and "qualify the station" in r.output and "reseat" not in r.output
    assert not out.exists()
    doc = {
        "format": "rig-qualification/1", "run_id": "20261221-120000-abcdef", "station": "S",
        "qualified_at": "2026-12-21T12:00:00Z", "verdict": "pass", "reason": None,
        "master": {"serial": "PR-000900"},
        "seat": {"tilt_deg": [0.0, 0.0], "tilt_se_deg": [0.0005, 0.0005]},
        "stand": {"geometry": geometry.to_dict(),
                  "geometry_covariance": (np.eye(5) * 1e-10).tolist()},
    }
    q = tmp_path / "qualification.json"
    q.write_text(json.dumps(doc))
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out), "--field-ut", "52",
                            "--stand", str(q), "--json"])
    assert r.exit_code == 0, r.output
    held = json.loads(r.stdout)["coefficients"]["fit"]["stand"]["geometry"]
    assert held["qualified"] and held["held"]["inclination_axis_tilt_deg"] == 0.1
    doc["stand"]["geometry_covariance"] = [[0.0]]
    q.write_text(json.dumps(doc))
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out), "--stand", str(q)])
    assert r.exit_code == 2 and "geometry_covariance" in r.output
