"""`rig eol`, `rig run`, `rig runs` as a user runs them. Where the process is what is
looked at it is a real `rig` process: a Ctrl-C (exit 4), a station another process holds
(exit 2 and the error line). The answers, records and errors of a command are the CLI's
own, run in-process (tests.helpers.cli: the same `RigGroup.main` that prints the errors
and sets the exit code), so a test pays no `rig` start-up (~1.7 s CPU) per command; a real
`rig eol`'s exit code against its answer is checked by the fault campaign's runs
(tests/rig/test_sim_campaign.py), a real full disk's exit 3 by tests/rig/test_full_disk.py."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig import config
from rig.station import station_lock
from tests.helpers import cli as run_cli

RIG = [sys.executable, "-m", "rig"]


def rig(*args, cwd: Path, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([*RIG, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture
def cli(monkeypatch):
    """``cli(*args, cwd=…)``: the command in-process (tests.helpers.cli) from ``cwd``."""

    def invoke(*args, cwd: Path):
        monkeypatch.chdir(cwd)
        return run_cli(*args)

    return invoke


def test_sim_eol_json_then_list_show_and_refit(tmp_path, records_home, cli):
    out = cli("eol", "--sim", "--json", cwd=tmp_path)
    assert out.exit_code == 0, out.stderr
    doc = json.loads(out.stdout)
    # without --station the records go to the per-user data directory, not ./runs
    run_dir = Path(doc["run_dir"])
    assert run_dir.parent.parent == records_home / "rig" / "runs"
    assert not (tmp_path / "runs").exists()
    for name in ("run.json", "report.html", "coefficients.json", "captures.csv"):
        assert (run_dir / name).stat().st_mode & 0o777 == 0o644, name  # QA reads them
    assert doc["reason"] is None
    for key in ("run_id", "serial", "verdict", "max_inc_err_deg", "max_tf_err_deg",
                "max_az_err_deg", "cycle_time_s", "coefficients_written", "coefficients_crc",
                "run_dir"):
        assert key in doc
    assert doc["verdict"] == "pass" and doc["serial"] == "PR-000123"
    assert doc["coefficients_written"] is True and isinstance(doc["coefficients_crc"], int)
    assert Path(tmp_path / doc["run_dir"], "report.html").exists()

    listed = json.loads(cli("runs", "list", "--json", cwd=tmp_path).stdout)
    assert [r["run_id"] for r in listed] == [doc["run_id"]]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shown = cli("runs", "show", doc["run_id"], cwd=elsewhere)
    assert shown.exit_code == 0 and "max azimuth error" in shown.stdout
    assert "max_az_err_deg" not in shown.stdout and "True" not in shown.stdout

    refit = cli("run", "fit", "--run", doc["run_id"], "--method", "paper", "--json",
                cwd=tmp_path)
    assert refit.exit_code == 0, refit.stderr
    refit_doc = json.loads(refit.stdout)
    assert refit_doc["parent_run"] == doc["run_id"] and refit_doc["verdict"] == "pass"
    by_verdict = json.loads(cli("runs", "list", "--verdict", "pass", "--json",
                                cwd=tmp_path).stdout)
    assert {r["procedure"] for r in by_verdict} == {"eol", "fit"}


def test_ctrl_c_aborts_safely_with_exit_4(tmp_path, records_home):
    proc = subprocess.Popen([*RIG, "eol", "--sim", "--json", "--operator", "Lu Chen"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300  # wall: far above a loaded host's start-up
    captures = None
    while time.monotonic() < deadline:  # wait until two poses are on disk
        found = list(records_home.glob("rig/runs/PR-*/*/captures.csv"))
        if found and found[0].read_text().count("\n") >= 3:
            captures = found[0]
            break
        time.sleep(0.05)
    assert captures is not None, "the capture never started"
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 4, stderr
    doc = json.loads(stdout)
    assert doc["verdict"] == "aborted" and doc["coefficients_written"] is False
    record = json.loads((captures.parent / "run.json").read_text())
    assert record["status"] == "aborted"
    # a Ctrl-C at the terminal is the operator's
    assert record["abort"]["by"] == "Lu Chen" and record["operator"] == "Lu Chen"
    assert record["abort"]["reason"] == "Ctrl-C at the station"
    assert captures.read_text().count("\n") >= 3  # what was captured is kept


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["eol", "--sim", "--serial", "../../x"], "not a probe serial number"),
        (["run", "fit"], "give --run RUN_ID"),
        (["run", "nope"], "unknown procedure 'nope'"),
        (["run", "fit", "--run", "../../etc"], "is not of the form"),
        (["eol", "--sim", "--method", "magic"], "two-stage, paper"),
        (["eol", "--sim", "--probe", "usb"], "expected can or serial"),
    ],
)
def test_bad_input_exits_2_and_creates_nothing(tmp_path, records_home, cli, args, message):
    # the CLI's validation (the real binary's exit 2 and error line: the held-station test)
    out = cli(*args, cwd=tmp_path)
    assert out.exit_code == 2
    assert message in out.stderr and out.stderr.startswith("error: ")
    runs = records_home / "rig" / "runs"
    assert not runs.exists() or not list(runs.glob("PR-*"))


def test_a_held_station_is_refused_with_who_holds_it(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text('name = "EOL-2"\nrecords_dir = "records"\n')
    with station_lock(config.load(station), "rig serve"):
        out = rig("eol", "--sim", "--station", str(station), cwd=tmp_path)
    assert out.returncode == 2 and out.stderr.startswith("error: ")
    assert "is in use by rig serve" in out.stderr and f"pid {os.getpid()}" in out.stderr
