"""End to end on the simulated bench, through the real stacks: Modbus TCP to the simulated
stand, CANopen on python-can's virtual bus or the serial protocol on a pty to the simulated
probe. The bench runs unpaced (the virtual clock advances only while the station waits)."""

import dataclasses
import json
import threading

import numpy as np
import pytest

import procedures
from calib import tour
from calib.frames import wrap_deg
from calib.model import ProbeCoefficients
from rig.captures import read_captures
from rig.config import ProbeFaults, StandFaults, StationConfig
from rig.errors import BadInput
from rig.records import RecordStore
from rig.runner import RunOptions
from rig.stand.map import RS3, kinematics
from rig.station import open_station
from tests.shared_runs import copy_records, own_environment

pytestmark = pytest.mark.long(40)  # wall seconds of a worker: handed out first


def _config(tmp_path, interface="can", keep_samples=False, stand_timeout_s=2.0):
    """``stand_timeout_s``: a Modbus reply's wait, wall time; far above a loaded host's
    pauses, shorter (each lost reply waited out) where a test makes the stand lose them."""
    c = StationConfig()
    return dataclasses.replace(
        c, records_dir=tmp_path, probe=dataclasses.replace(c.probe, interface=interface),
        capture=dataclasses.replace(c.capture, keep_samples=keep_samples),
        stand=dataclasses.replace(c.stand, timeout_s=stand_timeout_s),
        # unpaced (as fast as the host can); the stand's power-up and repeatability drawn
        # from a seed: on the virtual clock every run of a test is then the same run
        sim=dataclasses.replace(
            c.sim, time_scale=0.0, stand=dataclasses.replace(c.sim.stand, seed=11)
        ),
    )


def _pose_distance_deg(a, b) -> float:
    return max(
        abs(wrap_deg(a.azimuth_deg - b.azimuth_deg)),
        abs(a.inclination_deg - b.inclination_deg),
        abs(wrap_deg(a.toolface_deg - b.toolface_deg)),
    )


def _captured(event, k: int) -> bool:
    """The event that says pose k of the tour has been captured (or that pose k + 1 is
    next: the two come together)."""
    return event.kind == "progress" and event.data["step"] == "capture" and event.data["k"] == k


def _rows(run_dir) -> int:
    """Poses captured in the run, both roles."""
    return sum(
        len(read_captures(run_dir / name)) for name in ("captures.csv", "validation.csv")
        if (run_dir / name).exists()
    )


def _stand_moving(bench) -> bool:
    return bool(bench.stand.read_input(0x0000, 1)[0] & 0b10)  # STAND_STATUS bit 1


def _eol(records_dir, interface="can"):
    """An EOL on a fresh probe: (config, result, its events, the probe's active block)."""
    keep_samples = interface == "serial"  # once is enough to see the raw samples kept
    config = _config(records_dir, interface, keep_samples)
    events = []
    with open_station(config, sim=True) as station:
        result = procedures.execute(
            RunOptions("eol"), config, station=station, on_event=events.append
        )
        active = station.probe.read_active_calibration()
    return config, result, events, active


@pytest.fixture(scope="module")
def can_eol(tmp_path_factory):
    """The EOL over CAN that the pass test checks and the reruns start from (they rerun on
    a copy of its records)."""
    directory = tmp_path_factory.mktemp("can-eol")
    with own_environment(directory):
        return _eol(directory / "records")


