"""`rig qualify` and `rig qualify status` as a user runs them, and `rig eol` on a station
that requires a qualification. What is about the process — `rig qualify --sim` from a
script, nobody at a terminal — runs as a real process; the flows around it run the same
app in this one (tests.helpers.cli: its exit code and its output, without a process's 2 s of
imports each; its standard input is not a terminal either)."""

import json
import subprocess
import sys

import pytest

from rig.sim.probe import SIM_MASTER_SERIAL, certificate
from rig.sim.world import EarthField
from tests.helpers import cli

pytestmark = pytest.mark.long(20)  # wall seconds of a worker: handed out first

RIG = [sys.executable, "-m", "rig"]


def test_a_required_qualification_refuses_the_eol_until_the_station_is_qualified(tmp_path):
    (tmp_path / "master.json").write_text(
        certificate(SIM_MASTER_SERIAL, EarthField()).to_json())
    (tmp_path / "station.toml").write_text(f"""
name = "EOL-C"
records_dir = "runs"
[qualification]
master_serial = "{SIM_MASTER_SERIAL}"
certificate = "master.json"
samples_per_pose = 20
revisits = 2
max_repeatability_mdeg = 100.0   # not measurable at 20 samples: the flow is tested here
[sim]
time_scale = 0.0
[sim.stand]
mount_tilt_z_deg = 0.3
""")
    station = ("--station", str(tmp_path / "station.toml"))
    status = cli("qualify", "status", *station, "--json")
    assert status.exit_code == 1
    assert json.loads(status.stdout)["state"] == "none"

    refused = cli("eol", "--sim", *station)
    assert refused.exit_code == 2
    assert "has not been qualified" in refused.stdout and "rig qualify" in refused.stdout

    # standard input is not a terminal (it was a pipe with the answer in it, never read):
    # the simulated operator turns the master, as in a real process (the next test's)
    done = cli("qualify", "--sim", *station, "--json")
    assert done.exit_code == 0, done.stdout + done.stderr
    doc = json.loads(done.stdout)
    assert doc["verdict"] == "pass" and doc["serial"] == SIM_MASTER_SERIAL
    assert abs(doc["qualification"]["seat_tilt_deg"][1] - 0.3) < 0.02
    assert "Turn the master probe" in done.stderr  # asked on the terminal's stream

    status = cli("qualify", "status", *station)
    assert status.exit_code == 0, status.stdout
    assert "VALID" in status.stdout and doc["run_id"] in status.stdout
    assert (tmp_path / "runs" / "qualification" / f"{doc['run_id']}.json").exists()


def test_qualify_sim_runs_unattended_when_stdin_is_not_a_terminal(tmp_path):
    """The README's own example in a script: nobody at a terminal, the simulated operator
    turns the master; then a gauge study judged as AIAG MSA does."""
    (tmp_path / "station.toml").write_text("""
name = "EOL-U"
records_dir = "runs"
[qualification]
samples_per_pose = 20
revisits = 2
max_repeatability_mdeg = 100.0
[sim]
time_scale = 0.0
""")
    station = ("--station", "station.toml")
    done = subprocess.run([*RIG, "qualify", "--sim", *station], cwd=tmp_path,
                          capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "Turn the master probe" in done.stderr
    assert "answered by the simulated operator" in done.stderr
    assert "nobody can answer" not in done.stderr
    # the study in this process: its standard input is not a terminal either (CliRunner's)
    here = ("--station", str(tmp_path / "station.toml"))
    study = cli("qualify", "--sim", "--repeat", "2", *here, "--json")
    assert study.exit_code in (0, 1), study.stdout + study.stderr
    status = cli("qualify", "status", *here, "--json")
    gauge = json.loads(status.stdout)["gauge"]
    assert gauge["category"] in ("acceptable", "conditionally acceptable", "unacceptable")
    assert gauge["grr_limit_percent"] == 30.0
    shown = cli("qualify", "status", *here)
    assert f"measurement system (AIAG MSA): {gauge['category']}" in shown.stdout


def test_the_stand_bench_gathers_what_each_qualification_read(tmp_path, monkeypatch):
    """rig qualify bench --stand N: each qualification's repeatability with its interval and
    its geometry in units of its standard errors, gathered (the qualifications themselves
    are the procedure's, tested there; here they are documents of known content)."""
    import types

    from rig.bench import qualify as bench

    reads = iter([(2.0, 1.0), (4.0, 3.5)])  # (repeatability, toolface axis tilt in σ)

    def qualification(procedure, config):
        assert procedure == "qualify" and config.qualification.master_serial
        value, z = next(reads)
        run = tmp_path / config.qualification.master_serial
        run.mkdir()
        axes = {a: value for a in bench.AXES}
        geometry = {"inclination_axis_tilt_deg": 0.0, "toolface_axis_tilt_deg": 0.001 * z,
                    "encoder_scale_ppm": {a: 0.0 for a in bench.AXES}}
        se = {"inclination_axis_tilt_deg": 0.001, "toolface_axis_tilt_deg": 0.001,
              "encoder_scale_ppm": {a: 10.0 for a in bench.AXES}}
        (run / "qualification.json").write_text(json.dumps({"stand": {
            "repeatability_mdeg": axes, "repeatability_se_mdeg": {a: 0.5 for a in axes},
            "repeatability_interval_mdeg": {a: [value - 0.5, value + 0.5] for a in axes},
            "revisit_repeatability_mdeg": axes, "geometry": geometry, "geometry_se": se}}))
        return types.SimpleNamespace(run_dir=run, run_id=run.name)

    monkeypatch.setattr(bench, "_run", qualification)
    doc = bench.run_stand_bench(2, seed=0)
    a = doc["axes"]["inclination"]
    assert (a["mean_mdeg"], a["min_mdeg"], a["max_mdeg"]) == (3.0, 2.0, 4.0)
    assert a["interval_covers_truth"] == 0.0  # 3 mdeg lies in neither [1.5, 2.5] nor [3.5, 4.5]
    g = doc["geometry"]["toolface_axis_tilt"]
    assert g["mean_z"] == pytest.approx(2.25) and g["within_2_sigma"] == 0.5
    assert [r["run_id"] for r in doc["runs"]] == ["PR-900000", "PR-900001"]
