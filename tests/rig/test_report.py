"""The report a quality department archives per unit: reason, identities, limits, plots
with their limit lines, the coefficients in words; self-contained and escaped."""

import itertools
import re

from rig import charts, report
from rig.charts import HLine, Series


def _record(status="fail"):
    poses = [
        {"pose": "V01", "azimuth_deg": 0, "inclination_deg": -90, "toolface_deg": 0,
         "inc_err_deg": 0.01, "tf_err_deg": None, "az_err_deg": None, "gravity_err_g": 0.0001,
         "field_err_fraction": 0.002, "dip_err_deg": 0.01, "pass": True},
        {"pose": "[/V02]", "azimuth_deg": 90, "inclination_deg": -60, "toolface_deg": 0,
         "inc_err_deg": -0.02, "tf_err_deg": 0.1, "az_err_deg": 2.5, "gravity_err_g": -0.0002,
         "field_err_fraction": 0.001, "dip_err_deg": -0.02, "pass": False},
    ]
    limits = {"inclination_deg": 0.1, "azimuth_deg": 1.5, "toolface_deg": 0.5,
              "gravity_g": 0.005, "field_fraction": 0.01, "dip_deg": 0.5,
              "azimuth_max_inclination_deg": 80.0}
    return {
        "run_id": "20261213-101010-abcdef", "procedure": "eol", "status": status,
        "probe": {"serial": "PR-000042", "firmware": "2.4.1", "device_name": "INC-3AM"},
        "host": "station-pc-<7>", "operator": "ann",
        "station": {"name": "EOL-1", "config": "/etc/rig/station.toml",
                    "config_sha256": "ab" * 32},
        "stand": {"map": "RS-3", "firmware": "2.3", "endpoint": "modbus-tcp 10.0.0.5:502",
                  "device_id": 1},
        "error": None,
        "steps": [
            {"name": "identify", "status": "pass", "duration_s": 0.2, "error": None,
             "data": {"active_slot": 1, "active_sequence": 4, "active_crc": "0x1234ABCD",
                      "acc_counts_per_g": 10000, "mag_counts_per_ut": 200}},
            {"name": "capture", "status": "pass", "duration_s": 90.0, "error": None,
             "data": {"pose_set": "calibration", "poses": 24, "pose_set_sha256": "cd" * 32}},
            {"name": "verify", "status": "fail", "duration_s": 12.0, "error": None,
             "measurements": [{"name": "max_az_err_deg", "value": 2.5, "unit": "deg",
                               "low": None, "high": 1.5, "outcome": "fail"}],
             "data": {"poses": poses, "limits": limits, "pose_set": "validation",
                      "pose_set_sha256": "ef" * 32, "max_dip_err_deg": 0.02,
                      "failures": ["pose V02: AZ error +2.5° outside ±1.5°"]}},
        ],
        "summary": {"max_az_err_deg": 2.5, "cycle_time_s": 150.2,
                    "coefficients_written": False},
        "timing_s": {"moves": 100.0, "settling": 20.0, "sampling": 30.0},
        "prompts": [{"message": "Seat the probe [now]", "answer": "seated", "by": "terminal",
                     "outcome": "answered", "step": "capture"}],
        "versions": {"rig": "0.1.0"},
    }


COEFFICIENTS = {
    "accelerometer": {"matrix": [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 1e-4]], "bias": [1, 2, 3],
                      "unit": "g"},
    "magnetometer": {"matrix": [[5e-3, 0, 0], [0, 5e-3, 0], [0, 0, 5e-3]], "bias": [0, 0, 0],
                     "unit": "uT"},
    "method": "two-stage", "reference": {"dip_deg": 58.0, "total_field_ut": 52.0},
    "fit": {
        "method": "two-stage", "poses": 2, "residuals": {"rms_inc_err_deg": 0.004},
        "standard_errors": {"accelerometer": {"bias": [0.1, 0.1, 0.1]}},
        "decomposition": {"accelerometer": {
            "sensitivity": [10100.0, 9900.0, 10000.0],
            "nonorthogonality_deg": [0.1, -0.2, 0.3], "misalignment_deg": [1.0, 2.0, 3.0],
            "standard_errors": {"sensitivity": [1.0, 1.0, 1.0],
                                "nonorthogonality_deg": [0.01, 0.01, 0.01],
                                "misalignment_deg": [0.02, 0.02, 0.02]}}},
        "per_pose": {"pose": ["C01", "C02"], "inc_err_deg": [0.001, -0.002],
                     "tf_err_deg": [0.0, 0.001], "az_err_deg": [0.01, -0.01]},
    },
}


