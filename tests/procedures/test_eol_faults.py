"""End to end on the simulated bench with the faults a line meets (the stand's zero
offsets, a one-move read-back error, the probe turning in its seat, a magnetic
disturbance at a pose), through the real stacks over CAN and serial. Unpaced (the
virtual clock at time scale 0): the stand time is as on hardware, the wall time short."""

import dataclasses

import numpy as np
import pytest

import procedures
from calib import bench
from calib.model import ProbeCoefficients
from procedures.posesets import load_pose_set
from rig.captures import read_captures
from rig.config import SimStandConfig, StandFaults, StationConfig
from rig.runner import RunOptions
from rig.station import open_station

pytestmark = pytest.mark.long(15)  # wall seconds of a worker: handed out first

# the EOL's one tour from home: the default set's file order, calibration and validation
# poses interleaved; the stand counts its moves from power-up (homing is not a move)
TOUR = [pid for pid, _ in load_pose_set("default").poses]


def move_of(pid: str) -> int:
    return TOUR.index(pid) + 1


def _config(tmp_path, interface="can", faults=None, **stand):
    c = StationConfig()
    sim = dataclasses.replace(
        c.sim,
        time_scale=0.0,
        stand=SimStandConfig(faults=faults or StandFaults(), seed=7, **stand),
    )
    return dataclasses.replace(
        c, records_dir=tmp_path, probe=dataclasses.replace(c.probe, interface=interface), sim=sim
    )


def _eol(config):
    with open_station(config, sim=True) as station:
        before = station.probe.read_active_calibration()
        result = procedures.execute(RunOptions("eol"), config, station=station)
        after = station.probe.read_active_calibration()
        truth = station.bench.probe.truth
    return result, truth, before, after


def _step(result, name):
    (step,) = [s for s in result.record["steps"] if s["name"] == name]
    return step


def _measured(step, name):
    (m,) = [m for m in step["measurements"] if m["name"] == name]
    return m


def _accuracy(result, truth) -> tuple[float, float]:
    """Max INC and AZ error of the written coefficients against the probe's truth, on
    unseen orientations, azimuth against magnetic north."""
    c = ProbeCoefficients.from_json((result.run_dir / "coefficients.json").read_text())
    e = bench.truth_errors(c, truth, bench.validation_grid()[::7], 58.0, 52.0)
    return float(np.nanmax(np.abs(e.inc_err_deg))), float(np.nanmax(np.abs(e.az_err_deg)))


@pytest.mark.parametrize("interface", ["can", "serial"])
def test_one_off_faults_are_recaptured_and_the_probe_passes(tmp_path, interface):
    # the stand reads pose C05 back 0.3° off in inclination, once; on CAN also a
    # magnetic disturbance at C03 (steel passing by)
    disturbed = (move_of("C03"),) if interface == "can" else ()
    faults = StandFaults(
        readback_error_on_move=move_of("C05"), readback_error_deg=0.3,
        disturbance_on_moves=disturbed, disturbance_east_ut=1.0,
    )
    result, truth, _, after = _eol(_config(tmp_path, interface, faults))
    assert result.status == "pass", result.record["steps"]
    assert [pid for _, pid in _step(result, "capture")["data"]["tour"]] == TOUR
    fit = _step(result, "fit")
    (first,) = fit["data"]["attempts"]
    named = ["C03", "C05"] if disturbed else ["C05"]
    assert first["refusal"] == "InconsistentPoseError" and first["poses"] == named
    found = {f["pose"]: f for f in first["consistency"]["inconsistent_poses"]}
    assert found["C05"]["cause"] == "read-back"
    assert "inclination read-back were 0.3" in found["C05"]["message"]
    if disturbed:
        assert found["C03"]["sensor"] == "magnetometer" and found["C03"]["cause"] == "magnetic"
    assert fit["data"]["recaptured"] == named
    assert fit["data"]["recaptures"] == ["recaptures-1.csv"]
    assert read_captures(result.run_dir / "recaptures-1.csv").pose_ids == tuple(named)
    assert _measured(fit, "poses_recaptured")["value"] == len(named)
    inc, az = _accuracy(result, truth)
    assert inc < 0.03 and az < 0.15
    assert result.record["summary"]["coefficients_written"] is True
    assert after.crc == result.record["summary"]["coefficients_crc"]


def test_a_probe_that_turns_in_its_seat_fails_the_fit_and_nothing_is_written(tmp_path):
    faults = StandFaults(slip_on_move=move_of("C06"), slip_x_deg=0.15, slip_y_deg=-0.1)
    result, _, before, after = _eol(_config(tmp_path, "serial", faults))
    assert (result.status, result.exit_code) == ("fail", 1)
    assert [s["name"] for s in result.record["steps"]] == ["identify", "capture", "fit"]
    assert [pid for _, pid in _step(result, "capture")["data"]["tour"]] == TOUR
    fit = _step(result, "fit")
    (reason,) = fit["data"]["failures"]
    assert "the probe turned 0.1" in reason and "between poses C05 and C06" in reason
    assert "reseat the probe" in reason
    assert not (result.run_dir / "coefficients.json").exists()
    assert not (result.run_dir / "recaptures-1.csv").exists()  # a turn is not recaptured
    assert result.record["summary"]["coefficients_written"] is False
    assert (after.slot, after.crc) == (before.slot, before.crc)


