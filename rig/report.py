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
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calib.quantities import QUANTITIES
from rig import charts, reasons
from rig.charts import HLine, Series
from rig.errors import BadInput

if TYPE_CHECKING:  # rig.captures imports rig.records, which renders reports: no cycle
    from rig.captures import Captures
    from rig.records.store import RunFiles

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
code.hash { font-size: .85em; word-break: break-all }
.cert { border: 2px solid var(--ink); padding: .4em .8em; margin: 0 0 1em }
.cert h1 { margin: 0 } .cert .no { font-size: 1.1em; font-weight: 700 }
.warn { color: var(--aborted); font-weight: 700 }
@page { size: A4; margin: 16mm 11mm 16mm }
@media print {
  body { margin: 0; max-width: none; padding: 0; font-size: 10.5px }
  h2 { break-after: avoid }
  th, .verdict, table.kv td:first-child {
    print-color-adjust: exact; -webkit-print-color-adjust: exact }
  svg.chart { max-height: 62mm }
  .cols { grid-template-columns: 1fr 1fr }
}
"""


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
    """A digest in full (a certificate names exactly what it used), breaking anywhere."""
    return "—" if not digest else f"<code class=hash>{_esc(digest)}</code>"


def _outcome(ok: bool | None) -> str:
    if ok is None:
        return ""
    return '<span class="pass">pass</span>' if ok else '<span class="fail">FAIL</span>'


CERTIFIED = ("eol", "verify")  # procedures whose concluded runs are certificates
DECISION_RULES = {
    "simple": "simple acceptance (ILAC-G8:09/2019, 4.2.1; shared risk): a result conforms "
              "when its error is within the limit; its expanded uncertainty is stated, not "
              "subtracted",
    "guarded": "guarded acceptance (ILAC-G8:09/2019, 4.2.2; guard band w = U): a result "
               "conforms when |error| + U is within the limit, so the probability of a "
               "false accept is below 2.5 %",
}


def certificate_number(record: Mapping[str, Any]) -> str:
    """Unique across the line: the station's name and the run id (unique on a station)."""
    station = (record.get("station") or {}).get("name") or "station"
    return f"{station}-{record.get('run_id')}"


def is_certificate(record: Mapping[str, Any]) -> bool:
    """A concluded EOL or verification with per-pose results is a calibration certificate;
    any other run has a report."""
    verify = _step(record, "verify")
    poses = ((verify or {}).get("data") or {}).get("poses")
    return (record.get("procedure") in CERTIFIED and record.get("status") in ("pass", "fail")
            and isinstance(poses, list) and bool(poses))


def _css_string(value: Any) -> str:
    """Text as a CSS string literal (the page boxes' content): quotes, backslashes,
    control characters and angle brackets escaped, so it can end neither the string nor
    the style element."""
    out = []
    for ch in str(value):
        if ch.isalnum() or ch in " -_.:/·#()+,":
            out.append(ch)
        else:
            out.append(f"\\{ord(ch):x} ")
    return '"' + "".join(out) + '"'


def _page_boxes(title: str, serial: str) -> str:
    """Every printed page names the document and the probe and says "page k of n" (CSS
    page margin boxes: Chromium ≥ 131 prints them; the browser's own header and footer
    give way to them)."""
    font = "font: 8.5px system-ui, sans-serif; color: #333"
    return (
        "@page { "
        f"@top-left {{ content: {_css_string(title)}; {font} }} "
        f"@top-right {{ content: {_css_string('probe ' + serial)}; {font} }} "
        f'@bottom-right {{ content: "page " counter(page) " of " counter(pages); {font} }} '
        "}"
    )


