"""Station qualification on the simulated bench, through the real stacks: a seat tilted
0.2° recovered by roll reversal with the master probe, an EOL after it accurate against
the probe's housing, a station whose qualification is stale refused."""

import dataclasses
import json
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

import procedures
from calib import gauge as gauge_msa
from calib.model import ProbeCoefficients
from calib.synthetic import draw_probe_truth
from procedures.qualify import master, simulated_master, station_correction
from rig import runner
from rig.bench.qualify import housing_accuracy
from rig.clock import WallClock
from rig.config import StationConfig
from rig.errors import BadInput
from rig.prompts import Prompts
from rig.records import RecordStore
from rig.records import qualification as station
from rig.runner import RunOptions
from rig.sim.operator import SimOperator
from rig.sim.probe import SIM_MASTER_SERIAL, certificate
from rig.sim.world import EarthField
from rig.station import open_station

pytestmark = pytest.mark.long(30)  # wall seconds of a worker: handed out first

TILT_DEG = (0.16, -0.12)  # 0.2° across the tool axis


def _config(records, **qualification):
    c = StationConfig()
    cert = records / "master.certificate.json"
    if not cert.exists():
        records.mkdir(parents=True, exist_ok=True)
        cert.write_text(certificate(SIM_MASTER_SERIAL, EarthField()).to_json())
    return dataclasses.replace(
        c, name="EOL-Q", records_dir=records,
        qualification=dataclasses.replace(
            c.qualification, **({"master_serial": SIM_MASTER_SERIAL, "certificate": cert,
                                 "samples_per_pose": 100, "revisits": 4} | qualification),
        ),
        stand=dataclasses.replace(c.stand, timeout_s=2.0),  # far above a loaded host's pauses
        sim=dataclasses.replace(
            c.sim, time_scale=0.0,
            stand=dataclasses.replace(
                c.sim.stand, mount_tilt_y_deg=TILT_DEG[0], mount_tilt_z_deg=TILT_DEG[1], seed=5
            ),
        ),
    )


def _execute(options, config, **kwargs):
    prompts = Prompts()
    operator = SimOperator(prompts)
    result = procedures.execute(options, config, prompts=prompts, **kwargs)
    return result, operator


@pytest.fixture(scope="module")
def qualified(tmp_path_factory):
    """A station qualified with its master probe in a seat tilted 0.2°, then an EOL."""
    # the default samples and revisits: the stand's repeatability is measured within limits
    defaults = StationConfig().qualification
    config = _config(tmp_path_factory.mktemp("station") / "runs",
                     samples_per_pose=defaults.samples_per_pose, revisits=defaults.revisits)
    qualification, operator = _execute(RunOptions("qualify"), config, sim=True)
    eol, _ = _execute(RunOptions("eol"), config, sim=True)
    return config, qualification, operator, eol


def test_the_qualification_recovers_the_seats_tilt_within_its_standard_error(qualified):
    config, result, operator, _ = qualified
    assert result.status == "pass", result.record["summary"].get("reason")
    assert [s["name"] for s in result.record["steps"]] == list(
        procedures.get("qualify").steps)
    assert [p.key for p in operator.asked] == ["turn-probe-180"]
    doc = json.loads((result.run_dir / "qualification.json").read_text())
    tilt, se = np.array(doc["seat"]["tilt_deg"]), np.array(doc["seat"]["tilt_se_deg"])
    assert np.all(se < 0.005)
    # within its standard error: 4σ, as the simulated stand's ringing, still in its
    # read-back when it reports in position, biases the estimate by up to about 1σ
    assert np.all(np.abs(tilt - TILT_DEG) <= 4 * se), (tilt, se)
    assert doc["seat"]["turn_deg"] == pytest.approx(180.0, abs=0.1)
    # the stand has no zero offsets, repeats to 3 mdeg; the master is as certified
    stand = doc["stand"]
    assert abs(stand["azimuth_zero_deg"]) <= 4 * stand["azimuth_zero_se_deg"]
    assert abs(stand["inclination_zero_deg"]) <= 4 * stand["inclination_zero_se_deg"]
    assert stand["revisit_pairs"] == {"azimuth": 12, "inclination": 12, "toolface": 12}
    assert all(v <= config.qualification.max_repeatability_mdeg
               for v in stand["repeatability_mdeg"].values())
    # the simulator's 3 mdeg per move, told from the probe's noise by the whole fit: each
    # axis with its interval; inclination and toolface, seen by both sensors, to ±0.5 mdeg
    for axis, value in stand["repeatability_mdeg"].items():
        lo, hi = stand["repeatability_interval_mdeg"][axis]
        assert lo <= value <= hi <= stand["repeatability_upper_mdeg"][axis]
        assert stand["repeatability_se_mdeg"][axis] > 0
    for axis in ("inclination", "toolface"):
        assert 1.5 <= stand["repeatability_mdeg"][axis] <= 4.5
    assert stand["repeatability_upper_mdeg"]["azimuth"] >= 3.0
    assert doc["drift"]["max_inc_err_deg"] <= config.qualification.drift_inclination_deg
    # filed as the station's, never to be rewritten; the station is qualified now
    filed = config.records_dir / "qualification" / f"{result.run_id}.json"
    assert json.loads(filed.read_text()) == doc
    report = (result.run_dir / "report.html").read_text()
    assert "The station&#x27;s qualification" in report and "seat tilt about y" in report


