"""The run report's sections: the unit and the station, the limits, the verification
(per-pose errors, coverage, |G| and |B|), the fit at the calibration poses, the
coefficients in terms people read, the temperature, the prompts and the steps."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from calib.quantities import ANGLES, DIP, FIELD, GRAVITY, QUANTITIES
from rig import charts, reasons
from rig.charts import HLine, Series
from rig.report.markup import (
    esc,
    find_step,
    hash_code,
    kv,
    num,
    pass_fail,
    pose_set_text,
    qualification_used,
    slot_name,
    table,
)

if TYPE_CHECKING:  # rig.captures imports rig.records, which renders reports: no cycle
    from rig.captures import Captures

def _after_the_run(record: Mapping[str, Any], write: Mapping[str, Any]) -> str:
    """What the probe holds after the run (``reasons.probe_state``), in the report's words."""
    state = reasons.probe_state(record)
    if state == "written":
        found = (" · found active after the run was lost: written but not verified"
                 if write.get("verified") is False else "")
        return (f"slot {esc(slot_name(write.get('slot')))}, sequence "
                f"{esc(write.get('sequence'))}, CRC {esc(write.get('crc'))}{found}")
    if state == "restored":
        return "the previous calibration, put back after the write failed"
    if state == "unknown":
        return ('<span class="fail">not known: the write did not end cleanly (check the '
                "probe's active calibration)</span>")
    return ("unchanged (nothing written)" if record.get("procedure") in ("eol", "write", "thermal")
            else "—")


def unit_and_station(record: Mapping[str, Any], coefficients: Mapping[str, Any] | None) -> str:
    probe = record.get("probe") or {}
    station = record.get("station") or {}
    stand = record.get("stand") or {}
    summary = record.get("summary") or {}
    ident = ((find_step(record, "identify") or {}).get("data")) or {}
    sets = record.get("pose_sets") or {}  # a thermal run's, toured at each plateau
    cal = ((find_step(record, "capture") or {}).get("data")) or sets.get("calibration") or {}
    val = ({**sets.get("validation", {}), **((find_step(record, "verify") or {}).get("data")
                                           or {})})
    write = ((find_step(record, "write") or {}).get("data")) or {}
    config = station.get("config")
    unit = [
        ("probe", f"{esc(probe.get('serial') or 'unidentified')} · "
                  f"{esc(probe.get('device_name'))} · firmware "
                  f"{esc(probe.get('firmware'))}"
                  + (" · serial scanned from the label" if ident.get("serial_from") == "label"
                     else "")),
        ("calibration before the run",
         "—" if not ident else f"slot {esc(slot_name(ident.get('active_slot')))}, sequence "
         f"{esc(ident.get('active_sequence'))}, CRC {esc(ident.get('active_crc'))}"),
        ("calibration after the run", _after_the_run(record, write)),
        ("method", esc((coefficients or {}).get("method") or "—")),
        ("operator", esc(record.get("operator"))),
        *([("aborted by", f"{esc(record['abort'].get('by') or 'nobody')}: "
                          f"{esc(record['abort'].get('reason'))}")]
          if isinstance(record.get("abort"), Mapping) else []),
        ("started · ended (UTC)", f"{esc(record.get('started_at'))} · "
                                  f"{esc(record.get('ended_at'))}"),
        ("cycle time", f"{num(summary.get('cycle_time_s'), 1)} s of stand time"),
        ("from run", esc(record.get("parent_run") or "—")),
    ]
    if "qualification" in record:
        unit.append(("station's qualification", qualification_used(record["qualification"])))
    where = [
        ("station", esc(station.get("name"))),
        ("host", esc(record.get("host"))),
        ("station config", f"{esc(config)} · {hash_code(station.get('config_sha256'))}"
                           if station.get("config_sha256") else esc(config)),
        ("stand", "—" if not stand else f"{esc(stand.get('map'))} · firmware "
                  f"{esc(stand.get('firmware'))} · {esc(stand.get('endpoint'))} "
                  f"(device {esc(stand.get('device_id'))})"),
        ("calibration poses", pose_set_text(cal)),
        ("validation poses", pose_set_text(val)),
        ("rig", esc((record.get("versions") or {}).get("rig"))),
    ]
    return (f"<h2>Unit and station</h2><div class=cols>{kv(unit)}{kv(where)}</div>")


def limits_table(verify: Mapping[str, Any]) -> str:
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
        rows.append([esc(q.words), esc(reasons.limit_text(-limit, limit, q.unit)),
                     esc(reasons.number(value, q.unit, 4)), used, pass_fail(ok)])
    skip = limits.get("azimuth_max_inclination_deg")
    note = (f"<p class=muted>TF and AZ are not checked above |INC| {skip:g}° (undefined near "
            "vertical).</p>" if skip is not None else "")
    return ("<h2>Limits</h2>"
            + table(["quantity", "limit", "largest error", "of the limit", ""], rows) + note)


def verification(data: Mapping[str, Any]) -> str:
    poses, limits = data["poses"], data.get("limits") or {}
    labels = [str(p.get("pose")) for p in poses]
    parts = ["<h2>Verification at the validation poses</h2>"]
    for q in ANGLES:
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
            esc(p.get("pose")), num(p.get("azimuth_deg"), 1), num(p.get("inclination_deg"), 1),
            num(p.get("toolface_deg"), 1),
            *(cell(p, q.record_key, q.limit_key) for q in ANGLES),
            cell(p, GRAVITY.record_key, GRAVITY.limit_key, 1000.0, 2),
            cell(p, FIELD.record_key, FIELD.limit_key, 100.0, 3),
            cell(p, DIP.record_key, DIP.limit_key), pass_fail(p.get("pass")),
        ]
        for p in poses
    ]
    parts.append(table(
        ["pose", "AZ °", "INC °", "TF °", "INC err °", "TF err °", "AZ err °", "|G| err mg",
         "|B| err %", "dip err °", ""], rows))
    parts.append("<p class=muted>Under each error: its expanded uncertainty U (k = 2).</p>")
    return "<section>" + "".join(parts) + "</section>"


