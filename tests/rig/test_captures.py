import csv

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.frames import Pose
from rig.captures import (
    QUANTISATION_STD_COUNTS,
    REQUIRED,
    SAMPLE_COLUMNS,
    CaptureLog,
    CaptureRow,
    Captures,
    CapturesError,
    SampleLog,
    parse_captures,
    read_captures,
    write_captures,
)
from rig.devices import SampleBlock
from rig.errors import BadInput

HEADER = ",".join(REQUIRED)


def _row(pose="C01", acc=(1.5, -2.25, 10_000.125), **kw) -> CaptureRow:
    values = {
        "pose": pose,
        "readback": Pose(30.001, -19.998, 330.0),
        "acc": acc,
        "mag": (9000.0, -5000.5, 4000.0),
        "samples": 100,
    } | kw
    return CaptureRow(**values)


def test_round_trip_keeps_every_value_exactly(tmp_path):
    rows = [
        _row(
            "C01",
            acc_std=(20.0, 21.0, 22.0),
            mag_std=(3.0, 3.0, 3.5),
            temperature_c=25.25,
            t_start=10.0,
            t_end=11.0,
        ),
        _row(
            "C02",
            acc=(0.1, 1 / 3, -7e-5),
            acc_std=(1.0, 1.0, 1.0),
            mag_std=(0.0, 0.0, 0.0),
            temperature_c=25.5,
            t_start=12.0,
            t_end=13.0,
        ),
    ]
    c = Captures.from_rows(rows)
    path = tmp_path / "captures.csv"
    write_captures(path, c)
    back = read_captures(path)
    assert back.pose_ids == ("C01", "C02") and back.source == str(path)
    for name in (
        "poses_deg",
        "acc",
        "mag",
        "samples",
        "acc_std",
        "mag_std",
        "temperature_c",
        "t_start",
        "t_end",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(c, name))
    assert list(back.rows()) == rows
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-32768, 32767, allow_nan=False), min_size=6, max_size=6))
def test_any_finite_reading_round_trips(values):
    row = _row(acc=tuple(values[:3]), mag=tuple(values[3:]))
    back = parse_captures(HEADER + "\n" + _text_row(row))
    assert back.acc.tolist() == [values[:3]] and back.mag.tolist() == [values[3:]]


def _text_row(row: CaptureRow) -> str:
    v = row.values()
    return ",".join(repr(v[c]) if isinstance(v[c], float) else str(v[c]) for c in REQUIRED) + "\n"


def test_columns_in_any_order_and_extra_columns_ignored():
    text = (
        "samples,mag_z,mag_y,mag_x,note,acc_z,acc_y,acc_x,toolface_deg,inclination_deg,"
        "azimuth_deg,pose\n"
        "50,3,2,1,hello,6,5,4,9,8,7,P\n"
    )
    c = parse_captures(text)
    assert c.pose_ids == ("P",)
    assert c.poses_deg.tolist() == [[7, 8, 9]] and c.acc.tolist() == [[4, 5, 6]]
    assert c.mag.tolist() == [[1, 2, 3]] and c.samples.tolist() == [50]
    assert c.acc_std is None and c.temperature_c is None
    assert c.acc_sigma_counts() is None


def test_arrays_are_read_only_copies():
    c = parse_captures(HEADER + "\nP,0,0,0,1,2,3,4,5,6,10\n")
    with pytest.raises(ValueError, match="read-only"):
        c.acc[0, 0] = 5.0
    mine = np.zeros((1, 3))
    d = Captures(("P",), mine, mine, mine, np.array([1]))
    mine[0, 0] = 1.0  # the caller's array stays theirs
    assert d.acc[0, 0] == 0.0
    with pytest.raises(ValueError, match=r"Captures.mag: expected shape \(1, 3\)"):
        Captures(("P",), mine, mine, np.zeros(3), np.array([1]))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", r"empty file"),
        (HEADER.replace(",mag_y", "") + "\n", r"line 1: missing column\(s\) mag_y"),
        (HEADER + "\n", r"no captured poses"),
        (
            HEADER + "\nP,0,0,0,1,2,nan,4,5,6,10\n",
            r"line 2 \(pose 'P'\): acc_z: 'nan' is not a finite",
        ),
        (
            HEADER + "\nP,0,0,0,1,2,3,4,5,6,10\nQ,0,0,0,1,x2,3,4,5,6,10\n",
            r"line 3 \(pose 'Q'\): acc_y: 'x2' is not a number",
        ),
        (HEADER + "\nP,0,0,0,1,2,3,4,5,,10\n", r"line 2 \(pose 'P'\): mag_z: empty"),
        (
            HEADER + "\nP,0,0,0,1,2,3,4,5\n",
            r"line 2 \(pose 'P'\): samples: missing \(the row has 9 cells, the header 11\)",
        ),
        (HEADER + "\n,0,0,0,1,2,3,4,5,6,10\n", r"line 2: pose: empty"),
        (HEADER + "\nP,0,0,0,1,2,3,4,5,6,10.5\n", r"samples: expected a whole number"),
        (HEADER + "\nP,0,0,0,1,2,3,4,5,6,0\n", r"samples: expected a whole number ≥ 1"),
        (
            HEADER + "\nP,0,0,0,1,2,3,4,5,6,10\n\nP,0,0,0,1,2,3,4,5,6,10\n",
            r"line 4: pose 'P' already captured on line 2",
        ),
        (
            HEADER + ",acc_x_std\nP,0,0,0,1,2,3,4,5,6,10,1\n",
            r"acc_x_std without acc_y_std, acc_z_std",
        ),
        (
            HEADER + ",mag_x_std,mag_y_std,mag_z_std\nP,0,0,0,1,2,3,4,5,6,10,1,-1,1\n",
            r"mag_y_std: a standard deviation cannot be negative",
        ),
        (HEADER + ",acc_x\nP,0,0,0,1,2,3,4,5,6,10,1\n", r"column 'acc_x' appears twice"),
    ],
)
def test_bad_files_are_refused_naming_line_pose_and_column(text, message):
    with pytest.raises(CapturesError, match=rf"^captures.csv: .*{message}"):
        parse_captures(text, "captures.csv")