def render(
    record: Mapping[str, Any],
    coefficients: Mapping[str, Any] | None = None,
    captures: Captures | None = None,
    validation: Captures | None = None,
) -> str:
    status = str(record.get("status", "running"))
    serial = (record.get("probe") or {}).get("serial") or "unidentified"
    why, todo = reasons.reason(record), reasons.instruction(record)
    certificate = is_certificate(record)
    number = certificate_number(record)
    title = (f"Calibration certificate {number}" if certificate
             else f"Run report {number}")
    out = [
        "<!doctype html><html lang=en><head><meta charset=utf-8>",
        f"<title>{_esc(serial)} {_esc(record.get('run_id'))} {_esc(status.upper())}</title>",
        f"<style>{_STYLE}{_page_boxes(title, serial)}</style></head><body>",
    ]
    if certificate:
        out.append(_certificate_head(record, number))
    out += [
        f"<h1>Probe {_esc(serial)} — {_esc(record.get('procedure'))} "
        f"<span class=muted>run {_esc(record.get('run_id'))}</span></h1>",
        f'<div class=head><div class="verdict v-{_esc(status)}">{_esc(status.upper())}</div>'
        f"<div>{f'<div class=reason>{_esc(why)}</div>' if why else ''}"
        f"{f'<div class=todo>{_esc(todo)}</div>' if todo else ''}</div></div>",
    ]
    if certificate:
        out.append(_certificate(record, coefficients, captures, validation))
    out.append(_identity(record, coefficients))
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
    if record.get("procedure") == "thermal":
        out.append(_thermal(record))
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
    out.append(f"<p class=muted><small>{_esc(versions)}</small></p>")
    if certificate:
        out.append("<p class=muted><small>The results relate only to the item calibrated, "
                   "at the time of its calibration. This certificate may be reproduced in "
                   f"full only. End of certificate {_esc(number)}.</small></p>")
    out.append("</body></html>")
    return "\n".join(out)


def _certificate_head(record: Mapping[str, Any], number: str) -> str:
    station = record.get("station") or {}
    release = record.get("release") or {}
    state = release.get("state")
    if state == "awaiting":
        released = ('<div class="fail">AWAITING RELEASE: not valid until a second person '
                    "releases it (rig runs release)</div>")
    elif state == "released":
        released = (f"<div>released by <b>{_esc(release.get('by'))}</b> at "
                    f"{_esc(release.get('at'))} (UTC)</div>")
    else:
        released = ""
    return (
        "<div class=cert><h1>Calibration certificate</h1>"
        f"<div class=no>No. {_esc(number)}</div>"
        f"<div>issued by calibration station {_esc(station.get('name'))} "
        f"(host {_esc(record.get('host'))}) · calibrated {_esc(record.get('started_at'))} … "
        f"{_esc(record.get('ended_at'))} (UTC) · performed by "
        f"<b>{_esc(record.get('operator'))}</b></div>{released}</div>"
    )


def _conforms(value: float | None, plus_u: float | None, limit: float | None,
              rule: str) -> bool | None:
    if limit is None or value is None:
        return None
    if rule == "guarded":
        return plus_u is not None and plus_u <= limit
    return value <= limit


def _results(data: Mapping[str, Any], limits: Mapping[str, Any], rule: str
             ) -> list[str]:
    """One result's cells per quantity: largest |error|, largest U (k = 2), conformity."""
    rows = []
    for q in QUANTITIES:
        value = data.get(q.max_key)
        u = (data.get("max_u") or {}).get(q.key)
        plus = (data.get("max_err_plus_u") or {}).get(q.key)
        rows.append([_esc(reasons.number(value, q.unit, 4)), _esc(reasons.number(u, q.unit, 4)),
                     _outcome(_conforms(value, plus, limits.get(q.limit_key), rule))])
    return rows


