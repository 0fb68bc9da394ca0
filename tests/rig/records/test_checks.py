"""The station's intermediate checks as its records say them: when one is due, what a
failed one refuses, what a check is judged against, and the runs it puts under review."""

import dataclasses
import json
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from calib.check import N_QUANTITIES, Estimate
from rig.config import ChecksConfig, StationConfig
from rig.errors import BadInput
from rig.people import SignInRefused, account_store
from rig.records import RecordStore, suspects
from rig.records import checks as station_checks
from rig.records import qualification as station
from rig.records.synthetic import make_runs
from tests.helpers import people_at_floor

T0 = datetime(2026, 12, 1, 6, 0, tzinfo=UTC)
GEOMETRY = {"inclination_axis_tilt_deg": 0.001, "toolface_axis_tilt_deg": -0.002,
            "encoder_scale_ppm": {"azimuth": 10.0, "inclination": -20.0, "toolface": 5.0}}


def _config(tmp_path, **checks):
    c = StationConfig()
    return dataclasses.replace(
        c, name="EOL-1", records_dir=tmp_path, people=people_at_floor(),
        checks=ChecksConfig(**({"enabled": True} | checks)),
        qualification=dataclasses.replace(c.qualification, master_serial="PR-000900"),
    )


def _qualify(config, at=T0, verdict="pass", baseline=True):
    run_id = f"{at:%Y%m%d-%H%M%S}-0abcde"
    doc = {
        "format": station.FORMAT, "run_id": run_id, "station": config.name,
        "qualified_at": at.isoformat(), "verdict": verdict, "reason": None,
        "master": {"serial": "PR-000900"},
        "seat": {"tilt_deg": [0.01, -0.02], "tilt_se_deg": [0.001, 0.002],
                 "tilt_correlation": 0.5, "toolface_zero_deg": 0.3,
                 "toolface_zero_se_deg": 0.004, "field_nt": [1.0, 2.0, 3.0],
                 "field_se_nt": [0.5, 0.6, 0.7]},
        "stand": {"azimuth_zero_deg": 0.2, "azimuth_zero_se_deg": 0.01,
                  "inclination_zero_deg": -0.01, "inclination_zero_se_deg": 0.002,
                  "geometry": GEOMETRY,
                  "geometry_covariance": (np.diag([1e-10, 4e-10, 1e-10, 4e-10, 9e-10])
                                          ).tolist()},
    }
    if baseline:
        doc["check_baseline"] = {"standard": "PR-000900", "estimate": Estimate(
            np.arange(N_QUANTITIES, dtype=float), np.eye(N_QUANTITIES)).to_dict()}
    station.save(config.records_dir, doc)
    return run_id


def _check(config, at, verdict="pass"):
    run_id = f"{at:%Y%m%d-%H%M%S}-0c0c0c"
    station_checks.save(config.records_dir, station_checks.document(
        run_id, config, verdict, "seat" if verdict == "fail" else None,
        "the seat's field changed" if verdict == "fail" else None, None,
        {"serial": "PR-000900"}) | {"checked_at": at.isoformat()})
    return run_id


def _eols(config, n, start):
    return make_runs(RecordStore(config.records_dir), n, station=config.name, start=start)


def test_a_station_without_checks_or_without_a_qualification_is_not_held(tmp_path):
    assert station_checks.check_state(_config(tmp_path, enabled=False)).state == "off"
    state = station_checks.check_state(_config(tmp_path), now=T0)
    assert state.state == "none" and not state.refused


def test_a_check_is_due_after_every_runs_eols_or_every_hours(tmp_path):
    config = _config(tmp_path, every_runs=5, every_hours=8.0, at_start=False)
    q = _qualify(config)
    _eols(config, 4, T0 + timedelta(minutes=10))
    now = T0 + timedelta(hours=1)
    state = station_checks.check_state(config, now=now)
    assert state.state == "ok" and state.eols_since == 4 and not state.refused
    doc = state.to_dict()
    assert doc["runs_left"] == 1 and doc["next_due_at"] == "2026-12-01T14:00:00Z"
    assert doc["since"] == {"run_id": q, "at": "2026-12-01T06:00:00Z", "what": "qualification"}
    _eols(config, 1, T0 + timedelta(minutes=50))
    state = station_checks.check_state(config, now=now)
    assert state.state == "due" and state.refused
    assert state.due == (f"5 EOLs since the last qualification (run {q}; [checks] "
                         "every_runs = 5)",)
    assert state.reason.endswith("check the station with its check standard PR-000900 "
                                 "(rig check)")
    late = station_checks.check_state(config, now=T0 + timedelta(hours=8, minutes=1))
    assert "8.0 h since the last qualification" in late.due[1]
    warned = station_checks.check_state(_config(tmp_path, every_runs=5, on_due="warn",
                                                at_start=False), now=now)
    assert warned.state == "due" and not warned.refused