def test_after_it_an_eol_in_that_seat_is_accurate_against_the_housing(qualified):
    _, qualification, _, eol = qualified
    assert eol.status == "pass", eol.record["summary"].get("reason")
    used = eol.record["qualification"]
    assert used["state"] == "valid" and used["applied"]["run_id"] == qualification.run_id
    coefficients = ProbeCoefficients.from_json((eol.run_dir / "coefficients.json").read_text())
    assert coefficients.fit["seat"]["qualification"] == qualification.run_id
    serial = eol.record["probe"]["serial"]
    truth = draw_probe_truth(np.random.default_rng(int(serial[3:])))
    accuracy = housing_accuracy(coefficients, truth)
    assert accuracy["max_inc_err_deg"] <= 0.03, accuracy
    assert accuracy["max_az_err_deg"] <= 0.15, accuracy
    # and a refit of its captures applies the same correction
    refit, _ = _execute(RunOptions("fit", parent_run=eol.run_id), qualified[0])
    again = ProbeCoefficients.from_json((refit.run_dir / "coefficients.json").read_text())
    assert again.fit["seat"]["qualification"] == qualification.run_id
    np.testing.assert_allclose(again.accelerometer.matrix, coefficients.accelerometer.matrix)


def _filed(config, hours_ago, verdict="pass"):
    at = datetime.now(UTC) - timedelta(hours=hours_ago)
    run_id = f"{at:%Y%m%d-%H%M%S}-0abcde"
    station.save(config.records_dir, {
        "format": station.FORMAT, "run_id": run_id, "station": config.name,
        "qualified_at": at.isoformat(), "verdict": verdict, "reason": None,
        "master": {"serial": SIM_MASTER_SERIAL},
        "seat": {"tilt_deg": list(TILT_DEG), "tilt_se_deg": [0.001, 0.001]},
    })
    return run_id


def test_a_stale_qualification_refuses_an_eol_before_anything_is_touched(tmp_path):
    config = _config(tmp_path / "runs")
    _filed(config, hours_ago=config.qualification.max_age_h + 2)
    result, _ = _execute(RunOptions("eol"), config, sim=True)
    assert result.status == "error" and result.exit_code == 2
    reason = result.record["summary"]["reason"]
    assert "h old" in reason and "rig qualify" in reason and "nothing was done" in reason
    assert result.record["steps"] == [] and result.record["qualification"]["state"] == "stale"
    assert not (result.run_dir / "captures.csv").exists()
    assert RecordStore(config.records_dir).list()[0].reason == reason


def _station_check(config):
    """Only what an EOL does first: consult the station's qualification."""
    return runner.run(station_correction, RunOptions("eol"), config,
                      WallClock(), RecordStore(config.records_dir))


def test_with_on_stale_warn_it_runs_on_the_last_correction_with_a_warning(tmp_path):
    config = _config(tmp_path / "runs", on_stale="warn")
    run_id = _filed(config, hours_ago=30)
    result = _station_check(config)
    assert result.status == "pass"
    assert result.record["qualification"]["applied"]["run_id"] == run_id
    assert any("h old" in w for w in result.record["warnings"])


def test_a_failed_qualification_refuses_and_a_station_without_one_runs_as_before(tmp_path):
    config = _config(tmp_path / "runs")
    _filed(config, hours_ago=30)
    _filed(config, hours_ago=1, verdict="fail")
    result = _station_check(config)
    assert result.status == "error" and "failed its last qualification" in result.error
    # no [qualification] master: nothing required, nothing applied, nothing said
    free = dataclasses.replace(config, records_dir=tmp_path / "other", qualification=(
        dataclasses.replace(config.qualification, master_serial=None)))
    result = _station_check(free)
    assert result.status == "pass" and not result.record.get("warnings")
    assert result.record["qualification"]["state"] == "none"