def _certificate(
    record: Mapping[str, Any], coefficients: Mapping[str, Any] | None,
    captures: Captures | None, validation: Captures | None,
) -> str:
    """What ISO/IEC 17025 7.8 asks of a calibration certificate, first: the item and its
    condition, the results as found and as left with their uncertainty and the decision
    rule, the reference equipment, the conditions, the software and configuration, and
    who performed and released it."""
    probe = record.get("probe") or {}
    vdata = (_step(record, "verify") or {}).get("data") or {}
    ident = (_step(record, "identify") or {}).get("data") or {}
    limits = vdata.get("limits") or {}
    rule = str(vdata.get("decision") or limits.get("decision") or "simple")
    found = vdata.get("as_found")
    if found is None:
        condition = "not judged in this run (no identification of the probe)"
    elif found.get("slot") == 0:
        condition = "received without a calibration (no active calibration block)"
    else:
        condition = (f"received with calibration slot {_esc(_slot(found.get('slot')))}, "
                     f"sequence {_esc(found.get('sequence'))}, CRC {_esc(found.get('crc'))}")
        if found.get("verdict"):
            condition += (" — as found: " + _outcome(found["verdict"] == "pass")
                          + " against the limits below")
        elif found.get("note"):
            condition += f" — {_esc(found['note'])}"
    item = _kv([
        ("item", f"inclinometer probe {_esc(probe.get('device_name'))}, serial "
                 f"<b>{_esc(probe.get('serial'))}</b>"
                 + (" (scanned from its label)" if ident.get("serial_from") == "label" else "")),
        ("firmware", _esc(probe.get("firmware"))),
        ("condition as received", condition),
        ("method", f"multi-pose calibration on a motorised stand, "
                   f"{_esc((coefficients or {}).get('method') or '—')} fit; verification at "
                   f"{_esc(len(vdata.get('poses') or []))} validation poses"),
    ])
    rows = []
    as_left = _results(vdata, limits, rule)
    as_found = _results(found, limits, rule) if found and found.get("verdict") else None
    for i, q in enumerate(QUANTITIES):
        limit = limits.get(q.limit_key)
        if limit is None:
            continue
        rows.append([_esc(q.words), _esc(reasons.limit_text(-limit, limit, q.unit)),
                     *(as_found[i] if as_found else ["—", "—", ""]), *as_left[i]])
    results = _table(
        ["quantity", "limit", "as found: largest |error|", "U (k = 2)", "",
         "as left: largest |error|", "U (k = 2)", ""], rows)
    sources = vdata.get("uncertainty_sources") or []
    skip = limits.get("azimuth_max_inclination_deg")
    notes = (
        f"<p>Decision rule: {_esc(DECISION_RULES.get(rule, rule))} ([limits] decision = "
        f"{_esc(rule)}). U is the expanded uncertainty with coverage factor k = "
        f"{_num(vdata.get('coverage_factor', 2), 0)} (about 95 % coverage), from "
        f"{_esc(', '.join(sources) or 'no stated source')}; the largest |error| and the "
        "largest U may be at different poses, conformity is judged pose by pose."
        + (f" TF and AZ are not judged above |INC| {skip:g}°." if skip is not None else "")
        + "</p>"
    )
    return ("<section><h2>Item calibrated</h2>" + item
            + "<h2>Results: as found and as left</h2>" + results + notes
            + _reference_equipment(record) + _conditions(captures, validation)
            + _software(record, vdata) + _people(record) + "</section>")


def _due(value: str | None, overdue: Sequence[str], what: str) -> str:
    if not value:
        return "—"
    late = any(what in o for o in overdue)
    return (f'<span class="warn">{_esc(value)} — OVERDUE</span>' if late
            else _esc(value))


def _reference_equipment(record: Mapping[str, Any]) -> str:
    ref = record.get("reference_equipment") or {}
    stand = record.get("stand") or {}
    q = record.get("qualification") or {}
    overdue = ref.get("overdue") or []
    rows = [
        ("stand", "—" if not stand else f"{_esc(stand.get('map'))}, firmware "
                  f"{_esc(stand.get('firmware'))} at {_esc(stand.get('endpoint'))}"),
        ("stand asset number", _esc(ref.get("stand_asset"))),
        ("stand calibration due", _due(ref.get("stand_calibration_due"), overdue, "stand")),
        ("master probe", _esc(ref.get("master_serial"))),
        ("master probe's certificate", "—" if not ref.get("master_certificate") else
         f"{_esc(ref['master_certificate'])} · {_short(ref.get('master_certificate_sha256'))}"),
        ("master probe calibration due",
         _due(ref.get("master_calibration_due"), overdue, "master probe")),
        ("station qualification", _qualification_used(q) if q else "—"),
    ]
    warning = "".join(f'<p class="warn">{_esc(o)}</p>' for o in overdue)
    return "<h2>Reference equipment and traceability</h2>" + _kv(rows) + warning