@pytest.mark.parametrize("interface", ["can", "serial"])
def test_eol_passes_and_the_coefficients_are_in_the_eeprom(tmp_path, interface, request):
    if interface == "can":
        config, result, events, active = request.getfixturevalue("can_eol")
    else:
        config, result, events, active = _eol(tmp_path, interface)
    assert result.status == "pass", result.error
    assert result.exit_code == 0
    summary = result.record["summary"]
    # the accuracy the issue asks of a dry run with default noise and stand repeatability
    assert summary["max_inc_err_deg"] <= 0.03
    assert summary["max_az_err_deg"] <= 0.2
    assert summary["coefficients_written"] is True
    assert active.crc == summary["coefficients_crc"]
    written = ProbeCoefficients.from_json((result.run_dir / "coefficients.json").read_text())
    # the EEPROM holds REAL32: equal to the fitted numbers within float32 rounding
    np.testing.assert_allclose(active.coefficients.accelerometer.matrix,
                               written.accelerometer.matrix, rtol=1e-6)
    np.testing.assert_allclose(active.coefficients.magnetometer.bias,
                               written.magnetometer.bias, rtol=1e-6)
    # the record: steps in order, captures of both pose sets (one tour), a report
    steps = result.record["steps"]
    assert [s["name"] for s in steps] == ["identify", "capture", "fit", "verify", "write"]
    sets = config.calibration
    calibration = procedures.posesets.load_pose_set(sets.calibration_poses, "calibration")
    validation = procedures.posesets.load_pose_set(sets.validation_poses, "validation")
    n_cal, n_val = len(calibration), len(validation)
    assert len(read_captures(result.run_dir / "captures.csv")) == n_cal
    assert len(read_captures(result.run_dir / "validation.csv")) == n_val
    tour_taken = steps[1]["data"]["tour"]
    assert len(tour_taken) == n_cal + n_val
    assert steps[1]["data"]["roles"] == {"calibration": n_cal, "validation": n_val}
    roles = [role for role, _ in tour_taken]
    assert roles != sorted(roles)  # interleaved for a short tour, not set after set
    assert steps[3]["data"]["captures"] == str(result.run_dir / "validation.csv")
    assert "timing_s" not in steps[3]  # verify judged what the tour took: no stand time
    assert "PASS" in (result.run_dir / "report.html").read_text()
    if config.capture.keep_samples:
        lines = (result.run_dir / "samples.csv").read_text().splitlines()
        assert len(lines) == 1 + n_cal * config.capture.samples_per_pose
        lines = (result.run_dir / "validation-samples.csv").read_text().splitlines()
        assert len(lines) == 1 + n_val * config.capture.validation_samples_per_pose
    # where the stand time went: every second of the cycle is in one share
    timing = result.record["timing_s"]
    assert set(timing) >= {"moves", "in_position", "sampling", "host"}
    assert sum(timing.values()) == pytest.approx(summary["cycle_time_s"], abs=0.01)
    # stand time as on hardware, not the wall time: never below the kinematic bound of the
    # poses in the order visited, which no order beats
    rate = config.probe.sample_rate_hz
    dwell = (n_cal * config.capture.samples_per_pose
             + n_val * config.capture.validation_samples_per_pose) / rate
    poses = np.vstack([calibration.as_array(), validation.as_array()])
    best = tour.best_order(poses, kinematics(RS3)).moves_s + dwell
    bound = summary["kinematic_bound_s"]
    assert best <= bound + 1e-6
    tour_s = summary["cycle_time_s"] - timing.get("homing", 0) - timing["as_left"]
    assert bound <= tour_s < 1.1 * bound
    # the as-left check reads the probe where the tour left the stand: no move of its own,
    # each window (a retried one too) a share of its own
    assert summary["stand_moves"] == n_cal + n_val
    windows = 1 + sum(1 for r in steps[4]["data"].get("retries", []) if r.get("as_left"))
    assert 0 < timing["as_left"] < 0.05 * bound * windows
    (left,) = steps[4]["data"]["as_left"]["poses"]
    assert left["pose"] == tour_taken[-1][1]
    assert 0 < summary["modbus_requests_per_move"] < 30
    progress = [e for e in events if e.kind == "progress" and e.data["step"] == "capture"]
    assert progress[-1].data["k"] == progress[-1].data["n"] == n_cal + n_val
    assert {e.data["role"] for e in progress} == {"calibration", "validation"}
    (row,) = RecordStore(config.records_dir).list(serial="PR-000123")
    assert row.status == "pass" and row.coefficients_crc == active.crc


