"""The conformance kit: the built-in drivers pass it on their simulators; drivers broken on
purpose (wrong units, a flipped axis, ignoring cancel or a timeout, leaking the port) fail
it with a clause that says what is wrong."""

import contextlib
import dataclasses
import json

import pytest
from typer.testing import CliRunner

from rig import conform, drivers, plugins
from rig.cli import app
from rig.config import StationConfig
from rig.devices import SampleBlock

# .ci/run runs these again under load; a minute or more of a worker: scheduled first
pytestmark = [pytest.mark.device_timing, pytest.mark.long(45)]

runner = CliRunner()


def _serial_config() -> StationConfig:
    base = StationConfig()
    return dataclasses.replace(base, probe=dataclasses.replace(base.probe, interface="serial"))


def _by_id(report: conform.Report) -> dict[str, conform.Clause]:
    return {c.id: c for c in report.clauses}


@pytest.mark.parametrize("config", [StationConfig(), _serial_config()], ids=["can", "serial"])
def test_the_inc3am_driver_conforms_on_its_simulator(config):
    report = conform.conform_probe(drivers.probe("inc3am"), config, sim=True)
    clauses = _by_id(report)
    assert [c.status for c in report.clauses] == ["pass"] * 13, report.to_dict()
    assert list(clauses) == ["P0", "P1", "P2", "P7", "P8", "P9", "P3", "P4", "P5", "P10",
                             "P11", "P12", "P6"]
    assert "across the counter's wrap at 65536" in clauses["P8"].evidence
    assert "temperature-polynomial: written" in clauses["P11"].evidence
    assert "rolled back" in clauses["P5"].evidence or "re-activated" in clauses["P5"].evidence
    assert "ProbeTimeout" in clauses["P3"].evidence
    assert report.ok


def test_the_modbus_driver_conforms_on_its_simulator():
    report = conform.conform_stand(drivers.stand("modbus"), StationConfig(), sim=True)
    assert {c.id: c.status for c in report.clauses} == dict.fromkeys(
        ["S1", "S2", "S3", "S5", "S4"], "pass"
    ), report.to_dict()
    # the cancel comes at an exact clock time (a timer in the driver's own wait), so what
    # the clause sees does not depend on how loaded the host is
    assert _by_id(report)["S2"].evidence.startswith(
        "Aborted 0.00 s (clock) after cancel, the stand at rest 0.30 s after it"
    ), report.to_dict()


# ---------------------------------------------------------------- broken on purpose


class _Wrapped:
    """A driver that delegates everything to the real one but what a test overrides."""

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, name):
        return getattr(self._inner, name)


class _Plugin:
    """The INC-3AM plugin, its opened driver wrapped by ``wrap``."""

    def __init__(self, wrap, base="inc3am", group=plugins.PROBE_GROUP):
        self._real = plugins.find(group, base)
        self._wrap = wrap
        self.name, self.title, self.settings = "broken", "broken on purpose", None

    def __getattr__(self, name):
        return getattr(self._real, name)

    def open(self, *args, **kwargs):
        return self._wrap(self._real.open(*args, **kwargs))


def _transform(block: SampleBlock, acc) -> SampleBlock:
    return dataclasses.replace(block, acc=acc(block.acc))


class _InG(_Wrapped):
    """Reports acceleration in g instead of counts."""

    def capture(self, n):
        block = self._inner.capture(n)
        return _transform(block, lambda a: a / self._inner.identify().acc_counts_per_g)


class _FlippedZ(_Wrapped):
    """Reports the z axis pointing up-hole."""

    def capture(self, n):
        return _transform(self._inner.capture(n), lambda a: a * [1, 1, -1])


def test_wrong_units_fail_p1_naming_the_reading():
    report = conform.conform_probe(_Plugin(_InG), StationConfig(), sim=True, only={"P1"})
    p1 = _by_id(report)["P1"]
    assert p1.status == "fail" and not report.ok
    assert "gravity reads [0.0, 0.0, 0.0001] g" in p1.evidence
    assert "expected about [0.0, 0.0, 1.0] g: wrong units" in p1.evidence


def test_a_flipped_axis_fails_p1():
    report = conform.conform_probe(_Plugin(_FlippedZ), StationConfig(), sim=True, only={"P1"})
    p1 = _by_id(report)["P1"]
    assert p1.status == "fail"
    assert "at AZ 0.000° INC 0.000° TF 0.000° gravity reads" in p1.evidence
    assert "-0.8" in p1.evidence.split("g (counts")[0]  # z reads about −1 g


