"""The EOL runs as CSV: a row per run, per validation pose, per coefficient, units in the
headers, each row judged by its own run's limits, text never a formula."""

import csv
import io
import math

import pytest

from rig.errors import BadInput
from rig.records import export


def _record(run_id, serial, inc_limit, poses, *, operator="Ann", status="pass"):
    return {
        "run_id": run_id, "procedure": "eol", "status": status, "operator": operator,
        "started_at": f"{run_id[:4]}-12-13T10:00:00.000Z", "ended_at": None,
        "station": {"name": "EOL-1"}, "probe": {"serial": serial, "firmware": "2.4.1"},
        "summary": {"coefficients_written": status == "pass", "coefficients_crc": 0x1234ABCD,
                    "cycle_time_s": 41.5, "reason": None},
        "release": {"state": "released", "by": "Bob", "trail": []},
        "steps": [{"name": "verify", "status": status, "data": {
            "limits": {"inclination_deg": inc_limit, "toolface_deg": 0.5,
                       "azimuth_deg": 1.5, "gravity_g": 0.005, "field_fraction": 0.01,
                       "dip_deg": 0.5, "decision": "guarded"},
            "decision": "guarded",
            "max_inc_err_deg": max(abs(p["inc_err_deg"]) for p in poses),
            "max_u": {"inc": 0.004},
            "as_found": {"verdict": "fail", "max_inc_err_deg": 0.3},
            "poses": poses}}],
    }


def _pose(name, inc_err, ok=True):
    return {"pose": name, "azimuth_deg": 90.0, "inclination_deg": 30.0, "toolface_deg": 0.0,
            "inc_err_deg": inc_err, "inc_u": 0.004, "tf_err_deg": None, "tf_u": 0.01,
            "az_err_deg": -0.2, "az_u": 0.05, "gravity_err_g": 1e-4, "gravity_u": 2e-4,
            "field_err_fraction": 3e-4, "field_u": 5e-4, "dip_err_deg": 0.01, "dip_u": 0.02,
            "pass": ok}


COEFFICIENTS = {
    "method": "two-stage", "reference": {"dip_deg": 58.0, "total_field_ut": None},
    "accelerometer": {"matrix": [[1e-4, 2e-6, 0], [0, 1e-4, 0], [0, 0, 1e-4]],
                      "bias": [1.5, -2, 3]},
    "magnetometer": {"matrix": [[5e-3, 0, 0], [0, 5e-3, 0], [0, 0, 5e-3]],
                     "bias": [0, 0, 7]},
}
RUNS = [
    (_record("20261213-100000-aaaaaa", "PR-000001", 0.1,
             [_pose("V01", 0.01), _pose("V02", -0.02)]), COEFFICIENTS),
    (_record("20261214-100000-bbbbbb", "PR-000002", 0.005, [_pose("V01", 0.007, False)],
             operator="=HYPERLINK(\"x\")", status="fail"), None),
]


def _read(text):
    assert text.endswith("\r\n")
    return list(csv.DictReader(io.StringIO(text)))


def test_one_row_per_run_with_units_in_the_header_and_its_own_limits():
    rows = _read(export.export(RUNS, "runs"))
    assert [r["run_id"] for r in rows] == ["20261213-100000-aaaaaa", "20261214-100000-bbbbbb"]
    first, second = rows
    assert float(first["max_inc_err [deg]"]) == 0.02 and first["max_inc_u [deg]"] == "0.004"
    # each run against the limit it was judged by (the limits changed between them)
    assert first["inc_limit [deg]"] == "0.1" and second["inc_limit [deg]"] == "0.005"
    assert first["decision"] == "guarded" and first["as_found"] == "fail"
    assert first["coefficients_crc"] == "0x1234ABCD" and first["cycle_time [s]"] == "41.5"
    assert first["released_by"] == "Bob" and first["max_tf_u [deg]"] == ""
    # a name that a spreadsheet would run as a formula is written as text
    assert second["operator"] == "'=HYPERLINK(\"x\")"


def test_one_row_per_validation_pose_and_per_coefficient():
    poses = _read(export.export(RUNS, "poses"))
    assert [(p["run_id"][-6:], p["pose"], p["pass"]) for p in poses] == [
        ("aaaaaa", "V01", "true"), ("aaaaaa", "V02", "true"), ("bbbbbb", "V01", "false")]
    assert float(poses[1]["inc_err [deg]"]) == -0.02 and poses[1]["tf_err [deg]"] == ""
    assert float(poses[2]["inc_limit [deg]"]) == 0.005  # its own run's limit
    assert poses[0]["az_u [deg]"] == "0.05" and poses[0]["field_err [fraction]"] == "0.0003"

    coefficients = _read(export.export(RUNS, "coefficients"))
    # 9 + 3 per sensor and the reference field, of the one run with coefficients
    assert len(coefficients) == 2 * 12 + 2
    by = {(c["sensor"], c["coefficient"]): c for c in coefficients}
    assert float(by["accelerometer", "S_xy"]["value"]) == 2e-6
    assert by["accelerometer", "S_xy"]["unit"] == "g/count"
    assert by["magnetometer", "S_xx"]["unit"] == "unit field/count"  # normalised
    assert float(by["magnetometer", "b_z"]["value"]) == 7 and by["magnetometer", "b_z"][
        "unit"] == "count"
    assert by["reference", "total_field"]["value"] == ""


def test_no_runs_still_have_the_header_and_bad_choices_are_refused():
    for what in export.WHAT:
        rows = list(csv.reader(io.StringIO(export.export([], what))))
        assert len(rows) == 1 and rows[0][0] == "run_id", what
    assert "pose" in next(csv.reader(io.StringIO(export.export([], "poses"))))
    with pytest.raises(BadInput, match="--what: 'everything' is not one of"):
        export.export(RUNS, "everything")


def test_numbers_keep_their_precision_and_nan_is_empty():
    record, _ = RUNS[0]
    pose = dict(_pose("V09", 0.1 / 3), az_err_deg=math.nan)
    poses = _read(export.export([(_record(record["run_id"], "PR-000001", 0.1, [pose]),
                                  None)], "poses"))
    assert float(poses[0]["inc_err [deg]"]) == 0.1 / 3 and poses[0]["az_err [deg]"] == ""
