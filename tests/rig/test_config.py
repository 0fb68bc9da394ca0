import dataclasses
import hashlib
from pathlib import Path

import pytest

from rig import config
from rig.errors import ConfigError


def test_builtin_default_is_the_simulated_bench():
    c = config.load(None)
    assert c.source == config.DEFAULT_FILE
    assert c.limits.inclination_deg == 0.1
    assert c.limits.azimuth_deg == 1.5
    assert c.stand.map == "RS-3"


def test_full_file(tmp_path: Path):
    f = tmp_path / "station.toml"
    f.write_text(
        """
name = "EOL-3"
records_dir = "records"
[stand]
transport = "rtu"
serial_port = "/dev/ttyUSB0"
[probe]
interface = "serial"
[probe.serial]
port = "/dev/ttyUSB1"
[limits]
azimuth_deg = 1.0
[earth]
dip_deg = 58.2
"""
    )
    c = config.load(f)
    assert c.name == "EOL-3"
    assert c.records_dir == tmp_path / "records"  # relative to the file
    assert c.stand.transport == "rtu"
    assert c.probe.serial.port == "/dev/ttyUSB1"
    assert c.limits.azimuth_deg == 1.0 and c.limits.inclination_deg == 0.1
    assert c.earth.dip_deg == 58.2 and c.earth.total_field_ut is None


@pytest.mark.parametrize(
    ("text", "key", "problem"),
    [
        ("[stand]\nport = 'x'", "stand.port", "expected an integer"),
        ("[stand]\nport = 70000", "stand.port", "0 … 65535"),
        ("[stand]\ntransport = 'udp'", "stand.transport", "'tcp', 'rtu', 'rtu-over-tcp'"),
        ("[probe.can]\nbitrat = 1", "probe.can.bitrat", "unknown key"),
        ("[limits]\ninclination_deg = true", "limits.inclination_deg", "expected a number"),
        ("limits = 3", "limits", "expected a table"),
        ("[earth]\ndip_deg = 'steep'", "earth.dip_deg", "expected a number"),
        ("[daemon]\nauto_start = 1", "daemon.auto_start", "expected true or false"),
        ("[limits]\ndecision = 'lenient'", "limits.decision", "'simple', 'guarded'"),
        ("[calibration]\nfalse_alarm_probability = 0.5", "calibration.false_alarm_probability",
         "1e-12 … 0.1"),
        ("[calibration]\nrecaptures = -1", "calibration.recaptures", "0 … 10"),
        ("[earth]\ndip_tolerance_deg = -0.1", "earth.dip_tolerance_deg", "0 … 90"),
        ("[sim.stand.faults]\ndisturbance_on_moves = [3, 0]",
         "sim.stand.faults.disturbance_on_moves[1]", "1 … 1000000"),
        # stillness is judged from the halves of a window: fewer than 4 can never pass
        ("[capture]\nsamples_per_pose = 2", "capture.samples_per_pose", "can never pass"),
        ("[capture]\nsamples_per_pose = 3", "capture.samples_per_pose", "at least 4"),
        ("[capture]\nvalidation_samples_per_pose = 3", "capture.validation_samples_per_pose",
         "can never pass"),
        ("[capture]\nmax_drop_fraction = 0.9", "capture.max_drop_fraction", "0 … 0.5"),
        ("[sim]\ntime_scale = -1", "sim.time_scale", "0 … 1000"),
        ("[checks]\nshift_starts = ['06:00', '25:00']", "checks.shift_starts[1]",
         "expected a time HH:MM, got '25:00'"),
        ("[checks]\non_due = 'maybe'", "checks.on_due", "'refuse', 'warn'"),
        ("[checks]\nstandard_serial = 'X'", "checks.standard_serial", "PR-nnnnnn"),
    ],
)
def test_errors_name_file_key_and_expectation(tmp_path: Path, text, key, problem):
    f = tmp_path / "station.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        config.load(f)
    msg = str(info.value)
    assert str(f) in msg and key in msg and problem in msg


