"""Trends across units: yields, capability and individuals charts against hand-worked
truth, and the numbers a run contributes taken from its record."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.records.stats import (
    RunPoint,
    capability,
    compute,
    individuals_chart,
    run_point,
    yields,
)


def _p(serial, status, t, procedure="eol", **kw):
    return RunPoint(f"2026010{t}-000000-abcdef", serial, procedure, status,
                    f"2026-01-0{t}T00:00:00Z", **kw)


def test_yields_count_units_by_their_first_and_last_verdict():
    points = [
        _p("PR-000001", "pass", 1),                      # first pass
        _p("PR-000002", "fail", 2), _p("PR-000002", "pass", 3),   # passed on rework
        _p("PR-000003", "error", 1), _p("PR-000003", "fail", 4),  # the error is no verdict
        _p("PR-000004", "aborted", 5),                   # a unit with no verdict yet
        _p("PR-000001", "pass", 6, procedure="verify"),  # not an EOL
    ]
    y = yields(points)
    assert (y.units, y.with_verdict, y.calibrated) == (4, 3, 2)
    assert (y.passed_first, y.passed_last) == (1, 2)
    assert y.first_pass_yield == pytest.approx(1 / 3) and y.final_yield == pytest.approx(2 / 3)
    assert (y.runs, y.not_concluded) == (6, 2)
    assert yields([]).first_pass_yield is None


def test_capability_against_one_and_two_sided_limits():
    values = [1.0, 2.0, 3.0, 4.0, 5.0]  # mean 3, sample sd √2.5
    sd = math.sqrt(2.5)
    one = capability(values, None, 9.0)
    assert (one.mean, one.cp) == (3.0, None) and one.cpk == pytest.approx(6.0 / (3 * sd))
    two = capability(values, -6.0, 6.0)
    assert two.cp == pytest.approx(12.0 / (6 * sd)) and two.cpk == pytest.approx(3.0 / (3 * sd))
    assert capability([1.0], None, 2.0).cpk is None and capability([2.0, 2.0], 0, 3).cpk is None
    # a normal process centred at a third of the limit: Cpk within the sampling error of truth
    rng = np.random.default_rng(1)
    c = capability(list(rng.normal(1.0, 0.5, 20000)), -3.0, 3.0)
    assert c.cp == pytest.approx(2.0, rel=0.02) and c.cpk == pytest.approx(4 / 3, rel=0.02)


def test_individuals_chart_limits_from_the_moving_range_and_what_lies_beyond():
    values = [10.0, 12.0, 11.0, 13.0, 12.0, 30.0]
    chart = individuals_chart(values, [f"r{i}" for i in range(6)])
    mr = np.mean(np.abs(np.diff(values)))
    assert chart.centre == pytest.approx(np.mean(values))
    assert chart.sigma == pytest.approx(mr / 1.128)
    assert chart.ucl == pytest.approx(np.mean(values) + 3 * mr / 1.128)
    assert chart.out_of_control == (5,)  # 30 lies beyond the UCL of 27.4
    steady = individuals_chart([10.0, 10.1] * 10 + [11.0])
    assert steady.out_of_control == (20,)
    assert individuals_chart([]).centre is None and individuals_chart([1.0]).ucl is None


def _record(serial="PR-000001", az=0.02, started="2026-01-01T00:00:00Z"):
    return {
        "run_id": "20260101-000000-abcdef", "procedure": "eol", "status": "pass",
        "started_at": started, "probe": {"serial": serial},
        "steps": [
            {"name": "identify", "data": {"acc_counts_per_g": 10000, "mag_counts_per_ut": 200}},
            {"name": "verify", "measurements": [
                {"name": "max_az_err_deg", "value": az, "unit": "deg", "low": None, "high": 1.5,
                 "outcome": "pass"},
                {"name": "poses_captured", "value": 2, "unit": "poses"}],
             "data": {"limits": {"azimuth_deg": 1.5, "inclination_deg": 0.1},
                      "poses": [{"az_err_deg": az, "inc_err_deg": 0.01},
                                {"az_err_deg": -az / 2, "inc_err_deg": None}]}},
        ],
    }


COEFFICIENTS = {
    "accelerometer": {"bias": [1.0, 2.0, 3.0]}, "magnetometer": {"bias": [4.0, 5.0, 6.0]},
    "reference": {"dip_deg": 58.0, "total_field_ut": None},
    "fit": {"decomposition": {"accelerometer": {"sensitivity": [10100.0, 9900.0, 10000.0],
                                                "misalignment_deg": [3.0, 4.0, 0.0]}},
            "stand": {"estimated": True, "azimuth_zero_deg": 0.5, "azimuth_zero_se_deg": 0.01,
                      "inclination_zero_deg": -0.02}},
}


def test_a_run_contributes_its_errors_coefficients_and_stand_offsets():
    p = run_point(_record(), COEFFICIENTS)
    assert p.max_errors == {"max_az_err_deg": 0.02}
    assert p.pose_errors == {"az_err_deg": [0.02, -0.01], "inc_err_deg": [0.01]}
    assert p.limits["azimuth_deg"] == 1.5
    assert p.coefficients["acc bias z (counts)"] == 3.0
    assert p.coefficients["acc scale error x (%)"] == pytest.approx(1.0)
    assert p.coefficients["acc misalignment (°)"] == pytest.approx(5.0)
    assert "mag scale error x (%)" not in p.coefficients  # the field was normalised
    assert p.stand_offsets == {"azimuth zero (°)": 0.5, "inclination zero (°)": -0.02}
    assert run_point(_record(), None).coefficients == {}


def test_compute_orders_runs_in_time_and_charts_each_quantity():
    points = [run_point(_record(az=az, started=f"2026-01-0{i}T00:00:00Z"), COEFFICIENTS)
              for i, az in ((3, 0.03), (1, 0.01), (2, 0.02))]
    s = compute(points)
    az = next(m for m in s.max_errors if m.name == "max_az_err_deg")
    assert az.chart.values == (0.01, 0.02, 0.03)  # in time order
    assert az.capability.high == 1.5 and az.capability.n == 3
    pose = next(m for m in s.pose_errors if m.name == "az_err_deg")
    assert (pose.capability.low, pose.capability.high, pose.capability.n) == (-1.5, 1.5, 6)
    assert dict(s.stand_offsets)["azimuth zero (°)"].values == (0.5, 0.5, 0.5)
    doc = s.to_dict()
    assert doc["yields"]["units"] == 1 and doc["since"] == "2026-01-01T00:00:00Z"


def test_the_store_reads_each_run_for_the_trends_once_until_its_files_change(
    tmp_path, monkeypatch
):
    from rig.records import RecordStore
    from rig.records import store as store_module
    from rig.records.stats import run_point
    from rig.records.synthetic import make_runs

    store = RecordStore(tmp_path / "runs")
    ids = make_runs(store, 6, serials=3)
    reads = []
    real = store_module.read_run
    monkeypatch.setattr(store_module, "read_run", lambda p, **kw: reads.append(p) or real(p, **kw))

    first = store.eol_points()
    assert first == [run_point(r, c) for r, c in store.eol_runs()]  # the same points
    assert len(reads) == 12 and len(first) == 6  # eol_points and eol_runs: six each
    reads.clear()
    assert store.eol_points() == first and reads == []  # nothing changed: nothing read

    # a run filed again (e.g. reconciled) is read again, and only it
    files = store.new_run(store.load(ids[2]))
    files.dir = store.find(ids[2])
    assert first[2].status == "pass"
    files.record["status"] = "fail"
    files.save()
    reads.clear()
    again = store.eol_points()
    assert reads == [files.dir / "run.json"]
    assert again[2].status == "fail" and again[:2] == first[:2]
    # a run whose record is gone drops out
    (store.find(ids[4]) / "run.json").unlink()
    store.sync()
    assert [p.run_id for p in store.eol_points()] == [i for i in ids if i != ids[4]]


def test_a_point_the_index_keeps_reads_back_as_the_same_point():
    from rig.records.stats import point_of_text, point_text

    point = _p("PR-000001", "pass", 1, max_errors={"max_az_err_deg": 0.25},
               pose_errors={"az_err_deg": [0.1, -0.2]}, limits={"az_err_deg": 1.5},
               coefficients={"bias x": -1e-300, "scale": math.inf}, sequence=7,
               station="EOL-1", check_terms={"seat field x": 0.5},
               hard_iron_shift={"unit": "nT", "shift": [1.0, 2.0, 3.0],
                                "shift_covariance": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]})
    assert point_of_text(point_text(point)) == point
    nan = point_of_text(point_text(_p("PR-000001", "pass", 1, stand_offsets={"x": math.nan})))
    assert math.isnan(nan.stand_offsets["x"])
    for text in ("[]", '{"run_id": "x"}', "{", '{"run_id": "x", "what": 1}'):
        with pytest.raises((TypeError, ValueError)):
            point_of_text(text)


def test_a_new_process_reads_only_the_runs_whose_files_changed_since_the_index_kept_their_points(
    tmp_path, monkeypatch
):
    import sqlite3

    from rig.records import RecordStore, stats
    from rig.records import store as store_module
    from rig.records.synthetic import make_runs

    root = tmp_path / "runs"
    ids = make_runs(RecordStore(root), 6, serials=3)
    first = RecordStore(root).eol_points()
    reads = []
    real = store_module.read_run
    monkeypatch.setattr(store_module, "read_run", lambda p, **kw: reads.append(p) or real(p, **kw))

    # the next EOL's store (a new process): every point from the index, no record read
    assert RecordStore(root).eol_points() == first and reads == []

    # a run filed again, and another's coefficients rewritten: those two are read again
    store = RecordStore(root)
    files = store.new_run(store.load(ids[2]))
    files.dir = store.find(ids[2])
    files.record["status"] = "fail"
    files.save()
    coefficients = store.find(ids[3]) / "coefficients.json"
    assert first[3].coefficients
    coefficients.write_text("{", "utf-8")  # unreadable now: the run has no coefficients
    reads.clear()
    again = RecordStore(root).eol_points()
    assert sorted(reads) == sorted([files.dir / "run.json", coefficients.parent / "run.json"])
    assert again[2].status == "fail" and not again[3].coefficients
    assert again[:2] == first[:2] and again[4:] == first[4:]
    reads.clear()
    assert RecordStore(root).eol_points() == again and reads == []

    # the points another form of the point kept, or a row no rig wrote, are read again
    monkeypatch.setattr(stats, "POINT_FORM", stats.POINT_FORM + " and more")
    assert RecordStore(root).eol_points() == again and len(reads) == 6
    with sqlite3.connect(root / "runs.db") as con:
        con.execute("UPDATE points SET point = '[1, 2]' WHERE path LIKE ?", ("%" + ids[0],))
    reads.clear()
    assert RecordStore(root).eol_points() == again and len(reads) == 1
    reads.clear()
    assert RecordStore(root).eol_points() == again and reads == []

    # an index from before the kept points gains their table, and reads no record for it
    with sqlite3.connect(root / "runs.db") as con:
        con.execute("DROP TABLE points")
    reads.clear()
    assert [r.run_id for r in RecordStore(root).list(limit=10)] == list(reversed(ids))
    assert reads == []
    assert RecordStore(root).eol_points() == again and len(reads) == 6

    # a run whose record is gone drops out, its kept point with it
    (store.find(ids[4]) / "run.json").unlink()
    RecordStore(root).sync()
    assert [p.run_id for p in RecordStore(root).eol_points()] == [i for i in ids if i != ids[4]]
    with sqlite3.connect(root / "runs.db") as con:
        assert con.execute("SELECT count(*) FROM points").fetchone() == (5,)


def test_cpk_carries_bissells_interval_and_is_not_judged_from_too_few_units():
    values = [1.0, 2.0, 3.0, 4.0, 5.0]
    c = capability(values, None, 9.0)
    half = 1.959964 * math.sqrt(1 / 45 + c.cpk**2 / 8)
    assert (c.cpk_low, c.cpk_high) == (pytest.approx(c.cpk - half), pytest.approx(c.cpk + half))
    assert c.units == 5 and not c.enough
    assert capability(values * 5, None, 9.0).enough  # 25 values, one unit each
    assert not capability(values * 5, None, 9.0, units=3).enough  # 25 poses of 3 units
    # the interval covers the true Cpk about 95 % of the time (normal, n = 30)
    rng = np.random.default_rng(7)
    true_cpk = (3.0 - 1.0) / (3 * 0.5)
    covered = 0
    for _ in range(400):
        d = capability(list(rng.normal(1.0, 0.5, 30)), None, 3.0)
        covered += d.cpk_low <= true_cpk <= d.cpk_high
    assert 0.91 <= covered / 400 <= 0.99


def test_control_limits_stop_where_the_quantity_does():
    values = [0.001, 0.02, 0.002, 0.03, 0.001]  # wide moving range: centre − 3σ̂ < 0
    free = individuals_chart(values)
    bounded = individuals_chart(values, lower_bound=0.0)
    assert free.lcl < 0 and bounded.lcl == 0.0 and bounded.ucl == free.ucl


def _run(i, inc, limit, serial=None):
    record = _record(serial or f"PR-{i:06d}", started=f"2026-01-{i:02d}T00:00:00Z")
    record["run_id"] = f"202601{i:02d}-000000-abcdef"
    verify = record["steps"][1]
    verify["measurements"] = [{"name": "max_inc_err_deg", "value": inc, "unit": "deg",
                               "low": None, "high": limit, "outcome": "pass"}]
    verify["data"]["limits"] = {"inclination_deg": limit}
    verify["data"]["poses"] = [{"inc_err_deg": inc}, {"inc_err_deg": -inc}]
    return run_point(record, None)


def test_each_run_is_judged_against_its_own_limits_and_a_change_is_marked():
    # three runs judged against ±0.005°, then the limit opened to ±0.1°
    points = [_run(1, 0.004, 0.005), _run(2, 0.006, 0.005), _run(3, 0.003, 0.005),
              _run(4, 0.02, 0.1), _run(5, 0.03, 0.1)]
    s = compute(points)
    inc = next(m for m in s.max_errors if m.name == "max_inc_err_deg")
    assert inc.chart.limits == (0.005, 0.005, 0.005, 0.1, 0.1)
    assert inc.chart.beyond_limit == (1,)  # 0.006 > its own 0.005; 0.02 is inside 0.1
    assert inc.chart.limit_changes == (3,)
    assert inc.chart.lcl >= 0.0  # a largest error is never negative
    # capability against the latest limit, of the runs judged against it only
    assert inc.capability.high == 0.1 and inc.capability.n == 2
    assert inc.capability.other_limits == 3 and inc.capability.units == 2
    pose = next(m for m in s.pose_errors if m.name == "inc_err_deg")
    assert pose.capability.n == 4 and pose.capability.other_limits == 3
    from rig.records.stats import pooled_pose_errors
    assert sorted(pooled_pose_errors(points)["inc_err_deg"]) == [-0.03, -0.02, 0.02, 0.03]
    doc = s.to_dict()["max_errors"][0]
    assert doc["chart"]["limit_changes"] == [3] and doc["capability"]["enough"] is False
def test_run_rules_name_the_chart_the_rule_and_the_runs_since_the_shift():
    ids = [f"r{i:02d}" for i in range(30)]
    rng = np.random.default_rng(3)
    values = list(rng.normal(0.0, 1.0, 20)) + list(rng.normal(4.0, 1.0, 10))
    chart = individuals_chart(values, ids, name="acc bias x (counts)")
    sustained = [s for s in chart.signals if s.sustained and s.side == "high"]
    assert sustained, chart.signals
    first = min(int(s.since_run[1:]) for s in sustained)
    assert 18 <= first <= 22  # dated back to where the values crossed to the high side
    assert all(s.chart == "acc bias x (counts)" and s.run_ids[-1] == "r29" for s in sustained)
    assert f"rule {sustained[0].rule}" in sustained[0].message
    # rule 4 alone: eight in a row just above the centre, none beyond 1σ
    flat = individuals_chart([0.0, 1.0] * 10 + [0.6] * 8, [f"s{i}" for i in range(28)])
    assert {s.rule for s in flat.signals} == {4}
    assert flat.signals[0].since_run == "s19"  # s19 (1.0) is above the centre (0.53) too
    assert individuals_chart([1.0] * 5).signals == ()  # no spread: no rule applies


def _rules_by_definition(chart):
    """Each rule and side's first window as the rule reads (rig.records.stats.RUN_RULES):
    (rule, side, first run dated back, the runs that fired)."""
    from rig.records.stats import RUN_RULES

    z = [(v - chart.centre) / chart.sigma for v in chart.values]
    out = []
    for rule, window, need, beyond, _ in RUN_RULES:
        for side, sign in (("high", 1.0), ("low", -1.0)):
            for end in range(window - 1, len(z)):
                part = [sign * v for v in z[end - window + 1 : end + 1]]
                hits = [i for i, v in enumerate(part) if v > beyond]
                fires = len(hits) >= need and (rule != 1 or part[-1] > beyond)
                if fires:
                    first = end - window + 1 + hits[0]
                    while first > 0 and sign * z[first - 1] > 0:
                        first -= 1
                    out.append((rule, side, chart.run_ids[first],
                                tuple(chart.run_ids[end - window + 1 + i] for i in hits)))
                    break
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from([-3.5, -2.5, -1.5, -0.5, 0.0, 0.5, 1.5, 2.5, 3.5]),
                min_size=0, max_size=40),
       st.floats(0.1, 2.0))
def test_the_run_rules_fire_where_their_definition_does(levels, scale):
    values = [v * scale for v in levels]
    chart = individuals_chart(values, [f"r{i:02d}" for i in range(len(values))])
    if chart.sigma is None or not chart.sigma > 0:
        assert chart.signals == ()
        return
    assert [(s.rule, s.side, s.since_run, tuple(s.fired)) for s in chart.signals] == \
        _rules_by_definition(chart)


def _seat_points(shift_counts, before=30, after=10, spread=946.0, seed=0):
    """EOL runs whose magnetometer biases are those of random probes (uniform, the sim's
    spread), plus a seat field's ``shift_counts`` on every axis from run ``before`` on."""
    rng = np.random.default_rng(seed)
    points = []
    for i in range(before + after):
        bias = rng.uniform(-1.0, 1.0, 3) * spread * math.sqrt(3)
        if i >= before:
            bias = bias + shift_counts
        coefficients = {f"mag bias {a} (counts)": float(b)
                        for a, b in zip("xyz", bias, strict=True)}
        points.append(RunPoint(f"run{i:03d}", f"PR-{i:06d}", "eol", "pass",
                               f"2026-01-01T00:{i // 60:02d}:{i % 60:02d}Z",
                               coefficients=coefficients))
    return points


