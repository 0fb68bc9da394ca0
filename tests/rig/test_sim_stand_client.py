"""The simulated stand driven by a client that knows only the datasheet (plain pymodbus,
none of rig's code), in-process and through ``rig sim``; and ``rig devices check``."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from typer.testing import CliRunner

from rig.cli import app
from rig.cli.devices import exercise_poses
from rig.sim.bench import SimBench
from rig.stand.map import RS3

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load

runner = CliRunner()


def drive_azimuth_by_the_datasheet(client, target_mdeg: int, pause=lambda: time.sleep(0.005)):
    """Home axis 1, move it to ``target_mdeg``, wait for IN_POSITION (``pause`` between
    polls); return ACTUAL."""

    def status() -> int:
        return client.read_input_registers(0x0102, count=1, device_id=1).registers[0]

    assert not client.write_register(0x0106, 2, device_id=1).isError()  # COMMAND 2: home
    deadline = time.monotonic() + 20
    while not status() & 0b1000:  # HOMED
        assert time.monotonic() < deadline, "never homed"
        pause()
    words = [(target_mdeg >> 16) & 0xFFFF, target_mdeg & 0xFFFF]  # int32, upper word first
    assert not client.write_registers(0x0100, words, device_id=1).isError()  # TARGET
    assert not client.write_register(0x0106, 1, device_id=1).isError()  # COMMAND 1: move
    deadline = time.monotonic() + 20
    while not status() & 0b100:  # IN_POSITION
        assert time.monotonic() < deadline, "never in position"
        pause()
    hi, lo = client.read_input_registers(0x0100, count=2, device_id=1).registers  # ACTUAL
    return (hi << 16) | lo


def test_a_plain_pymodbus_client_drives_the_stand():
    with SimBench(time_scale=0) as bench:
        host, port = bench.endpoints[0].address.split(":")
        client = ModbusTcpClient(host, port=int(port), timeout=1)
        try:
            assert client.connect()
            # in-process, the client is the station: its waits are the bench's clock's
            actual = drive_azimuth_by_the_datasheet(
                client, 123_456, pause=lambda: bench.clock.sleep(0.05)
            )
            assert abs(actual - 123_456) <= 10  # INPOS_WINDOW
            firmware = client.read_input_registers(0x0002, count=1, device_id=1).registers[0]
            assert firmware == 0x0203
            # a move of an axis not homed: exception 6
            reply = client.write_register(0x0206, 1, device_id=1)
            assert reply.isError() and reply.exception_code == 6
        finally:
            client.close()


def test_rig_sim_serves_tcp_and_rtu_until_interrupted():
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig", "sim", "--json", "--rtu", "--time-scale", "20",
         "--seed", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        doc = json.loads(line)
        assert doc["stand_map"] == "RS-3" and doc["time_scale"] == 20.0
        host, port = doc["endpoints"]["modbus-tcp"].split(":")
        assert host == "127.0.0.1"
        tcp = ModbusTcpClient(host, port=int(port), timeout=1)
        try:
            assert tcp.connect()
            assert abs(drive_azimuth_by_the_datasheet(tcp, 45_000) - 45_000) <= 10
            # the thermal sleeve behind the same port, device 2: FIRMWARE 1.3
            assert doc["sleeve_device_id"] == 2
            assert tcp.read_input_registers(3, count=1, device_id=2).registers == [0x0103]
        finally:
            tcp.close()
        rtu = ModbusSerialClient(doc["endpoints"]["modbus-rtu"], baudrate=115200, parity="N",
                                 timeout=1)
        try:
            assert rtu.connect()
            assert abs(drive_azimuth_by_the_datasheet(rtu, 300_000) - 300_000) <= 10
            assert rtu.read_input_registers(3, count=1, device_id=2).registers == [0x0103]
        finally:
            rtu.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
        assert "Ctrl-C stops it" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_rig_sim_prints_its_endpoints_and_stops_on_sigterm():
    proc = subprocess.Popen([sys.executable, "-m", "rig", "sim", "--stall", "azimuth:90"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "COLUMNS": "200"})
    try:
        kind, address = proc.stdout.readline().split()
        assert kind == "modbus-tcp" and address.startswith("127.0.0.1:")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert "stall_axis=azimuth, stall_at_deg=90.0" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_rig_sim_refuses_bad_fault_options():
    result = runner.invoke(app, ["sim", "--stall", "roll:3"])
    assert result.exit_code == 2 and "AXIS:DEG" in result.output
    result = runner.invoke(app, ["sim", "--exception-code", "9"])
    assert result.exit_code == 2
    assert "sim.stand.faults.exception_code" in result.output


def test_devices_check_sim():
    result = runner.invoke(app, ["devices", "check", "--sim", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    stand = doc["stand"]
    assert doc["ok"] and stand["ok"]
    assert stand["firmware"] == "2.3" and stand["map"] == "RS-3"
    assert stand["heartbeat"] == "ticking" and stand["endpoint"].startswith("modbus-tcp")
    assert [a["name"] for a in stand["axes"]] == ["azimuth", "inclination", "toolface"]
    assert not any(a["homed"] for a in stand["axes"])  # just powered up
    human = runner.invoke(app, ["devices", "check", "--sim"])
    assert human.exit_code == 0 and "firmware 2.3" in human.output and "inclination" in human.output


def test_devices_check_when_the_stand_does_not_answer(tmp_path: Path):
    station = tmp_path / "station.toml"
    station.write_text("[stand]\nport = 1\ntimeout_s = 0.1\n")
    result = runner.invoke(app, ["devices", "check", "--station", str(station), "--json"])
    assert result.exit_code == 3
    doc = json.loads(result.output)
    assert not doc["ok"] and "cannot connect to the stand" in doc["stand"]["error"]


def test_devices_exercise_sim():
    result = runner.invoke(
        app, ["devices", "exercise", "--sim", "--moves", "3", "--time-scale", "100", "--json"]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["moves"] == 3 and doc["endpoint"].startswith("modbus-tcp 127.0.0.1:")
    assert doc["readback_error_mdeg"]["max"] <= 10  # within INPOS_WINDOW
    assert 0 < doc["true_error_mdeg"]["max"] < 30  # a few σ of 3 mdeg, plus ringing
    # per move: 3 axis reads, 3 TARGETs, the start, then at least one poll of each kind
    assert doc["requests_per_move"]["mean"] >= 11
    assert doc["move_s"]["max"] > 1.0  # each move takes its real (clock) time


def test_exercise_poses_cover_the_travel():
    poses = exercise_poses(40, RS3)
    assert len(set(poses)) == 40
    assert all(-85 <= p.inclination_deg <= 85 for p in poses)
    inclinations = [p.inclination_deg for p in poses]
    assert min(inclinations) < -70 and max(inclinations) > 70
    assert all(0 <= p.azimuth_deg < 360 and 0 <= p.toolface_deg < 360 for p in poses)
