import re

from rig import report


def _record(status="fail"):
    poses = [
        {"pose": "V01", "azimuth_deg": 0, "inclination_deg": -90, "toolface_deg": 0,
         "inc_err_deg": 0.01, "tf_err_deg": None, "az_err_deg": None},
        {"pose": "V02", "azimuth_deg": 90, "inclination_deg": -60, "toolface_deg": 0,
         "inc_err_deg": -0.02, "tf_err_deg": 0.1, "az_err_deg": 2.5},
    ]
    return {
        "run_id": "20261213-101010-abcdef", "procedure": "eol", "status": status,
        "probe": {"serial": "PR-000042"}, "station": {"name": "sim"},
        "error": {"type": "X", "message": "azimuth <out> of limits"},
        "steps": [{"name": "verify", "status": "fail", "duration_s": 12.0, "error": None,
                   "data": {"poses": poses, "limits": {"inclination_deg": 0.1,
                                                        "azimuth_deg": 1.5,
                                                        "toolface_deg": 0.5}}}],
        "summary": {"max_az_err_deg": 2.5, "cycle_time_s": 150.2},
        "timing_s": {"moves": 100.0, "settling": 20.0, "sampling": 30.0},
    }


def test_report_shows_verdict_plots_and_failing_cells():
    page = report.render(_record(), {
        "accelerometer": {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "bias": [1, 2, 3],
                          "unit": "g"},
        "method": "two-stage", "reference": {"dip_deg": 58.0, "total_field_ut": 52.0},
    })
    assert ">FAIL<" in page and "PR-000042" in page
    assert page.count("<svg") == 3  # INC, AZ and TF charts
    assert "azimuth &lt;out&gt; of limits" in page  # escaped, never raw HTML from a record
    # the AZ bar of V02 is outside ±1.5 and drawn red; the skipped V01 says n/a
    assert re.search(r'fill="#b3261e"><title>V02: \+2\.5000', page)
    assert "n/a" in page
    assert '<span class="fail">2.5000</span>' in page
    assert "Where the stand time went" in page and "67 %" in page


def test_chart_clamps_large_errors_into_the_plot():
    svg = report.error_chart("t", ["a", "b"], [100.0, -0.01], 0.1, "°")
    heights = [float(h) for h in re.findall(r'height="([0-9.]+)" fill="#(?:b3261e|1b7f3b)"', svg)]
    assert max(heights) <= 220
