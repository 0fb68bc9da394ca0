"""`rig posesets design / show / list` as a user runs them: files that load, figures that
agree with calib.design and calib.tour, bad input refused with exit 2."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from calib import tour
from procedures.posesets import load_pose_set
from rig.cli import app
from rig.config import StationConfig
from rig.stand.map import RS3, kinematics

pytestmark = pytest.mark.long(15)  # wall seconds of a worker: handed out first

runner = CliRunner()
FAST = ["--grid-step-deg", "60", "--starts", "1", "--calibration-poses", "8",
        "--validation-poses", "6"]  # fmt: skip


@pytest.fixture(scope="module")
def designed(tmp_path_factory):
    out = tmp_path_factory.mktemp("sets") / "mine.toml"
    r = runner.invoke(
        app, ["posesets", "design", "--out", str(out), "--name", "[bold]x[/bold]", *FAST, "--json"]
    )
    assert r.exit_code == 0, r.output
    return out, json.loads(r.stdout)


def test_design_writes_a_pose_set_that_loads_with_both_roles_in_its_tour(designed):
    out, doc = designed
    ps = load_pose_set(out)
    assert ps.name == "[bold]x[/bold]"
    assert ps.roles.count("calibration") == 8 and ps.roles.count("validation") == 6
    assert len(ps.role("calibration")) == 8 and ps.role("validation").ids[0].startswith("V")
    # designed for the station's samples per pose (capture.*samples_per_pose)
    capture = StationConfig().capture
    n = {"calibration": capture.samples_per_pose,
         "validation": capture.validation_samples_per_pose}  # fmt: skip
    assert ps.samples == n and ps.sample_rate_hz == 100
    # the reported tour is the file's order from home, and no order is faster
    dwell = [n[r] / 100 for r in ps.roles]
    t = tour.tour_time(ps.as_array(), kinematics(RS3), dwell)
    assert doc["tour"]["total_s"] == pytest.approx(t.total_s)
    assert doc["tour"]["least_exact"] and doc["tour"]["least_total_s"] == pytest.approx(t.total_s)
    assert doc["blind"]["inc"]["over_limit"] is not None  # no blind direction
    assert oct(out.stat().st_mode & 0o777) == "0o644"


def test_show_recomputes_what_design_reported_and_prints_names_literally(designed):
    out, doc = designed
    r = runner.invoke(app, ["posesets", "show", str(out), "--json"])
    assert r.exit_code == 0, r.output
    shown = json.loads(r.stdout)
    assert shown["tour"] == pytest.approx(doc["tour"])
    assert shown["crb_deg"]["az"]["max"] == pytest.approx(doc["crb_deg"]["az"]["max"])
    assert shown["blind"]["az"]["worst"] == pytest.approx(doc["blind"]["az"]["worst"], rel=1e-6)
    assert [p["id"] for p in shown["poses"]] == list(load_pose_set(out).ids)
    r = runner.invoke(app, ["posesets", "show", str(out)], env={"COLUMNS": "120"})
    assert r.exit_code == 0, r.output
    assert "[bold]x[/bold]" in r.output and "Cramér–Rao bound" in r.output
    assert "INC\\AZ" in r.output and "Blind directions" in r.output


def test_show_a_calibration_set_with_a_separate_validation_set(tmp_path):
    cal = tmp_path / "cal.toml"
    val = tmp_path / "val.toml"
    poses = [(a, i, (a + 45 * k) % 360) for k, (i, a) in enumerate(
        (i, a) for i in (-60, -20, 20, 60) for a in range(0, 360, 90))]  # fmt: skip
    cal.write_text(_set(poses, "C"))
    val.write_text(_set([(10, 0, 10), (100, 45, 200), (200, -45, 300), (300, 75, 30)], "V"))
    r = runner.invoke(
        app, ["posesets", "show", str(cal), "--validation", str(val), "--samples", "20", "--json"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["counts"] == {"calibration": 16, "validation": 4}
    validation_samples = StationConfig().capture.validation_samples_per_pose
    assert doc["samples"]["calibration"] == 20
    assert doc["samples"]["validation"] == validation_samples  # the station's capture
    p = np.array(
        [[x["azimuth_deg"], x["inclination_deg"], x["toolface_deg"]] for x in doc["poses"]]
    )
    dwell = [0.2] * 16 + [validation_samples / 100] * 4
    assert doc["tour"]["total_s"] == pytest.approx(
        tour.tour_time(p, kinematics(RS3), dwell).total_s
    )
    assert doc["tour"]["least_total_s"] <= doc["tour"]["total_s"] + 1e-9


def _set(poses, prefix):
    rows = ",\n".join(
        f'  {{ id = "{prefix}{k}", azimuth_deg = {a}, inclination_deg = {i}, toolface_deg = {t} }}'
        for k, (a, i, t) in enumerate(poses)
    )
    return f"poses = [\n{rows}\n]\n"


def test_show_uses_the_stations_samples_and_says_what_the_file_was_designed_for(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text("[capture]\nsamples_per_pose = 30\nvalidation_samples_per_pose = 5\n")
    r = runner.invoke(app, ["posesets", "show", "default", "--station", str(station), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["samples"]["calibration"] == 30 and doc["samples"]["validation"] == 5
    assert doc["designed_samples"] == load_pose_set("default").samples
    assert doc["tour"]["sampling_s"] == pytest.approx((10 * 30 + 8 * 5) / 100)
    r = runner.invoke(app, ["posesets", "show", "default", "--station", str(station)])
    assert "designed for 50 / 10 samples per pose; shown at 30 / 5" in " ".join(r.output.split())


def test_list_names_the_shipped_sets():
    r = runner.invoke(app, ["posesets", "list", "--json"])
    assert r.exit_code == 0, r.output
    names = {s["name"] for s in json.loads(r.stdout)}
    assert {"default", "calibration-24", "validation-16"} <= names


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["design", "--out", "x.txt"], "must end in .toml"),
        # no validation poses: the refusal needs only a design that cannot fit (8 poses
        # take 21 s), and a validation exchange was a third of the work
        (["design", "--out", "x.toml", "--budget-s", "5", *FAST, "--validation-poses", "0"],
         "fits 5 s of stand time"),
        (["design", "--out", "x.toml", "--criterion", "z"], "expected i or d"),
        (["show", "nonexistent"], "no such pose set"),
        (["show", "default", "--as", "other"], "expected calibration or validation"),
        (["show", "default", "--validation", "validation-16"], "holds both roles already"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, ["posesets", *args])
    assert r.exit_code == 2, r.output
    assert message in " ".join(r.output.split())
    assert not list(tmp_path.iterdir())


def test_a_malformed_file_and_a_pose_outside_the_stands_travel(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('poses = [{ id = "A", azimuth_deg = 0, inclination_deg = 0, toolface_deg = 0, '
                   'role = "both" }]\n')  # fmt: skip
    r = runner.invoke(app, ["posesets", "show", str(bad)])
    assert r.exit_code == 2 and "role: expected one of" in " ".join(r.output.split())
    station = tmp_path / "station.toml"
    station.write_text("[stand.map.axes.inclination]\ntravel_deg = [-45, 45]\n")
    r = runner.invoke(app, ["posesets", "show", "default", "--station", str(station)])
    assert r.exit_code == 2 and "outside the stand's travel" in " ".join(r.output.split())
