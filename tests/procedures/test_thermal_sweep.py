"""rig thermal --method sweep end to end on the simulated bench, unpaced on the virtual
clock: a short range, a fast sleeve, a fast probe (τ 40 s) and a short return (over 1 °C
past the peak) keep it lean — about 130 rows; the probe's thermometer lags its sensors by
the simulator's default 30 s."""

import dataclasses

import numpy as np
import pytest

from procedures.tour import VALIDATION
from rig.captures import read_captures
from tests.procedures.test_thermal import _config, _step, _thermal


@pytest.mark.timeout(600)  # far above its work: minutes of chamber time, unpaced
def test_a_sweep_tours_while_the_sleeve_ramps_and_the_fit_undoes_the_thermometer_lag(tmp_path):
    config = _config(tmp_path, method="sweep", points_c=(15.0, 45.0),
                     validation_points_c=(30.0,), calibration_poses="default",
                     sweep_temperature_error_c=2.0, sweep_step_c=20.0, sweep_return_c=1.0,
                     probe_tau_s=40.0)
    fast = dataclasses.replace(config.sim.sleeve, max_heat_c_per_min=20.0,
                               max_cool_c_per_min=10.0)
    probe = dataclasses.replace(config.sim.probe, thermal_tau_s=40.0)
    config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, sleeve=fast,
                                                                 probe=probe))
    result, before, after, running, bench = _thermal(config)
    assert result.status == "pass", result.error
    assert after.thermal is not None and after.crc != before.crc
    assert not running and result.record["sleeve_left"]["off"] is True
    assert [s["name"] for s in result.record["steps"]] == [
        "identify", "firmware", "sweep 15 … 45 °C", "fit", "verify", "write"]
    sweep = result.record["summary"]["thermal"]
    assert sweep["method"] == "sweep" and len(sweep["turns_s"]) == 2
    lo, hi = sweep["probe_range_c"]
    assert 14.0 < lo <= 15.5 and 44.0 <= hi < 46.5  # turned before each end, no soak
    assert sweep["bound_s"] < sweep["chamber_s"] < 3 * sweep["bound_s"]
    assert sweep["trace"]["points"] and {t["role"] for t in sweep["tours"]} == {
        "calibration", VALIDATION}
    assert bench.sleeve.stats.watchdog_trips == 0  # kept alive between the poses
    run_dir = tmp_path / "PR-000123" / result.run_id
    caps = read_captures(run_dir / "captures.csv")
    assert caps.t_start is not None and len(caps) == sweep["rows"] - len(
        read_captures(run_dir / "validation.csv"))
    report = (run_dir / "report.html").read_text()
    assert "Temperatures of the sweep and its tours" in report and "against a bound of" in report
    assert "the calibration poses toured" in report and "swept the probe over 15 … 45 °C" in report
    assert np.ptp(caps.temperature_c) > 28  # every row at its own temperature
    lag = _step(result, "fit")["data"]["thermometer_lag"]
    # estimated from this short sweep: 35.0 ± 1.8 s, quiet or beside two CPU-bound loops
    # (the stand's seed makes every run the same run); the calibrator's own accuracy over
    # a whole sweep is tests/calib/test_thermal_sweep.py's
    assert lag["mode"] == "estimated" and abs(lag["lag_s"] - 30.0) < 3 * lag["se_s"]
    per = _step(result, "verify")["data"]["per_temperature"]
    # toured once as the probe passed 30 °C (heating at 20 °C/min: its mean a little on)
    assert len(per) == 1 and 29.0 < per[0]["temperature_c"] < 45.0 and per[0]["pass"]