def test_disturbed_magnetometer_fails_verification_and_nothing_is_written(tmp_path):
    config = _config(tmp_path)
    with open_station(config, sim=True) as station:
        before = station.probe.read_active_calibration()

        def steel_trolley_at_the_validation_poses(event):
            # a steel trolley beside the stand (8 µT east) whenever a validation pose is
            # taken, and only then: the fit never sees it
            if event.kind == "progress":
                east = 8.0 if event.data["role"] == "validation" else 0.0
                station.bench.world.disturbance_ut = np.array([0.0, east, 0.0])

        result = procedures.execute(
            RunOptions("eol"), config, station=station,
            on_event=steel_trolley_at_the_validation_poses,
        )
        after = station.probe.read_active_calibration()
    assert (result.status, result.exit_code) == ("fail", 1)
    assert [s["name"] for s in result.record["steps"]] == [
        "identify", "capture", "fit", "verify"]
    verify = result.record["steps"][-1]
    assert verify["status"] == "fail"
    assert any("AZ error" in f for f in verify["data"]["failures"])
    assert result.record["summary"]["coefficients_written"] is False
    assert (after.slot, after.crc) == (before.slot, before.crc)
    assert not (result.run_dir / "report.html").read_text().count("PASS")


def test_abort_mid_capture_stops_the_stand_and_keeps_the_captures(tmp_path):
    config = _config(tmp_path)
    cancel = threading.Event()
    eeprom = tmp_path / ".sim-probe" / "PR-000123.eeprom"

    with open_station(config, sim=True) as station:
        clock = station.bench.clock

        sixth = []

        def abort_during_the_sixth_move(event):
            if _captured(event, 5):
                sixth.append((event.data["role"], event.data["pose"]))
                # early in the move (the default set's moves take 1–4 s): far from its pose
                clock.at(clock.now() + 0.25, cancel.set)

        result = procedures.execute(
            RunOptions("eol"), config, station=station, cancel=cancel,
            on_event=abort_during_the_sixth_move,
        )
        bench = station.bench
        bench.clock.sleep(1.0)  # longer than a stop from full speed takes (0.5 s)
        assert not _stand_moving(bench)
        rest = bench.stand.true_pose()
        bench.clock.sleep(1.0)
        later = bench.stand.true_pose()
    # stopped for good (only the dying ringing moves it), and short of the sixth pose
    assert _pose_distance_deg(later, rest) < 0.01
    role, pid = sixth[-1]  # the pose after the fifth: the one the stand was moving to
    target = dict(procedures.posesets.load_pose_set(config.calibration.calibration_poses,
                                                    role))[pid]
    assert _pose_distance_deg(rest, target) > 0.1
    assert (result.status, result.exit_code) == ("aborted", 4)
    on_disk = json.loads((result.run_dir / "run.json").read_text())
    assert on_disk["status"] == "aborted"
    assert on_disk["steps"][-1]["name"] == "capture"
    assert on_disk["steps"][-1]["status"] == "aborted"
    assert _rows(result.run_dir) == 5
    assert not eeprom.exists()  # never written: the probe keeps what it had


def test_a_stand_that_stops_answering_ends_the_run_as_a_device_error(tmp_path):
    config = _config(tmp_path, stand_timeout_s=0.5)

    with open_station(config, sim=True) as station:
        def stand_goes_silent(event):
            if _captured(event, 3):
                station.bench.stand.faults = StandFaults(no_reply_every=1)

        result = procedures.execute(
            RunOptions("eol"), config, station=station, on_event=stand_goes_silent
        )
    assert (result.status, result.exit_code) == ("error", 3)
    assert "no answer from the stand" in result.error
    assert result.record["error"]["type"] == "NoAnswer"
    assert _rows(result.run_dir) == 3


