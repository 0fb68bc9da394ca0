"""rig thermal end to end on the simulated bench (stand, probe over CAN, sleeve over Modbus
TCP), unpaced on the virtual clock: hours of chamber time in seconds of wall time. Every
refusal and fault leaves the sleeve off and the probe's previous calibration active."""

import dataclasses
import importlib

import numpy as np
import pytest

import procedures
from calib.thermal import ThermalCoefficients
from procedures.thermal import plan_points, ramp_s
from procedures.tour import CALIBRATION, VALIDATION
from rig.captures import read_captures
from rig.config import SimSleeveConfig, SleeveFaults, StationConfig, ThermalConfig
from rig.report import is_certificate
from rig.runner import RunOptions
from rig.station import open_station

pytestmark = pytest.mark.long(40)  # wall seconds of a worker: handed out first


def _config(tmp_path, firmware="2.5.0", faults=None, **thermal):
    c = StationConfig()
    probe = dataclasses.replace(c.sim.probe, firmware=firmware, thermal_tau_s=60.0)
    # the stand's power-up and repeatability drawn from a seed: every run the same run
    sim = dataclasses.replace(
        c.sim, time_scale=0.0, probe=probe, stand=dataclasses.replace(c.sim.stand, seed=11),
        sleeve=SimSleeveConfig(faults=faults or SleeveFaults()),
    )
    settings = {"points_c": (10.0, 40.0, 70.0), "validation_points_c": (25.0, 55.0),
                "soak_poll_s": 10.0, "probe_tau_s": 60.0, "method": "plateaus", **thermal}
    return dataclasses.replace(
        c, records_dir=tmp_path, sim=sim, thermal=ThermalConfig(**settings)
    )


def _thermal(config, first_calibration=True):
    with open_station(config, sim=True) as station:
        bench = station.bench
        if first_calibration:  # a probe with a (layout-1) calibration already
            truth = bench.probe.truth.coefficients(58.0, 52.0, serial=bench.probe.serial)
            station.probe.write_calibration(truth)
        before = station.probe.read_active_calibration()
        result = procedures.execute(RunOptions("thermal"), config, station=station)
        # read before the clock jumps: the simulated probe's SDO answers lag a jump of
        # 31 s by seconds of wall time (more on a loaded host)
        after = station.probe.read_active_calibration()
        bench.clock.sleep(31.0)  # a silent sleeve's own watchdog has had its 30 s
        running = bench.sleeve.air_temperature_c(bench.clock.now()) and bench.sleeve.running
    return result, before, after, running, bench


def _step(result, name):
    return next(s for s in result.record["steps"] if s["name"] == name)


def test_plan_sweeps_the_cheaper_way():
    up = plan_points((-10.0, 25.0, 150.0), (80.0,), 25.0, 40.0, 5.0, 2.0)
    assert [p.temperature_c for p in up] == [-10.0, 25.0, 80.0, 150.0]
    assert [p.role for p in up] == [CALIBRATION, CALIBRATION, VALIDATION, CALIBRATION]
    # from a hot sleeve, down first
    down = plan_points((-10.0, 25.0, 150.0), (), 150.0, 140.0, 5.0, 2.0)
    assert [p.temperature_c for p in down] == [150.0, 25.0, -10.0]
    assert ramp_s(25.0, -10.0, 5.0, 2.0) == pytest.approx(35 / 2 * 60)