def _relative(poses: Sequence[Mapping[str, Any]], key: str, limit: float | None) -> list:
    return [None if p.get(key) is None or not limit else 100 * p[key] / limit for p in poses]


def _coverage(poses: Sequence[Mapping[str, Any]], limits: Mapping[str, Any]) -> str:
    """INC, TF and AZ errors as a percentage of their limits, against the pose's
    inclination and azimuth: where the verification looked and how close it came."""
    quantities = [(q.label, q.record_key, q.limit_key, charts.PALETTE[colour])
                  for q, colour in zip(ANGLES, (0, 2, 4), strict=True)]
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
    g_lim = limits.get(GRAVITY.limit_key)
    g = [None if p.get(GRAVITY.record_key) is None else 1.0 + p[GRAVITY.record_key]
         for p in poses]
    if any(v is not None for v in g):
        lines = [] if g_lim is None else [HLine(1 + g_lim, f"1 + {g_lim:g} g"),
                                          HLine(1 - g_lim, f"1 − {g_lim:g} g")]
        out.append(charts.plot(
            "|G| per pose (g)", [Series("|G|", idx, g, charts.PALETTE[0], line=True)],
            x_label="validation pose", y_label="|G| (g)", lines=lines, x_ticks=ticks,
            band=None if g_lim is None else (1 - g_lim, 1 + g_lim),
            flag=None if g_lim is None else (1 - g_lim, 1 + g_lim), height=170,
        ))
    b_lim = limits.get(FIELD.limit_key)
    b = [None if p.get(FIELD.record_key) is None else 100 * p[FIELD.record_key]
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


def fit_residuals(fit: Mapping[str, Any], limits: Mapping[str, Any]) -> str:
    per = fit["per_pose"]
    labels = [str(p) for p in per.get("pose", [])]
    r = fit.get("residuals") or {}
    parts = ["<section><h2>The fit at the calibration poses</h2>",
             f"<p>{esc(fit.get('method'))} fit of {esc(fit.get('poses'))} poses; residuals "
             "(rms / max): "
             + ", ".join(f"{q.label} {num(r.get(q.rms_key), 4)} / {num(r.get(q.max_key), 4)}°"
                         for q in ANGLES)
             + ". The verification limits are drawn for scale.</p>"]
    for q in ANGLES:
        limit = limits.get(q.limit_key)
        values = per.get(q.record_key)
        if values is not None and limit is not None:
            parts.append(charts.bars(f"{q.label} residual per calibration pose (°)", labels,
                                     values, limit, "°", height=200))
    return "".join(parts) + "</section>"


def coefficients_table(doc: Mapping[str, Any], record: Mapping[str, Any]) -> str:
    fit = doc.get("fit") or {}
    decomposition = fit.get("decomposition") or {}
    se_all = fit.get("standard_errors") or {}
    ident = ((find_step(record, "identify") or {}).get("data")) or {}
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
        f"<tr><td class=l>{esc(sensor)} S</td><td class=l><code>"
        + "<br>".join(" ".join(f"{v: .6e}" for v in row) for row in (doc.get(sensor) or {}).get(
            "matrix", []))
        + "</code></td></tr>"
        for sensor in ("accelerometer", "magnetometer")
    )
    se_note = "" if se_all else (
        "<p class=muted>No standard errors: this method has no joint refinement.</p>")
    return (
        "<section><h2>Coefficients</h2>"
        + table(None, rows)
        + se_note
        + f"<p>reference field: dip {num(ref.get('dip_deg'), 3)}° "
        f"({esc(dip.get('source', 'given'))}"
        + (f", ± {num(dip.get('se_deg'), 4)}°" if dip.get("se_deg") is not None else "")
        + "), total field " + (f"{num(ref.get('total_field_ut'), 2)} µT"
                               if ref.get("total_field_ut") is not None
                               else "not known (the magnetometer is normalised to it)")
        + "; calibrated = S · (raw − b)</p>"
        + f"<table><tbody>{matrices}</tbody></table></section>"
    )


def temperature_chart(captures: Captures | None, validation: Captures | None) -> str:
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


def prompts_table(prompts: Sequence[Mapping[str, Any]]) -> str:
    rows = [[esc(p.get("message")), esc(p.get("answer") or "—"), esc(p.get("by") or "—"),
             esc(p.get("outcome")), esc(p.get("step") or "—")] for p in prompts]
    return "<h2>Asked of the operator</h2>" + table(
        ["question", "answer", "by", "outcome", "step"], rows, text_columns=5)


def steps_table(record: Mapping[str, Any]) -> str:
    steps = [
        [esc(s["name"]), esc(s["status"]), num(s.get("duration_s"), 1),
         esc((s.get("error") or {}).get("message", "")),
         esc("; ".join((s.get("data") or {}).get("failures", [])[:3]))]
        for s in record.get("steps", [])
    ]
    out = ["<section><h2>Steps</h2>",
           table(["step", "status", "stand time (s)", "error", "failures"], steps,
                  text_columns=-2)]
    timing = record.get("timing_s") or {}
    if timing:
        total = sum(timing.values()) or 1.0
        rows = [[esc(k), num(v, 1), f"{100 * v / total:.0f} %"] for k, v in timing.items()]
        out += ["<h2>Where the stand time went</h2>", table(["", "s", "share"], rows)]
    return "".join(out) + "</section>"
