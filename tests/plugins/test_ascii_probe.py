"""The second probe family, as a plugin package (tests/plugins/rig-probe-ascii, installed
by .ci/run): its line protocol, its write-back and rollback, the conformance kit, and a
whole EOL through its entry point on the simulated bench."""

import dataclasses
import importlib.metadata as md
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

try:
    from rig_probe_ascii import protocol as pr
except ImportError as exc:  # say how to get it, not just that it is missing
    raise ImportError(
        "rig-probe-ascii is not installed: .venv/bin/pip install -e tests/plugins/rig-probe-ascii"
        " (as the quick start and .ci/run do)"
    ) from exc

from rig import conform, drivers, plugins
from rig.cli import app
from rig.config import StationConfig
from rig.conform.probe_write import kit_coefficients
from rig.devices import WriteBackError
from rig.sim.bench import SimBench
from rig.station import open_probe

pytestmark = pytest.mark.long(30)  # wall seconds of a worker: handed out first


def test_it_is_found_by_its_entry_point():
    (ep,) = [e for e in md.entry_points(group=plugins.PROBE_GROUP) if e.name == "ascii"]
    assert ep.dist.name == "rig-probe-ascii" and ep.value == "rig_probe_ascii.plugin:DRIVER"
    assert drivers.probe("ascii").settings.__name__ == "AsciiSettings"


def test_lines_carry_an_xor_checksum():
    assert pr.checksum("ID") == "0D"  # 0x49 ^ 0x44
    assert pr.encode("ID") == b"$ID*0D\r\n"
    assert pr.decode(pr.encode("S", 7, -12, 4000)) == ["S", "7", "-12", "4000"]
    line = bytearray(pr.encode("RATE", 100))
    line[3] ^= 0x01  # one bit flipped on the line
    with pytest.raises(pr.LineError, match="checksum"):
        pr.decode(bytes(line))
    reader = pr.LineReader()
    got = reader.feed(b"noise\r\n" + bytes(line) + pr.encode("LAST", 3)[:5])
    assert got == [] and reader.bad_lines == 2
    assert reader.feed(pr.encode("LAST", 3)[5:]) == [["LAST", "3"]]
    assert reader.feed(b"x" * 2000) == [] and reader.bad_lines == 3  # no LF for too long
    with pytest.raises(pr.LineError):
        pr.encode("A*B")


def test_a_calibrations_crc_covers_its_text():
    numbers = np.arange(24) / 7.0
    cal = pr.make_calibration(3, numbers)
    assert pr.Calibration.parse(cal.fields()) == cal
    tampered = cal.fields()
    tampered[5] = pr.number(float(tampered[5]) + 1e-6)
    with pytest.raises(pr.LineError, match="CRC"):
        pr.Calibration.parse(tampered)


def _config(tmp_path: Path) -> StationConfig:
    base = StationConfig()
    probe = dataclasses.replace(base.probe, driver="ascii",
                                settings=drivers.probe("ascii").settings())
    return dataclasses.replace(base, probe=probe, records_dir=tmp_path)


def test_it_passes_the_conformance_kit(tmp_path):
    report = conform.conform_probe(drivers.probe("ascii"), _config(tmp_path), sim=True)
    assert [(c.id, c.status) for c in report.clauses] == [
        (f"P{i}", "pass") for i in (0, 1, 2, 7, 8, 9, 3, 4, 5, 10, 11, 12, 6)
    ], report.to_dict()


