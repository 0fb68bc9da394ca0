"""The calibration certificate's own parts (ISO/IEC 17025 §7.8): its number, which runs
are certificates, the head with its state, the results as found and as left with U and
the decision rule, the reference equipment, the conditions, the software and the people.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from calib.quantities import QUANTITIES
from rig import reasons
from rig.report import marks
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
    verify = find_step(record, "verify")
    poses = ((verify or {}).get("data") or {}).get("poses")
    return (record.get("procedure") in CERTIFIED and record.get("status") in ("pass", "fail")
            and isinstance(poses, list) and bool(poses))


def certificate_head(record: Mapping[str, Any], number: str) -> str:
    """The certificate's number, issuer and people, and its state marks (rig.report.marks)."""
    station = record.get("station") or {}
    release = record.get("release") or {}
    released = ""
    if release.get("state") == "released":
        released = (f"<div>released by <b>{esc(release.get('by'))}</b> at "
                    f"{esc(release.get('at'))} (UTC)</div>")
    return (
        "<div class=cert><h1>Calibration certificate</h1>"
        f"<div class=no>No. {esc(number)}</div>"
        f"<div>issued by calibration station {esc(station.get('name'))} "
        f"(host {esc(record.get('host'))}) · calibrated {esc(record.get('started_at'))} … "
        f"{esc(record.get('ended_at'))} (UTC) · performed by "
        f"<b>{esc(record.get('operator'))}</b></div>{released}"
        f"{marks.head(marks.marks(record))}</div>"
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
        rows.append([esc(reasons.number(value, q.unit, 4)), esc(reasons.number(u, q.unit, 4)),
                     pass_fail(_conforms(value, plus, limits.get(q.limit_key), rule))])
    return rows


def certificate_body(
    record: Mapping[str, Any], coefficients: Mapping[str, Any] | None,
    captures: Captures | None, validation: Captures | None,
) -> str:
    """What ISO/IEC 17025 7.8 asks of a calibration certificate, first: the item and its
    condition, the results as found and as left with their uncertainty and the decision
    rule, the reference equipment, the conditions, the software and configuration, and
    who performed and released it."""
    probe = record.get("probe") or {}
    vdata = (find_step(record, "verify") or {}).get("data") or {}
    ident = (find_step(record, "identify") or {}).get("data") or {}
    limits = vdata.get("limits") or {}
    rule = str(vdata.get("decision") or limits.get("decision") or "simple")
    found = vdata.get("as_found")
    if found is None:
        condition = "not judged in this run (no identification of the probe)"
    elif found.get("slot") == 0:
        condition = "received without a calibration (no active calibration block)"
    else:
        condition = (f"received with calibration slot {esc(slot_name(found.get('slot')))}, "
                     f"sequence {esc(found.get('sequence'))}, CRC {esc(found.get('crc'))}")
        if found.get("verdict"):
            condition += (" — as found: " + pass_fail(found["verdict"] == "pass")
                          + " against the limits below")
        elif found.get("note"):
            condition += f" — {esc(found['note'])}"
    item = kv([
        ("item", f"inclinometer probe {esc(probe.get('device_name'))}, serial "
                 f"<b>{esc(probe.get('serial'))}</b>"
                 + (" (scanned from its label)" if ident.get("serial_from") == "label" else "")),
        ("firmware", esc(probe.get("firmware"))),
        ("condition as received", condition),
        ("method", f"multi-pose calibration on a motorised stand, "
                   f"{esc((coefficients or {}).get('method') or '—')} fit; verification at "
                   f"{esc(len(vdata.get('poses') or []))} validation poses"),
    ])
    rows = []
    as_left = _results(vdata, limits, rule)
    as_found = _results(found, limits, rule) if found and found.get("verdict") else None
    for i, q in enumerate(QUANTITIES):
        limit = limits.get(q.limit_key)
        if limit is None:
            continue
        rows.append([esc(q.words), esc(reasons.limit_text(-limit, limit, q.unit)),
                     *(as_found[i] if as_found else ["—", "—", ""]), *as_left[i]])
    results = table(
        ["quantity", "limit", "as found: largest |error|", "U (k = 2)", "",
         "as left: largest |error|", "U (k = 2)", ""], rows)
    sources = vdata.get("uncertainty_sources") or []
    skip = limits.get("azimuth_max_inclination_deg")
    notes = (
        f"<p>Decision rule: {esc(DECISION_RULES.get(rule, rule))} ([limits] decision = "
        f"{esc(rule)}). U is the expanded uncertainty with coverage factor k = "
        f"{num(vdata.get('coverage_factor', 2), 0)} (about 95 % coverage), from "
        f"{esc(', '.join(sources) or 'no stated source')}; the largest |error| and the "
        "largest U may be at different poses, conformity is judged pose by pose."
        + (f" TF and AZ are not judged above |INC| {skip:g}°." if skip is not None else "")
        + "</p>"
    )
    return ("<section><h2>Item calibrated</h2>" + item
            + "<h2>Results: as found and as left</h2>" + results + notes
            + as_left_in_probe(record) + _reference_equipment(record)
            + _conditions(record, captures, validation)
            + _software(record, vdata) + _people(record) + "</section>")


def as_left_in_probe(record: Mapping[str, Any]) -> str:
    """The as-left evidence from the probe itself (the write step's ``as_left``): its own
    calibrated output at the poses asked, against the limits and against the written
    coefficients on the same samples — or its block re-read over a fresh connection."""
    data = (find_step(record, "write") or {}).get("data") or {}
    left = data.get("as_left")
    if not isinstance(left, Mapping):
        return ""
    head = (f"<p>Evidence: {esc(left.get('evidence'))} — "
            f"{pass_fail(left.get('verdict') == 'pass')}.</p>")
    poses = left.get("poses") if isinstance(left.get("poses"), list) else []
    if poses:
        shown = [q for q in QUANTITIES if q.key != "dip"]
        rows = [[esc(p.get("pose")), *(esc(reasons.number(p.get(q.record_key), q.unit, 4))
                                       for q in shown),
                 esc(reasons.number(p.get("gravity_disagreement_g"), "g", 2))]
                for p in poses if isinstance(p, Mapping)]
        head += table(["pose", *(f"{q.label} error" for q in shown),
                       "its output − the written coefficients"], rows)
    elif left.get("crc"):
        head += kv([("active block re-read", f"slot {esc(slot_name(left.get('slot')))}, CRC "
                                             f"{esc(left.get('crc'))}")])
    failures = "".join(f'<p class="warn">{esc(f)}</p>' for f in left.get("failures") or [])
    return "<h2>As left in the probe</h2>" + head + failures


def _due(value: str | None, overdue: Sequence[str], what: str) -> str:
    if not value:
        return "—"
    late = any(what in o for o in overdue)
    return (f'<span class="warn">{esc(value)} — OVERDUE</span>' if late
            else esc(value))


def _reference_equipment(record: Mapping[str, Any]) -> str:
    ref = record.get("reference_equipment") or {}
    stand = record.get("stand") or {}
    q = record.get("qualification") or {}
    overdue = ref.get("overdue") or []
    rows = [
        ("stand", "—" if not stand else f"{esc(stand.get('map'))}, firmware "
                  f"{esc(stand.get('firmware'))} at {esc(stand.get('endpoint'))}"),
        ("stand asset number", esc(ref.get("stand_asset"))),
        ("stand calibration due", _due(ref.get("stand_calibration_due"), overdue, "stand")),
        ("master probe", esc(ref.get("master_serial"))),
        ("master probe's certificate", "—" if not ref.get("master_certificate") else
         f"{esc(ref['master_certificate'])} · {hash_code(ref.get('master_certificate_sha256'))}"),
        ("master probe calibration due",
         _due(ref.get("master_calibration_due"), overdue, "master probe")),
        ("station qualification", qualification_used(q) if q else "—"),
    ]
    warning = "".join(f'<p class="warn">{esc(o)}</p>' for o in overdue)
    return "<h2>Reference equipment and traceability</h2>" + kv(rows) + warning


def _range_c(caps: Captures | None) -> str:
    if caps is None or caps.temperature_c is None or not len(caps.temperature_c):
        return "not measured"
    values = [float(v) for v in caps.temperature_c]
    return f"{min(values):.1f} … {max(values):.1f} °C ({len(values)} poses)"


def _conditions(
    record: Mapping[str, Any], captures: Captures | None, validation: Captures | None
) -> str:
    rows = [
        ("probe temperature, calibration poses", esc(_range_c(captures))),
        ("probe temperature, validation poses", esc(_range_c(validation))),
    ]
    # a thermal wait that ran out with the probe still warming (procedures.capture)
    warm = [w for w in record.get("warnings") or [] if "thermal wait" in str(w)]
    if warm:
        rows.append(("warning", "<br>".join(f'<span class="warn">{esc(w)}</span>'
                                            for w in warm)))
    return "<h2>Conditions</h2>" + kv(rows)


def _software(record: Mapping[str, Any], vdata: Mapping[str, Any]) -> str:
    station = record.get("station") or {}
    cal = (find_step(record, "capture") or {}).get("data") or {}
    rows = [(f"{name}", esc(version)) for name, version in
            (record.get("versions") or {}).items()]
    rows += [
        ("station config", f"{esc(station.get('config'))} · "
                           f"SHA-256 {hash_code(station.get('config_sha256'))}"),
        ("calibration poses", pose_set_text(cal)),
        ("validation poses", pose_set_text(vdata)),
        ("coefficients verified", f"SHA-256 {hash_code(vdata.get('coefficients_sha256'))}"),
    ]
    return "<h2>Software and configuration</h2>" + kv(rows)


def _people(record: Mapping[str, Any]) -> str:
    release = record.get("release") or {}
    answered = sorted({str(p.get("by")) for p in record.get("prompts") or [] if p.get("by")})
    rows = [
        ("performed by", esc(record.get("operator"))),
        ("prompts answered by", esc(", ".join(answered) or "—")),
        ("released by", "not required ([quality] require_release = false)" if not release
         else f"{esc(release.get('by'))} at {esc(release.get('at'))}"
         if release.get("state") == "released" else '<span class="fail">awaiting release</span>'),
    ]
    trail = [[esc(t.get("at")), esc(t.get("action")), esc(t.get("by")), esc(t.get("reason"))]
             for t in release.get("trail") or []]
    out = "<h2>Performed and released</h2>" + kv(rows)
    if trail:
        out += table(["time (UTC)", "action", "by", "reason"], trail, text_columns=4)
    return out