def test_a_temperature_calibration_writes_a_layout_2_block_and_leaves_the_sleeve_off(tmp_path):
    result, before, after, running, _ = _thermal(_config(tmp_path))
    assert result.status == "pass", result.error
    assert before.thermal is None and after.thermal is not None  # layout 2 active now
    assert after.crc == result.record["summary"]["coefficients_crc"] != before.crc
    assert not running and result.record["sleeve_left"]["off"] is True
    names = [s["name"] for s in result.record["steps"]]
    assert names == ["identify", "firmware", "plateau 10 °C", "validate 25 °C", "plateau 40 °C",
                     "validate 55 °C", "plateau 70 °C", "fit", "verify", "write"]
    run_dir = tmp_path / "PR-000123" / result.run_id
    caps = read_captures(run_dir / "captures.csv")
    # [thermal] calibration_poses: calibration-24 at each plateau, not the EOL's 10
    assert caps.temperature_c is not None and len(caps) == 3 * 24
    # each row at its plateau, within the soak tolerance
    for plateau in (10.0, 40.0, 70.0):
        rows = [t for pid, t in zip(caps.pose_ids, caps.temperature_c, strict=True)
                if pid.endswith(f"@{plateau:g}")]
        assert len(rows) == 24 and np.all(np.abs(np.array(rows) - plateau) <= 0.5)
    coefficients = ThermalCoefficients.from_json((run_dir / "coefficients.json").read_text())
    np.testing.assert_allclose(after.thermal.terms, coefficients.terms, rtol=1e-6)
    verify = _step(result, "verify")
    assert [round(t["temperature_c"]) for t in verify["data"]["per_temperature"]] == [25, 55]
    report = (run_dir / "report.html").read_text()
    assert "Temperature calibration" in report and "at each validation temperature" in report
    assert "the sleeve was left off" in report
    # errors per validation temperature, bias and scale of each sensor against temperature,
    # the temperature over the run
    assert report.count("<svg") >= 6
    for chart in ("Accelerometer bias against", "Magnetometer bias against",
                  "Accelerometer scale against", "Magnetometer scale against"):
        assert f"{chart} temperature" in report
    thermal = result.record["summary"]["thermal"]
    assert len(thermal["temperatures"]) == 5 and thermal["soak_bound_s"] > 0
    assert 0.5 < thermal["soak_over_bound"] < 2.0

    # a temperature calibration has a certificate: its number, results and U at each
    # validation temperature with the decision rule, the range it is valid for, and the
    # sleeve and the probe's thermometer among the references
    assert is_certificate(result.record)
    page = (run_dir / "report.html").read_text()
    assert f"No. sim-bench-{result.run_id}" in page
    assert "Results at each validation temperature" in page and "simple acceptance" in page
    for row in verify["data"]["per_temperature"]:
        assert row["max_u"]["inc"] > 0 and row["max_u"]["az"] > 0
        assert f"{row['max_u']['inc']:.4g}°" in page  # U (k = 2) of INC at that temperature
    assert (f"probe temperatures {coefficients.min_c:.1f} … {coefficients.max_c:.1f} °C"
            in page)
    assert "thermal sleeve" in page and "probe's thermometer" in page
    assert "calibration-24 (24 poses)" in page  # the pose sets, not "—"
    assert "Statement of conformity:</b> probe PR-000123 conforms to" in page


def test_an_unknown_thermal_pose_set_is_refused_before_the_sleeve_runs(tmp_path):
    config = _config(tmp_path, calibration_poses="no-such-set")
    result, before, after, running, bench = _thermal(config)
    assert result.status == "error" and "no-such-set" in result.error
    assert after == before and not running and bench.sleeve.stats.commands == 0


def test_old_firmware_is_refused_before_the_sleeve_runs(tmp_path):
    result, before, after, running, bench = _thermal(_config(tmp_path, firmware="2.4.1"))
    assert result.status == "error" and "layout-2" in result.error and "2.4.1" in result.error
    assert _step(result, "firmware")["status"] == "error"
    assert after == before and not running and bench.sleeve.stats.commands == 0


def test_a_sleeve_alarm_stops_the_run_and_leaves_it_off(tmp_path):
    faults = SleeveFaults(alarm_code=2, alarm_after_s=600.0)
    result, before, after, running, _ = _thermal(_config(tmp_path, faults=faults))
    assert result.status == "error" and "alarm 2 (heater fault)" in result.error
    assert after == before and not running
    assert result.record["sleeve_left"]["alarm"] == 2


