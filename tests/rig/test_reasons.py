"""The one reason sentence per run that did not pass, and the instruction for the unit."""

from rig.reasons import instruction, limit_text, number, reason


def _verify_fail(poses, measurements=(), failures=()):
    return {
        "status": "fail", "error": None, "summary": {"coefficients_written": False},
        "steps": [
            {"name": "capture", "status": "pass", "measurements": [], "data": {}},
            {"name": "verify", "status": "fail", "measurements": list(measurements),
             "data": {"limits": {"inclination_deg": 0.1, "azimuth_deg": 0.15,
                                 "toolface_deg": 0.5, "gravity_g": 0.005,
                                 "field_fraction": 0.01, "dip_deg": 0.5},
                      "poses": poses, "failures": list(failures)}},
        ],
    }


def test_limits_failure_names_quantity_value_pose_and_limit():
    poses = [
        {"pose": "V01", "inc_err_deg": 0.01, "az_err_deg": 0.02, "tf_err_deg": None},
        {"pose": "V07", "inc_err_deg": 0.02, "az_err_deg": -0.21, "tf_err_deg": 0.1},
    ]
    record = _verify_fail(poses)
    assert reason(record) == "azimuth error -0.21° at pose V07 exceeds ±0.15°"
    assert "max_" not in reason(record) and "True" not in reason(record)
    assert instruction(record) == (
        "set the probe aside for rework: it keeps its previous calibration")


def test_the_worst_violation_relative_to_its_limit_comes_first_and_the_rest_are_counted():
    poses = [
        {"pose": "V02", "az_err_deg": 0.2},                       # 1.33 × its limit
        {"pose": "V03", "field_err_fraction": 0.03},              # 3 × its limit
        {"pose": "V04", "inc_err_deg": -0.12},                    # 1.2 × its limit
    ]
    assert reason(_verify_fail(poses)) == (
        "|B| error +3 % at pose V03 exceeds ±1 % (and 2 more out of limits)"
    )


def test_a_failed_measurement_without_poses_is_said_in_words():
    check = {"name": "check_gravity_g", "value": 0.97, "unit": "g", "low": 0.99, "high": 1.01,
             "outcome": "fail"}
    record = {"status": "fail", "error": None, "summary": {"coefficients_written": True},
              "steps": [{"name": "write", "status": "fail", "measurements": [check],
                         "data": {}}]}
    assert reason(record) == (
        "|G| read after the write 0.97 g is outside 0.99 … 1.01 g")
    assert "line engineer" in instruction(record)
    check["value"] = None
    assert reason(record) == "|G| read after the write was not measured"


def test_step_failures_without_measurements_are_their_own_sentence():
    record = {"status": "fail", "error": None, "steps": [
        {"name": "fit", "status": "fail", "measurements": [],
         "data": {"failures": ["the captures cannot be calibrated: pose C03 disagrees"]}}]}
    assert reason(record) == "the captures cannot be calibrated: pose C03 disagrees"


def test_errors_and_aborts_are_their_message_and_a_bug_says_so():
    assert reason({"status": "error", "error": {"type": "NoAnswer", "message": "stand silent",
                                                "exit_code": 3}}) == "stand silent"
    assert reason({"status": "aborted", "error": {"type": "Aborted",
                                                  "message": "run aborted by request"}}) \
        == "run aborted by request"
    bug = {"status": "error", "traceback": "…", "error": {"type": "KeyError", "message": "'x'"},
           "steps": [{"name": "fit", "status": "error"}]}
    assert reason(bug) == "internal error in step fit (KeyError: 'x'): tell the line engineer"
    assert reason({"status": "pass", "steps": []}) is None
    assert instruction({"status": "pass", "summary": {"coefficients_written": True}}) \
        == "calibrated: remove the probe"
    assert "correct what the message says" in instruction(
        {"status": "error", "error": {"exit_code": 2}})


def test_numbers_and_limits_read_as_people_write_them():
    assert number(0.0072345, "deg") == "0.00723°"
    assert number(0.0123, "fraction") == "1.23 %"
    assert number(None, "deg") == "—"
    assert limit_text(-0.1, 0.1, "deg") == "±0.1°"
    assert limit_text(None, 0.005, "g") == "≤ 0.005 g"
    assert limit_text(None, 0.01, "fraction") == "≤ 1 %"


def _device_error(**error):
    return {"status": "error", "error": {"exit_code": 3, **error}}


def test_a_device_errors_instruction_follows_its_cause():
    estop = _device_error(type="StandAlarm", device="stand", message="…", alarms=[
        {"axis": "azimuth", "code": 4, "meaning": "emergency stop"}])
    assert instruction(estop).startswith("release the emergency stop")
    # a record from before error.alarms: the meaning is read from the message
    old = _device_error(type="StandAlarm", message="move to AZ 330.000°: stand alarm — "
                        "azimuth: alarm 4 (emergency stop)")
    assert instruction(old).startswith("release the emergency stop")
    travel = _device_error(type="StandAlarm", alarms=[
        {"axis": "inclination", "code": 1, "meaning": "over-travel"}])
    assert "the inclination axis ran onto a limit switch" in instruction(travel)
    drive = _device_error(type="StandAlarm", alarms=[
        {"axis": "toolface", "code": 3, "meaning": "drive fault"}])
    assert instruction(drive).startswith("call maintenance: the toolface axis is in alarm")
    wire = _device_error(type="NoAnswer", device="stand", message="no answer from the stand")
    assert "the stand is powered and its cable" in instruction(wire)
    probe = _device_error(type="ProbeTimeout", message="no heartbeat")
    assert "the probe's cable" in instruction(probe)
    for record in (estop, travel, drive, wire, probe):
        assert "check the stand and the probe connections" not in instruction(record)


def test_an_emergency_stop_on_the_simulated_stand_is_recorded_with_its_alarm(tmp_path):
    import dataclasses

    import procedures
    from rig.config import StandFaults, StationConfig
    from rig.runner import RunOptions

    config = StationConfig(records_dir=tmp_path / "runs")
    sim = dataclasses.replace(config.sim, time_scale=0.0, stand=dataclasses.replace(
        config.sim.stand, faults=StandFaults(estop_on_move=2)))
    result = procedures.execute(RunOptions("eol"), dataclasses.replace(config, sim=sim),
                                sim=True)
    assert result.status == "error"
    error = result.record["error"]
    assert error["device"] == "stand"
    assert any(a["meaning"] == "emergency stop" for a in error["alarms"])
    assert instruction(result.record).startswith("release the emergency stop")


def test_a_gauge_study_says_which_aiag_category_the_station_is_in():
    def study(category):
        return {"procedure": "gauge", "status": "pass",
                "summary": {"msa": {"category": category}}}

    assert "conditionally acceptable" in instruction(study("conditionally acceptable"))
    assert instruction(study("acceptable")) == (
        "the station's verification is repeatable enough: remove the master probe")