def test_a_probe_that_misapplies_its_calibration_fails_for_rework_and_keeps_its_own(tmp_path):
    from rig import reasons
    from rig.config import ProbeFaults

    config = _config(tmp_path)
    probe = dataclasses.replace(config.sim.probe, faults=ProbeFaults(calibrated_offset_g=0.05))
    config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, probe=probe))
    result, _, before, after = _eol(config)
    # the unit's fault, not the station's: FAIL, set aside for rework, its calibration back
    assert (result.status, result.exit_code) == ("fail", 1)
    write = _step(result, "write")
    assert write["status"] == "fail" and write["data"]["eeprom"] == "restored"
    (reason,) = write["data"]["failures"]
    assert reason.startswith("the probe does not apply what was written: ")
    assert "differs from the block's" in reason
    assert result.record.get("error") is None and result.error is None
    assert reasons.instruction(result.record) == (
        "set the probe aside for rework: it keeps its previous calibration")
    assert reasons.next_step(result.record) == "remove"
    assert result.record["summary"]["coefficients_written"] is False
    # it had no calibration: the driver gave it the nominal block that stands for none
    assert before.slot == 0 and f"0x{after.crc:08X}" == write["data"]["rollback"]["active_crc"]
    assert "the previous calibration (0x" in write["data"]["eeprom_check"]


def test_the_stand_s_zero_offsets_are_estimated_and_the_probe_passes(tmp_path):
    config = _config(tmp_path, "can", azimuth_zero_deg=0.5, inclination_zero_deg=0.1)
    result, truth, _, _ = _eol(config)
    assert result.status == "pass", result.record["steps"]
    fit = _step(result, "fit")
    az0 = _measured(fit, "stand_azimuth_zero_deg")
    inc0 = _measured(fit, "stand_inclination_zero_deg")
    se_az = _measured(fit, "stand_azimuth_zero_se_deg")["value"]
    se_inc = _measured(fit, "stand_inclination_zero_se_deg")["value"]
    assert az0["value"] == pytest.approx(0.5, abs=max(4 * se_az, 0.01))
    assert inc0["value"] == pytest.approx(0.1, abs=max(4 * se_inc, 0.005))
    assert (az0["low"], az0["high"]) == (-1.0, 1.0) and az0["outcome"] == "pass"
    # verification compares against the read-back corrected by these offsets: no 0.5° here
    verify = _step(result, "verify")
    assert verify["data"]["stand_offsets_applied_deg"]["azimuth_zero"] == az0["value"]
    assert _measured(verify, "max_az_err_deg")["value"] < 0.15
    inc, az = _accuracy(result, truth)
    assert inc < 0.03 and az < 0.15  # against magnetic north, not the stand's zero


def test_a_disturbance_that_stays_fails_the_fit_naming_the_pose(tmp_path):
    # at the pose's place on every visit (the recaptures come after the tour)
    n = len(TOUR)
    faults = StandFaults(
        disturbance_on_moves=(move_of("C03"), n + 1, n + 2), disturbance_east_ut=1.0
    )
    result, _, before, after = _eol(_config(tmp_path, "can", faults))
    assert (result.status, result.exit_code) == ("fail", 1)
    fit = _step(result, "fit")
    assert [a["poses"] for a in fit["data"]["attempts"]] == [["C03"]] * 3
    (reason,) = fit["data"]["failures"]
    assert reason.startswith("pose C03: the magnetometer disagrees")
    assert "still after 2 recaptures: nothing was written" in reason
    assert not (result.run_dir / "coefficients.json").exists()
    assert (after.slot, after.crc) == (before.slot, before.crc)


def test_a_vibrating_warming_probe_is_too_uncertain_to_judge_never_passed(tmp_path):
    """The audit's end to end: vibration 0.6 mg of 0.05 s correlation and a probe still
    warming when its thermal wait runs out. Its U is far above a quarter of the INC limit:
    the verdict is "too uncertain", naming what inflated U; nothing is written, and the
    unsettled thermal wait is a warning in the record and on the report's conditions."""
    from rig.config import CaptureConfig, SimProbeConfig
    from rig.report import render

    config = _config(tmp_path)
    sim = dataclasses.replace(config.sim, probe=SimProbeConfig(
        vibration_mg=0.6, vibration_correlation_s=0.05, warmup_c=6.0, warmup_tau_s=300.0))
    # a short thermal budget: the wait runs out, as the audit's did after 120 s
    config = dataclasses.replace(config, sim=sim,
                                 capture=CaptureConfig(thermal_wait_max_s=10.0))
    result, _, before, after = _eol(config)
    record = result.record
    assert result.status == "fail" and record["summary"]["verification"] == "too uncertain"
    verify = _step(result, "verify")
    assert verify["data"]["verdict"] == "too uncertain"
    assert _measured(verify, "max_u_over_limit")["value"] > 0.25
    reason = record["summary"]["reason"]
    assert reason.startswith("too uncertain to judge: the ") and "U (k = 2)" in reason
    assert "out of limits" not in reason
    assert before == after  # nothing was written
    (warning,) = [w for w in record["warnings"] if "thermal wait" in w]
    assert "still moved" in warning and "unsettled" in warning
    html = render(record)
    assert "TOO UNCERTAIN" in html and "FAIL</div>" not in html
