"""Intermediate checks on the simulated bench, through the real stacks: the issue's
scenario end to end (a seat field appears after the qualification; the check that is due
finds it, the EOLs since are put under review), and a dedicated check standard."""

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

import procedures
from rig import config as station_config
from rig.cli import app
from rig.people import account_store
from rig.prompts import Prompts
from rig.records import RecordStore
from rig.runner import RunOptions
from rig.sim.operator import SimOperator
from rig.sim.world import EarthField
from tests.helpers import ARGON2_FLOOR_TOML

pytestmark = pytest.mark.long(25)  # wall seconds of a worker: handed out first

SEAT_FIELD_UT = (0.2, -0.1, 0.2)  # 0.3 µT, as the seat holds a probe

STATION = """\
name = "EOL-C"
records_dir = "runs"
[capture]
samples_per_pose = 20
validation_samples_per_pose = 10
[stand]
timeout_s = 2.0  # a reply within 2 s of wall time, far above a loaded host's pauses
[limits]
max_u_fraction = 0  # 10 validation samples leave U about 0.3 of the INC limit: the flow is tested
[qualification]
samples_per_pose = 30
revisits = 2
max_repeatability_mdeg = 100.0  # not measurable at 30 samples: the flow is what is tested
[checks]
every_runs = 5
samples_per_pose = 50
[sim]
time_scale = 0.0
[sim.stand]
seat_field_ut = {field}
[people]
"""


def _station(tmp_path, field=(0.0, 0.0, 0.0)):
    path = tmp_path / "station.toml"
    path.write_text(STATION.format(field=list(field)) + ARGON2_FLOOR_TOML)
    return path, station_config.load(path)


def _probe(config, serial):
    """The same station with another probe in the fixture."""
    return dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, probe=dataclasses.replace(config.sim.probe, serial=serial)))


def _run(procedure, config):
    prompts = Prompts()
    SimOperator(prompts)  # turns the master in its seat when the qualification asks
    return procedures.execute(RunOptions(procedure), config, sim=True, prompts=prompts)


def _cli(*args, stdin=None):
    result = CliRunner().invoke(app, list(args), input=stdin)
    return result.exit_code, result.stdout


