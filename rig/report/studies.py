"""The sections of the station's studies and the temperature calibration: a
qualification's measurements, a gauge study (AIAG MSA) and a thermal run's errors,
coefficients and chamber time against temperature (a sweep's: its temperature trace with
the tours along it, and the chamber time against its bound)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any

from rig import charts, reasons
from rig.charts import HLine, Series
from rig.report.markup import esc, find_step, num, pass_fail, table


def _measurements(step: Mapping[str, Any], title: str) -> str:
    """A step's measurements against their limits, as the limits table of a unit."""
    rows = []
    for m in step.get("measurements") or []:
        unit = reasons.unit_of(m)
        outcome = m.get("outcome")
        rows.append([
            esc(reasons.words(m["name"])), esc(reasons.number(m.get("value"), unit, 4)),
            esc(reasons.limit_text(m.get("low"), m.get("high"), unit)),
            "" if outcome == "info" else pass_fail(outcome == "pass"),
        ])
    failures = (step.get("data") or {}).get("failures") or []
    note = "".join(f'<p class="fail">{esc(f)}</p>' for f in failures)
    return f"<h2>{esc(title)}</h2>" + table(["", "value", "limit", ""], rows) + note


def thermal_section(record: Mapping[str, Any]) -> str:
    """A temperature calibration: errors per validation temperature, the coefficients
    against temperature, and the chamber time of each temperature against its bound."""
    out = ["<h2>Temperature calibration</h2>"]
    vstep = find_step(record, "verify") or {}
    verify = (vstep.get("data") or {}).get("per_temperature") or []
    limits = {}
    for m in vstep.get("measurements") or []:
        for quantity in ("inc", "az"):
            if m["name"].startswith(f"max_{quantity}_err_deg_at_") and m.get("high") is not None:
                limits[f"{quantity.upper()} limit"] = float(m["high"])
    if verify:
        ts = [float(r["temperature_c"]) for r in verify]
        out.append(charts.plot(
            "Largest verification error at each validation temperature",
            [Series("INC °", ts, [r.get("max_inc_err_deg") for r in verify], charts.PALETTE[0],
                    line=True),
             Series("AZ °", ts, [r.get("max_az_err_deg") for r in verify], charts.PALETTE[1],
                    line=True),
             Series("TF °", ts, [r.get("max_tf_err_deg") for r in verify], charts.PALETTE[2],
                    line=True)],
            x_label="probe temperature, °C", y_label="|error|, °",
            lines=[HLine(v, k) for k, v in limits.items()],
        ))
        out.append(table(
            ("°C", "poses", "max INC °", "max AZ °", "max TF °", ""),
            [(num(r["temperature_c"], 1), str(r["poses"]), num(r.get("max_inc_err_deg"), 4),
              num(r.get("max_az_err_deg"), 3), num(r.get("max_tf_err_deg"), 3),
              pass_fail(r.get("pass"))) for r in verify],
        ))
    fit = ((find_step(record, "fit") or {}).get("data") or {}).get("coefficients_vs_temperature")
    if fit:
        ts = [float(t) for t in fit["temperature_c"]]
        for key, title, unit in (
            ("acc_bias_counts", "Accelerometer bias against temperature", "counts"),
            ("mag_bias_counts", "Magnetometer bias against temperature", "counts"),
        ):
            rows = fit[key]
            out.append(charts.plot(
                title,
                [Series(axis, ts, [float(r[i]) for r in rows], charts.PALETTE[i], line=True)
                 for i, axis in enumerate("xyz")],
                x_label="probe temperature, °C", y_label=unit,
            ))
        mid = len(ts) // 2  # the scale's drift, from its value mid-range
        for key, title in (
            ("acc_matrix_diagonal", "Accelerometer scale against temperature"),
            ("mag_matrix_diagonal", "Magnetometer scale against temperature"),
        ):
            rows = fit.get(key)
            if not rows:
                continue
            out.append(charts.plot(
                f"{title} (from its value at {ts[mid]:.0f} °C)",
                [Series(axis, ts, [(float(r[i]) / float(rows[mid][i]) - 1.0) * 1e6
                                   for r in rows], charts.PALETTE[i], line=True)
                 for i, axis in enumerate("xyz")],
                x_label="probe temperature, °C", y_label="ppm",
            ))
    chamber = ((record.get("summary") or {}).get("thermal") or {})
    if chamber.get("method") == "sweep":
        out += _sweep(chamber)
    if chamber.get("temperatures"):
        out.append(table(
            ("°C", "role", "probe °C", "soak s", "bound s", "tour s"),
            [(num(c["temperature_c"], 1), esc(c["role"]), num(c["probe_c"], 2),
              num(c["soak_s"], 0), num(c["bound_s"], 0), num(c["tour_s"], 0))
             for c in chamber["temperatures"]],
        ))
        out.append(f"<p>chamber time {num(chamber.get('chamber_s'), 0)} s; soaks "
                   f"{num(chamber.get('soak_s'), 0)} s against a bound of "
                   f"{num(chamber.get('soak_bound_s'), 0)} s (ratio "
                   f"{num(chamber.get('soak_over_bound'), 3)})</p>")
    left = record.get("sleeve_left") or {}
    if left:
        off = {True: "off", False: "NOT off", None: "not answering (its watchdog holds it off)"}
        out.append(f"<p>the sleeve was left {esc(off.get(left.get('off'), '?'))} at "
                   f"{num(left.get('air_c'), 1)} °C</p>")
    return "\n".join(out)