def _range_c(caps: Captures | None) -> str:
    if caps is None or caps.temperature_c is None or not len(caps.temperature_c):
        return "not measured"
    values = [float(v) for v in caps.temperature_c]
    return f"{min(values):.1f} … {max(values):.1f} °C ({len(values)} poses)"


def _conditions(captures: Captures | None, validation: Captures | None) -> str:
    return "<h2>Conditions</h2>" + _kv([
        ("probe temperature, calibration poses", _esc(_range_c(captures))),
        ("probe temperature, validation poses", _esc(_range_c(validation))),
    ])


def _software(record: Mapping[str, Any], vdata: Mapping[str, Any]) -> str:
    station = record.get("station") or {}
    cal = (_step(record, "capture") or {}).get("data") or {}
    rows = [(f"{name}", _esc(version)) for name, version in
            (record.get("versions") or {}).items()]
    rows += [
        ("station config", f"{_esc(station.get('config'))} · "
                           f"SHA-256 {_short(station.get('config_sha256'))}"),
        ("calibration poses", _pose_set(cal)),
        ("validation poses", _pose_set(vdata)),
        ("coefficients verified", f"SHA-256 {_short(vdata.get('coefficients_sha256'))}"),
    ]
    return "<h2>Software and configuration</h2>" + _kv(rows)


def _people(record: Mapping[str, Any]) -> str:
    release = record.get("release") or {}
    answered = sorted({str(p.get("by")) for p in record.get("prompts") or [] if p.get("by")})
    rows = [
        ("performed by", _esc(record.get("operator"))),
        ("prompts answered by", _esc(", ".join(answered) or "—")),
        ("released by", "not required ([quality] require_release = false)" if not release
         else f"{_esc(release.get('by'))} at {_esc(release.get('at'))}"
         if release.get("state") == "released" else '<span class="fail">awaiting release</span>'),
    ]
    trail = [[_esc(t.get("at")), _esc(t.get("action")), _esc(t.get("by")), _esc(t.get("reason"))]
             for t in release.get("trail") or []]
    out = "<h2>Performed and released</h2>" + _kv(rows)
    if trail:
        out += _table(["time (UTC)", "action", "by", "reason"], trail, text_columns=4)
    return out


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
        *([("aborted by", f"{_esc(record['abort'].get('by') or 'nobody')}: "
                          f"{_esc(record['abort'].get('reason'))}")]
          if isinstance(record.get("abort"), Mapping) else []),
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


