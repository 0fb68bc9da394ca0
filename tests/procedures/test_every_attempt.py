"""Every attempt leaves a record, a report and a --json answer: a device that fails at
open (issue 12.5), a verify that errors mid-capture (12.4), a refusal before any run.

The commands run in this process (tests.helpers.cli): what is checked is what a command
answers and files, not the process (the real binary's signals and start-up are
tests/rig/test_cli_eol.py's and tests/rig/test_cli.py's); a `rig` process would pay its
imports (~1.7 s of CPU) again for each."""

import json

import pytest

from rig import report
from tests.helpers import cli


@pytest.fixture
def rig(tmp_path, monkeypatch):
    """``rig(*args)``: the command in-process from ``tmp_path`` (relative paths as from
    there)."""
    monkeypatch.chdir(tmp_path)
    return cli


def test_devices_that_fail_at_open_still_give_a_record_and_a_json_answer(tmp_path, rig):
    station = tmp_path / "station.toml"
    station.write_text(
        '[stand]\ntimeout_s = 0.05\nretries = 0\n'
        "[sim.stand.faults]\nno_reply_every = 1\n"
    )
    out = rig("eol", "--sim", "--station", str(station), "--json")
    assert out.exit_code == 3, out.stderr
    doc = json.loads(out.stdout)
    assert doc["verdict"] == "error" and doc["exit_code"] == 3
    assert "no answer" in doc["error"] and doc["coefficients_written"] is False
    record = json.loads((tmp_path / doc["run_dir"] / "run.json").read_text())
    assert record["status"] == "error" and record["run_id"] == doc["run_id"]
    assert [s["name"] for s in record["steps"]] == ["open devices"]
    assert (tmp_path / doc["report"]).exists()
    listed = json.loads(rig("runs", "list", "--station", str(station), "--json").stdout)
    assert [(r["run_id"], r["status"]) for r in listed] == [(doc["run_id"], "error")]


def test_a_refusal_before_any_run_is_a_json_answer_too(rig):
    out = rig("run", "fit", "--json")
    assert out.exit_code == 2
    doc = json.loads(out.stdout)
    assert doc["run_id"] is None and doc["verdict"] == "error" and doc["exit_code"] == 2
    assert "give --run RUN_ID" in doc["error"]


def test_a_bad_station_config_is_a_json_answer_too(tmp_path, rig):
    station = tmp_path / "station.toml"
    station.write_text("[stand]\ntimeout_s = nan\n")
    out = rig("eol", "--sim", "--station", str(station), "--json")
    assert out.exit_code == 2
    doc = json.loads(out.stdout)
    assert doc["run_id"] is None and "stand.timeout_s: expected a finite number" in doc["error"]


def test_a_verify_that_errors_mid_capture_still_gets_its_report(tmp_path, rig):
    # the repro was an emergency stop at move 30 of an EOL, in verify's capture;
    # an EOL now takes its validation poses in its one tour, so a verify captures only
    # when rerun on the stand: its sixth move meets the emergency stop
    station = tmp_path / "station.toml"
    station.write_text("[sim]\ntime_scale = 0\n")
    eol = json.loads(rig("eol", "--sim", "--station", str(station), "--json").stdout)
    assert eol["verdict"] == "pass", eol
    station.write_text("[sim]\ntime_scale = 0\n[sim.stand.faults]\nestop_on_move = 6\n")
    out = rig("run", "verify", "--run", eol["run_id"], "--sim", "--station", str(station),
              "--json")
    doc = json.loads(out.stdout)
    assert doc["verdict"] == "error", out.stderr
    record = json.loads((tmp_path / doc["run_dir"] / "run.json").read_text())
    assert record["steps"][-1]["name"] == "verify"
    assert "warnings" not in record, record.get("warnings")
    page = (tmp_path / doc["report"]).read_text()
    assert "ERROR" in page and "verify" in page


def test_the_report_of_an_old_record_with_a_pose_count_renders():
    record = {"run_id": "20260101-000000-abcdef", "procedure": "eol", "status": "error",
              "steps": [{"name": "verify", "status": "error", "data": {"poses": 16},
                         "error": {"type": "StandError", "message": "emergency stop"}}],
              "error": {"type": "StandError", "message": "emergency stop"}}
    assert "emergency stop" in report.render(record)


def test_an_interrupt_before_the_run_began_is_exit_4_and_a_json_answer(monkeypatch):
    from typer.testing import CliRunner

    from rig import config
    from rig.cli import app

    def interrupted(path):
        raise KeyboardInterrupt  # a second Ctrl-C while the config loads

    monkeypatch.setattr(config, "load", interrupted)
    r = CliRunner().invoke(app, ["eol", "--sim", "--json"])
    assert r.exit_code == 4 and "Traceback" not in r.output
    doc = json.loads(r.stdout)
    assert doc["verdict"] == "aborted" and doc["run_id"] is None