def test_the_report_is_what_gets_archived_per_unit():
    page = report.render(_record(), COEFFICIENTS)
    assert 'class="verdict v-fail">FAIL<' in page
    # the reason in words, and what to do with the unit
    assert "azimuth error +2.5° at pose [/V02] exceeds ±1.5°" in page
    assert "set the probe aside for rework" in page
    # identities: probe model and firmware, host, stand, config and pose sets with hashes
    for text in ("INC-3AM · firmware 2.4.1", "station-pc-&lt;7&gt;", "RS-3 · firmware 2.3",
                 "/etc/rig/station.toml", "ab" * 32, "calibration (24 poses)",
                 "validation (2 poses)", "slot A, sequence 4, CRC 0x1234ABCD"):
        assert text in page, text
    # the limits table has |G|, |B| and dip; the per-pose table their columns and a verdict
    for text in ("|G| − 1 g", "(|B| − F) / F", "dip", "|G| err mg", "|B| err %", "dip err °"):
        assert html_escaped(text) in page, text
    assert '<span class="fail">FAIL</span>' in page and '<span class="pass">pass</span>' in page
    # the coefficients people read: scale %, non-orthogonality, misalignment with errors
    assert "scale error vs nominal 10000 (%)" in page and "+1.000 ± 0.010" in page
    assert "+1.0000 ± 0.0200" in page and "non-orthogonality" in page
    assert "Seat the probe [now]" in page
    # no code names or Python booleans shown to people
    assert "max_az_err_deg" not in page and "True" not in page and "False" not in page
    # self-contained: nothing loaded from outside, no scripts
    assert "<script" not in page and "http" not in page.replace("http://www.w3.org/2000/svg", "")
    assert "@page { size: A4" in page and "@media print" in page


def html_escaped(text):
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def test_charts_always_show_their_limit_lines():
    # errors far inside the limit: the axis still reaches past ±limit
    svg = charts.bars("t", ["a", "b"], [0.001, -0.002], 0.1, "°")
    assert "+0.1° limit" in svg and "−0.1° limit" in svg
    ticks = [float(t) for t in re.findall(r'text-anchor="end" fill="#1d1f21">(-?[0-9.]+)<', svg)]
    assert max(ticks) >= 0.1 and min(ticks) <= -0.1
    # and errors far outside are clipped into the plot, drawn red
    svg = charts.bars("t", ["a", "b"], [100.0, -0.01], 0.1, "°")
    heights = [float(h) for h in re.findall(r'height="([0-9.]+)" fill="#(?:b3261e|1b7f3b)"', svg)]
    assert max(heights) <= 230 and 'fill="#b3261e"><title>a: +100' in svg


def test_a_run_without_verification_still_reports_its_reason():
    record = {"run_id": "20261213-101010-abcdef", "procedure": "identify", "status": "error",
              "error": {"type": "BadInput", "message": "probe <PR-1> [x]", "exit_code": 2},
              "steps": [], "summary": {}}
    page = report.render(record)
    assert "probe &lt;PR-1&gt; [x]" in page and "ERROR" in page and "<svg" not in page


def test_every_state_mark_is_in_the_certificates_head_and_on_every_page():
    record = _record("pass")
    record["steps"][2]["status"] = "pass"
    page = report.render(record, COEFFICIENTS)
    assert "@top-center" not in page and "UNDER REVIEW" not in page
    record["release"] = {"state": "awaiting", "trail": []}
    record["suspect"] = {"state": "open", "check_run": "20261214-080000-abcdef",
                         "reason": "the seat's field changed by 300 nT <b>"}
    page = report.render(record, COEFFICIENTS)
    head = page.split("<div class=cert>", 1)[1].split("</div></div>", 1)[0]
    # one mechanism for every state: each mark in the head, all of them on every page
    assert "AWAITING RELEASE: not valid until a second person releases it" in head
    assert ("UNDER REVIEW: the station&#x27;s check (run 20261214-080000-abcdef) failed "
            "after this calibration: the seat&#x27;s field changed by 300 nT &lt;b&gt;") in head
    assert '@top-center { content: "AWAITING RELEASE · UNDER REVIEW"' in page
    record["suspect"]["state"] = "cleared"
    assert "UNDER REVIEW" not in report.render(record, COEFFICIENTS)