def _sweep(chamber: Mapping[str, Any]) -> list[str]:
    """The sweep's trace (the probe's temperature, its thermometer's lag undone, and the
    air) over chamber time, each tour drawn along the probe's temperature where it was
    taken, the turns and the bound marked; then the chamber time against its bound."""
    out = []
    trace = chamber.get("trace") or {}
    columns = list(trace.get("columns") or [])
    points = [p for p in trace.get("points") or [] if isinstance(p, list | tuple)
              and len(p) == len(columns)]
    chamber_s, bound_s = chamber.get("chamber_s"), chamber.get("bound_s")
    if points and {"t_s", "probe_c", "air_c"} <= set(columns):
        at = {c: i for i, c in enumerate(columns)}
        minutes = [_number(p[at["t_s"]]) / 60.0 for p in points]
        probe = [_number(p[at["probe_c"]]) for p in points]
        known = [(t, c) for t, c in zip(minutes, probe, strict=True) if c is not None]
        tours = chamber.get("tours") or []
        series = [Series("air", minutes, [_number(p[at["air_c"]]) for p in points],
                         charts.GREY, line=True, dots=False),
                  Series("probe", minutes, probe, charts.PALETTE[0], line=True, dots=False),
                  _tours(tours, "calibration", charts.PALETTE[3], known, line=False),
                  _tours(tours, "validation", charts.PALETTE[1], known, line=True)]
        span_s = max([x for x in (chamber_s, bound_s) if _number(x) is not None]
                     + [minutes[-1] * 60.0])
        markers = [(float(t) / 60.0, f"turned {way}")
                   for t, way in zip(chamber.get("turns_s") or [], ("up", "down"), strict=False)]
        if _number(bound_s) is not None:
            markers.append((bound_s / 60.0, f"bound {bound_s / 60.0:.0f} min"))
        out.append(charts.plot(
            "Temperatures of the sweep and its tours",
            [s for s in series if s.xs], x_label="chamber time, min", y_label="°C",
            x_range=(0.0, span_s / 60.0 * 1.02),
            markers=markers, height=280,
        ))
    tours = chamber.get("tours") or []
    counts = {role: sum(t.get("role") == role for t in tours)
              for role in ("calibration", "validation")}
    probe_range = chamber.get("probe_range_c") or [None, None]
    out.append(
        f"<p>chamber time {num(chamber_s, 0)} s ({num(_hours(chamber_s), 2)} h) against a "
        f"bound of {num(bound_s, 0)} s ({num(_hours(bound_s), 2)} h: the air at the "
        f"sleeve's limits, {num(chamber.get('max_cool_c_per_min'), 1)} °C/min down and "
        f"{num(chamber.get('max_heat_c_per_min'), 1)} °C/min up), ratio "
        f"{num(chamber.get('over_bound'), 3)}; heated at "
        f"{num(chamber.get('rate_c_per_min'), 2)} °C/min; the probe over "
        f"{num(probe_range[0], 2)} … {num(probe_range[-1], 2)} °C; {esc(chamber.get('rows'))} "
        f"rows in {_count(counts['calibration'], 'calibration tour')} and "
        f"{_count(counts['validation'], 'validation tour')}</p>")
    validation = [t for t in tours if t.get("role") == "validation"]
    if validation:
        out.append(table(
            ("validation tour", "poses", "from s", "to s", "probe °C"),
            [(str(i + 1), esc(t.get("poses")), num(t.get("t_start_s"), 0),
              num(t.get("t_end_s"), 0), f"{num(t.get('min_c'), 2)} … {num(t.get('max_c'), 2)}")
             for i, t in enumerate(validation)],
        ))
    return out