@pytest.mark.timeout(900)  # a qualification, eight EOLs, two checks: minutes on a busy CI
def test_a_seat_field_after_the_qualification_is_found_and_the_eols_since_are_suspect(
        tmp_path):
    path, clean = _station(tmp_path)
    qualified = _run("qualify", clean)
    assert qualified.status == "pass", qualified.record["summary"]["reason"]
    assert "check_baseline" in json.loads((qualified.run_dir / "qualification.json").read_text())
    eols = [_run("eol", _probe(clean, f"PR-00020{k}")) for k in (1, 2)]
    _, magnetised = _station(tmp_path, SEAT_FIELD_UT)
    # three more probes pass with the seat's field in their coefficients: unavoidable,
    # nothing in one probe's captures can tell it from the probe's own bias
    eols += [_run("eol", _probe(magnetised, f"PR-00020{k}")) for k in (3, 4, 5)]
    assert [r.status for r in eols] == ["pass"] * 5, [r.error for r in eols]
    assert all(r.record["summary"]["coefficients_written"] for r in eols)

    refused = _run("eol", _probe(magnetised, "PR-000206"))  # the sixth: a check is due
    assert refused.status == "error" and refused.exit_code == 2
    reason = refused.record["summary"]["reason"]
    assert "a check is due (5 EOLs since the last qualification" in reason
    # the qualification's master is the check standard when none is named
    assert "with its check standard PR-000900 (rig check)" in reason
    assert "nothing was done to the probe" in reason
    assert refused.record["steps"] == []

    code, out = _cli("check", "--sim", "--station", str(path), "--json")
    doc = json.loads(out)
    assert code == 1 and doc["verdict"] == "fail" and doc["cause"] == "seat"
    assert doc["reason"].startswith("the magnetic field of the seat")
    assert "rig runs suspects" in doc["action"]
    check_doc = json.loads((tmp_path / "runs" / "qualification" / "checks" /
                            f"{doc['run_id']}.json").read_text())
    se = np.sqrt(np.diag(np.array(check_doc["estimate"]["covariance"])[:3, :3]))
    measured = np.array(doc["seat_field_vector_nt"])
    assert np.all(np.abs(measured - np.array(SEAT_FIELD_UT) * 1e3) <= 3 * se), (measured, se)
    assert doc["seat_field_nt"] == pytest.approx(np.linalg.norm(measured))
    assert doc["measurements"]["seat_field_change_nt"] > 250.0

    ids = [r.run_id for r in eols]
    code, out = _cli("runs", "suspects", "--json", "--station", str(path))
    listed = json.loads(out)
    assert code == 0 and [s["run_id"] for s in listed] == ids  # exactly the five, in order
    assert all(s["check_run"] == doc["run_id"] and s["since"]["run_id"] == qualified.run_id
               for s in listed)
    store = RecordStore(tmp_path / "runs")
    for run_id in ids:
        record = store.load(run_id)
        assert record["suspect"]["state"] == "open" and record["summary"]["suspect"] == "open"
        assert record["revision"] > 1  # a new revision, for the index and the central store
        report = (store.find(run_id) / "report.html").read_text()
        assert "UNDER REVIEW" in report and "@top-center" in report

    again = _run("eol", _probe(magnetised, "PR-000206"))
    assert again.exit_code == 2 and "last check" in again.record["summary"]["reason"]

    _station(tmp_path)  # the seat is demagnetised
    code, out = _cli("check", "--sim", "--station", str(path), "--json")
    assert code == 0 and json.loads(out)["verdict"] == "pass"
    still = [s["run_id"] for s in json.loads(_cli("runs", "suspects", "--json", "--station",
                                                  str(path))[1])]
    assert still == ids  # a passing check clears nobody

    # cleared by a quality account's signature with a reason, or by calibrating that
    # probe again; a name typed without its credential clears nothing
    account_store(clean).add("qeng", "q-secret", ["quality"], name="Q. Engineer")
    why = "field found 0.02 µT at its calibration: within AZ limits"
    code, out = _cli("runs", "clear-suspect", ids[0], "--by", "Q. Engineer", "--reason", why,
                     "--station", str(path), stdin="q-secret\n")
    assert code == 2 and store.load(ids[0])["suspect"]["state"] == "open"
    code, out = _cli("runs", "clear-suspect", ids[0], "--by", "qeng", "--reason", why,
                     "--station", str(path), "--json", stdin="q-secret\n")
    assert code == 0, out
    cleared = json.loads(out)["cleared"]
    assert (cleared["by"], cleared["account"]) == ("Q. Engineer", "qeng")
    assert _cli("runs", "clear-suspect", ids[0], "--by", "qeng", "--reason", "again",
                "--station", str(path), stdin="q-secret\n")[0] == 2  # not suspect: refused
    # EOLs run again. PR-000203 comes back: calibrated again in the clean seat, its hard
    # iron is the seat's field less than when the magnetised seat calibrated it (the
    # probe's own history)
    recalibrated = _run("eol", _probe(clean, "PR-000203"))
    assert recalibrated.status == "pass", recalibrated.record["summary"]["reason"]
    assert recalibrated.record["summary"]["suspects_cleared"] == [ids[2]]
    record = store.load(ids[2])
    assert record["suspect"]["state"] == "cleared"
    assert record["suspect"]["cleared"]["run"] == recalibrated.run_id
    assert [t["action"] for t in record["suspect"]["trail"]] == ["marked", "cleared"]
    assert "UNDER REVIEW" not in (store.find(ids[2]) / "report.html").read_text()
    came_back = recalibrated.record["history"]
    assert came_back["previous_run"] == ids[2] and came_back["significant"]
    # the simulated bench's magnetometers are normalised to its field (52 µT)
    assert came_back["unit"] == "of the field"
    shift_se = np.sqrt(np.diag(came_back["shift_covariance"]))
    expected = -np.array(SEAT_FIELD_UT) / EarthField().total_field_ut
    assert np.all(np.abs(np.array(came_back["shift"]) - expected) <= 4 * shift_se), (
        came_back["shift"], expected, shift_se)
    assert any("came back with its hard iron shifted by" in w
               for w in recalibrated.record["warnings"])
    code, out = _cli("runs", "suspects", "--format", "csv", "--station", str(path))
    lines = out.splitlines()
    assert lines[0].startswith("run_id,serial,started_at") and len(lines) == 1 + 3
    assert {line.split(",")[0] for line in lines[1:]} == {ids[1], ids[3], ids[4]}
