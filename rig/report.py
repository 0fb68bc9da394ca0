"""The run report: what is archived per unit. One self-contained HTML file (no scripts,
nothing loaded from anywhere; charts are inline SVG from rig.charts) that prints on A4 as
it looks on screen.

What it holds: the verdict with its reason and what to do with the unit; the unit and
the station (probe model and firmware, host, stand and its firmware, station config and
pose sets with their SHA-256, the calibration the probe had before); the limits with the
largest errors against them; per-pose verification errors as charts and a table; the
fit at the calibration poses; the errors against inclination and azimuth (coverage);
|G| and |B| per pose; the temperature over the run; the coefficients in terms people
read (scale, non-orthogonality, misalignment, with standard errors); the operator's
prompts; the steps and where the stand time went. Built from the plain run record, the
coefficients and the captures only.
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from rig import charts, reasons
from rig.charts import HLine, Series
from rig.errors import BadInput

if TYPE_CHECKING:  # rig.captures imports rig.records, which renders reports: no cycle
    from rig.captures import Captures

_STYLE = """
:root { --pass: #1b7f3b; --fail: #b3261e; --aborted: #8a5a00; --ink: #1d1f21; }
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--ink);
       margin: 2em auto; max-width: 980px; padding: 0 1em; font-size: 14px; line-height: 1.35 }
