"""rig calib fit --temperature-order and rig calib check with rig-coefficients/2."""

import json

import numpy as np
from typer.testing import CliRunner

from calib import frames
from calib.synthetic import draw_thermal_truth
from calib.thermal import ThermalCoefficients
from procedures.posesets import load_pose_set
from rig.captures import CaptureRow, Captures, write_captures
from rig.cli import app

runner = CliRunner()
DIP, FIELD = 58.0, 52.0
SIGMA = 2.0


def _captures(path, pose_set, truth, temps, rng, with_temperature=True):
    ps = load_pose_set(pose_set)
    rows = []
    for t in temps:
        p = ps.as_array()
        acc, mag = truth.raw(
            frames.gravity_vector(*p.T), frames.field_vector(*p.T, DIP, FIELD), np.full(len(p), t)
        )
        acc = acc + rng.normal(0.0, SIGMA, acc.shape)
        mag = mag + rng.normal(0.0, SIGMA, mag.shape)
        for i, (pid, pose) in enumerate(ps):
            rows.append(CaptureRow(
                f"{pid}@{t:g}", pose, tuple(acc[i]), tuple(mag[i]), 100, (20.0,) * 3,
                (20.0,) * 3, temperature_c=float(t) if with_temperature else None,
            ))
    write_captures(path, Captures.from_rows(rows))
    return path


def test_fit_thermal_and_check_at_each_temperature(tmp_path):
    rng = np.random.default_rng(8)
    truth = draw_thermal_truth(rng)
    cal = _captures(tmp_path / "cal.csv", "calibration-24", truth, (-10, 25, 60, 95, 130, 150), rng)
    val = _captures(tmp_path / "val.csv", "validation-16", truth, (5, 78, 140), rng)
    out = tmp_path / "coefficients.json"
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out), "--field-ut", "52",
                            "--temperature-order", "auto"])
    assert r.exit_code == 0, r.output
    assert "residuals against temperature" in r.stdout
    doc = json.loads(out.read_text())
    assert doc["format"] == "rig-coefficients/2"
    c = ThermalCoefficients.from_dict(doc)
    assert c.order >= 2 and c.min_c == -10.0 and c.max_c == 150.0

    r = runner.invoke(app, ["calib", "check", str(val), "--coefficients", str(out), "--json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert [round(t["temperature_c"]) for t in report["per_temperature"]] == [5, 78, 140]
    assert all(t["pass"] for t in report["per_temperature"])

    # order 0 (one set of coefficients for the whole range) fails somewhere in it
    flat = tmp_path / "flat.json"
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(flat), "--field-ut", "52",
                            "--temperature-order", "0"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["calib", "check", str(val), "--coefficients", str(flat)])
    assert r.exit_code == 1, r.output
    assert "per temperature" in r.stdout


def test_thermal_refusals(tmp_path):
    rng = np.random.default_rng(9)
    truth = draw_thermal_truth(rng)
    cal = _captures(tmp_path / "cal.csv", "calibration-24", truth, (0, 60), rng)
    out = tmp_path / "c.json"
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out),
                            "--temperature-order", "2"])
    assert r.exit_code == 2 and "at most 1" in r.output and not out.exists()
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out),
                            "--temperature-order", "cubic"])
    assert r.exit_code == 2 and "--temperature-order" in r.output
    bare = _captures(tmp_path / "bare.csv", "calibration-24", truth, (0,), rng,
                     with_temperature=False)
    r = runner.invoke(app, ["calib", "fit", str(bare), "--out", str(out),
                            "--temperature-order", "auto"])
    assert r.exit_code == 2 and "temperature_c" in r.output
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out), "--field-ut", "52",
                            "--temperature-order", "1"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["calib", "check", str(bare), "--coefficients", str(out)])
    assert r.exit_code == 2 and "temperature_c" in r.output
    # rows outside the range the coefficients are valid for (0 … 60 °C) are refused
    hot = _captures(tmp_path / "hot.csv", "calibration-24", truth, (30, 75), rng)
    r = runner.invoke(app, ["calib", "check", str(hot), "--coefficients", str(out)])
    assert r.exit_code == 2, r.output
    assert "24 row(s) outside the temperature range the coefficients are valid for, 0 … 60 °C" \
        in " ".join(r.output.split())


def test_the_thermal_bench_verifies_each_probe_against_the_stations_limits(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text("[limits]\ninclination_deg = 0.001\n[thermal]\n"
                       "validation_points_c = [80]\n")
    result = runner.invoke(app, ["calib", "bench", "--thermal", "--probes", "1", "--seed", "2",
                                 "--json", "--station", str(station)])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    assert doc["settings"]["limits"]["inclination_deg"] == 0.001
    assert doc["settings"]["validation_c"] == [80.0]
    auto = next(m for m in doc["methods"] if m["method"] == "auto")
    # no probe is within 0.001°: refused by the verification, never accepted outside
    assert (auto["accepted"], auto["refused_by_verification"]) == (0, 1)
    assert auto["accepted_outside_limits"] == 0
    assert doc["probes"] == [{"probe": 0, **{m: {"accepted": False, "within_limits": False}
                                             for m in ("auto", "order-0", "room-temperature")}}]