def test_read_errors_and_bom(tmp_path):
    with pytest.raises(CapturesError, match="cannot read"):
        read_captures(tmp_path / "missing.csv")
    f = tmp_path / "excel.csv"
    f.write_bytes(("\ufeff" + HEADER + "\nP,0,0,0,1,2,3,4,5,6,10\n").encode())
    assert read_captures(f).pose_ids == ("P",)
    assert issubclass(CapturesError, BadInput)


def test_sigma_is_the_standard_error_of_the_mean_with_a_quantisation_floor():
    c = parse_captures(HEADER + ",acc_x_std,acc_y_std,acc_z_std\nP,0,0,0,1,2,3,4,5,6,100,20,0,5\n")
    np.testing.assert_allclose(c.acc_sigma_counts(), [[2.0, QUANTISATION_STD_COUNTS / 10, 0.5]])
    assert c.mag_sigma_counts() is None


def test_row_from_a_sample_block():
    acc = np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 5.0]])
    block = SampleBlock(
        counter=np.array([7, 8]),
        acc=acc,
        mag=acc * 10,
        temperature_c=np.array([25.0, 26.0]),
        host_time_s=np.array([100.0, 100.01]),
        dropped=0,
    )
    row = CaptureRow.from_block("C07", Pose(1, 2, 3), block)
    assert row.acc == (2.0, 2.0, 4.0) and row.mag == (20.0, 20.0, 40.0) and row.samples == 2
    assert row.acc_std == pytest.approx((np.sqrt(2), 0.0, np.sqrt(2)))
    assert (row.temperature_c, row.t_start, row.t_end) == (25.5, 100.0, 100.01)


def test_log_makes_each_row_durable_as_it_is_appended(tmp_path):
    path = tmp_path / "captures.csv"
    with CaptureLog(path, with_std=False, with_temperature=False, with_times=False) as log:
        log.append(_row("C01"))
        # readable while the log is still open: nothing waits for close()
        assert read_captures(path).pose_ids == ("C01",)
        log.append(_row("C02"))
        with pytest.raises(CapturesError, match="'C02' is already in the file"):
            log.append(_row("C02"))
        with pytest.raises(ValueError, match="no value for acc_x_std"):
            CaptureLog(tmp_path / "other.csv").append(_row("C03"))
    assert read_captures(path).pose_ids == ("C01", "C02")
    assert path.read_text().splitlines()[0] == HEADER


def test_log_refuses_an_existing_file_unless_resuming(tmp_path):
    path = tmp_path / "captures.csv"
    with CaptureLog(path, with_std=False, with_temperature=False, with_times=False) as log:
        log.append(_row("C01"))
    with pytest.raises(CapturesError, match="already exists"):
        CaptureLog(path, with_std=False, with_temperature=False, with_times=False)
    with open(path, "a") as f:
        f.write("C02,1,2")  # and a torn last line
    before = path.read_bytes()
    with pytest.raises(CapturesError, match="header is not the one this log writes"):
        CaptureLog(path, resume=True)  # with the default (std, temperature, times) columns
    assert path.read_bytes() == before  # a refused file is left exactly as it was


def test_resume_after_a_crash_drops_the_half_written_row(tmp_path):
    path = tmp_path / "captures.csv"
    opts = {"with_std": False, "with_temperature": False, "with_times": False}
    with CaptureLog(path, **opts) as log:
        log.append(_row("C01"))
        log.append(_row("C02"))
    with open(path, "a") as f:
        f.write("C03,30.0,-20.0,33")  # the crash: a row cut short
    log = CaptureLog(path, resume=True, **opts)
    assert log.dropped_partial_line and log.pose_ids == ["C01", "C02"]
    log.append(_row("C03"))
    log.close()
    assert read_captures(path).pose_ids == ("C01", "C02", "C03")


def test_resume_after_a_crash_in_the_header(tmp_path):
    path = tmp_path / "captures.csv"
    path.write_text("pose,azimuth_d")
    with CaptureLog(
        path, resume=True, with_std=False, with_temperature=False, with_times=False
    ) as log:
        assert log.dropped_partial_line and log.pose_ids == []
        log.append(_row("C01"))
    assert read_captures(path).pose_ids == ("C01",)


def test_sample_log_keeps_every_sample_with_its_pose(tmp_path):
    n = 4
    block = SampleBlock(
        counter=np.arange(65534, 65534 + n), acc=np.arange(3 * n, dtype=float).reshape(n, 3),
        mag=-np.arange(3 * n, dtype=float).reshape(n, 3),
        temperature_c=np.array([25.0, 25.01, np.nan, 25.02]),
        host_time_s=np.array([0.0, 0.01, 0.02, 0.03]), dropped=0,
    )
    path = tmp_path / "samples.csv"
    with SampleLog(path) as log:
        log.append("C01", block)
        log.append("C02", block)
    rows = list(csv.DictReader(path.open()))
    assert tuple(rows[0]) == SAMPLE_COLUMNS
    assert [r["pose"] for r in rows] == ["C01"] * n + ["C02"] * n
    assert rows[1]["counter"] == "65535" and rows[1]["acc_y"] == "4.0"
    assert rows[2]["temperature_c"] == ""  # a sample without a temperature frame
    with pytest.raises(CapturesError, match="already exists"):
        SampleLog(path)