def test_each_procedure_reruns_from_a_saved_run(tmp_path, can_eol):
    # from the shared EOL (a pass over CAN with this config), on a copy of its records and
    # the probe's EEPROM: the station opened again, as for a rerun on another day
    shared, eol, _, _ = can_eol
    assert eol.status == "pass", eol.error
    records = copy_records(shared.records_dir, tmp_path / "records")
    config = _config(records)
    with open_station(config, sim=True) as station:
        def run(procedure, **kw):
            return procedures.execute(RunOptions(procedure, **kw), config, station=station)

        # refit the saved captures with the seed's method: a new run naming its parent
        refit = run("fit", parent_run=eol.run_id, method="paper")
        assert refit.status == "pass", refit.error
        assert refit.record["parent_run"] == eol.run_id
        paper = json.loads((refit.run_dir / "coefficients.json").read_text())
        assert paper["method"] == "paper"
        assert not (refit.run_dir / "captures.csv").exists()  # used from the parent
        # re-verify the refit offline, on the EOL's saved validation captures
        offline = run("verify", parent_run=refit.run_id, offline=True)
        assert offline.status in ("pass", "fail")
        assert offline.record["steps"][0]["data"]["captures"].endswith(
            f"{eol.run_id}/validation.csv")
        # coefficients that were not verified in their own lineage are never written (the
        # offline verify above is a child of the refit, not one of its ancestors)
        refused = run("write", parent_run=refit.run_id)
        assert (refused.status, refused.exit_code) == ("error", 2)
        assert "not passed verification" in refused.error
        assert station.probe.read_active_calibration().crc == eol.record["summary"][
            "coefficients_crc"]
        # re-verify the EOL's coefficients on the stand, then rewrite them from that run
        verify = run("verify", parent_run=eol.run_id)
        assert verify.status == "pass", verify.error
        assert [s["name"] for s in verify.record["steps"]] == ["identify", "verify"]
        rewrite = run("write", parent_run=verify.run_id)
        assert rewrite.status == "pass", rewrite.error
        assert rewrite.record["steps"][-1]["data"]["verified_in_run"] == verify.run_id
        active = station.probe.read_active_calibration()
        assert active.crc == rewrite.record["summary"]["coefficients_crc"]
        assert active.sequence == 2  # the EOL wrote sequence 1; the rewrite replaced it
        ident = run("identify")
        assert ident.record["steps"][0]["data"]["active_crc"] == f"0x{active.crc:08X}"
    parents = {r.run_id: r.parent_run for r in RecordStore(records).list()}
    assert parents[rewrite.run_id] == verify.run_id and parents[verify.run_id] == eol.run_id


def test_rerun_refuses_another_probe(tmp_path):
    config = _config(tmp_path)
    with open_station(config, sim=True) as station:
        result = procedures.execute(
            RunOptions("identify", expected_serial="PR-999999"), config, station=station
        )
    assert (result.status, result.exit_code) == ("error", 2)
    assert "PR-000123, expected PR-999999" in result.error
    # the probe was read: the refusal is filed under its serial, with the reason in words
    assert result.run_dir.parent == tmp_path / "PR-000123"
    assert result.record["summary"]["reason"] == result.error
    row = RecordStore(tmp_path).list(serial="PR-000123")[0]
    assert (row.run_id, row.reason) == (result.run_id, result.error)


def test_a_rerun_with_nothing_to_work_on_is_refused_before_any_run(tmp_path):
    config = _config(tmp_path)
    with open_station(config, sim=True) as station:
        ident = procedures.execute(RunOptions("identify"), config, station=station)
        for procedure, offline, missing in (
            ("verify", True, "no coefficients.json and no validation.csv: nothing to verify"),
            ("fit", False, "no captures.csv: nothing to fit"),
        ):
            with pytest.raises(BadInput, match=missing):
                procedures.execute(RunOptions(procedure, parent_run=ident.run_id,
                                              offline=offline), config, station=station)
    assert [r.run_id for r in RecordStore(tmp_path).list()] == [ident.run_id]


def _with(config, *, stand_faults=None, probe_faults=None, **capture):
    sim = config.sim
    if stand_faults is not None:
        sim = dataclasses.replace(sim, stand=dataclasses.replace(sim.stand, faults=stand_faults))
    if probe_faults is not None:
        sim = dataclasses.replace(sim, probe=dataclasses.replace(sim.probe, faults=probe_faults))
    return dataclasses.replace(
        config, sim=sim, capture=dataclasses.replace(config.capture, **capture)
    )


