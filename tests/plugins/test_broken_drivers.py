"""Drivers broken on purpose (tests/plugins/rig-probe-broken: the ASCII-9 with one
integration bug each): each fails the conformance kit with the clause that names its bug,
and none ends an EOL "pass, written" unless the probe applies this run's calibration —
judged by the simulated probe's own memory, not by the driver. A correct probe at 1,000
counts/µT and one that reports no calibrated output pass both."""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import procedures
from rig import conform, plugins, reasons
from rig.cli import app
from rig.config import StationConfig
from rig.runner import RunOptions
from rig.station import open_station

sys.path.insert(0, str(Path(__file__).parent / "rig-probe-broken"))
import rig_probe_broken as broken
from rig_probe_ascii import sim as ascii_sim

pytestmark = pytest.mark.long(70)  # wall seconds of a worker: handed out first

runner = CliRunner()

# each bug: the clause that names it, and words of its evidence
KIT = {
    "ascii-decitesla": ("P10", "applies its calibration to other counts than the driver reports"),
    "ascii-nanotesla": ("P1", "outside the declared range -32768 … 32767"),
    "ascii-undone": ("P5", "after the write the active slot is 0"),
    "ascii-staged": ("P5", "over a fresh connection the active slot is 0"),
    "ascii-rollback": ("P5", "after the rollback the active slot is"),
    "ascii-stale": ("P7", "stale samples"),
    "ascii-counter8": ("P8", "sample counter went back from 255"),
    "ascii-kelvin": ("P9", "temperature 298.15 °C, outside -55 … 200 °C"),
    "ascii-layout2": ("P11", "reads back as a constant one"),
    "ascii-serial": ("P12", "PR-000000 and PR-000123"),
    "ascii-timeout": ("P4", "TimeoutError"),
    "ascii-none": ("P4", "identify() answered with no probe on the line"),
}


@pytest.fixture(autouse=True)
def registered():
    with plugins.registered(plugins.PROBE_GROUP, broken.PROBES), \
            plugins.registered(plugins.STAND_GROUP, broken.STANDS):
        yield


def _config(tmp_path, name: str) -> StationConfig:
    base = StationConfig()
    plugin = plugins.find(plugins.PROBE_GROUP, name)
    # replies awaited far above a loaded host's pauses (wall time)
    settings = dataclasses.replace(plugin.settings(), timeout_s=2.0)
    return dataclasses.replace(base, records_dir=tmp_path, probe=dataclasses.replace(
        base.probe, driver=name, settings=settings))


def test_every_bug_has_its_clause():
    assert set(KIT) == set(broken.BROKEN)


@pytest.mark.parametrize("name", sorted(KIT))
def test_each_bug_fails_the_kit_naming_its_clause(tmp_path, name):
    clause, words = KIT[name]
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "runs"\n[probe]\ndriver = "{name}"\n'
                       f'[probe.{name}]\ntimeout_s = 2.0\n')
    result = runner.invoke(app, ["devices", "conform", "--sim", "--probe-driver", name,
                                 "--allow-write", "--clause", clause, "--station", str(station),
                                 "--json"])
    assert result.exit_code == 1, result.output
    (report,) = json.loads(result.output)["reports"]
    (found,) = report["clauses"]
    assert (found["id"], found["status"]) == (clause, "fail"), found
    assert words in found["evidence"], found["evidence"]


@pytest.mark.parametrize("name", ["ascii-1000", "ascii-noout"])
def test_the_correct_variants_pass_the_whole_kit(tmp_path, name):
    report = conform.conform_probe(plugins.find(plugins.PROBE_GROUP, name),
                                   _config(tmp_path, name), sim=True)
    assert report.ok, report.to_dict()
    status = {c.id: c.status for c in report.clauses}
    assert status["P10"] == ("pass" if name == "ascii-1000" else "skip")