def test_a_seat_field_after_qualification_warns_within_ten_probes_naming_the_run():
    # 1.5 σ of the probes' own bias spread (946 counts: about 7 µT at 200 counts/µT)
    for seed in range(5):
        stats = compute(_seat_points(1.5 * 946.0, seed=seed))
        assert stats.seat_warning is not None, seed
        since = stats.seat_warning.split("since run ")[1].split(" ")[0]
        assert 27 <= int(since[3:]) <= 31, stats.seat_warning
        assert "qualify the station" in stats.seat_warning
        seat = [s for s in stats.signals if s.rule == 0]
        assert seat and seat[0].run_ids[-1] == "run039"
    quiet = [compute(_seat_points(0.0, seed=s)).seat_warning for s in range(20)]
    assert sum(w is not None for w in quiet) <= 1
    assert "seat_warning" in compute(_seat_points(0.0)).to_dict()


def test_the_seat_shift_is_the_largest_two_sample_statistic_by_its_definition():
    from rig.records.stats import SEAT_CHARTS, SEAT_MIN_RUNS, seat_shift, seat_signal

    for seed, shift in ((0, 1.5 * 946.0), (1, 2.0 * 946.0), (2, 0.0)):
        points = _seat_points(shift, seed=seed)
        charts = {name: individuals_chart([p.coefficients[name] for p in points],
                                          [p.run_id for p in points]) for name in SEAT_CHARTS}
        z = [np.array(charts[name].values) / charts[name].sigma for name in SEAT_CHARTS]
        n = len(points)
        t = {start: sum((a[start:].mean() - a[:start].mean()) ** 2 for a in z)
             / (1 / (n - start) + 1 / start)
             for start in range(SEAT_MIN_RUNS, n - SEAT_MIN_RUNS + 1)}
        found = seat_shift(charts)
        in_compute = next((s for s in compute(points).signals if s.rule == 0), None)
        assert seat_signal(points) == found == in_compute
        if found is not None:
            assert found.since_run == points[max(t, key=t.get)].run_id
    assert seed == 2 and found is None  # no shift: nothing found