def test_a_check_is_due_after_a_start_a_shift_an_alarm_or_a_reconnect(tmp_path):
    config = _config(tmp_path, every_runs=0, every_hours=0.0)
    _qualify(config)
    now = T0 + timedelta(hours=1)
    assert station_checks.check_state(config, now=now).state == "ok"
    station_checks.note_event(config, "start", "rig serve 1.0")
    assert "rig serve started" in station_checks.check_state(config).due[0]
    station_checks.note_event(dataclasses.replace(config, name="EOL-2"), "reconnect", "x")
    assert len(station_checks.check_state(config).due) == 1  # another station's events
    station_checks.note_event(config, "reconnect", "the probe (probe-can vcan0)")
    station_checks.note_event(config, "alarm", "the idle stand's alarm (the emergency stop)")
    due = station_checks.check_state(config).due
    assert any("the probe (probe-can vcan0) reconnected" in d for d in due)
    assert any("the idle stand's alarm (the emergency stop) at" in d for d in due)
    shifts = _config(tmp_path / "s", every_runs=0, every_hours=0.0, shift_starts=("06:00",))
    local_six = datetime(2026, 12, 1, 6, 0).astimezone()  # 06:00 where the station is
    _qualify(shifts, at=(local_six - timedelta(hours=3)).astimezone(UTC))
    assert "a shift began at 06:00" in station_checks.check_state(
        shifts, now=local_six + timedelta(minutes=1)).due
    assert not station_checks.check_state(shifts, now=local_six - timedelta(minutes=1)).due


def test_a_run_ended_by_a_stand_alarm_or_a_device_error_makes_a_check_due(tmp_path):
    config = _config(tmp_path, every_runs=0, every_hours=0.0, at_start=False)
    _qualify(config)
    store = RecordStore(tmp_path)
    run_id, other = _eols(config, 2, T0 + timedelta(minutes=5))
    for rid, error in ((run_id, {"type": "StandAlarm", "message": "alarm", "exit_code": 3,
                                 "alarms": [{"axis": "stand", "code": 4,
                                             "meaning": "emergency stop"}]}),
                       (other, {"type": "NoAnswer", "message": "no answer", "exit_code": 3})):
        files = store.new_run(store.load(rid) | {"status": "error", "error": error})
        files.dir = store.find(rid)
        files.save()
    due = station_checks.check_state(config, now=T0 + timedelta(hours=1)).due
    assert due == (f"the stand's alarm in run {run_id} (emergency stop)",
                   f"the device error in run {other} (the devices were opened again)")


def test_a_failed_check_refuses_eols_until_a_check_passes_or_the_station_is_qualified(
        tmp_path):
    config = _config(tmp_path, every_runs=5, on_due="warn", at_start=False)
    _qualify(config)
    failed = _check(config, T0 + timedelta(hours=1), "fail")
    now = T0 + timedelta(hours=2)
    state = station_checks.check_state(config, now=now)
    assert state.state == "failed" and state.refused  # whatever on_due says
    assert f"the station's last check (run {failed}) failed: the seat's field changed" in (
        state.reason)
    passed = _check(config, T0 + timedelta(hours=1, minutes=30))
    state = station_checks.check_state(config, now=now)
    assert state.state == "ok" and state.since.run_id == passed and state.since.what == "check"
    _check(config, T0 + timedelta(hours=1, minutes=40), "fail")
    assert station_checks.check_state(config, now=now).state == "failed"
    q = _qualify(config, at=T0 + timedelta(hours=1, minutes=50))
    state = station_checks.check_state(config, now=now)
    assert state.state == "ok" and state.since.run_id == q


def test_the_limits_come_from_the_qualification_unless_checks_say_otherwise(tmp_path):
    config = _config(tmp_path)
    assert station_checks.limits(config) == {
        "seat_field": 50.0, "seat_tilt": 0.02, "stand_azimuth_zero": 1.0,
        "stand_inclination_zero": 0.25, "stand_axis_tilt": 0.02,
        "stand_encoder_scale": pytest.approx(222.22, rel=1e-4)}
    tighter = _config(tmp_path, seat_field_nt=30.0, stand_encoder_scale_ppm=100.0)
    assert station_checks.limits(tighter)["seat_field"] == 30.0
    assert station_checks.limits(tighter)["stand_encoder_scale"] == 100.0