def test_a_stand_plugin_runs_the_kit_on_its_own_simulator(tmp_path):
    base = StationConfig()
    config = dataclasses.replace(base, stand=dataclasses.replace(base.stand,
                                                                 driver="rs3-radians"))
    report = conform.conform_stand(plugins.find(plugins.STAND_GROUP, "rs3-radians"), config,
                                   sim=True)
    status = {c.id: c.status for c in report.clauses}
    assert status == {"S1": "fail", "S2": "pass", "S3": "pass", "S5": "pass", "S4": "pass"}
    assert "read back AZ 0.524° INC 0.785° TF 1.571°: not degrees" in report.clauses[0].evidence


# ---------------------------------------------------------------- the EOL


def _eol(config, before=None):
    """An EOL on the driver's own simulated bench; ``before(bench)`` arms a fault. Returns
    the result and what the simulated probe's memory holds afterwards (its truth)."""
    with open_station(config, sim=True) as station:
        if before is not None:
            before(station.bench)
        result = procedures.execute(RunOptions("eol"), config, station=station)
        memory = json.loads(station.bench.probe.memory_path.read_text()) if \
            station.bench.probe.memory_path.exists() else {"active": None}
    active = memory["active"]
    return result, None if active is None else int(active[-1], 16)


@pytest.fixture(scope="module")
def eol_of(tmp_path_factory):
    """``eol_of(name)``: the EOL of the driver ``name`` with the default config (as
    ``_eol``), run once for the module: the tests that judge the same driver's EOL share
    that run and only read it."""
    runs = {}

    def run(name):
        if name not in runs:
            runs[name] = _eol(_config(tmp_path_factory.mktemp(name), name))
        return runs[name]

    return run


def _write_step(result):
    return next(s for s in result.record["steps"] if s["name"] == "write")


def _never_a_false_pass(result, active_crc):
    summary = result.record["summary"]
    if result.status == "pass" and summary["probe_calibration"] == "written":
        assert active_crc == summary["coefficients_crc"]  # the probe applies this run's


@pytest.mark.parametrize("name", ["ascii-decitesla", "ascii-undone", "ascii-staged"])
def test_a_probe_that_does_not_apply_what_was_written_fails_and_is_put_back(eol_of, name):
    result, active = eol_of(name)
    _never_a_false_pass(result, active)
    assert (result.status, result.exit_code) == ("fail", 1), result.error
    summary = result.record["summary"]
    assert summary["reason"].startswith("the probe does not apply what was written: ")
    assert summary["probe_calibration"] == "restored" and not summary["coefficients_written"]
    assert active is None  # the simulated ASCII-9 came uncalibrated and is again
    data = _write_step(result)["data"]
    assert data["as_left"]["verdict"] == "fail"
    assert "read over a fresh connection: the previous calibration (no calibration)" in \
        data["eeprom_check"]
    assert reasons.instruction(result.record) == (
        "set the probe aside for rework: it keeps its previous calibration")
    report = (result.run_dir / "report.html").read_text()
    assert "<h2>As left in the probe</h2>" in report
    assert "the probe does not apply what was written" in report


def test_the_rescaled_magnetometer_is_seen_in_the_probes_own_output(eol_of):
    result, _ = eol_of("ascii-decitesla")  # the EOL of the test above
    as_left = _write_step(result)["data"]["as_left"]
    assert as_left["evidence"] == "the probe's own calibrated output"
    assert as_left["applies_what_was_written"] is False
    # the probe applies the coefficients to its own counts, five times the driver's (less
    # the bias, fitted in the driver's): |B| some 4 times the field too many, give or take
    # what the bias makes of it at the pose
    assert 3.5 < as_left["max_field_err_fraction"] < 5.0
    assert len(as_left["poses"]) == 1  # where the tour left the stand


def test_a_rollback_that_reports_success_unchecked_is_not_believed(tmp_path):
    result, active = _eol(_config(tmp_path, "ascii-rollback"),
                          before=lambda bench: bench.probe.fail_writes(True))
    _never_a_false_pass(result, active)
    assert (result.status, result.exit_code) == ("error", 3)
    summary = result.record["summary"]
    assert summary["probe_calibration"] == "unknown"
    data = _write_step(result)["data"]
    assert data["rollback"]["ok"] is True  # the driver's word …
    assert data["eeprom_check"] == (  # … and what the station read itself
        "after the failed write, read over a fresh connection: the probe holds "
        f"0x{active:08X}, not the previous calibration (0x00000000)")