def test_the_stats_page_shows_the_seat_warning_and_the_signals():
    from rig.daemon.stats_page import render

    page = render(compute(_seat_points(2.0 * 946.0)), "station-1", {}, None, None)
    assert "the seat may be magnetised since run run0" in page and "qualify the station" in page
    assert "Signals of the run rules" in page
    assert "seat may be magnetised" not in render(compute(_seat_points(0.0, seed=2)),
                                                   "station-1", {}, None, None)


def test_the_seat_watch_reads_the_records_since_the_last_qualification(tmp_path):
    import dataclasses
    import json
    from datetime import UTC, datetime

    from rig.config import StationConfig
    from rig.records import RecordStore
    from rig.records.seat_watch import seat_warning
    from rig.records.synthetic import make_runs

    config = dataclasses.replace(StationConfig(), records_dir=tmp_path / "runs")
    store = RecordStore(config.records_dir)
    make_runs(store, 30, serials=30)
    assert seat_warning(config) is None
    later = make_runs(store, 10, serials=30, seed=1, start=datetime(2026, 12, 2, 6, tzinfo=UTC))
    for run_id in later:  # a seat field of 2.5 µT in the probe's frame: 500 counts each axis
        path = store.find(run_id) / "coefficients.json"
        doc = json.loads(path.read_text())
        doc["magnetometer"]["bias"] = [b + 500.0 for b in doc["magnetometer"]["bias"]]
        path.write_text(json.dumps(doc))
    warning = seat_warning(config)
    assert warning is not None and warning.endswith("qualify the station")
    assert f"since run {later[0]}" in warning


