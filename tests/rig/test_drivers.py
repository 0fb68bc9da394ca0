"""Drivers as plugins: entry-point discovery, the driver's own config table, the errors of
a driver that is missing or does not load."""

import dataclasses
import importlib.metadata as md
import json
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rig import config, drivers, plugins
from rig.cli import app
from rig.errors import ConfigError

runner = CliRunner()


def test_the_built_in_drivers_are_registered_by_entry_point():
    probes = {ep.name: ep for ep in md.entry_points(group=plugins.PROBE_GROUP)}
    stands = {ep.name: ep for ep in md.entry_points(group=plugins.STAND_GROUP)}
    assert probes["inc3am"].value == "rig.probe.plugin:DRIVER"
    assert stands["modbus"].value == "rig.stand.plugin:DRIVER"
    assert probes["inc3am"].dist.name == "bench-rig"
    entry = plugins.installed(plugins.PROBE_GROUP)["inc3am"]
    assert entry.note == ""  # found through its entry point, not the fallback
    assert drivers.probe("inc3am").name == "inc3am"


@dataclass(frozen=True)
class FakeSettings:
    port: str = ""
    baudrate: int = field(default=9600, metadata={"min": 1200, "max": 115200})


class FakePlugin:
    name = "fake"
    title = "a fake probe"
    settings = FakeSettings

    def endpoint(self, cfg):
        return f"fake {cfg.settings.port}"

    def detect_timeout_s(self, cfg):
        return 0.1

    def open(self, cfg, clock, *, require_present=True):
        raise NotImplementedError


def _install(monkeypatch, group, name, load, package="rig-probe-fake"):
    real = plugins.installed

    def installed(g):
        found = real(g)
        if g == group:
            found[name] = plugins.Installed(g, name, "fake:DRIVER", package, "9.9", load)
        return found

    monkeypatch.setattr(plugins, "installed", installed)
    plugins._LOADED.clear()


def test_a_drivers_own_table_is_validated_by_its_schema_and_shown(monkeypatch):
    _install(monkeypatch, plugins.PROBE_GROUP, "fake", lambda: FakePlugin())
    c = config.loads('[probe]\ndriver = "fake"\n[probe.fake]\nport = "/dev/ttyS9"\n')
    assert c.probe.driver == "fake"
    assert c.probe.settings == FakeSettings(port="/dev/ttyS9")
    shown = config.to_toml(c)
    assert '[probe.fake]\nport = "/dev/ttyS9"\nbaudrate = 9600' in shown
    assert config.loads(shown).probe == c.probe  # what `rig config show` prints loads back
    # defaults when the table is left out
    assert config.loads('[probe]\ndriver = "fake"\n').probe.settings == FakeSettings()
    with pytest.raises(ConfigError, match=r"probe\.fake\.baud: unknown key"):
        config.loads('[probe]\ndriver = "fake"\n[probe.fake]\nbaud = 1\n')
    with pytest.raises(ConfigError, match=r"probe\.fake\.baudrate: expected a value in 1200"):
        config.loads('[probe]\ndriver = "fake"\n[probe.fake]\nbaudrate = 1\n')
    # the INC-3AM has no table of its own; another driver's table is an unknown key
    with pytest.raises(ConfigError, match=r"probe\.inc3am: driver 'inc3am' has no settings"):
        config.loads('[probe]\ndriver = "inc3am"\n[probe.inc3am]\nport = "x"\n')
    with pytest.raises(ConfigError, match=r"probe\.fake: unknown key"):
        config.loads('[probe.fake]\nport = "x"\n')


def test_a_missing_driver_names_the_package_to_install(tmp_path: Path):
    f = tmp_path / "station.toml"
    f.write_text('[probe]\ndriver = "nmea9"\n')
    with pytest.raises(ConfigError) as err:
        config.load(f)
    message = str(err.value)
    assert message.startswith(f"{f}: probe.driver: no probe driver 'nmea9' is installed")
    installed = message.split("(installed: ", 1)[1].split(")")[0].split(", ")
    assert "inc3am" in installed and "pip install rig-probe-nmea9" in message
    result = runner.invoke(app, ["config", "show", "--station", str(f)])
    assert result.exit_code == 2 and "rig-probe-nmea9" in result.output
    with pytest.raises(ConfigError, match=r"no stand driver 'xy' .*rig-stand-xy"):
        config.loads('[stand]\ndriver = "xy"\n')
    with pytest.raises(ConfigError, match="expected a driver name"):
        config.loads('[probe]\ndriver = "../evil"\n')