def test_invalid_toml_and_missing_file(tmp_path: Path):
    f = tmp_path / "station.toml"
    f.write_text("[stand\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(f)
    with pytest.raises(ConfigError, match="cannot read"):
        config.load(tmp_path / "nope.toml")


def test_effective_config_round_trips_through_toml(tmp_path: Path):
    f = tmp_path / "station.toml"
    f.write_text('name = "EOL-7"\n[limits]\nazimuth_deg = 1.0\n[earth]\ndip_deg = 58.5\n')
    c = config.load(f)
    text = config.to_toml(c)
    assert 'name = "EOL-7"' in text and "azimuth_deg = 1.0" in text
    assert "# total_field_ut =  (not set)" in text
    again = config.loads(text, "again.toml")
    assert dataclasses.replace(again, source=c.source, source_sha256=c.source_sha256) == c
    # which version of the file a run used: the SHA-256 of its text
    assert c.source_sha256 == hashlib.sha256(f.read_bytes()).hexdigest() != again.source_sha256


def test_rig_config_show(tmp_path: Path):
    from typer.testing import CliRunner

    from rig.cli import app

    f = tmp_path / "station.toml"
    f.write_text("[stand]\nport = 'x'\n")
    bad = CliRunner().invoke(app, ["config", "show", "--station", str(f)])
    assert bad.exit_code == 2 and "stand.port: expected an integer" in bad.stderr
    good = CliRunner().invoke(app, ["config", "show"])
    assert good.exit_code == 0 and "[sim.stand.faults]" in good.stdout


def test_the_thermal_calibration_has_its_own_pose_set():
    c = config.loads("")
    assert c.thermal.calibration_poses == "calibration-24" != c.calibration.calibration_poses
    assert '[thermal]\npoints_c' in config.to_toml(c)
    assert 'calibration_poses = "calibration-24"' in config.to_toml(c).split("[thermal]")[1]
    own = config.loads('[thermal]\ncalibration_poses = "my-set.toml"\n', "station.toml")
    assert own.thermal.calibration_poses == "my-set.toml"
    assert own.calibration.calibration_poses == "default"
    with pytest.raises(ConfigError, match=r"thermal\.calibration_poses: expected a string"):
        config.loads("[thermal]\ncalibration_poses = 24\n", "station.toml")


def test_the_simulated_stands_geometry_and_seat_field():
    c = config.loads(
        "[sim.stand]\nseat_field_ut = [0.3, 0, -0.1]\n[sim.stand.geometry]\n"
        "inclination_axis_tilt_deg = [0.05, 0]\ntoolface_axis_tilt_deg = [0, 0.1]\n"
        "[sim.stand.geometry.encoder_scale_ppm]\ninclination = 500\n",
        "station.toml",
    )
    g = c.sim.stand.geometry
    assert g.inclination_axis_tilt_deg == (0.05, 0.0) and g.toolface_axis_tilt_deg == (0.0, 0.1)
    assert g.encoder_scale_ppm.inclination == 500.0 and g.encoder_scale_ppm.azimuth == 0.0
    assert c.sim.stand.seat_field_ut == (0.3, 0.0, -0.1)
    assert config.loads(config.to_toml(c), "again.toml").sim.stand == c.sim.stand
    with pytest.raises(ConfigError, match=r"inclination_axis_tilt_deg.*expected 2 components"):
        config.loads("[sim.stand.geometry]\ninclination_axis_tilt_deg = [0.1]\n", "s.toml")
    with pytest.raises(ConfigError, match=r"seat_field_ut\[1\].*expected a value in"):
        config.loads("[sim.stand]\nseat_field_ut = [0, 1000, 0]\n", "s.toml")


def test_a_station_with_a_checks_table_checks_itself(tmp_path: Path):
    assert not config.StationConfig().checks.enabled  # the built-in bench: as before
    f = tmp_path / "station.toml"
    f.write_text("[checks]\nevery_runs = 5\nstandard_certificate = 'PR-000901.json'\n")
    c = config.load(f).checks
    assert c.enabled and c.every_runs == 5 and c.every_hours == 8.0 and c.on_due == "refuse"
    assert c.standard_certificate == tmp_path / "PR-000901.json"  # relative: to the file
    f.write_text("[checks]\nenabled = false\nevery_runs = 5\n")
    assert not config.load(f).checks.enabled
