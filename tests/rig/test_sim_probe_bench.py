"""The simulated probe on the simulated bench: reached through ``bench.config`` on either
transport, feeling the stand's true orientation, its EEPROM beside the records."""

import dataclasses

import numpy as np
import pytest

from calib import frames
from calib.frames import Pose
from rig.config import StationConfig
from rig.probe.block import largest_block
from rig.probe.driver import open_probe
from rig.sim.bench import SimBench
from rig.stand.driver import open_stand


def station(tmp_path) -> StationConfig:
    return dataclasses.replace(StationConfig(), records_dir=tmp_path / "runs")


def test_probe_on_can_feels_the_stand(tmp_path):
    with SimBench(station(tmp_path), time_scale=0) as bench:
        assert bench.probe_endpoint.kind == "probe-can"
        assert bench.config.probe.can.channel == bench.probe.channel
        with (
            open_stand(bench.config, bench.clock) as stand,
            open_probe(bench.config.probe, bench.clock) as probe,
        ):
            assert probe.identify().serial == bench.probe.serial
            stand.home()
            stand.move_to(Pose(40.0, 30.0, 120.0))
            bench.clock.sleep(3.0)  # let the ringing die down
            block = probe.capture(200)
            gravity, field = bench.world.probe_vectors()
    expected_acc, expected_mag = bench.probe.truth.raw(gravity, field)
    assert np.all(np.abs(block.acc.mean(0) - expected_acc) < 5 * 5 / np.sqrt(200) + 1)
    assert np.all(np.abs(block.mag.mean(0) - expected_mag) < 5 * 10 / np.sqrt(200) + 1)
    c = bench.probe.truth.coefficients(58.0, 52.0)
    g = c.accelerometer.apply(block.acc.mean(0))
    assert float(frames.inclination_deg(g)) == pytest.approx(30.0, abs=0.5)
    assert float(frames.toolface_deg(g)) == pytest.approx(120.0, abs=0.5)


def test_probe_on_serial_and_its_eeprom_beside_the_records(tmp_path):
    config = station(tmp_path)
    with SimBench(config, probe_interface="serial", probe_serial="PR-000042") as bench:
        endpoint = bench.probe_endpoint
        assert endpoint.kind == "probe-serial" and endpoint.address.startswith("/dev/")
        assert bench.config.probe.interface == "serial"
        assert bench.config.probe.serial.port == endpoint.address
        with open_probe(bench.config.probe, bench.clock) as probe:
            identity = probe.identify()
            assert identity.serial == "PR-000042"
            firmware = identity.firmware
            coefficients = bench.probe.truth.coefficients(58.0, 52.0, serial="PR-000042")
            report = probe.write_calibration(coefficients)
    assert report.slot == 1
    image = tmp_path / "runs" / ".sim-probe" / "PR-000042.eeprom"
    assert image.stat().st_size == 2 * largest_block(firmware)  # two slots, each the largest