def test_a_checks_report_says_what_it_found_and_what_it_put_under_review():
    record = {
        "run_id": "20261214-080000-abcdef", "procedure": "check", "status": "fail",
        "probe": {"serial": "PR-000900"}, "station": {"name": "EOL-1"},
        "steps": [{"name": "check", "status": "fail", "measurements": [
            {"name": "seat_field_change_nt", "value": 301.0, "unit": "nT", "low": None,
             "high": 50.0, "outcome": "fail"}], "data": {"filed": "/r/q/checks/x.json"}}],
        "summary": {"check": {"action": "find what magnetised the seat <now>",
                              "suspects": ["20261213-101010-abcdef"]}},
    }
    page = report.render(record)
    assert "The station&#x27;s intermediate check" in page
    assert "change of the seat&#x27;s magnetic field since the qualification" in page
    assert "find what magnetised the seat &lt;now&gt;" in page
    assert "under review: 20261213-101010-abcdef" in page


def test_the_labels_of_close_lines_do_not_overlap():
    # a control chart's UCL, centre and LCL a pixel apart, and a limit beside them
    lines = [HLine(1.000, "UCL"), HLine(0.999, "centre"), HLine(0.998, "LCL"),
             HLine(1.0005, "limit")]
    svg = charts.plot("c", [Series("v", [0, 1, 2], [0.0, 1.0, 2.0])], x_label="x",
                      y_label="y", lines=lines)
    ys = sorted(float(y) for y in re.findall(r'<text x="[0-9.]+" y="([0-9.]+)" '
                                             r'font-size="9.5"', svg))
    assert len(ys) == 4
    assert all(b - a >= 11.0 for a, b in itertools.pairwise(ys)), ys


def test_a_sweeps_report_draws_its_trace_with_the_tours_and_its_time_against_the_bound():
    from rig.report.studies import thermal_section

    points = [[t, -10.0 + t / 30.0 if t else None, -12.0 + t / 28.0, "heat"]
              for t in range(0, 4801, 20)]
    tours = [{"role": "calibration", "t_start_s": 60.0 * k, "t_end_s": 60.0 * k + 55.0,
              "poses": 24, "min_c": 0.0, "max_c": 2.0} for k in range(1, 70)]
    tours.insert(30, {"role": "validation", "t_start_s": 2500.0, "t_end_s": 2520.0,
                      "poses": 8, "min_c": 73.2, "max_c": 73.9})
    record = {"procedure": "thermal", "steps": [], "summary": {"thermal": {
        "method": "sweep", "chamber_s": 4516.0, "bound_s": 2970.0, "over_bound": 1.521,
        "rate_c_per_min": 5.0, "max_heat_c_per_min": 5.0, "max_cool_c_per_min": 2.0,
        "turns_s": [1364.0, 3685.0], "probe_range_c": [-10.05, 150.45], "rows": 1855,
        "tours": tours,
        "trace": {"columns": ["t_s", "probe_c", "air_c", "phase"], "points": points}}}}
    html = thermal_section(record)
    chart = html[html.index("<svg"):html.index("</svg>")]
    assert "Temperatures of the sweep and its tours" in chart
    # the air and the probe as lines, the validation tour a segment; the calibration tours
    # a point where each begins and ends, each saying which it is
    assert chart.count("<polyline") == 3
    assert "validation tour 1: 8 poses, 2500 … 2520 s, 73.20 … 73.90 °C" in chart
    assert chart.count("<title>calibration tour ") == 2 * 69
    assert "bound 50 min" in chart and "turned up" in chart and "turned down" in chart
    assert ("chamber time 4516 s (1.25 h) against a bound of 2970 s (0.82 h" in html
            and "ratio 1.521" in html and "69 calibration tours and 1 validation tour<" in html)
    # the tours lie along the probe's temperature: the validation tour starts on its line
    lines = re.findall(r'<polyline points="([^"]*)" fill="none" stroke="([^"]*)"', chart)
    probe = lines[1][0].split()
    validation = next(v for v, colour in lines if colour == charts.PALETTE[1]).split()
    assert validation[0] in probe
    assert thermal_section({**record, "summary": {"thermal": {"method": "sweep"}}}).count(
        "<svg") == 0  # no trace, no chart (and no error)