def test_a_check_is_judged_against_the_qualifications_baseline(tmp_path):
    config = _config(tmp_path)
    _qualify(config)
    q = station.station_state(config, T0).applied
    master = station_checks.baseline(q, "PR-000900")
    assert master.how == "check model"
    np.testing.assert_array_equal(master.estimate.values, np.arange(N_QUANTITIES))
    other = station_checks.baseline(q, "PR-000901")  # a dedicated standard: the terms
    assert other.how == "station terms"
    np.testing.assert_allclose(other.estimate.values, [
        1.0, 2.0, 3.0, 0.01, -0.02, 0.3, 0.2, -0.01, 0.001, -0.002, 10.0, -20.0, 5.0])
    se = other.estimate.se()
    np.testing.assert_allclose(se[:3], [0.5, 0.6, 0.7])
    assert other.estimate.covariance[3, 4] == pytest.approx(0.5 * 0.001 * 0.002)
    np.testing.assert_allclose(se[8:10], np.degrees([1e-5, 2e-5]))  # radians → degrees
    np.testing.assert_allclose(se[10:], [10.0, 20.0, 30.0])  # fractions → ppm
    doc = dict(q.document)
    doc["seat"] = {k: v for k, v in doc["seat"].items() if k != "field_nt"}
    with pytest.raises(BadInput, match="did not measure the seat's field in µT"):
        station_checks.baseline(station.Qualification.from_dict(doc), "PR-000900")


def test_a_filed_check_is_read_back_checked(tmp_path):
    config = _config(tmp_path)
    run_id = _check(config, T0)
    found, bad = station_checks.history(tmp_path, "EOL-1")
    assert [c.run_id for c in found] == [run_id] and not bad
    broken = station_checks.directory(tmp_path) / "20261201-070000-0d0d0d.json"
    broken.write_text(json.dumps({"format": station_checks.FORMAT,
                                  "run_id": "20261201-070000-0d0d0d", "verdict": "maybe"}))
    found, bad = station_checks.history(tmp_path, "EOL-1")
    assert len(found) == 1 and "verdict: expected 'pass' or 'fail'" in bad[0][1]
    with pytest.raises(BadInput, match="filed for run"):
        _check(config, T0)


def test_the_checks_filed_long_before_the_qualification_are_not_read(tmp_path, monkeypatch):
    config = _config(tmp_path, every_runs=5, on_due="warn", at_start=False)
    for days in (400, 30, 2):  # a year of checks before the station was qualified again
        _check(config, T0 - timedelta(days=days))
    qualified_at = T0 + timedelta(days=1)
    _qualify(config, at=qualified_at)
    near = _check(config, qualified_at - timedelta(hours=2))  # within a day: read, not counted
    after = _check(config, qualified_at + timedelta(hours=1), "fail")
    (station_checks.directory(tmp_path) / "not-a-run.json").write_text("{")
    reads = []
    real = station_checks.read
    monkeypatch.setattr(station_checks, "read", lambda p: reads.append(p.name) or real(p))

    found, bad = station_checks.history(tmp_path, "EOL-1", qualified_at)
    assert [c.run_id for c in found] == [after]
    assert sorted(reads) == sorted([f"{near}.json", f"{after}.json", "not-a-run.json"])
    assert [b[0].rsplit("/", 1)[-1] for b in bad] == ["not-a-run.json"]  # still named
    assert len(station_checks.history(tmp_path, "EOL-1")[0]) == 5  # without a time: all

    reads.clear()
    state = station_checks.check_state(config, now=qualified_at + timedelta(hours=2))
    assert state.state == "failed" and after in state.reason
    assert f"{after}.json" in reads
    assert set(reads) <= {f"{near}.json", f"{after}.json", "not-a-run.json"}