@pytest.mark.parametrize(("name", "words"), [
    ("ascii-nanotesla", "outside the driver's declared range -32768 … 32767"),
    ("ascii-stale", "were received before the stream was started (stale"),
    ("ascii-counter8", "sample counter went back from 255"),
    ("ascii-kelvin", "temperature 298.15 °C, outside -55 … 200 °C"),
    ("ascii-serial", "its identity cannot be trusted"),
])
def test_a_driver_fault_ends_the_eol_as_a_device_error(tmp_path, name, words):
    config = _config(tmp_path, name)
    if name == "ascii-counter8":
        # windows of 50 samples see the 8-bit wrap (every 2.56 s) only when one happens to
        # straddle it, and one that does not is read right; 300 samples straddle it always
        config = dataclasses.replace(config, capture=dataclasses.replace(
            config.capture, samples_per_pose=300))
    result, active = _eol(config)
    _never_a_false_pass(result, active)
    assert (result.status, result.exit_code) == ("error", 3)
    assert words in result.error
    assert result.record["summary"]["probe_calibration"] == "untouched" and active is None


def test_a_layout_claim_aside_the_eol_writes_what_the_probe_applies(tmp_path):
    result, active = _eol(_config(tmp_path, "ascii-layout2"))
    assert result.status == "pass" and active == result.record["summary"]["coefficients_crc"]


@pytest.mark.parametrize("name", ["ascii-timeout", "ascii-none"])
def test_an_undocumented_answer_with_no_probe_is_a_device_error_with_json(
        tmp_path, monkeypatch, name):
    start = ascii_sim.SimAsciiProbe.start

    def without_probe(self):
        start(self)
        self.remove()  # the fixture is empty
        return self

    monkeypatch.setattr(ascii_sim.SimAsciiProbe, "start", without_probe)
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "runs"\n[probe]\ndriver = "{name}"\n'
                       f'[probe.{name}]\ntimeout_s = 0.05\nretries = 0\n')
    result = runner.invoke(app, ["eol", "--sim", "--station", str(station), "--json"])
    assert result.exit_code == 3, result.output
    doc = json.loads(result.output)
    assert doc["verdict"] == "error"
    assert "Traceback" not in result.output
    said = "raised TimeoutError" if name == "ascii-timeout" else "answered NoneType None"
    assert said in doc["reason"] and f"(probe driver '{name}')" in doc["reason"]
    record = json.loads((Path(doc["run_dir"]) / "run.json").read_text())
    assert record["error"]["type"] == "DriverFault" and record["error"]["exit_code"] == 3
    assert "traceback" not in record


def test_a_correct_probe_at_1000_counts_per_microtesla_passes_an_eol(tmp_path):
    result, active = _eol(_config(tmp_path, "ascii-1000"))
    assert result.status == "pass", result.error
    summary = result.record["summary"]
    assert active == summary["coefficients_crc"] and summary["as_left"] == "pass"
    report = (result.run_dir / "report.html").read_text()
    assert "As left in the probe</h2><p>Evidence: the probe&#x27;s own calibrated output" in report
    identify = next(s for s in result.record["steps"] if s["name"] == "identify")
    assert identify["data"]["mag_counts_per_ut"] == 1000
    assert identify["data"]["counts_range"] == [-(2**23), 2**23 - 1]
    mags = [abs(x) for row in _rows(result.run_dir / "captures.csv") for x in row]
    assert max(mags) > 32767  # beyond 16 bits, and accepted


def _rows(path):
    from rig.captures import read_captures

    caps = read_captures(path)
    return np.asarray(caps.mag).tolist()


def test_a_probe_without_its_own_output_is_re_read_after_a_reset(tmp_path):
    result, active = _eol(_config(tmp_path, "ascii-noout"))
    assert result.status == "pass", result.error
    as_left = _write_step(result)["data"]["as_left"]
    assert as_left["evidence"] == (
        "the active calibration re-read over a reset and a fresh connection")
    written = result.record["summary"]["coefficients_crc"]
    assert as_left["crc"] == f"0x{active:08X}" == f"0x{written:08X}"