def test_a_few_dropped_samples_do_not_stop_the_run(tmp_path):
    # ~1 % of the samples lost (a TPDO1 or TPDO2 of 0.5 % of the frames): four windows in
    # ten miss one; a missing sample does not bias a still pose, so they are kept
    config = _with(_config(tmp_path), probe_faults=ProbeFaults(drop_rate=0.005))
    result = procedures.execute(RunOptions("eol"), config, sim=True)
    assert result.status == "pass", result.record["steps"]
    n = config.capture.samples_per_pose
    samples = read_captures(result.run_dir / "captures.csv").samples
    assert samples.min() < n  # windows with a drop were kept …
    assert samples.min() >= (1 - config.capture.max_drop_fraction) * n  # … within the limit


def test_a_limping_stand_ends_the_run_with_the_reason(tmp_path):
    # every other reply lost: each request gets through on a retry, the run would limp on
    config = _with(_config(tmp_path, stand_timeout_s=0.5),
                   stand_faults=StandFaults(no_reply_every=2))
    result = procedures.execute(RunOptions("eol"), config, sim=True)
    assert (result.status, result.exit_code) == ("error", 3)
    assert result.record["error"]["type"] == "StandLimping"
    assert "of the last" in result.error and "stand.max_error_rate" in result.error


def test_a_run_over_its_stand_time_budget_ends_with_the_reason(tmp_path):
    config = _with(_config(tmp_path), run_budget_s=30.0)
    result = procedures.execute(RunOptions("eol"), config, sim=True)
    assert (result.status, result.exit_code) == ("error", 3)
    assert result.record["error"]["type"] == "RunBudgetExceeded"
    assert "capture.run_budget_s" in result.error
    assert 30.0 < result.record["summary"]["cycle_time_s"] < 40.0  # ended at the next pose
    assert _rows(result.run_dir) > 5


def test_a_warming_probe_is_waited_for_and_the_temperature_span_recorded(tmp_path):
    # 10 °C of self-heating with a 60 s time constant: 10 °C/min at power-up, below the
    # 0.2 °C/min of [capture] max_temperature_rate_c_per_min after about 4 minutes
    config = _with(_config(tmp_path), thermal_wait_max_s=400.0)
    config = dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, probe=dataclasses.replace(config.sim.probe, warmup_c=10.0,
                                              warmup_tau_s=60.0)))
    result = procedures.execute(RunOptions("eol"), config, sim=True)
    capture = next(s for s in result.record["steps"] if s["name"] == "capture")
    waits = capture["data"]["thermal_waits"]
    assert waits and all(abs(w["rate_c_per_min"]) > 0.2 for w in waits), waits
    assert waits[-1]["settled"] and abs(waits[-1]["rate_after_c_per_min"]) <= 0.2, waits
    assert 60.0 < sum(w["waited_s"] for w in waits) <= 400.0
    span = next(m for m in capture["measurements"] if m["name"] == "temperature_span_c")
    assert span["unit"] == "°C" and 0.0 < span["value"] < 10.0


def test_a_vibrating_probe_is_calibrated_with_the_noise_its_samples_show(tmp_path):
    # 0.5 mg of vibration correlated over 50 ms (five samples) beside 0.5 mg of white
    # noise: the window means scatter three times σ/√n; the captures say so and the fit
    # judges by it — and so does verification: at 20 validation samples that noise puts
    # the INC error's U far above a quarter of its limit, so the probe is not judged
    config = _config(tmp_path)
    config = dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, probe=dataclasses.replace(config.sim.probe, vibration_mg=0.5,
                                              vibration_correlation_s=0.05)))
    result = procedures.execute(RunOptions("eol"), config, sim=True)
    fit, verify = (next(s for s in result.record["steps"] if s["name"] == name)
                   for name in ("fit", "verify"))
    assert fit["status"] == "pass", result.record["summary"].get("reason")
    assert verify["data"]["verdict"] == "too uncertain"
    assert "the validation captures' noise" in result.record["summary"]["reason"]
    caps = read_captures(result.run_dir / "captures.csv")
    assert np.median(caps.acc_effective_samples) < 0.3 * config.capture.samples_per_pose
    assert np.median(caps.mag_effective_samples) > 0.8 * config.capture.samples_per_pose