def _thermal(record: Mapping[str, Any]) -> str:
    """A temperature calibration: errors per validation temperature, the coefficients
    against temperature, and the chamber time of each temperature against its bound."""
    out = ["<h2>Temperature calibration</h2>"]
    vstep = _step(record, "verify") or {}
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
        out.append(_table(
            ("°C", "poses", "max INC °", "max AZ °", "max TF °", ""),
            [(_num(r["temperature_c"], 1), str(r["poses"]), _num(r.get("max_inc_err_deg"), 4),
              _num(r.get("max_az_err_deg"), 3), _num(r.get("max_tf_err_deg"), 3),
              _outcome(r.get("pass"))) for r in verify],
        ))
    fit = ((_step(record, "fit") or {}).get("data") or {}).get("coefficients_vs_temperature")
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
    if chamber.get("temperatures"):
        out.append(_table(
            ("°C", "role", "probe °C", "soak s", "bound s", "tour s"),
            [(_num(c["temperature_c"], 1), _esc(c["role"]), _num(c["probe_c"], 2),
              _num(c["soak_s"], 0), _num(c["bound_s"], 0), _num(c["tour_s"], 0))
             for c in chamber["temperatures"]],
        ))
        out.append(f"<p>chamber time {_num(chamber.get('chamber_s'), 0)} s; soaks "
                   f"{_num(chamber.get('soak_s'), 0)} s against a bound of "
                   f"{_num(chamber.get('soak_bound_s'), 0)} s (ratio "
                   f"{_num(chamber.get('soak_over_bound'), 3)})</p>")
    left = record.get("sleeve_left") or {}
    if left:
        off = {True: "off", False: "NOT off", None: "not answering (its watchdog holds it off)"}
        out.append(f"<p>the sleeve was left {_esc(off.get(left.get('off'), '?'))} at "
                   f"{_num(left.get('air_c'), 1)} °C</p>")
    return "\n".join(out)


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
    for q in QUANTITIES:
        limit = limits.get(q.limit_key)
        if limit is None:
            continue
        m = measured.get(q.max_key) or {}
        value = m.get("value", data.get(q.max_key))
        ok = None if value is None else value <= limit
        used = f"{100 * value / limit:.0f} %" if value is not None and limit else "—"
        rows.append([_esc(q.words), _esc(reasons.limit_text(-limit, limit, q.unit)),
                     _esc(reasons.number(value, q.unit, 4)), used, _outcome(ok)])
    skip = limits.get("azimuth_max_inclination_deg")
    note = (f"<p class=muted>TF and AZ are not checked above |INC| {skip:g}° (undefined near "
            "vertical).</p>" if skip is not None else "")
    return ("<h2>Limits</h2>"
            + _table(["quantity", "limit", "largest error", "of the limit", ""], rows) + note)


def _verification(data: Mapping[str, Any]) -> str:
    poses, limits = data["poses"], data.get("limits") or {}
    labels = [str(p.get("pose")) for p in poses]
    parts = ["<h2>Verification at the validation poses</h2>"]
    for q in QUANTITIES[:3]:  # the angles: INC, TF, AZ
        limit = limits.get(q.limit_key)
        if limit is not None:
            parts.append(charts.bars(f"{q.name.capitalize()} error per pose (limit ±{limit:g}°)",
                                     labels, [p.get(q.record_key) for p in poses], limit, "°"))
    parts.append(_coverage(poses, limits))
    parts.append(_magnitudes(poses, limits))

    def cell(p: Mapping[str, Any], key: str, limit_key: str, scale: float = 1.0,
             digits: int = 4) -> str:
        value, limit = p.get(key), limits.get(limit_key)
        if value is None:
            return "—"
        bad = limit is not None and abs(value) > limit
        u = p.get(f"{key.split('_')[0]}_u")  # its expanded uncertainty (k = 2)
        spread = "" if u is None else f"<br><small class=muted>± {u * scale:.{digits}f}</small>"
        return (f'<span class="{"fail" if bad else ""}">{value * scale:+.{digits}f}</span>'
                + spread)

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
    parts.append("<p class=muted>Under each error: its expanded uncertainty U (k = 2).</p>")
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
    write_files(ctx.files, ctx.artifact, ctx.config.quality.pdf)


def rewrite_report(files: RunFiles, pdf: str = "off") -> None:
    """Render the report of a run that has ended again (after a release), its artifacts
    from its own directory or the runs it came from."""
    store = files.store

    def artifact(name: str) -> Path:
        record: Mapping[str, Any] | None = files.record
        run_dir = files.dir
        while record is not None and run_dir is not None:
            if (run_dir / name).exists():
                return run_dir / name
            parent = record.get("parent_run")
            if parent is None:
                break
            run_dir, record = store.find(parent), store.load(parent)
        raise BadInput(f"{name} not found in run {files.run_id} or the runs it came from")

    write_files(files, artifact, pdf)