def test_only_the_master_probe_qualifies_the_station(tmp_path):
    config = _config(tmp_path / "runs")
    with open_station(config, sim=True) as st:  # the fixture holds the EOL's probe
        result, _ = _execute(RunOptions("qualify"), config, station=st)
    assert result.status == "error" and result.exit_code == 2
    assert f"expected {SIM_MASTER_SERIAL}" in result.error
    assert not (config.records_dir / "qualification").exists()


def test_a_master_without_its_certificate_is_refused(tmp_path):
    config = _config(tmp_path / "runs")
    missing = dataclasses.replace(config, qualification=dataclasses.replace(
        config.qualification, certificate=tmp_path / "nowhere.json"))
    result, _ = _execute(RunOptions("qualify"), missing, sim=True)
    assert result.status == "error" and "nowhere.json" in result.error
    other = certificate("PR-000901", EarthField())
    wrong = tmp_path / "other.json"
    wrong.write_text(other.to_json())
    with pytest.raises(BadInput, match="certificate is of probe PR-000901"):
        master(dataclasses.replace(config, qualification=(
            dataclasses.replace(config.qualification, certificate=wrong))))


def test_a_probe_not_turned_fails_the_qualification_and_the_station(tmp_path):
    config = _config(tmp_path / "runs", samples_per_pose=20, revisits=0)
    with open_station(simulated_master(config), sim=True) as st:
        st.bench.fixture_actions["turn-probe-180"] = lambda: None  # confirmed, not turned
        result, _ = _execute(RunOptions("qualify"), config, station=st)
    assert result.status == "fail"
    assert "turn of the probe in its seat" in result.record["summary"]["reason"]
    state = station.station_state(config)
    assert state.state == "failed" and state.refused and state.applied is None


def test_a_gauge_study_repeats_the_masters_eol_and_writes_nothing(tmp_path):
    config = _config(tmp_path / "runs", grr_limit_percent=100.0)
    _filed(config, hours_ago=1)
    with open_station(simulated_master(config), sim=True) as st:
        before = st.probe.read_active_calibration()
        result, _ = _execute(RunOptions("gauge", repeat=2), config, station=st)
        after = st.probe.read_active_calibration()
    assert result.status == "pass", result.record["summary"].get("reason")
    assert after.crc == before.crc and result.record["summary"]["coefficients_written"] is False
    assert [s["name"] for s in result.record["steps"]] == list(
        procedures.get("gauge").step_names(RunOptions("gauge", repeat=2)))
    study = result.record["steps"][-1]
    grr = {m["name"]: m for m in study["measurements"] if m["name"].startswith("grr_")}
    assert set(grr) == {f"grr_{q}_percent" for q in ("inc", "tf", "az", "gravity", "field", "dip")}
    assert all(m["high"] == 100.0 and m["outcome"] == "pass" for m in grr.values())
    sigma = study["data"]["study"]["inc_err_deg"]["sigma"]
    assert grr["grr_inc_percent"]["value"] == pytest.approx(100 * 6 * sigma / 0.2)
    assert "%GRR of the INC error" in (result.run_dir / "report.html").read_text()
    # judged as AIAG MSA does: a category per quantity and for the station, and the ndc
    msa = result.record["summary"]["msa"]
    inc = msa["quantities"]["inc_err_deg"]
    assert inc["category"] == gauge_msa.category(inc["grr_percent"])
    assert msa["category"] == gauge_msa.worst_category(
        [q["category"] for q in msa["quantities"].values()])
    assert isinstance(inc["ndc"], int) and inc["ndc"] >= 1
    assert {m["name"] for m in study["measurements"]} >= {"ndc_inc", "ndc_az"}
    assert f"Measurement system (AIAG MSA): {msa['category']}" in (
        result.run_dir / "report.html").read_text()
    # filed beside the qualifications: the station's state shows it
    shown = station.station_state(config).to_dict()["gauge"]
    assert shown["run_id"] == result.run_id and shown["category"] == msa["category"]
    assert shown["quantities"]["inc_err_deg"]["grr_percent"] == inc["grr_percent"]
    for k in (1, 2):  # each repetition corrected by the station's seat, none written
        c = ProbeCoefficients.from_json((result.run_dir / f"coefficients-{k}.json").read_text())
        assert c.fit["seat"]["tilt_deg"] == list(TILT_DEG)


# ---------------------------------------------------------------- the stand's geometry, the seat