def test_a_silent_sleeve_stops_the_run_and_its_watchdog_holds_it_off(tmp_path):
    faults = SleeveFaults(silent_after_s=600.0)
    result, before, after, running, bench = _thermal(_config(tmp_path, faults=faults))
    assert result.status == "error" and "does not answer" in result.error
    assert after == before and not running and bench.sleeve.stats.watchdog_trips == 1
    assert result.record["sleeve_left"]["off"] is None  # it could not be told: its watchdog


def test_a_probe_that_never_soaks_stops_the_run(tmp_path):
    faults = SleeveFaults(power_fraction=0.02)  # a sleeve that barely heats or cools
    config = _config(tmp_path, faults=faults, soak_max_min=20.0)
    result, before, after, running, _ = _thermal(config)
    assert result.status == "error" and "thermal.soak_max_min" in result.error
    step = _step(result, "plateau 10 °C")
    assert step["status"] == "error" and step["data"]["soak_trace"]
    assert after == before and not running


def test_a_too_uncertain_verification_fails_the_run_with_its_reason_and_writes_nothing(
        tmp_path, monkeypatch):
    # a validation window noisier than its plateau's others is captured again there at once
    # (here the first of each validation tour, once) and verification judges the new one;
    # a U above max_u_fraction (here 1 %) of its limit leaves the probe unjudged: the run
    # fails naming it, nothing is written — never a pass that leaves the probe as it was
    thermal = importlib.import_module("procedures.thermal")
    taken, judged = [], []

    def first_pose_once(caps):
        temperature = caps.pose_ids[0].split("@")[1]
        if any(p.endswith(f"@{temperature}") for p in taken):
            return set()
        taken.append(caps.pose_ids[0])
        return {caps.pose_ids[0]}

    def check_thermal(coefficients, poses, acc, *args, **kw):
        judged.append((args[3], acc))  # (mag, temperature_c, limits, pose_ids, …)
        return real_check(coefficients, poses, acc, *args, **kw)

    real_check = thermal.check_thermal
    monkeypatch.setattr(thermal, "noisier_than_the_tour", first_pose_once)
    monkeypatch.setattr(thermal, "check_thermal", check_thermal)
    # the EOL's 10 calibration poses at each plateau, not calibration-24: the verdict needs
    # only a fit that passes and a U above 1 % of its limit (any window's is: "too
    # uncertain" is judged before the errors), not the accuracy 24 poses give at the
    # range's ends (the pass test's); 50 fewer poses to tour
    config = _config(tmp_path, calibration_poses="default")
    config = dataclasses.replace(
        config, limits=dataclasses.replace(config.limits, max_u_fraction=0.01))
    result, before, after, running, _ = _thermal(config)
    verify = _step(result, "verify")
    assert result.status == "fail" and verify["status"] == "fail", result.error
    assert verify["data"]["verdict"] == "too uncertain"
    assert result.record["summary"]["reason"].startswith("too uncertain to judge")
    assert result.record["summary"]["coefficients_written"] is False
    assert "write" not in [s["name"] for s in result.record["steps"]]
    assert after.crc == before.crc and not running
    run_dir = tmp_path / "PR-000123" / result.run_id
    again = read_captures(run_dir / thermal.VALIDATION_RECAPTURES)
    assert list(again.pose_ids) == taken and [p.split("@")[1] for p in taken] == ["25", "55"]
    for pid in taken:
        temperature = pid.split("@")[1]
        assert _step(result, f"validate {temperature} °C")["data"]["recaptured"] == [[pid]]
    (ids, acc), = judged  # the window taken again is the one judged, not the first
    first = read_captures(run_dir / "validation.csv")
    for pid in taken:
        k, j = list(ids).index(pid), list(again.pose_ids).index(pid)
        np.testing.assert_array_equal(acc[k], again.acc[j])
        assert not np.array_equal(acc[k], first.acc[list(first.pose_ids).index(pid)])
