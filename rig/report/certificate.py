"""The calibration certificate's own parts (ISO/IEC 17025 §7.8): its number, which runs
are certificates, the head with its state, the results as found and as left with U and
the decision rule, the reference equipment, the conditions, the software and the people.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from calib.quantities import QUANTITIES
from rig import reasons
from rig.report import marks
from rig.report.issue import (
    authoriser,
    conformity,
    issuer_block,
    traceability,
    withdrawn_by,
)
from rig.report.markup import (
    esc,
    find_step,
    hash_code,
    kv,
    num,
    pass_fail,
    pose_set_text,
    slot_name,
    table,
)

if TYPE_CHECKING:  # rig.captures imports rig.records, which renders reports: no cycle
    from rig.captures import Captures


CERTIFIED = ("eol", "verify", "thermal")  # procedures whose concluded runs are certificates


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
    """A concluded EOL or verification with per-pose results, or a temperature
    calibration with results per validation temperature, is a calibration certificate;
    any other run has a report."""
    data = (find_step(record, "verify") or {}).get("data") or {}
    results = data.get("per_temperature" if record.get("procedure") == "thermal" else "poses")
    return (record.get("procedure") in CERTIFIED and record.get("status") in ("pass", "fail")
            and isinstance(results, list) and bool(results))


def certificate_head(record: Mapping[str, Any], number: str,
                     fit_method: str | None = None) -> str:
    """The certificate's issuer, number, dates, method and people, and its state marks
    (rig.report.marks)."""
    return issuer_block(record, number, "Calibration certificate", fit_method,
                        marks.head(marks.marks(record)))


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
    # as left is what the probe holds: the new calibration once written, else the one it
    # came with (a rejected calibration is shown apart, never as the probe's)
    written = bool((record.get("summary") or {}).get("coefficients_written"))
    judged = bool(found and found.get("verdict"))
    new = _results(vdata, limits, rule)
    as_found = _results(found, limits, rule) if judged else None
    as_left = new if written else as_found
    blank = ["—", "—", ""]
    rows, rejected = [], []
    for i, q in enumerate(QUANTITIES):
        limit = limits.get(q.limit_key)
        if limit is None:
            continue
        words = [esc(q.words), esc(reasons.limit_text(-limit, limit, q.unit))]
        rows.append([*words, *(as_found[i] if as_found else blank),
                     *(as_left[i] if as_left else blank)])
        rejected.append([*words, *new[i]])
    left = ("as left (the new calibration, written)" if written else
            "as left (unchanged: the calibration it came with, nothing written)")
    results = table(
        ["quantity", "limit", "as found: largest |error|", "U (k = 2)", "",
         f"{left}: largest |error|", "U (k = 2)", ""], rows)
    if not written:
        results += ("<h3>The calibration this run made, not written to the probe</h3>"
                    + table(["quantity", "limit", "largest |error|", "U (k = 2)", ""],
                            rejected))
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
    statement = conformity(record, limits, DECISION_RULES.get(rule, rule),
                           f"probe {probe.get('serial')}")
    return ("<section><h2>Item calibrated</h2>" + item
            + "<h2>Results: as found and as left</h2>" + results + notes + statement
            + as_left_in_probe(record) + traceability(record)
            + _conditions(record, captures, validation)
            + _software(record, vdata) + people_section(record) + "</section>")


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


def people_section(record: Mapping[str, Any]) -> str:
    """Who performed it, answered its questions and released it, and the audit trail of
    the release (each signature's account, role and meaning)."""
    release = record.get("release") or {}
    held = any(t.get("action") == "held" for t in release.get("trail") or [])
    answered = sorted({str(p.get("by")) for p in record.get("prompts") or [] if p.get("by")})
    operator = esc(record.get("operator"))
    if record.get("operator_account"):
        operator += f" (account {esc(record['operator_account'])})"
    rows = [
        ("performed by", operator),
        ("prompts answered by", esc(", ".join(answered) or "—")),
        ("released by", authoriser(record) if held else
         "not required ([quality] require_release = false)"),
        *([("withdrawn by", w)] if (w := withdrawn_by(record)) else []),
    ]
    trail = [[esc(t.get("at")), esc(t.get("action")),
              esc(t.get("by")) + (f" ({esc(t['account'])}, {esc(t.get('role'))})"
                                  if t.get("account") else "")
              + (f"<br><small>{esc(t['method'])}</small>" if t.get("method") else ""),
              esc(t.get("meaning") or "—"), esc(t.get("reason"))]
             for t in release.get("trail") or []]
    out = "<h2>Performed and released</h2>" + kv(rows)
    if trail:
        out += table(["time (UTC)", "action", "by", "meaning", "reason"], trail,
                     text_columns=5)
    return out
