"""The daemon's /stats page: the trends across units (rig.records.stats) for the quality
engineer, as one self-contained HTML page (inline SVG charts, no scripts) with a filter
form that reloads it."""

from __future__ import annotations

import dataclasses
import html
from collections.abc import Sequence
from urllib.parse import urlencode

from rig import charts
from rig.charts import HLine, Series
from rig.records.stats import MIN_UNITS, Capability, ControlChart, Measurement, Stats

_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 0;
       color: #1d1f21; background: #f4f5f7 }
header { background: #1d1f21; color: #fff; padding: .6rem 1.2rem; display: flex; gap: 1.5rem;
         align-items: baseline; font-size: 1.3rem }
header a { color: #9ec1ff } main { max-width: 1200px; margin: 0 auto; padding: 1rem 1.2rem }
form { display: flex; gap: .8rem; flex-wrap: wrap; align-items: end; margin-bottom: 1rem }
label { display: flex; flex-direction: column; font-size: .9rem; color: #444 }
input, button { font-size: 1.1rem; padding: .3em .5em }
.tiles { display: grid; grid-template-columns: repeat(auto-fit, minmax(170px, 1fr)); gap: .8rem }
.tile { background: #fff; border-radius: .6rem; padding: .6rem .9rem; box-shadow: 0 1px 2px #0002 }
.tile b { display: block; font-size: 2rem } .tile span { color: #555 }
h2 { margin: 1.4rem 0 .4rem; font-size: 1.3rem }
.grid { display: grid; grid-template-columns: repeat(auto-fit, minmax(460px, 1fr)); gap: .8rem }
figure { background: #fff; margin: 0; padding: .4rem .6rem; border-radius: .6rem;
         box-shadow: 0 1px 2px #0002 }
.warn { background: #fde2e1; color: #8a1c17; padding: .6rem .9rem; border-radius: .6rem }
figcaption { font-size: .92rem; color: #333 } svg.chart { width: 100%; height: auto }
.bad { color: #b3261e; font-weight: 700 } .good { color: #1b7f3b; font-weight: 700 }
.few { color: #555 }
p.none { color: #555 }
"""


def _esc(value: object) -> str:
    return html.escape("—" if value is None else str(value), quote=True)


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def _cpk(c: Capability) -> str:
    """A Cpk with its 95 % interval; judged (green ≥ 1.33, red < 1) only from enough units."""
    if c.cpk is None:
        return "—"
    shown = f"{c.cpk:.2f}"
    if c.cpk_low is not None and c.cpk_high is not None:
        shown += f" (95 % CI {c.cpk_low:.2f} … {c.cpk_high:.2f})"
    if not c.enough:
        return (f'<span class="few">{shown} · too few units ({c.units} &lt; {MIN_UNITS}): '
                "not judged</span>")
    cls = "good" if c.cpk_low is not None and c.cpk_low >= 1.33 else (
        "bad" if c.cpk < 1.0 else "")
    return f'<span class="{cls}">{shown}</span>'


def _cp(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}"


def _ticks(chart: ControlChart) -> list[tuple[float, str]]:
    """About six time labels, each printed once: a label equal to the one before it (runs in
    the same minute) is left out; within one day only the time is printed."""
    n = len(chart.values)
    days = {t[:10] for t in chart.started_at if t}
    cut = slice(11, 16) if len(days) <= 1 else slice(5, 16)
    step = max(1, n // 6)
    out: list[tuple[float, str]] = []
    for i in range(0, n, step):
        label = chart.started_at[i][cut].replace("T", " ")
        if label and (not out or out[-1][1] != label):
            out.append((i, label))
    return out


def _point_title(chart: ControlChart, i: int, unit: str) -> str:
    limit = chart.limits[i] if i < len(chart.limits) else None
    judged = "" if limit is None else f" · limit ≤ {limit:g}{unit}" + (
        " · PAST ITS LIMIT" if i in chart.beyond_limit else "")
    return (f"run {chart.run_ids[i]} · {chart.started_at[i].replace('T', ' ')[:19]} UTC · "
            f"{chart.values[i]:.4g}{unit}{judged}")


CHART_RUNS = 500  # a chart draws the latest runs; its centre and limits are of all of them


def latest(chart: ControlChart, n: int = CHART_RUNS) -> ControlChart:
    """The chart's latest ``n`` runs, its centre, limits and signals those of all of them."""
    skip = len(chart.values) - n
    if skip <= 0:
        return chart
    return dataclasses.replace(
        chart, run_ids=chart.run_ids[skip:], started_at=chart.started_at[skip:],
        values=chart.values[skip:], limits=chart.limits[skip:],
        out_of_control=tuple(i - skip for i in chart.out_of_control if i >= skip),
        beyond_limit=tuple(i - skip for i in chart.beyond_limit if i >= skip),
        limit_changes=tuple(i - skip for i in chart.limit_changes if i > skip),
    )


def control_chart(title: str, chart: ControlChart, unit: str = "") -> str:
    """An individuals chart of the latest ``CHART_RUNS`` runs (the title says so when
    there are more); each point names its run (tooltip, link to its report). A largest
    error's chart also draws the limit each run was judged against (a dashed red step),
    the points past their own limit red, and a marker where the limit changed."""
    y_label = title.split(" (")[-1].rstrip(")") if "(" in title else ""
    shown = latest(chart)
    heading = title if shown is chart else (
        f"{title}: the last {len(shown.values):,} of {len(chart.values):,} runs")
    chart = shown
    lines = []
    if chart.centre is not None:
        lines.append(HLine(chart.centre, f"centre {chart.centre:.4g}", charts.GREY, ""))
    if chart.ucl is not None and chart.lcl is not None:
        lines += [HLine(chart.ucl, f"UCL {chart.ucl:.4g}", charts.PALETTE[2]),
                  HLine(chart.lcl, f"LCL {chart.lcl:.4g}", charts.PALETTE[2])]
    flag = None if chart.ucl is None else (chart.lcl, chart.ucl)
    xs = list(range(len(chart.values)))
    shown_unit = "" if unit in ("", "of F") else unit
    series = [Series(
        title, xs, list(chart.values), line=True,
        titles=[_point_title(chart, i, shown_unit) for i in xs],
        links=[f"/api/runs/{run_id}/report" for run_id in chart.run_ids],
        bad=[i in chart.beyond_limit for i in xs],
    )]
    markers = []
    if any(v is not None for v in chart.limits):
        series.append(Series("limit of each run", xs, list(chart.limits), colour=charts.RED,
                             step=True))
        markers = [(i - 0.5, f"limit {_limit(chart.limits[i - 1])} → "
                             f"{_limit(chart.limits[i])}") for i in chart.limit_changes]
    return charts.plot(
        heading, series,
        x_label="units in time order (UTC)", y_label=y_label, lines=lines, x_ticks=_ticks(chart),
        x_range=(-0.5, max(len(chart.values) - 0.5, 0.5)), flag=flag, markers=markers,
        height=210,
    )


def _limit(value: float | None) -> str:
    return "none" if value is None else f"≤ {value:g}"


def _measurement(m: Measurement, values: Sequence[float]) -> str:
    c = m.capability
    caption = (f"{_esc(m.words)} ({_esc(m.unit)}): n {c.n} from {c.units} unit"
               f"{'' if c.units == 1 else 's'}, mean {_esc(_g(c.mean))}, "
               f"σ {_esc(_g(c.sd))}, Cp {_cp(c.cp)}, Cpk {_cpk(c)}")
    if c.other_limits:
        caption += (f"; {c.other_limits} earlier run{'' if c.other_limits == 1 else 's'} "
                    "judged against another limit left out (see the control chart)")
    counted = "runs" if m.chart is not None else "poses"
    svg = charts.histogram(f"{m.words} ({m.unit})", values, m.unit, c.low, c.high,
                           counted=counted)
    return f"<figure>{svg}<figcaption>{caption}</figcaption></figure>"


def _judged_against(m: Measurement) -> list[float]:
    """The largest errors of the runs judged against the capability's limit."""
    if m.chart is None:
        return []
    limits = m.chart.limits or (m.capability.high,) * len(m.chart.values)
    return [v for v, lim in zip(m.chart.values, limits, strict=True)
            if lim == m.capability.high]


def _g(value: float | None) -> str:
    return "—" if value is None else f"{value:.4g}"


def _downloads(since: str | None, serial_prefix: str | None) -> str:
    """Links to the same runs as CSV (/api/export.csv), for a spreadsheet."""
    query = urlencode({k: v for k, v in (("since", since), ("serial_prefix", serial_prefix))
                       if v})
    links = " · ".join(
        f'<a href="/api/export.csv?what={what}{"&amp;" + _esc(query) if query else ""}" '
        f'download>{what}</a>' for what in ("runs", "poses", "coefficients"))
    return f"<p class=downloads>Download as CSV: {links}</p>"


def render(
    stats: Stats,
    station: str,
    pose_values: dict[str, list[float]],
    since: str | None,
    serial_prefix: str | None,
) -> str:
    """The page; ``pose_values``: the pooled signed per-pose errors by name (the
    histograms of the two-sided measurements)."""
    y = stats.yields
    out = [
        "<!doctype html><html lang=en><head><meta charset=utf-8>",
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>rig · trends · {_esc(station)}</title><style>{_STYLE}</style></head><body>",
        f'<header><b>rig</b><span>trends across units · {_esc(station)}</span>'
        '<a href="/">operator page</a></header><main>',
        '<form method="get" action="/stats">'
        f'<label>since (date, UTC)<input name="since" value="{_esc(since or "")}" '
        'placeholder="YYYY-MM-DD"></label>'
        f'<label>serial starts with<input name="serial_prefix" '
        f'value="{_esc(serial_prefix or "")}" placeholder="PR-0001"></label>'
        "<button>Show</button></form>",
        _downloads(since, serial_prefix),
        '<section class="tiles">',
        *(f'<div class="tile"><b>{_esc(v)}</b><span>{_esc(k)}</span></div>' for k, v in (
            ("units", y.units), ("calibrated", y.calibrated),
            ("first-pass yield", _pct(y.first_pass_yield)), ("final yield", _pct(y.final_yield)),
            ("EOL runs", y.runs), ("errors and aborts", y.not_concluded),
        )),
        "</section>",
    ]
    if stats.seat_warning:
        out.append(f"<p class=warn><b>{_esc(stats.seat_warning)}</b></p>")
    if stats.signals:
        out.append("<h2>Signals of the run rules</h2><ul>")
        out += [f"<li>{_esc(s.message)}</li>" for s in stats.signals]  # it names its runs
        out.append("</ul>")
    if not stats.max_errors:
        out.append("<p class=none>No verified EOL runs in this window yet.</p>")
    else:
        out.append("<h2>Largest errors per unit against their limits</h2><section class=grid>")
        for m in stats.max_errors:
            out.append(_measurement(m, _judged_against(m)))
        out.append("</section><h2>Errors at each validation pose (all units)</h2>"
                   "<section class=grid>")
        for m in stats.pose_errors:
            out.append(_measurement(m, pose_values.get(m.name, [])))
        out.append("</section><h2>Control charts: largest errors</h2><section class=grid>")
        for m in stats.max_errors:
            if m.chart is not None:
                # the control limits, and the limit each run was judged against
                svg = control_chart(f"{m.words} ({m.unit})", m.chart, m.unit)
                out.append(f"<figure>{svg}</figure>")
        out.append("</section>")
    for heading, group in (("Control charts: key coefficients", stats.coefficients),
                           ("Stand offsets per run", stats.stand_offsets),
                           ("Intermediate checks: the station's terms", stats.checks)):
        if group:
            out.append(f"<h2>{_esc(heading)}</h2><section class=grid>")
            out += [f"<figure>{control_chart(name, chart)}</figure>" for name, chart in group]
            out.append("</section>")
    if not stats.stand_offsets:
        out.append("<h2>Stand offsets per run</h2><p class=none>Not estimated by these runs' "
                   "fits.</p>")
    out.append("</main></body></html>")
    return "\n".join(out)