def test_a_signal_names_the_runs_that_make_it_not_every_later_one():
    # 19 runs about 0, then 4 of 5 beyond 1σ high (r20, r21, r23, r24), then 10 more runs
    values = [0.3, -0.3] * 10 + [3.0, 3.0, -0.2, 3.0, 3.0] + [0.3, -0.3] * 5
    ids = [f"r{i:02d}" for i in range(len(values))]
    chart = individuals_chart(values, ids, name="acc bias x (counts)")
    rule3 = next(s for s in chart.signals if s.rule == 3 and s.side == "high")
    assert set(rule3.fired) == {"r20", "r21", "r23", "r24"}
    assert "at runs r20, r21, r23, r24" in rule3.message
    assert "r34" not in rule3.message and "(15 runs)" not in rule3.message


def test_an_error_runs_rolled_back_coefficients_are_not_the_process_output():
    doc = {"accelerometer": {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "bias": [1, 2, 3]},
           "magnetometer": {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "bias": [4, 5, 6]}}
    record = {"run_id": "20261213-101010-abcdef", "procedure": "eol", "started_at": "x",
              "steps": [], "summary": {}}
    assert run_point({**record, "status": "pass"}, doc).coefficients
    assert run_point({**record, "status": "fail"}, doc).coefficients  # refused, charted
    for status in ("error", "aborted"):
        assert run_point({**record, "status": status}, doc).coefficients == {}
