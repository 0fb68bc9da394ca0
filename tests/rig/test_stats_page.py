"""The /stats page tells the truth: each point against its own run's limit, the limit
change marked, every point naming its run, Cpk with its interval or "too few units", and
one label per tick."""

import re

from rig.daemon import stats_page
from rig.records.stats import compute, individuals_chart, pooled_pose_errors
from tests.rig.records.test_stats import _run


def _page(points):
    return stats_page.render(compute(points), "line 1", pooled_pose_errors(points), None, None)


def test_points_name_their_runs_and_are_drawn_against_their_own_limits():
    points = [_run(1, 0.004, 0.005), _run(2, 0.006, 0.005), _run(3, 0.02, 0.1)]
    page = _page(points)
    # every point: a tooltip naming its run and a link to its report
    for p in points:
        assert f'href="/api/runs/{p.run_id}/report"' in page
        assert f"<title>run {p.run_id} · " in page
    assert "0.006° · limit ≤ 0.005° · PAST ITS LIMIT" in page
    assert "limit ≤ 0.005 → ≤ 0.1" in page  # where the limit changed
    assert "<title>limit of each run</title>" in page  # the dashed step of the limits
    # the run past its own limit is red although it lies far inside the latest limit
    assert re.search(r'fill="#b3261e"><title>run 20260102-000000-abcdef', page)
    assert "too few units (3 &lt; 25): not judged" not in page  # 1 run with the latest limit
    assert "2 earlier runs judged against another limit left out" in page


def test_cpk_shows_its_interval_and_too_few_units():
    points = [_run(i, 0.01 + 0.001 * (i % 4), 0.1) for i in range(1, 7)]
    page = _page(points)
    assert re.search(r"Cpk <span class=\"few\">[0-9.]+ \(95 % CI [0-9.−-]+ … [0-9.]+\) · too few "
                     r"units \(6 &lt; 25\): not judged</span>", page)
    assert 'class="good"' not in page  # six units are never a green Cpk


def test_no_negative_lower_control_limit_on_a_largest_error():
    points = [_run(i, v, 0.1) for i, v in enumerate((0.001, 0.05, 0.001, 0.06, 0.001), 1)]
    page = _page(points)
    lcls = [float(x) for x in re.findall(r">LCL (-?[0-9.e-]+)<", page)]
    assert lcls and min(lcls) >= 0


def test_one_label_per_tick():
    # runs in the same minute, on one day and across days
    times = [f"2026-01-01T10:05:{s:02d}Z" for s in range(0, 12, 2)] + [
        "2026-01-02T08:00:00Z"] * 3
    chart = individuals_chart([1.0] * len(times), [str(i) for i in range(len(times))], times)
    labels = [label for _, label in stats_page._ticks(chart)]
    assert len(labels) == len(set(labels)) and labels == ["01-01 10:05", "01-02 08:00"]
    same_day = individuals_chart([1.0, 2.0], ["a", "b"], ["2026-01-01T10:05:00Z",
                                                            "2026-01-01T11:00:00Z"])
    assert [label for _, label in stats_page._ticks(same_day)] == ["10:05", "11:00"]


def test_a_long_chart_draws_its_latest_runs_against_the_limits_of_all_of_them():
    n = stats_page.CHART_RUNS + 700
    values = [0.0, 1.0] * (n // 2)
    values[100] = values[n - 3] = 50.0  # one out of control early, one among the latest
    limits = [10.0] * 900 + [20.0] * (n - 900)  # the limit changed among the drawn runs
    ids = [f"r{i:05d}" for i in range(n)]
    times = [f"2026-01-01T00:00:{i % 60:02d}Z" for i in range(n)]
    chart = individuals_chart(values, ids, times, lower_bound=0.0, limits=limits)
    shown = stats_page.latest(chart)
    skip = n - stats_page.CHART_RUNS
    assert shown.run_ids == chart.run_ids[skip:] and shown.values == chart.values[skip:]
    assert (shown.centre, shown.ucl, shown.lcl) == (chart.centre, chart.ucl, chart.lcl)
    assert [shown.run_ids[i] for i in shown.out_of_control] == [ids[n - 3]]
    assert [shown.run_ids[i] for i in shown.beyond_limit] == [ids[n - 3]]
    assert [shown.run_ids[i] for i in shown.limit_changes] == [ids[900]]
    assert shown.signals == chart.signals  # the run rules over all of them

    svg = stats_page.control_chart("max inclination error (°)", chart, "°")
    assert f"max inclination error (°): the last 500 of {n:,} runs" in svg
    assert f"/api/runs/{ids[skip]}/report" in svg and f"/api/runs/{ids[skip - 1]}/" not in svg
    assert "limit ≤ 10 → ≤ 20" in svg
    short = individuals_chart(values[:10], ids[:10])
    assert stats_page.latest(short) is short
    assert "the last" not in stats_page.control_chart("x (°)", short, "°")