h1 { font-size: 1.6em; margin: 0 0 .4em } h2 { font-size: 1.2em; margin: 1.4em 0 .4em;
     border-bottom: 2px solid #ddd; padding-bottom: .15em }
table { border-collapse: collapse; margin: .3em 0 1em; font-size: .92em }
td, th { border: 1px solid #ccc; padding: 2px 7px; text-align: right;
         font-variant-numeric: tabular-nums; vertical-align: top }
th { background: #f3f3f3 } td.l, th.l { text-align: left }
table.kv td:first-child { text-align: left; color: #444; background: #fafafa }
table.kv td { text-align: left }
.head { display: flex; gap: 1.2em; align-items: center; flex-wrap: wrap }
.verdict { font-size: 2.4em; font-weight: 800; color: #fff; padding: .1em .5em;
           border-radius: .2em }
.v-pass { background: var(--pass) } .v-fail, .v-error { background: var(--fail) }
.v-aborted, .v-interrupted, .v-running { background: var(--aborted) }
.reason { font-size: 1.25em; font-weight: 600 } .todo { font-size: 1.05em }
.fail { color: var(--fail); font-weight: 700 } .pass { color: var(--pass) }
.muted { color: #666 } .cols { display: grid; grid-template-columns: 1fr 1fr; gap: 0 1.5em }
svg.chart { width: 100%; height: auto; display: block; margin: .2em 0 .8em }
svg.chart, table.kv, tr { break-inside: avoid }
@page { size: A4; margin: 12mm 11mm 14mm }
@media print {
  body { margin: 0; max-width: none; padding: 0; font-size: 10.5px }
  h2 { break-after: avoid }
  th, .verdict, table.kv td:first-child {
    print-color-adjust: exact; -webkit-print-color-adjust: exact }
  svg.chart { max-height: 62mm }
  .cols { grid-template-columns: 1fr 1fr }
}
"""
_LIMITS = (  # (limit key, measurement, words, unit)
    ("inclination_deg", "max_inc_err_deg", "inclination (INC)", "deg"),
    ("toolface_deg", "max_tf_err_deg", "toolface (TF)", "deg"),
    ("azimuth_deg", "max_az_err_deg", "azimuth (AZ)", "deg"),
    ("gravity_g", "max_gravity_err_g", "|G| − 1 g", "g"),
    ("field_fraction", "max_field_err_fraction", "(|B| − F) / F", "fraction"),
    ("dip_deg", "max_dip_err_deg", "dip", "deg"),
)


def _esc(value: Any) -> str:
    return html.escape("—" if value is None else str(value))


def _num(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | float):
        return f"{value:.{digits}f}"
    return _esc(value)


def _table(
    header: Sequence[str] | None, rows: Sequence[Sequence[str]], cls: str = "",
    text_columns: int = 1,
) -> str:
    """A table: its first ``text_columns`` columns (negative: the first and the last
    ones) are text, aligned left; the others are numbers."""

    def align(i: int, n: int) -> str:
        text = i < text_columns if text_columns >= 0 else i == 0 or i >= n + text_columns
        return "l" if text else ""

    n = len(header) if header else max((len(r) for r in rows), default=0)
    head = "" if header is None else "<thead><tr>" + "".join(
        f'<th class="{align(i, n)}">{_esc(h)}</th>' for i, h in enumerate(header)
    ) + "</tr></thead>"
    body = "".join(
        "<tr>" + "".join(f'<td class="{align(i, n)}">{c}</td>' for i, c in enumerate(r))
        + "</tr>"
        for r in rows
    )
    return f'<table class="{cls}">{head}<tbody>{body}</tbody></table>'


def _kv(rows: Sequence[tuple[str, str]]) -> str:
    body = "".join(f"<tr><td>{_esc(k)}</td><td>{v}</td></tr>" for k, v in rows)
    return f'<table class="kv"><tbody>{body}</tbody></table>'


def _step(record: Mapping[str, Any], name: str) -> Mapping[str, Any] | None:
    return next((s for s in reversed(record.get("steps", [])) if s["name"] == name), None)


def _short(digest: str | None) -> str:
    return "—" if not digest else f'<span title="{_esc(digest)}">{_esc(digest[:12])}…</span>'


def _outcome(ok: bool | None) -> str:
    if ok is None:
        return ""
    return '<span class="pass">pass</span>' if ok else '<span class="fail">FAIL</span>'


def render(
    record: Mapping[str, Any],
    coefficients: Mapping[str, Any] | None = None,
    captures: Captures | None = None,
    validation: Captures | None = None,
) -> str:
    status = str(record.get("status", "running"))
    serial = (record.get("probe") or {}).get("serial") or "unidentified"
    why, todo = reasons.reason(record), reasons.instruction(record)
    out = [
        "<!doctype html><html lang=en><head><meta charset=utf-8>",
        f"<title>{_esc(serial)} {_esc(record.get('run_id'))} {_esc(status.upper())}</title>",
        f"<style>{_STYLE}</style></head><body>",
        f"<h1>Probe {_esc(serial)} — {_esc(record.get('procedure'))} "
        f"<span class=muted>run {_esc(record.get('run_id'))}</span></h1>",
        f'<div class=head><div class="verdict v-{_esc(status)}">{_esc(status.upper())}</div>'
        f"<div>{f'<div class=reason>{_esc(why)}</div>' if why else ''}"
        f"{f'<div class=todo>{_esc(todo)}</div>' if todo else ''}</div></div>",
        _identity(record, coefficients),
    ]
    verify = _step(record, "verify")
    vdata = (verify or {}).get("data") or {}
    poses = vdata.get("poses")
    # a verify step that ended before its check (an error mid-capture) has no per-pose list
    if isinstance(poses, list) and poses and all(isinstance(p, Mapping) for p in poses):
        out += [_limits(verify), _verification(vdata)]
    if record.get("procedure") == "qualify":
        out.append(_qualification(record))
    if record.get("procedure") == "gauge":
        out.append(_gauge(record))
    fit = (coefficients or {}).get("fit") or {}
    if fit.get("per_pose"):
        out.append(_fit(fit, vdata.get("limits") or {}))
    if coefficients:
        out.append(_coefficients(coefficients, record))
    temperature = _temperature(captures, validation)
    if temperature:
        out.append(temperature)
    if record.get("prompts"):
        out.append(_prompts(record["prompts"]))
    out.append(_steps(record))
    versions = ", ".join(f"{k} {v}" for k, v in (record.get("versions") or {}).items())
    out += [f"<p class=muted><small>{_esc(versions)}</small></p>", "</body></html>"]
    return "\n".join(out)


def _identity(record: Mapping[str, Any], coefficients: Mapping[str, Any] | None) -> str:
    probe = record.get("probe") or {}
    station = record.get("station") or {}
    stand = record.get("stand") or {}
    summary = record.get("summary") or {}
    ident = ((_step(record, "identify") or {}).get("data")) or {}
    cal = ((_step(record, "capture") or {}).get("data")) or {}
    val = ((_step(record, "verify") or {}).get("data")) or {}
    write = ((_step(record, "write") or {}).get("data")) or {}
    config = station.get("config")
    unit = [
        ("probe", f"{_esc(probe.get('serial') or 'unidentified')} · "
                  f"{_esc(probe.get('device_name'))} · firmware "
                  f"{_esc(probe.get('firmware'))}"
                  + (" · serial scanned from the label" if ident.get("serial_from") == "label"
                     else "")),
        ("calibration before the run",
         "—" if not ident else f"slot {_esc(_slot(ident.get('active_slot')))}, sequence "
         f"{_esc(ident.get('active_sequence'))}, CRC {_esc(ident.get('active_crc'))}"),
        ("calibration after the run",
         f"slot {_esc(_slot(write.get('slot')))}, sequence {_esc(write.get('sequence'))}, CRC "
         f"{_esc(write.get('crc'))}" if summary.get("coefficients_written")
         else "unchanged (nothing written)" if record.get("procedure") in ("eol", "write")
         else "—"),
        ("method", _esc((coefficients or {}).get("method") or "—")),
        ("operator", _esc(record.get("operator"))),
        ("started · ended (UTC)", f"{_esc(record.get('started_at'))} · "
                                  f"{_esc(record.get('ended_at'))}"),
        ("cycle time", f"{_num(summary.get('cycle_time_s'), 1)} s of stand time"),
        ("from run", _esc(record.get("parent_run") or "—")),
    ]
    if "qualification" in record:
        unit.append(("station's qualification", _qualification_used(record["qualification"])))
    where = [
        ("station", _esc(station.get("name"))),
        ("host", _esc(record.get("host"))),
        ("station config", f"{_esc(config)} · {_short(station.get('config_sha256'))}"
                           if station.get("config_sha256") else _esc(config)),
        ("stand", "—" if not stand else f"{_esc(stand.get('map'))} · firmware "
                  f"{_esc(stand.get('firmware'))} · {_esc(stand.get('endpoint'))} "
                  f"(device {_esc(stand.get('device_id'))})"),
        ("calibration poses", _pose_set(cal)),
        ("validation poses", _pose_set(val)),
        ("rig", _esc((record.get("versions") or {}).get("rig"))),
    ]
    return (f"<h2>Unit and station</h2><div class=cols>{_kv(unit)}{_kv(where)}</div>")


def _qualification_used(q: Mapping[str, Any]) -> str:
    """Which qualification an EOL ran on, and the correction it applied."""
    state = str(q.get("state"))
    applied = q.get("applied") or {}
    text = f"{_esc(state)} (run {_esc(q.get('run_id'))})" if q.get("run_id") else _esc(state)
    tilt = applied.get("seat_tilt_deg")
    if tilt:
        text += (f" · seat tilt {_num(tilt[0], 4)}° / {_num(tilt[1], 4)}° corrected "
                 f"(run {_esc(applied.get('run_id'))})")
    else:
        text += " · no correction"
    if q.get("reason"):
        text += f' · <span class="fail">{_esc(q["reason"])}</span>'
    return text


def _measurements(step: Mapping[str, Any], title: str) -> str:
    """A step's measurements against their limits, as the limits table of a unit."""
    rows = []
    for m in step.get("measurements") or []:
        unit = reasons.unit_of(m)
        outcome = m.get("outcome")
        rows.append([
            _esc(reasons.words(m["name"])), _esc(reasons.number(m.get("value"), unit, 4)),
            _esc(reasons.limit_text(m.get("low"), m.get("high"), unit)),
            "" if outcome == "info" else _outcome(outcome == "pass"),
        ])
    failures = (step.get("data") or {}).get("failures") or []
    note = "".join(f'<p class="fail">{_esc(f)}</p>' for f in failures)
    return f"<h2>{_esc(title)}</h2>" + _table(["", "value", "limit", ""], rows) + note


def _qualification(record: Mapping[str, Any]) -> str:
    """A qualification run: what it measured against its limits, and what it found."""
    step = _step(record, "qualify")
    if step is None:
        return ""
    out = [_measurements(step, "The station's qualification")]
    data = step.get("data") or {}
    if data.get("filed"):
        out.append(f"<p class=muted>filed as the station's qualification: "
                   f"{_esc(data['filed'])}</p>")
    return "".join(out)


def _gauge(record: Mapping[str, Any]) -> str:
    """A gauge study: each measurement's repeatability over the repetitions and its %GRR,
    and the largest errors of each repetition."""
    step = _step(record, "gauge")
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
        rows.append([_esc(s["name"]), _esc(s["status"]),
                     *(_num(m.get(k), 4) for k in ("max_inc_err_deg", "max_tf_err_deg",
                                                   "max_az_err_deg"))])
    out.append("<h2>Repetitions</h2>" + _table(
        ["repetition", "status", "max INC °", "max TF °", "max AZ °"], rows, text_columns=2))
    return "".join(out)


def _msa(data: Mapping[str, Any]) -> str:
    """The study judged as AIAG MSA does: each quantity's %GRR, its category and ndc, and
    the station's category (its worst quantity's)."""
    rows = []
    for key, q in (data.get("study") or {}).items():
        if "grr_percent" not in q:
            continue
        rows.append([_esc(reasons.words(f"repeatability_{key}").replace("repeatability of ",
                                                                         "")),
                     _num(q.get("grr_percent"), 3), _esc(q.get("category") or "—"),
                     _esc("—" if q.get("ndc") is None else q["ndc"])])
    category = data.get("category") or "not judged"
    return (f"<h2>Measurement system (AIAG MSA): {_esc(category)}</h2>"
            f"<p>%GRR ≤ 10 % acceptable, 10–30 % conditionally acceptable, over 30 % "
            f"unacceptable; this station refuses over {_esc(data.get('grr_limit_percent'))} "
            "% ([qualification] grr_limit_percent). ndc: the number of distinct categories "
            "of poses the measurement tells apart.</p>"
            + _table(["quantity", "%GRR", "category", "ndc"], rows, text_columns=1))


def _slot(slot: Any) -> str:
    return {0: "none", 1: "A", 2: "B"}.get(slot, "—" if slot is None else str(slot))


def _pose_set(data: Mapping[str, Any]) -> str:
    if not data.get("pose_set"):
        return "—"
    poses = data.get("poses_planned", data.get("poses"))  # verify: its per-pose results
    count = len(poses) if isinstance(poses, list) else poses
    return (f"{_esc(data['pose_set'])} ({_esc(count)} poses) · "
            f"{_short(data.get('pose_set_sha256'))}")


def _limits(verify: Mapping[str, Any]) -> str:
    data = verify.get("data") or {}
    limits = data.get("limits") or {}
    measured = {m["name"]: m for m in verify.get("measurements") or []}
    rows = []
    for key, name, words, unit in _LIMITS:
        limit = limits.get(key)
        if limit is None:
            continue
        m = measured.get(name) or {}
        value = m.get("value", data.get(name))
        ok = None if value is None else value <= limit
        used = f"{100 * value / limit:.0f} %" if value is not None and limit else "—"
        rows.append([_esc(words), _esc(reasons.limit_text(-limit, limit, unit)),
                     _esc(reasons.number(value, unit, 4)), used, _outcome(ok)])
    skip = limits.get("azimuth_max_inclination_deg")
    note = (f"<p class=muted>TF and AZ are not checked above |INC| {skip:g}° (undefined near "
            "vertical).</p>" if skip is not None else "")
    return ("<h2>Limits</h2>"
            + _table(["quantity", "limit", "largest error", "of the limit", ""], rows) + note)


def _verification(data: Mapping[str, Any]) -> str:
    poses, limits = data["poses"], data.get("limits") or {}
    labels = [str(p.get("pose")) for p in poses]
    parts = ["<h2>Verification at the validation poses</h2>"]
    for key, name, limit_key in (
        ("inc_err_deg", "Inclination error", "inclination_deg"),
        ("tf_err_deg", "Toolface error", "toolface_deg"),
        ("az_err_deg", "Azimuth error", "azimuth_deg"),
    ):
        if limits.get(limit_key) is not None:
            parts.append(charts.bars(f"{name} per pose (limit ±{limits[limit_key]:g}°)",
                                     labels, [p.get(key) for p in poses], limits[limit_key], "°"))
    parts.append(_coverage(poses, limits))
    parts.append(_magnitudes(poses, limits))

    def cell(p: Mapping[str, Any], key: str, limit_key: str, scale: float = 1.0,
             digits: int = 4) -> str:
        value, limit = p.get(key), limits.get(limit_key)
        if value is None:
            return "—"
        bad = limit is not None and abs(value) > limit
        return f'<span class="{"fail" if bad else ""}">{value * scale:+.{digits}f}</span>'

    rows = [
        [
            _esc(p.get("pose")), _num(p.get("azimuth_deg"), 1), _num(p.get("inclination_deg"), 1),
            _num(p.get("toolface_deg"), 1), cell(p, "inc_err_deg", "inclination_deg"),
            cell(p, "tf_err_deg", "toolface_deg"), cell(p, "az_err_deg", "azimuth_deg"),
            cell(p, "gravity_err_g", "gravity_g", 1000.0, 2),
            cell(p, "field_err_fraction", "field_fraction", 100.0, 3),
            cell(p, "dip_err_deg", "dip_deg"), _outcome(p.get("pass")),
        ]
        for p in poses
    ]
    parts.append(_table(
        ["pose", "AZ °", "INC °", "TF °", "INC err °", "TF err °", "AZ err °", "|G| err mg",
         "|B| err %", "dip err °", ""], rows))
    return "<section>" + "".join(parts) + "</section>"


def _relative(poses: Sequence[Mapping[str, Any]], key: str, limit: float | None) -> list:
    return [None if p.get(key) is None or not limit else 100 * p[key] / limit for p in poses]


def _coverage(poses: Sequence[Mapping[str, Any]], limits: Mapping[str, Any]) -> str:
    """INC, TF and AZ errors as a percentage of their limits, against the pose's
    inclination and azimuth: where the verification looked and how close it came."""
    quantities = (("INC", "inc_err_deg", "inclination_deg", charts.PALETTE[0]),
                  ("TF", "tf_err_deg", "toolface_deg", charts.PALETTE[2]),
                  ("AZ", "az_err_deg", "azimuth_deg", charts.PALETTE[4]))
    lines = [HLine(100.0, "+limit"), HLine(-100.0, "−limit")]
    out = []
    for x_key, x_label, x_range, ticks in (
        ("inclination_deg", "inclination of the pose (°)", (-95.0, 95.0),
         [(v, f"{v:g}") for v in range(-90, 91, 30)]),
        ("azimuth_deg", "azimuth of the pose (°)", (-10.0, 370.0),
         [(v, f"{v:g}") for v in range(0, 361, 45)]),
    ):
        xs = [p.get(x_key) for p in poses]
        series = [Series(name, xs, _relative(poses, key, limits.get(lim)), colour)
                  for name, key, lim, colour in quantities if limits.get(lim)]
        out.append(charts.plot(
            f"Errors against {x_label.split(' of')[0]} (% of each limit)", series,
            x_label=x_label, y_label="% of the limit", lines=lines, band=(-100.0, 100.0),
            x_range=x_range, x_ticks=ticks, flag=(-100.0, 100.0), height=220,
        ))
    return "".join(out)


def _magnitudes(poses: Sequence[Mapping[str, Any]], limits: Mapping[str, Any]) -> str:
    idx = list(range(len(poses)))
    ticks = [(i, str(p.get("pose"))) for i, p in enumerate(poses)]
    out = []
    g_lim = limits.get("gravity_g")
    g = [None if p.get("gravity_err_g") is None else 1.0 + p["gravity_err_g"] for p in poses]
    if any(v is not None for v in g):
        lines = [] if g_lim is None else [HLine(1 + g_lim, f"1 + {g_lim:g} g"),
                                          HLine(1 - g_lim, f"1 − {g_lim:g} g")]
        out.append(charts.plot(
            "|G| per pose (g)", [Series("|G|", idx, g, charts.PALETTE[0], line=True)],
            x_label="validation pose", y_label="|G| (g)", lines=lines, x_ticks=ticks,
            band=None if g_lim is None else (1 - g_lim, 1 + g_lim),
            flag=None if g_lim is None else (1 - g_lim, 1 + g_lim), height=170,
        ))
    b_lim = limits.get("field_fraction")
    b = [None if p.get("field_err_fraction") is None else 100 * p["field_err_fraction"]
         for p in poses]
    if any(v is not None for v in b):
        lim = None if b_lim is None else 100 * b_lim
        out.append(charts.plot(
            "|B| per pose, against the reference field (%)",
            [Series("|B|", idx, b, charts.PALETTE[4], line=True)],
            x_label="validation pose", y_label="(|B| − F) / F (%)", x_ticks=ticks,
            lines=[] if lim is None else [HLine(lim, f"+{lim:g} %"), HLine(-lim, f"−{lim:g} %")],
            band=None if lim is None else (-lim, lim),
            flag=None if lim is None else (-lim, lim), height=170,
        ))
    return "".join(out)


def _fit(fit: Mapping[str, Any], limits: Mapping[str, Any]) -> str:
    per = fit["per_pose"]
    labels = [str(p) for p in per.get("pose", [])]
    r = fit.get("residuals") or {}
    parts = ["<section><h2>The fit at the calibration poses</h2>",
             f"<p>{_esc(fit.get('method'))} fit of {_esc(fit.get('poses'))} poses; residuals "
             f"(rms / max): INC {_num(r.get('rms_inc_err_deg'), 4)} / "
             f"{_num(r.get('max_inc_err_deg'), 4)}°, TF {_num(r.get('rms_tf_err_deg'), 4)} / "
             f"{_num(r.get('max_tf_err_deg'), 4)}°, AZ {_num(r.get('rms_az_err_deg'), 4)} / "
             f"{_num(r.get('max_az_err_deg'), 4)}°. The verification limits are drawn for "
             "scale.</p>"]
    for key, name, limit_key in (("inc_err_deg", "INC residual", "inclination_deg"),
                                 ("tf_err_deg", "TF residual", "toolface_deg"),
                                 ("az_err_deg", "AZ residual", "azimuth_deg")):
        limit = limits.get(limit_key)
        values = per.get(key)
        if values is not None and limit is not None:
            parts.append(charts.bars(f"{name} per calibration pose (°)", labels, values,
                                     limit, "°", height=200))
    return "".join(parts) + "</section>"


def _coefficients(doc: Mapping[str, Any], record: Mapping[str, Any]) -> str:
    fit = doc.get("fit") or {}
    decomposition = fit.get("decomposition") or {}
    se_all = fit.get("standard_errors") or {}
    ident = ((_step(record, "identify") or {}).get("data")) or {}
    nominal = {"accelerometer": ident.get("acc_counts_per_g"),
               "magnetometer": ident.get("mag_counts_per_ut")}
    normalised = (doc.get("reference") or {}).get("total_field_ut") is None
    rows = []

    def pm(values: Sequence[float] | None, ses: Sequence[float] | None, fmt: str,
           scale: float = 1.0) -> list[str]:
        if values is None:
            return ["—"] * 3
        ses = ses or [None] * 3  # type: ignore[list-item]
        bare = fmt.lstrip("+")  # a standard error has no sign
        return [format(v * scale, fmt) + ("" if s is None else f" ± {format(s * scale, bare)}")
                for v, s in zip(values, ses, strict=True)]

    for sensor in ("accelerometer", "magnetometer"):
        d = decomposition.get(sensor) or {}
        se = d.get("standard_errors") or {}
        cal = doc.get(sensor) or {}
        unit = "g" if sensor == "accelerometer" else ("unit field" if normalised else "µT")
        rows.append([f"<b>{sensor}</b>", "x", "y", "z"])
        rows.append(["bias (counts)", *pm(cal.get("bias"), (se_all.get(sensor) or {}).get(
            "bias"), "+.2f")])
        sens = d.get("sensitivity")
        rows.append([f"sensitivity (counts/{unit})", *pm(sens, se.get("sensitivity"), ".3f")])
        nom = nominal.get(sensor)
        if sens and nom and not (sensor == "magnetometer" and normalised):
            rows.append([f"scale error vs nominal {nom:g} (%)",
                         *pm([s / nom - 1 for s in sens],
                             [x / nom for x in se["sensitivity"]] if se.get("sensitivity")
                             else None, "+.3f", 100.0)])
        non = d.get("nonorthogonality_deg")
        rows.append(["non-orthogonality α β γ (°)", *pm(non, se.get("nonorthogonality_deg"),
                                                        "+.4f")])
        rows.append(["misalignment, rotation vector (°)",
                     *pm(d.get("misalignment_deg"), se.get("misalignment_deg"), "+.4f")])
    ref = doc.get("reference") or {}
    dip = fit.get("dip") or {}
    matrices = "".join(
        f"<tr><td class=l>{_esc(sensor)} S</td><td class=l><code>"
        + "<br>".join(" ".join(f"{v: .6e}" for v in row) for row in (doc.get(sensor) or {}).get(
            "matrix", []))
        + "</code></td></tr>"
        for sensor in ("accelerometer", "magnetometer")
    )
    se_note = "" if se_all else (
        "<p class=muted>No standard errors: this method has no joint refinement.</p>")
    return (
        "<section><h2>Coefficients</h2>"
        + _table(None, rows)
        + se_note
        + f"<p>reference field: dip {_num(ref.get('dip_deg'), 3)}° "
        f"({_esc(dip.get('source', 'given'))}"
        + (f", ± {_num(dip.get('se_deg'), 4)}°" if dip.get("se_deg") is not None else "")
        + "), total field " + (f"{_num(ref.get('total_field_ut'), 2)} µT"
                               if ref.get("total_field_ut") is not None
                               else "not known (the magnetometer is normalised to it)")
        + "; calibrated = S · (raw − b)</p>"
        + f"<table><tbody>{matrices}</tbody></table></section>"
    )


def _temperature(captures: Captures | None, validation: Captures | None) -> str:
    series, t0 = [], None
    for name, caps, colour in (("calibration poses", captures, charts.PALETTE[0]),
                               ("validation poses", validation, charts.PALETTE[2])):
        if caps is None or caps.temperature_c is None or caps.t_start is None:
            continue
        if t0 is None:
            t0 = float(caps.t_start[0])
        series.append(Series(name, [(t - t0) / 60.0 for t in caps.t_start],
                             [float(v) for v in caps.temperature_c], colour, line=True))
    if not series:
        return ""
    temps = [v for s in series for v in s.ys if v is not None]
    return ("<section><h2>Temperature over the run</h2>"
            + charts.plot(f"Probe temperature per pose (°C; {min(temps):.1f} … "
                          f"{max(temps):.1f})", series, x_label="stand time since the first "
                          "pose (min)", y_label="temperature (°C)", height=200)
            + "</section>")


def _prompts(prompts: Sequence[Mapping[str, Any]]) -> str:
    rows = [[_esc(p.get("message")), _esc(p.get("answer") or "—"), _esc(p.get("by") or "—"),
             _esc(p.get("outcome")), _esc(p.get("step") or "—")] for p in prompts]
    return "<h2>Asked of the operator</h2>" + _table(
        ["question", "answer", "by", "outcome", "step"], rows, text_columns=5)


def _steps(record: Mapping[str, Any]) -> str:
    steps = [
        [_esc(s["name"]), _esc(s["status"]), _num(s.get("duration_s"), 1),
         _esc((s.get("error") or {}).get("message", "")),
         _esc("; ".join((s.get("data") or {}).get("failures", [])[:3]))]
        for s in record.get("steps", [])
    ]
    out = ["<section><h2>Steps</h2>",
           _table(["step", "status", "stand time (s)", "error", "failures"], steps,
                  text_columns=-2)]
    timing = record.get("timing_s") or {}
    if timing:
        total = sum(timing.values()) or 1.0
        rows = [[_esc(k), _num(v, 1), f"{100 * v / total:.0f} %"] for k, v in timing.items()]
        out += ["<h2>Where the stand time went</h2>", _table(["", "s", "share"], rows)]
    return "".join(out) + "</section>"


def _read(path: Any) -> Captures | None:
    from rig.captures import CapturesError, read_captures

    try:
        return read_captures(path) if path.exists() else None
    except CapturesError:
        return None  # the report of a broken run still shows everything else


def write_report(ctx: Any) -> None:
    """The runner's ``finalize`` hook: render the record into the run's report.html (the
    captures of this run, or of the run it came from)."""
    coefficients = None
    path = ctx.files.path("coefficients.json")
    if path.exists():
        coefficients = json.loads(path.read_text(encoding="utf-8"))
    found = {}
    for name in ("captures.csv", "validation.csv"):
        try:
            found[name] = _read(ctx.artifact(name))
        except BadInput:  # not in this run's lineage: the report has no temperature
            found[name] = None
    ctx.files.record["report"] = "report.html"
    ctx.files.write("report.html", render(
        ctx.files.record, coefficients, found["captures.csv"], found["validation.csv"]))
