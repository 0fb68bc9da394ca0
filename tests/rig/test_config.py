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