GEOMETRY = {"inclination_axis_tilt_deg": (0.1, 0.0), "toolface_axis_tilt_deg": (0.0, 0.08)}
SCALE_PPM = 500.0  # the inclination encoder


def _with_stand(config, **stand):
    from rig.config import SimEncoderScale, SimStandGeometry

    geometry = SimStandGeometry(**GEOMETRY,
                                encoder_scale_ppm=SimEncoderScale(inclination=SCALE_PPM))
    sim_stand = dataclasses.replace(config.sim.stand, geometry=geometry, **stand)
    return dataclasses.replace(config, sim=dataclasses.replace(config.sim, stand=sim_stand))


@pytest.fixture(scope="module")
def off_stand(tmp_path_factory):
    """A stand whose axes are 0.1° / 0.08° off perpendicular and whose inclination encoder
    is 0.05 % off: an EOL before its qualification, the qualification, an EOL after."""
    defaults = StationConfig().qualification
    config = _with_stand(_config(tmp_path_factory.mktemp("station") / "runs",
                                 samples_per_pose=defaults.samples_per_pose,
                                 revisits=defaults.revisits, master_serial=None))
    before, _ = _execute(RunOptions("eol"), config, sim=True)
    qualification, _ = _execute(RunOptions("qualify"), config, sim=True)
    after, _ = _execute(RunOptions("eol"), config, sim=True)
    return config, before, qualification, after


def test_an_unqualified_stand_off_its_geometry_is_refused_naming_the_stand(off_stand):
    _, before, _, _ = off_stand
    assert before.status == "fail"
    reason = before.record["summary"]["reason"]
    assert "qualify the station" in reason and "reseat" not in reason, reason


def test_the_qualification_measures_the_stands_geometry_and_every_eol_corrects_it(off_stand):
    _, _, qualification, after = off_stand
    assert qualification.status == "pass", qualification.record["summary"].get("reason")
    doc = json.loads((qualification.run_dir / "qualification.json").read_text())
    g, se = doc["stand"]["geometry"], doc["stand"]["geometry_se"]
    assert g["inclination_axis_tilt_deg"] == pytest.approx(0.1, abs=4 * se[
        "inclination_axis_tilt_deg"])
    assert g["toolface_axis_tilt_deg"] == pytest.approx(0.08, abs=4 * se["toolface_axis_tilt_deg"])
    assert se["inclination_axis_tilt_deg"] < 0.003
    ppm, ppm_se = g["encoder_scale_ppm"], se["encoder_scale_ppm"]
    assert ppm["inclination"] == pytest.approx(SCALE_PPM, abs=4 * ppm_se["inclination"])
    for axis in ("azimuth", "toolface"):
        assert abs(ppm[axis]) <= 4 * ppm_se[axis]
    assert after.status == "pass", after.record["summary"].get("reason")
    coefficients = ProbeCoefficients.from_json((after.run_dir / "coefficients.json").read_text())
    assert coefficients.fit["stand"]["geometry"]["qualified"] is True
    serial = after.record["probe"]["serial"]
    accuracy = housing_accuracy(coefficients, draw_probe_truth(np.random.default_rng(
        int(serial[3:]))))
    assert accuracy["max_inc_err_deg"] <= 0.03, accuracy
    assert accuracy["max_az_err_deg"] <= 0.15, accuracy


def test_a_magnetised_seat_fails_the_qualification_naming_the_seat(tmp_path):
    # 100 samples a pose (this module's), not the default 200 (half the CPU): the seat's
    # 300 nT, six times its limit, is measured to about 1 nT (0.7 at 200), inside the 5 nT
    # allowed below; the default revisits keep the stand's repeatability, judged before the
    # seat, well within its limit (azimuth 2.4-6.6 mdeg over seeds 0-10; 7.3 at 200 samples,
    # seed 2), so that the reason names the seat
    config = _config(tmp_path / "runs", revisits=StationConfig().qualification.revisits)
    config = dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, stand=dataclasses.replace(config.sim.stand, seat_field_ut=(0.1, 0.2, -0.2))))
    result, _ = _execute(RunOptions("qualify"), config, sim=True)
    assert result.status == "fail"
    assert "field of the seat" in result.record["summary"]["reason"]
    doc = json.loads((result.run_dir / "qualification.json").read_text())
    field, se = np.array(doc["seat"]["field_nt"]), np.array(doc["seat"]["field_se_nt"])
    np.testing.assert_allclose(field, [100.0, 200.0, -200.0], atol=4 * se.max() + 5.0)
    assert station.station_state(config).state == "failed"