def test_suspects_are_marked_listed_and_cleared_with_a_trail(tmp_path):
    config = _config(tmp_path)
    store = RecordStore(tmp_path)
    ids = _eols(config, 3, T0)
    keep = store.load(ids[2])
    keep["summary"]["coefficients_written"] = False  # it wrote nothing: nothing to recall
    files = store.new_run(keep)
    files.dir = store.find(ids[2])
    files.save()
    since = station_checks.Since("20261201-050000-0abcde", T0, "qualification")
    marked = suspects.mark(store, store.after(None), "20261201-090000-0c0c0c", since,
                           "the seat's field changed")
    assert marked == ids[:2]
    again = suspects.mark(store, store.after(None), "20261201-100000-0c0c0c", since, "again")
    assert again == []  # suspect already: one mark is enough
    rows = suspects.listing(store)
    assert [r["run_id"] for r in rows] == ids[:2] and rows[0]["state"] == "open"
    assert {r.run_id for r in store.list() if r.suspect == "open"} == set(ids[:2])
    # a name alone clears nothing: a quality account's own credential at that moment
    accounts = account_store(config)
    with pytest.raises(SignInRefused, match="this station has no accounts"):
        suspects.clear(store, ids[0], accounts, "Q. Engineer", "guess", "reviewed")
    accounts.add("qeng", "q-secret", ["quality"], name="Q. Engineer")
    accounts.add("op", "op-secret", ["operator"], name="O. Perator")
    with pytest.raises(SignInRefused, match="wrong name, badge or credential"):
        suspects.clear(store, ids[0], accounts, "Q. Engineer", "q-secret", "reviewed")
    with pytest.raises(SignInRefused, match="wrong name, badge or credential"):
        suspects.clear(store, ids[0], accounts, "qeng", "guess", "reviewed")
    with pytest.raises(BadInput, match="does not hold the quality role"):
        suspects.clear(store, ids[0], accounts, "op", "op-secret", "reviewed")
    assert store.load(ids[0])["suspect"]["state"] == "open"
    record = suspects.clear(store, ids[0], accounts, "qeng", "q-secret",
                            "reviewed: within limits")
    cleared = record["suspect"]["cleared"]
    assert (cleared["by"], cleared["account"]) == ("Q. Engineer", "qeng")
    assert cleared["signature"]["meaning"] == "cleared-suspect"
    assert cleared["signature"]["role"] == "quality"
    trail = record["suspect"]["trail"]
    assert [t["action"] for t in trail] == ["marked", "cleared"]
    assert (trail[1]["account"], trail[1]["role"]) == ("qeng", "quality")
    assert "q-secret" not in json.dumps(record)
    with pytest.raises(BadInput, match=r"is not suspect \(it was cleared"):
        suspects.clear(store, ids[0], accounts, "qeng", "q-secret", "again")
    with pytest.raises(BadInput, match="a name is required"):
        suspects.clear(store, ids[1], accounts, " ", "q-secret", "why")
    with pytest.raises(BadInput, match="--reason"):
        suspects.clear(store, ids[1], accounts, "qeng", "q-secret", "")
    serial = store.load(ids[1])["probe"]["serial"]
    assert suspects.clear_recalibrated(store, serial, "20261201-120000-0e0e0e") == [ids[1]]
    assert suspects.listing(store) == []
    assert len(suspects.listing(store, include_cleared=True)) == 2


def test_the_checks_terms_are_charted_with_run_rules():
    from rig.records import stats

    rng = np.random.default_rng(3)
    field = [*rng.normal(0.0, 3.0, 12), *rng.normal(300.0, 3.0, 4)]  # a seat magnetised
    points = [stats.run_point({
        "run_id": f"20261201-{k:02d}0000-0c0c0c", "procedure": "check", "status": "pass",
        "started_at": f"2026-12-01T{k:02d}:00:00Z", "sequence": k,
        "station": {"name": "EOL-1"}, "probe": {"serial": "PR-000900"},
        "steps": [{"name": "check", "measurements": [
            {"name": "seat_field_x_nt", "value": v, "unit": "nT"},
            {"name": "seat_field_change_nt", "value": abs(v), "unit": "nT"}]}],
    }, None) for k, v in enumerate(field)]
    found = stats.compute(points)
    assert [name for name, _ in found.checks] == ["check: seat_field_x_nt (nT)"]
    chart = found.checks[0][1]
    assert chart.values == tuple(field) and chart.out_of_control
    assert any(s.chart == "check: seat_field_x_nt (nT)" and s.rule == 1 for s in found.signals)
    assert found.yields.runs == 0  # a check is no EOL: the yields are the units'


def test_returning_probes_that_shifted_alike_are_a_seat_warning(tmp_path):
    from rig.records import seat_watch, stats

    def point(k, change):
        return stats.RunPoint(f"20261201-{k:02d}0000-0e0e0e", f"PR-00030{k}", "eol", "pass",
                              f"2026-12-01T{k:02d}:00:00Z", sequence=k, hard_iron_shift={
                                  "shift": change, "unit": "nT",
                                  "shift_covariance": (np.eye(3) * 25.0).tolist()})

    alike = [point(k, [300.0 + k, -2.0 * k, 1.0]) for k in (1, 2)]
    shift = seat_watch.returning_shift(alike, 1e-4)
    assert shift is not None and shift.run_ids == tuple(p.run_id for p in alike)
    words = seat_watch.warning(shift)
    assert words.startswith("the seat may be magnetised: the hard iron of 2 returning probes "
                            "shifted together by (+302, -3, +1) nT")
    assert "rig check" in words
    assert seat_watch.returning_shift([point(1, [300.0, 0.0, 0.0]), point(2, [0.0, 0.0, 0.0])],
                                      1e-4) is None
