"""Hostile and careless input — captures files, coefficients.json, station.toml, serials,
run ids — gets a clear error naming what and where (exit 2), never a traceback, and never
a number that is not one (issue 12, findings L1–L9)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from calib import bench
from calib.model import CoefficientsFormatError, ProbeCoefficients
from calib.synthetic import draw_probe_truth
from procedures.posesets import load_pose_set
from rig import captures as caps
from rig import config
from rig.captures import CaptureRow, Captures, CapturesError, parse_captures, write_captures
from rig.cli import app
from rig.devices import validate_serial
from rig.errors import BadInput, ConfigError
from rig.records import validate_run_id

runner = CliRunner()
HEADER = "pose,azimuth_deg,inclination_deg,toolface_deg,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z,samples"


def row(**cells):
    values = {"pose": "P", "azimuth_deg": "0", "inclination_deg": "0", "toolface_deg": "0",
              "acc_x": "1", "acc_y": "2", "acc_z": "3", "mag_x": "4", "mag_y": "5", "mag_z": "6",
              "samples": "10"} | cells
    return HEADER + "\n" + ",".join(values.values()) + "\n"


@pytest.mark.parametrize(
    ("cells", "message"),
    [
        ({"samples": str(2**63)}, r"samples: 9223372036854775808 is outside"),
        ({"samples": "1e300"}, r"samples: 1e300 is outside"),
        ({"acc_x": "1e300"}, r"acc_x: 1e300 is outside -2147483648 … 2147483648"),
        ({"acc_x": "1e999"}, r"acc_x: 1e999 is outside"),
        ({"azimuth_deg": "1_000"}, r"azimuth_deg: '1_000' is not a number"),
        ({"acc_y": "١٢٣"}, r"acc_y: '١٢٣' is not a number"),
        ({"acc_z": "１２"}, r"acc_z: '１２' is not a number"),
        ({"samples": "0x10"}, r"samples: '0x10' is not a number"),
        ({"mag_x": "-inf"}, r"mag_x: '-inf' is not a finite number"),
        ({"mag_y": "7" * 5000}, r"mag_y: 7777777777.*\(5000 characters\) is outside"),
    ],
)
def test_captures_take_only_plain_finite_numbers_in_range(cells, message):
    with pytest.raises(CapturesError, match=r"line 2 \(pose 'P'\): " + message):
        parse_captures(row(**cells))


def test_a_quoted_field_over_the_csv_limit_is_a_clear_error():
    text = row(pose='"' + "x" * 200_000 + '"')
    with pytest.raises(CapturesError, match=r"not a CSV file the station reads.*field larger"):
        parse_captures(text)


def test_a_captures_file_over_the_bounds_is_refused_before_parsing(tmp_path, monkeypatch):
    path = tmp_path / "captures.csv"
    path.write_text(HEADER + "\n" + row().split("\n")[1] * 0 + "".join(
        row(pose=f"P{i}").split("\n")[1] + "\n" for i in range(50)))
    monkeypatch.setattr(caps, "MAX_FILE_BYTES", 1000)
    with pytest.raises(CapturesError, match="more than 0 MiB, larger than any captures file"):
        caps.read_captures(path)
    monkeypatch.setattr(caps, "MAX_FILE_BYTES", 10**6)
    monkeypatch.setattr(caps, "MAX_ROWS", 20)
    with pytest.raises(CapturesError, match="line 22: more than 20 poses"):
        caps.read_captures(path)


def _coefficients_doc():
    rng = np.random.default_rng(1)
    truth = draw_probe_truth(rng)
    return truth.coefficients(58.0, 52.0, serial="PR-000123").to_dict()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["accelerometer"].update(bias=[True, 0, 0]), r"bias\[0\]: expected a number"),
        (lambda d: d["magnetometer"]["matrix"][1].__setitem__(2, False), r"matrix\[1\]\[2\]"),
        (lambda d: d["reference"].update(dip_deg=1e999), r"dip_deg: inf is outside -90 … 90"),
        (lambda d: d["reference"].update(dip_deg=91), r"dip_deg: 91 is outside"),
        (lambda d: d["reference"].update(dip_deg=10**400), r"dip_deg: .* is too large"),
        (lambda d: d["reference"].update(total_field_ut=-5), r"total_field_ut: -5 is outside"),
        (lambda d: d["probe"].update(serial="../../x"), r"probe.serial: .*PR-nnnnnn"),
        (lambda d: d["probe"].update(serial="PR-１２３４５６"), r"probe.serial: .*PR-nnnnnn"),
        (lambda d: d.update(method="x" * 1000), r"method: expected a method name"),
    ],
)
def test_coefficients_documents_are_checked_number_by_number(change, message):
    doc = _coefficients_doc()
    change(doc)
    with pytest.raises(CoefficientsFormatError, match=message):
        ProbeCoefficients.from_dict(doc)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[" * 100_000 + "]" * 100_000, "nested too deep"),
        ('{"format": ' + "9" * 5000 + "}", "not JSON the station reads"),
        (" " * (2 * 1024 * 1024), "larger than any coefficients document"),
    ],
)
def test_coefficients_json_that_is_no_document_is_a_clear_error(text, message):
    with pytest.raises(CoefficientsFormatError, match=message):
        ProbeCoefficients.from_json(text)


def test_calib_check_with_a_hostile_coefficients_file_exits_2_without_a_traceback(tmp_path):
    ps = load_pose_set("validation-16")
    rng = np.random.default_rng(3)
    acc, mag = bench.simulate(draw_probe_truth(rng), ps.as_array(), 58.0, 52.0, 2.0, 2.0, rng)
    cal = tmp_path / "val.csv"
    write_captures(cal, Captures.from_rows(
        CaptureRow(pid, pose, tuple(acc[i]), tuple(mag[i]), 100) for i, (pid, pose) in
        enumerate(ps)))
    for text in ("[" * 100_000, '{"format": ' + "9" * 5000 + "}",
                 json.dumps(_coefficients_doc() | {"reference": {"dip_deg": 1e999}})):
        coefficients = tmp_path / "c.json"
        coefficients.write_text(text.replace("Infinity", "1e999"))
        r = runner.invoke(app, ["calib", "check", str(cal), "--coefficients", str(coefficients)])
        assert r.exit_code == 2 and "Traceback" not in r.output, r.output
        assert f"{coefficients}:" in r.output


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("[stand]\ntimeout_s = nan", "stand.timeout_s: expected a finite number, got nan"),
        ("[daemon]\nprobe_poll_s = nan", "daemon.probe_poll_s: expected a finite number"),
        ("[limits]\ninclination_deg = inf", "limits.inclination_deg: expected a finite number"),
        ("[earth]\ndip_deg = -inf", "earth.dip_deg: expected a finite number"),
        ("[limits]\ndip_deg = 1e999", "limits.dip_deg: expected a finite number"),
        ("[sim.stand.faults]\nstall_at_deg = 1e300", "stall_at_deg: expected a value in"),
        ("[stand]\ntimeout_s = 99999999999999999999", "timeout_s: expected a number, got 9"),
        ("[sim.stand]\nseed = -1", "sim.stand.seed: expected a value in 0"),
        ("[sim.probe]\nserial = 'PR-１２３４５６'", "sim.probe.serial: expected a probe serial"),
        ("[stand.map.alarms]\n'²' = 'x'", "stand.map.alarms.²: expected a code"),
        ("x = " + "[" * 5000 + "]" * 5000, "not valid TOML: nested too deeply"),
        ("[daemon]\nallowed_hosts = ['a b']", r"daemon.allowed_hosts\[0\]: expected a host"),
    ],
)
def test_station_configs_refuse_what_no_setting_can_be(toml, message):
    with pytest.raises(ConfigError, match=message):
        config.loads(toml)


def test_a_station_file_that_is_not_utf8_or_too_big_is_a_clear_error(tmp_path):
    station = tmp_path / "station.toml"
    station.write_bytes(b'name = "\xff\xfe"\n')
    r = runner.invoke(app, ["config", "show", "--station", str(station)])
    assert r.exit_code == 2 and "not UTF-8 text (byte 8)" in r.output
    assert "Traceback" not in r.output
    station.write_bytes(b"#" * (config.MAX_FILE_BYTES + 1))
    with pytest.raises(ConfigError, match="not a station config"):
        config.load(station)


def test_a_records_dir_that_is_a_file_is_a_clear_error(tmp_path):
    (tmp_path / "runs").write_text("not a directory")
    station = tmp_path / "station.toml"
    station.write_text('records_dir = "runs"\n')
    for args in (["eol", "--sim"], ["runs", "list"], ["config", "show"]):
        r = runner.invoke(app, [*args, "--station", str(station)])
        assert r.exit_code == 2, (args, r.output)
        assert "records_dir" in r.output and "is not a directory" in r.output


@pytest.mark.parametrize("serial", ["PR-１２３４５６", "PR-١٢٣٤٥٦", "PR-12345６", "PR-12345"])
def test_serials_take_ascii_digits_only(serial):
    with pytest.raises(BadInput, match="PR-nnnnnn"):
        validate_serial(serial)


@pytest.mark.parametrize("run_id", ["２0261213-201244-1c2021", "20261213-٢01244-1c2021"])
def test_run_ids_take_ascii_digits_only(run_id):
    with pytest.raises(BadInput, match="YYYYMMDD-HHMMSS-xxxxxx"):
        validate_run_id(run_id)