def _tours(tours: list, role: str, colour: str, known: list[tuple[float, float]],
           line: bool) -> Series:
    """A role's tours on the probe's temperature: a point where each begins and ends, each
    saying which tour it is, joined (``line``) into a segment per tour."""
    xs: list[float | None] = []
    ys: list[float | None] = []
    titles: list[str] = []
    for i, t in enumerate(x for x in tours if isinstance(x, Mapping) and x.get("role") == role):
        start, end = _number(t.get("t_start_s")), _number(t.get("t_end_s"))
        if start is None or end is None or not known:
            continue
        what = (f"{role} tour {i + 1}: {t.get('poses')} poses, {start:.0f} … {end:.0f} s, "
                f"{_number(t.get('min_c')) or 0:.2f} … {_number(t.get('max_c')) or 0:.2f} °C")
        for x in (start / 60.0, end / 60.0):
            xs.append(x)
            ys.append(_along(known, x))
            titles.append(what)
        xs.append(None)
        ys.append(None)
        titles.append("")
    return Series(role, xs, ys, colour, line=line, titles=titles)  # type: ignore[arg-type]


def _along(known: list[tuple[float, float]], x: float) -> float:
    """The probe's temperature at ``x`` (linear between the trace's points)."""
    for (x0, y0), (x1, y1) in itertools.pairwise(known):
        if x0 <= x <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return known[0][1] if x < known[0][0] else known[-1][1]


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def _hours(seconds: Any) -> float | None:
    n = _number(seconds)
    return None if n is None else n / 3600.0


def qualification_section(record: Mapping[str, Any]) -> str:
    """A qualification run: what it measured against its limits, and what it found."""
    step = find_step(record, "qualify")
    if step is None:
        return ""
    out = [_measurements(step, "The station's qualification")]
    data = step.get("data") or {}
    if data.get("filed"):
        out.append(f"<p class=muted>filed as the station's qualification: "
                   f"{esc(data['filed'])}</p>")
    return "".join(out)


def check_section(record: Mapping[str, Any]) -> str:
    """An intermediate check: the station's terms now and their changes since the
    qualification against their limits, what it put under review, where it is filed."""
    step = find_step(record, "check")
    if step is None:
        return ""
    out = [_measurements(step, "The station's intermediate check")]
    found = (record.get("summary") or {}).get("check") or {}
    if found.get("action"):
        out.append(f"<p><b>{esc(found['action'])}</b></p>")
    if found.get("suspects"):
        out.append("<p>under review: " + ", ".join(esc(r) for r in found["suspects"]) + "</p>")
    data = step.get("data") or {}
    if data.get("filed"):
        out.append(f"<p class=muted>filed as the station's check: {esc(data['filed'])}</p>")
    return "".join(out)


def gauge_section(record: Mapping[str, Any]) -> str:
    """A gauge study: each measurement's repeatability over the repetitions and its %GRR,
    and the largest errors of each repetition."""
    step = find_step(record, "gauge")
    if step is None:
        return ""
    out = [_measurements(step, "Gauge study: repeatability against the tolerance")]
    data = step.get("data") or {}
    if "category" in data:
        out.append(_msa(data))
    repeats = [s for s in record.get("steps", []) if s["name"].startswith("repeat-")]
    rows = []
    for s in repeats:
        m = {x["name"]: x.get("value") for x in s.get("measurements") or []}
        rows.append([esc(s["name"]), esc(s["status"]),
                     *(num(m.get(k), 4) for k in ("max_inc_err_deg", "max_tf_err_deg",
                                                   "max_az_err_deg"))])
    out.append("<h2>Repetitions</h2>" + table(
        ["repetition", "status", "max INC °", "max TF °", "max AZ °"], rows, text_columns=2))
    return "".join(out)


def _msa(data: Mapping[str, Any]) -> str:
    """The study judged as AIAG MSA does: each quantity's %GRR, its category and ndc, and
    the station's category (its worst quantity's)."""
    rows = []
    for key, q in (data.get("study") or {}).items():
        if "grr_percent" not in q:
            continue
        rows.append([esc(reasons.words(f"repeatability_{key}").replace("repeatability of ",
                                                                         "")),
                     num(q.get("grr_percent"), 3), esc(q.get("category") or "—"),
                     esc("—" if q.get("ndc") is None else q["ndc"])])
    category = data.get("category") or "not judged"
    return (f"<h2>Measurement system (AIAG MSA): {esc(category)}</h2>"
            f"<p>%GRR ≤ 10 % acceptable, 10–30 % conditionally acceptable, over 30 % "
            f"unacceptable; this station refuses over {esc(data.get('grr_limit_percent'))} "
            "% ([qualification] grr_limit_percent). ndc: the number of distinct categories "
            "of poses the measurement tells apart.</p>"
            + table(["quantity", "%GRR", "category", "ndc"], rows, text_columns=1))