def write_files(files: RunFiles, artifact: Callable[[str], Path], pdf: str = "off") -> None:
    """report.html of the record in ``files`` (and certificate.pdf, with a renderer)."""
    coefficients = None
    path = files.path("coefficients.json")
    if path.exists():
        coefficients = json.loads(path.read_text(encoding="utf-8"))
    found = {}
    for name in ("captures.csv", "validation.csv"):
        try:
            found[name] = _read(artifact(name))
        except BadInput:  # not in this run's lineage: the report has no temperature
            found[name] = None
    files.record["report"] = "report.html"
    report = files.write("report.html", render(
        files.record, coefficients, found["captures.csv"], found["validation.csv"]))
    browser = pdf_renderer(pdf)
    if browser is not None and is_certificate(files.record):
        try:
            print_pdf(report, files.path("certificate.pdf"), browser)
            files.record["certificate"] = "certificate.pdf"
        except BadInput as exc:  # the HTML report stands; its print stylesheet does it
            files.record.setdefault("warnings", []).append(str(exc))


def certificate_pdf(run_dir: Path, record: Mapping[str, Any], setting: str) -> Path:
    """The run's certificate.pdf, printed now from its report.html when it has none (or
    an older one): ``BadInput`` for a run that is not a certificate or without a browser
    (``[quality] pdf``; "off" still finds Chromium on the PATH when asked)."""
    if not is_certificate(record):
        raise BadInput(f"run {record.get('run_id')} is not a calibration certificate "
                       "(only a concluded EOL or verification is)")
    html_path, pdf_path = run_dir / "report.html", run_dir / "certificate.pdf"
    if not html_path.is_file():
        raise BadInput(f"run {record.get('run_id')} has no report.html")
    if pdf_path.is_file() and pdf_path.stat().st_mtime_ns >= html_path.stat().st_mtime_ns:
        return pdf_path
    browser = pdf_renderer("auto" if setting == "off" else setting)
    if browser is None:
        raise BadInput("no PDF renderer: install Chromium or set [quality] pdf to a "
                       "browser's path (or print report.html from a browser)")
    return print_pdf(html_path, pdf_path, browser)


_BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
PDF_TIMEOUT_S = 180.0  # wall: Chromium on a loaded PC (2 s idle, 50 s at a load of 25)


def pdf_renderer(setting: str) -> str | None:
    """The browser that prints certificates to PDF: ``[quality] pdf`` "off" (none),
    "auto" (Chromium on the PATH, if any) or a path."""
    if setting == "off":
        return None
    if setting == "auto":
        return next((found for name in _BROWSERS if (found := shutil.which(name))), None)
    return setting


def print_pdf(html_path: Path, pdf_path: Path, browser: str) -> Path:
    """Print ``html_path`` to ``pdf_path`` with headless Chromium (A4 and the page boxes
    from the report's own print stylesheet; nothing loaded from anywhere). ``BadInput``
    naming the browser when it fails."""
    partial = pdf_path.with_name(pdf_path.name + ".part")
    with tempfile.TemporaryDirectory(prefix="rig-pdf-") as profile:
        command = [
            browser, "--headless", "--disable-gpu", "--no-first-run", "--disable-extensions",
            # the line has no Internet: nothing in the background tries to reach it
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--disable-default-apps", "--no-pdf-header-footer", f"--user-data-dir={profile}",
            f"--print-to-pdf={partial}", html_path.resolve().as_uri(),
        ]
        if os.geteuid() == 0:  # Chromium refuses root without it (a container, CI)
            command.insert(1, "--no-sandbox")
        try:
            done = subprocess.run(command, capture_output=True, timeout=PDF_TIMEOUT_S,
                                  check=False)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise BadInput(f"certificate.pdf not written: {browser}: {exc}") from None
    if done.returncode != 0 or not partial.exists() or partial.stat().st_size == 0:
        partial.unlink(missing_ok=True)
        tail = done.stderr.decode("utf-8", "replace").strip().splitlines()[-1:] or [""]
        raise BadInput(f"certificate.pdf not written: {browser} exited {done.returncode} "
                       f"{tail[0][:200]}")
    os.replace(partial, pdf_path)
    return pdf_path