def test_a_driver_that_fails_to_load_names_its_package(monkeypatch):
    def broken():
        raise ImportError("No module named 'serial_ascii_helpers'")

    _install(monkeypatch, plugins.PROBE_GROUP, "fake", broken)
    with pytest.raises(ConfigError) as err:
        config.loads('[probe]\ndriver = "fake"\n')
    assert "failed to load: ImportError: No module named 'serial_ascii_helpers'" in str(err.value)
    assert "reinstall rig-probe-fake" in str(err.value)
    result = runner.invoke(app, ["devices", "drivers", "--json"])
    assert result.exit_code == 2
    rows = {r["name"]: r for r in json.loads(result.output)["drivers"]}
    assert not rows["fake"]["ok"] and "rig-probe-fake" in rows["fake"]["error"]
    assert rows["inc3am"]["ok"]


def test_an_object_that_is_not_a_driver_is_refused(monkeypatch):
    _install(monkeypatch, plugins.PROBE_GROUP, "fake", lambda: object())
    with pytest.raises(plugins.DriverMissing, match="is not a rig probe driver: it lacks name"):
        drivers.probe("fake")


def test_rig_devices_drivers_lists_them_with_versions():
    from rig import __version__

    result = runner.invoke(app, ["devices", "drivers", "--json"])
    assert result.exit_code == 0, result.output
    rows = {(r["kind"], r["name"]): r for r in json.loads(result.output)["drivers"]}
    inc = rows[("probe", "inc3am")]
    assert (inc["package"], inc["version"], inc["simulator"]) == ("bench-rig", __version__, True)
    assert rows[("stand", "modbus")]["entry_point"] == "rig.stand.plugin:DRIVER"


def test_the_station_opens_the_probe_through_its_entry_point(monkeypatch, tmp_path: Path):
    from rig.station import open_station

    opened = []
    real = drivers.probe("inc3am")

    class Spy:
        name, title, settings = real.name, real.title, None

        def endpoint(self, cfg):
            return real.endpoint(cfg)

        def detect_timeout_s(self, cfg):
            return real.detect_timeout_s(cfg)

        def open(self, cfg, clock, *, require_present=True):
            opened.append(cfg.interface)
            return real.open(cfg, clock, require_present=require_present)

        def simulate(self, world, cfg, **options):
            return real.simulate(world, cfg, **options)

    _install(monkeypatch, plugins.PROBE_GROUP, "inc3am", lambda: Spy(), "bench-rig")
    cfg = dataclasses.replace(config.StationConfig(), records_dir=tmp_path)
    with open_station(cfg, sim=True, stand=False) as station:
        assert station.probe.identify().serial == "PR-000123"
    assert opened == ["can"]


def test_neither_procedures_nor_calib_name_a_probe_family():
    root = Path(__file__).parents[2]
    named = [
        f"{path.relative_to(root)}:{n}"
        for folder in ("procedures", "calib")
        for path in sorted((root / folder).rglob("*"))
        if path.is_file() and path.suffix in (".py", ".toml")
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if "inc-3am" in line.lower() or "inc3am" in line.lower() or "rig.probe." in line
    ]
    assert named == []


def test_a_stand_drivers_own_table(monkeypatch):
    @dataclass(frozen=True)
    class GantrySettings:
        host: str = "10.0.0.9"

    class Gantry:
        name, title, settings = "gantry", "a gantry stand", GantrySettings

        def endpoint(self, cfg):
            return f"gantry {cfg.settings.host}"

        def open(self, cfg, clock):
            raise NotImplementedError

    _install(monkeypatch, plugins.STAND_GROUP, "gantry", lambda: Gantry(), "rig-stand-gantry")
    c = config.loads('[stand]\ndriver = "gantry"\n[stand.gantry]\nhost = "10.0.0.7"\n')
    assert c.stand.settings == GantrySettings("10.0.0.7")
    from rig.station import stand_endpoint

    assert stand_endpoint(c) == "gantry 10.0.0.7"
    assert "[stand.gantry]\nhost = \"10.0.0.7\"" in config.to_toml(c)
    with pytest.raises(ConfigError, match=r"stand\.gantry\.port: unknown key"):
        config.loads('[stand]\ndriver = "gantry"\n[stand.gantry]\nport = 1\n')
