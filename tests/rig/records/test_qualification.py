"""The station's qualification state: documents filed once, the latest one decides."""

import json
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from calib import seat
from rig.config import QualificationConfig, StationConfig
from rig.errors import BadInput
from rig.records import qualification as q

NOW = datetime(2026, 12, 15, 12, 0, tzinfo=UTC)


def doc(run_id="20261215-080000-abcdef", hours_ago=4.0, verdict="pass", station="EOL-1",
        tilt=(0.2, -0.1)):
    return {
        "format": q.FORMAT,
        "run_id": run_id,
        "station": station,
        "qualified_at": (NOW - timedelta(hours=hours_ago)).isoformat().replace("+00:00", "Z"),
        "verdict": verdict,
        "reason": None if verdict == "pass" else "seat tilt 1.3° is outside ≤ 1°",
        "master": {"serial": "PR-000900"},
        "seat": {"tilt_deg": list(tilt), "tilt_se_deg": [0.001, 0.001]},
    }


def state(docs, master="PR-000900", on_stale="refuse", max_age_h=24.0, station="EOL-1"):
    settings = QualificationConfig(master_serial=master, on_stale=on_stale, max_age_h=max_age_h)
    return q.assess([q.Qualification.from_dict(d) for d in docs], settings, station, NOW)


def test_a_fresh_passing_qualification_is_valid_and_gives_the_correction():
    s = state([doc()])
    assert s.state == "valid" and not s.refused and s.reason is None
    assert s.applied.run_id == "20261215-080000-abcdef"
    assert s.age_h == pytest.approx(4.0)
    np.testing.assert_allclose(s.applied.seat_matrix(), seat.swing(np.radians([0.2, -0.1])))


def test_an_old_one_is_stale_and_refuses_where_required():
    s = state([doc(hours_ago=30.5)])
    assert s.state == "stale" and s.refused
    assert "30.5 h old" in s.reason and "max_age_h" in s.reason and "PR-000900" in s.reason
    assert s.applied is not None  # with on_stale = "warn" the EOL keeps the last correction
    assert not state([doc(hours_ago=30.5)], on_stale="warn").refused


def test_the_latest_decides_a_failure_supersedes_an_earlier_pass():
    s = state([doc(), doc("20261215-100000-abcdef", 2.0, "fail")])
    assert s.state == "failed" and s.refused and s.applied is None
    assert "failed its last qualification" in s.reason and "1.3°" in s.reason


def test_none_refuses_a_station_that_requires_it_and_not_one_that_does_not():
    assert state([]).refused
    free = state([], master=None)
    assert free.state == "none" and not free.required and not free.refused
    stale = state([doc(hours_ago=50)], master=None)
    assert not stale.refused and stale.reason  # warned, still applied
    assert stale.applied is not None


def test_a_qualification_dated_in_the_future_is_not_trusted():
    s = state([doc(hours_ago=-3.0)])
    assert s.state == "stale" and "in the future" in s.reason


def test_another_stations_qualification_does_not_count():
    assert state([doc(station="EOL-2")]).state == "none"


def test_documents_are_filed_once_and_read_newest_first(tmp_path):
    config = StationConfig(name="EOL-1", records_dir=tmp_path)
    q.save(tmp_path, doc())
    q.save(tmp_path, doc("20261215-090000-abcdef", 3.0, station="EOL-2"))
    with pytest.raises(BadInput, match="filed for run 20261215-080000-abcdef already"):
        q.save(tmp_path, doc())
    path = tmp_path / "qualification" / "20261215-080000-abcdef.json"
    assert oct(path.stat().st_mode & 0o777) == "0o644"
    latest, bad = q.latest(tmp_path, "EOL-1")
    assert latest.run_id == "20261215-080000-abcdef" and bad == []
    assert q.station_state(config, NOW).state == "valid"
    found, _ = q.history(tmp_path)
    assert [f.station for f in found] == ["EOL-1", "EOL-2"]


def test_a_bad_document_is_skipped_and_named_never_used(tmp_path):
    q.save(tmp_path, doc())
    folder = tmp_path / "qualification"
    (folder / "20261215-110000-abcdef.json").write_text("{not json")
    wrong = doc("20261215-113000-abcdef", 0.5)
    wrong["seat"]["tilt_deg"] = [float("nan"), 0.0]
    (folder / "20261215-113000-abcdef.json").write_text(json.dumps(wrong).replace("NaN", "1e999"))
    moved = doc("20261215-114000-abcdef", 0.2)
    (folder / "20261215-115000-abcdef.json").write_text(json.dumps(moved))  # not its name
    s = q.station_state(StationConfig(name="EOL-1", records_dir=tmp_path), NOW)
    assert s.latest.run_id == "20261215-080000-abcdef"
    problems = " ".join(p for _, p in s.skipped)
    assert len(s.skipped) == 3
    assert "tilt_deg" in problems and "filed as 20261215-115000-abcdef.json" in problems


def test_a_document_must_say_what_it_is():
    with pytest.raises(q.BadQualification, match="format"):
        q.Qualification.from_dict({**doc(), "format": "rig-run/1"})
    with pytest.raises(q.BadQualification, match="verdict"):
        q.Qualification.from_dict({**doc(), "verdict": "maybe"})
    with pytest.raises(q.BadQualification, match="no time zone"):
        q.Qualification.from_dict({**doc(), "qualified_at": "2026-12-15T08:00:00"})
    with pytest.raises(q.BadQualification, match="within ±10°"):
        q.Qualification.from_dict(doc(tilt=(12.0, 0.0)))
    # a failed qualification may have measured no seat at all
    failed = {**doc(verdict="fail"), "seat": {}}
    assert q.Qualification.from_dict(failed).verdict == "fail"


def test_the_correction_a_record_names_is_read_back_checked():
    applied = q.Qualification.from_dict(doc()).summary()
    record = {"run_id": "x", "qualification": {"applied": applied}}
    c = q.SeatCorrection.from_record(record)
    assert c == q.SeatCorrection((0.2, -0.1), "20261215-080000-abcdef")
    assert q.SeatCorrection.from_record({"qualification": {"applied": None}}) is None
    bad = {"run_id": "x", "qualification": {"applied": {**applied, "seat_tilt_deg": "0.2"}}}
    with pytest.raises(BadInput, match=r"qualification\.applied"):
        q.SeatCorrection.from_record(bad)