def test_a_failed_first_write_leaves_the_probe_uncalibrated(tmp_path):
    with SimBench(_config(tmp_path)) as bench:
        probe = open_probe(bench.config, bench.clock)
        try:
            assert probe.accepts_layout("constant")
            assert not probe.accepts_layout("temperature-polynomial")
            block = probe.capture(20)
            acc, mag = block.acc.mean(axis=0), block.mag.mean(axis=0)
            coefficients = kit_coefficients(probe.identify(), acc, mag, "PR-000123")
            bench.probe.fail_writes(True)
            with pytest.raises(WriteBackError) as err:
                probe.write_calibration(coefficients)
            assert err.value.step == "sanity check"
            assert err.value.rollback.ok and err.value.rollback.changed
            assert "the probe stays uncalibrated" in err.value.rollback.action
            assert probe.read_active_calibration().slot == 0
            bench.probe.fail_writes(False)
            report = probe.write_calibration(coefficients)
            active = probe.read_active_calibration()
            assert (active.slot, active.crc, active.sequence) == (1, report.crc, 1)
            memory = json.loads(bench.probe.memory_path.read_text())
            assert memory["active"][-1] == f"{report.crc:08X}" and memory["backup"] is None
        finally:
            probe.close()


def test_rig_eol_calibrates_it_end_to_end(tmp_path):
    """`rig eol --sim` with the station config naming the plugin's driver (the command in
    this process: what is tested is the plugin through the command, not the process)."""
    station = tmp_path / "station.toml"
    station.write_text('records_dir = "runs"\n[probe]\ndriver = "ascii"\n')
    out = CliRunner().invoke(app, ["eol", "--sim", "--station", str(station), "--json"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert doc["verdict"] == "pass" and doc["coefficients_written"] is True
    record = json.loads((Path(doc["run_dir"]) / "run.json").read_text())
    identify = next(s for s in record["steps"] if s["name"] == "identify")
    assert identify["data"]["device_name"] == "ASCII-9"
    assert identify["data"]["acc_counts_per_g"] == 4000
    memory = json.loads((tmp_path / "runs" / ".sim-probe" / "PR-000123.ascii9.json").read_text())
    assert int(memory["active"][-1], 16) == doc["coefficients_crc"]


def test_the_daemon_watches_its_fixture_and_calibrates_it(tmp_path):
    """`rig serve --sim` with the ASCII-9: the fixture watch (present, identify) and an EOL
    through the API, on the driver's own simulator."""
    from rig.daemon import StationService, create_app
    from tests.rig.test_daemon import (
        AUTH,
        BASE,
        LOOPBACK,
        TOKEN,
        TestClient,
        fast_config,
        wait_for,
    )

    base = fast_config(tmp_path)
    config = dataclasses.replace(base, probe=dataclasses.replace(
        base.probe, driver="ascii", settings=drivers.probe("ascii").settings()))
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        wait_for(client, lambda s: s["state"] == "waiting-for-probe", "the empty fixture")
        r = client.post("/api/sim/probe", json={"action": "insert", "serial": "PR-000321"},
                        headers=AUTH)
        assert r.status_code == 200, r.text
        status = wait_for(client, lambda s: s["state"] == "ready", "the probe to be seen")
        assert status["probe"]["serial"] == "PR-000321"
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 202, r.text
        run_id = r.json()["run_id"]
        status = wait_for(client, lambda s: s["run"] is None, "the run to end", timeout_s=120)
        assert status["state"] == "finished"
        assert status["last_result"]["run_id"] == run_id
        assert status["last_result"]["status"] == "pass", status["last_result"]
        assert status["probe"]["serial"] == "PR-000321" and status["probe"]["ran"] == run_id


def test_rig_qualify_sim_qualifies_with_it_as_the_master_probe(tmp_path):
    """The master's certificate comes from the plugin (its simulator's truth), so the
    qualification judges the simulated ASCII-9 against its own exact coefficients."""
    station = tmp_path / "station.toml"
    station.write_text('records_dir = "runs"\n[probe]\ndriver = "ascii"\n'
                       '[probe.ascii]\ntimeout_s = 2.0\n')  # far above a loaded host's pauses
    result = CliRunner().invoke(app, ["qualify", "--sim", "--station", str(station), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output[result.output.index("{"):])
    assert doc["verdict"] == "pass" and doc["qualification"]["verdict"] == "pass", doc
    certificate = tmp_path / "runs" / ".sim-probe" / f"{doc['serial']}.certificate.json"
    assert json.loads(certificate.read_text())["fit"]["issued_by"].startswith("the simulated")
