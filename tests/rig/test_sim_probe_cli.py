"""``rig sim`` with the simulated probe: another process reaches it on its pty."""

import json
import os
import signal
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from rig import config
from rig.cli import app
from rig.clock import WallClock
from rig.config import ProbeConfig, SerialConfig
from rig.probe.driver import open_probe
from rig.sim.bench import SimBench

runner = CliRunner()


def test_rig_sim_serves_the_probe_on_a_pty_to_another_process(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{tmp_path / "runs"}"\n')
    proc = subprocess.Popen(
        [
            sys.executable, "-m", "rig", "sim", "--json", "--station", str(station),
            "--probe-interface", "serial", "--probe-serial", "PR-000321",
            "--probe-fault", "busy_requests=2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200"},
    )  # fmt: skip
    try:
        doc = json.loads(proc.stdout.readline())
        port = doc["endpoints"]["probe-serial"]
        assert doc["probe"] == {"serial": "PR-000321", "node_id": 0x21}
        config = ProbeConfig(interface="serial", serial=SerialConfig(port=port, timeout_s=0.5))
        with open_probe(config, WallClock()) as probe:
            ident = probe.identify()  # the two "busy" refusals are retried
            block = probe.capture(20)
        assert ident.serial == "PR-000321" and ident.firmware == "2.5.0"
        assert len(block) == 20 and block.dropped == 0
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
        assert "probe PR-000321 on serial" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_rig_sim_refuses_a_bad_probe_serial_or_fault():
    result = runner.invoke(app, ["sim", "--probe-serial", "../../x"])
    assert result.exit_code == 2 and "'../../x' is not a probe serial number" in result.output
    result = runner.invoke(app, ["sim", "--probe-fault", "torn_write_bytes=120"])
    assert result.exit_code == 2 and "sim.probe.faults.torn_write_bytes" in result.output
    result = runner.invoke(app, ["sim", "--probe-fault", "drop_rate"])
    assert result.exit_code == 2 and "KEY=VALUE" in result.output
    result = runner.invoke(app, ["sim", "--probe-interface", "usb"])
    assert result.exit_code == 2 and "can or serial" in result.output


def station_file(tmp_path, extra=""):
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{tmp_path / "runs"}"\n{extra}')
    return station


def test_devices_check_reports_the_probe_and_its_active_calibration(tmp_path):
    station = station_file(tmp_path)
    result = runner.invoke(app, ["devices", "check", "--sim", "--station", str(station), "--json"])
    assert result.exit_code == 0, result.output
    probe = json.loads(result.output)["probe"]
    assert probe["ok"] and probe["serial"] == "PR-000123" and probe["firmware"] == "2.5.0"
    assert probe["endpoint"].startswith("CAN virtual:")
    assert probe["calibration"] == {
        "slot": "none", "sequence": 0, "crc": "0x00000000", "layout": None, "temperature": None
    }
    assert probe["layouts_accepted"] == ["constant", "temperature-polynomial"]  # firmware 2.5
    # Calibrate the simulated probe (its EEPROM lives beside the records), check again.
    with SimBench(config.load(station)) as bench, open_probe(bench.config.probe, bench.clock) as p:
        report = p.write_calibration(bench.probe.truth.coefficients(58, 52, serial="PR-000123"))
    result = runner.invoke(app, ["devices", "check", "--sim", "--station", str(station), "--json"])
    probe = json.loads(result.output)["probe"]
    assert probe["calibration"] == {
        "slot": "A", "sequence": 1, "crc": f"0x{report.crc:08X}", "layout": 1, "temperature": None
    }
    human = runner.invoke(app, ["devices", "check", "--sim", "--station", str(station)])
    assert f"calibration slot A, sequence 1, CRC 0x{report.crc:08X}" in " ".join(
        human.output.split()
    )


def test_devices_check_refuses_a_probe_with_an_invalid_serial(tmp_path):
    station = station_file(tmp_path, "[sim.probe.faults]\nserial_number = 1234567\n")
    result = runner.invoke(app, ["devices", "check", "--sim", "--station", str(station), "--json"])
    assert result.exit_code == 3
    doc = json.loads(result.output)
    assert not doc["ok"] and doc["stand"]["ok"] and not doc["probe"]["ok"]
    assert "serial number 1234567 is outside 0 … 999999" in doc["probe"]["error"]


def test_devices_check_and_exercise_cover_the_sleeve(tmp_path):
    station = station_file(tmp_path)
    result = runner.invoke(app, ["devices", "check", "--sim", "--station", str(station), "--json"])
    assert result.exit_code == 0, result.output
    sleeve = json.loads(result.output)["sleeve"]
    assert sleeve["ok"] and sleeve["firmware"] == "1.3" and not sleeve["running"]
    assert sleeve["endpoint"].startswith("modbus-tcp 127.0.0.1:") and sleeve["air_c"] == 25.0
    result = runner.invoke(app, ["devices", "exercise", "--sim", "--sleeve", "10", "--station",
                                 str(station), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    heat, cool = doc["legs"]
    assert heat["to_c"] == pytest.approx(35.0, abs=0.5) and cool["to_c"] == pytest.approx(
        25.0, abs=0.5
    )
    assert heat["rate_c_per_min"] <= heat["rated_c_per_min"] and not doc["running_at_end"]