class _IgnoresTimeout(_Wrapped):
    """Its reads wait a minute whatever timeout they are given."""

    @contextlib.contextmanager
    def stream(self):
        with self._inner.stream() as stream:
            yield _Reader(stream)


class _Reader:
    def __init__(self, stream):
        self._stream = stream

    def read(self, n, timeout_s=None):
        return self._stream.read(n, timeout_s=60.0)


def test_a_read_that_ignores_its_timeout_fails_p3():
    report = conform.conform_probe(
        _Plugin(_IgnoresTimeout), StationConfig(), sim=True, only={"P3"}
    )
    p3 = _by_id(report)["P3"]
    assert p3.status == "fail"
    # it ends in ProbeTimeout after 60 s of clock time, or the kit's watchdog gives up first
    assert p3.evidence.startswith("the read ignores its timeout_s=1.0: ")


class _LeaksPort(_Wrapped):
    """Its close() does nothing."""

    def close(self):
        pass


def test_a_driver_that_leaks_its_port_fails_p6_naming_it():
    report = conform.conform_probe(_Plugin(_LeaksPort), _serial_config(), sim=True, only={"P6"})
    p6 = _by_id(report)["P6"]
    assert p6.status == "fail"
    assert p6.evidence.startswith("after close() the driver still holds: descriptor")
    assert "/dev/pts/" in p6.evidence and "thread 'rx serial /dev/pts/" in p6.evidence


class _IgnoresCancel(_Wrapped):
    def move_to(self, pose, cancel=None):
        return self._inner.move_to(pose)


def test_a_stand_that_ignores_cancel_fails_s2():
    plugin = _Plugin(_IgnoresCancel, "modbus", plugins.STAND_GROUP)
    report = conform.conform_stand(plugin, StationConfig(), sim=True, only={"S2"})
    s2 = _by_id(report)["S2"]
    assert s2.status == "fail"
    assert "ran to its end although cancel was set 0.3 s into it: it ignores cancel" in s2.evidence


def test_an_undocumented_exception_fails_its_clause():
    class Raises(_Wrapped):
        def identify(self, label_serial=None):
            raise KeyError("0x1018")

    report = conform.conform_probe(_Plugin(Raises), StationConfig(), sim=True, only={"P0"})
    assert _by_id(report)["P0"].evidence == "raised KeyError: '0x1018'"


def test_rig_devices_conform_reports_json_and_exit_codes(tmp_path):
    result = runner.invoke(app, ["devices", "conform", "--sim", "--stand-driver", "modbus",
                                 "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    assert doc["ok"] and [r["kind"] for r in doc["reports"]] == ["stand"]
    result = runner.invoke(app, ["devices", "conform", "--sim", "--probe-driver", "nope"])
    assert result.exit_code == 2 and "no probe driver 'nope'" in result.output


def test_on_hardware_the_kit_is_read_only_unless_allowed(tmp_path):
    """Without --sim the kit drives what the config points at (here a simulated bench
    started by the test, as if it were hardware): the stand holds the probe level, and the
    clauses that need the simulator or a write are skipped, saying why."""
    from rig.sim.bench import SimBench

    base = dataclasses.replace(StationConfig(), records_dir=tmp_path)
    with SimBench(base) as bench:
        plugin = drivers.probe("inc3am")
        # P8 on hardware streams a whole counter period (11 min at 100 Hz): not here
        every = {f"P{i}" for i in range(13)} - {"P8"}
        report = conform.conform_probe(plugin, bench.config, clock=bench.clock, only=every)
        status = {c.id: c.status for c in report.clauses}
        assert status == {"P0": "pass", "P1": "pass", "P2": "pass", "P7": "pass", "P9": "pass",
                          "P3": "skip", "P4": "pass", "P5": "skip", "P10": "skip",
                          "P11": "skip", "P12": "pass", "P6": "pass"}, report.to_dict()
        assert report.ok and report.target.startswith("CAN virtual:")
        clauses = _by_id(report)
        assert "read-only on hardware (--allow-write" in clauses["P5"].evidence
        assert "at AZ 0.000° INC 0.000° TF 0.000°" in clauses["P1"].evidence  # the stand's
        assert bench.stand.true_pose().inclination_deg == pytest.approx(0.0, abs=0.05)
        assert bench.probe.stats.boots == 1  # never made to go silent
        written = conform.conform_probe(plugin, bench.config, allow_write=True, only={"P5"},
                                        clock=bench.clock)
        assert _by_id(written)["P5"].status == "pass"
        assert "(no simulator: the rollback not tried)" in _by_id(written)["P5"].evidence
