"""What makes a certificate a laboratory's (ISO/IEC 17025 §7.8.2.1, §7.8.4, §7.8.6): who
issues it (``[station.laboratory]``: name, address, accreditation), for whom (the
customer), its number and date of issue, the method and its version, who performed it and
who authorised it with their role, the specification its statement of conformity is made
against, and the traceability of each reference — certificate number, issuer, due date.
Shared by the EOL's certificate and the thermal run's."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from calib.quantities import QUANTITIES
from rig import reasons
from rig.report.markup import esc, hash_code, kv, qualification_used, table


def method_id(record: Mapping[str, Any], fit_method: str | None) -> str:
    """The method's identifier and version: rig's procedure and fit, at rig's version."""
    rig = (record.get("versions") or {}).get("rig") or "?"
    kind = f"rig-{record.get('procedure')}" + (f"/{fit_method}" if fit_method else "")
    return f"{kind}, version {rig}"


def never_issued(release: Mapping[str, Any]) -> bool:
    """A certificate held for release and withdrawn before anyone released it."""
    return release.get("state") == "withdrawn" and not release.get("signature") and any(
        t.get("action") == "held" for t in release.get("trail") or [])


def issued(record: Mapping[str, Any]) -> str:
    """The date of issue: the release's, when it needs one, else the run's end."""
    release = record.get("release") or {}
    if release.get("state") == "awaiting":
        return "not issued yet: awaiting release"
    if never_issued(release):
        return "never issued: withdrawn before its release"
    at = release.get("at") if release.get("signature") else record.get("ended_at")
    return str(at or "—")[:10]


def authoriser(record: Mapping[str, Any]) -> str:
    release = record.get("release") or {}
    if release.get("signature"):  # the release's
        signature = release["signature"]
        return (f"<b>{esc(release.get('by'))}</b> ({esc(release.get('account'))}), "
                f"{esc(signature.get('role') or 'quality')} — electronic signature at "
                f"{esc(release.get('at'))} (UTC)")
    if release.get("state") == "awaiting":
        return '<span class="fail">awaiting release by a quality account</span>'
    if never_issued(release):
        return '<span class="fail">nobody: withdrawn before its release</span>'
    return (f"<b>{esc(record.get('operator'))}</b>, operator (performed and authorised it: "
            "[quality] require_release = false)")


def withdrawn_by(record: Mapping[str, Any]) -> str | None:
    """Who withdrew the certificate, when and why (None: it stands)."""
    w = (record.get("release") or {}).get("withdrawal")
    if not w:
        return None
    return (f'<span class="fail"><b>{esc(w.get("name"))}</b> ({esc(w.get("account"))}), '
            f"{esc(w.get('role'))} — electronic signature at {esc(w.get('at'))} (UTC): "
            f"{esc(w.get('reason'))}</span>")


def issuer_block(record: Mapping[str, Any], number: str, title: str,
                 fit_method: str | None, marks: str = "") -> str:
    """The certificate's head: the laboratory, the number, the customer, the dates, the
    method and the people."""
    lab = record.get("laboratory") or {}
    station = record.get("station") or {}
    where = (f"calibration station {esc(station.get('name'))} (host "
             f"{esc(record.get('host'))})")
    name = esc(lab.get("name")) if lab.get("name") else where
    head = [f"<div class=lab><b>{name}</b>"]
    if lab.get("address"):
        head.append(f"<br>{esc(lab['address'])}")
    if lab.get("accreditation"):
        head.append(f"<br>accreditation {esc(lab['accreditation'])}")
    head.append("</div>")
    operator = esc(record.get("operator"))
    if record.get("operator_account"):
        operator += f" ({esc(record['operator_account'])})"
    method = esc(method_id(record, fit_method))
    if lab.get("method_document"):
        method += f"; described in {esc(lab['method_document'])}"
    rows = kv([
        ("customer", esc(record.get("customer") or "—")),
        ("date of issue", esc(issued(record))),
        ("calibrated", f"{esc(record.get('started_at'))} … {esc(record.get('ended_at'))} "
                       f"(UTC)" + (f" at {where}" if lab.get("name") else "")),
        ("method", method),
        ("performed by", operator),
        ("authorised by", authoriser(record)),
        *([("withdrawn by", w)] if (w := withdrawn_by(record)) else []),
    ])
    return (f"<div class=cert>{''.join(head)}<h1>{esc(title)}</h1>"
            f"<div class=no>No. {esc(number)}</div>{rows}{marks}</div>")


def specification(record: Mapping[str, Any], limits: Mapping[str, Any]) -> str:
    """What the statement of conformity is made against: ``[quality] specification``,
    with the limits it puts to each quantity."""
    named = record.get("specification")
    station = record.get("station") or {}
    bounds = ", ".join(
        f"{q.label} {reasons.limit_text(-limits[q.limit_key], limits[q.limit_key], q.unit)}"
        for q in QUANTITIES if limits.get(q.limit_key) is not None)
    source = (f"{esc(named)}: " if named else
              f"the station's limits ([limits] of {esc(station.get('config'))}): ")
    return source + esc(bounds)


def conformity(record: Mapping[str, Any], limits: Mapping[str, Any], rule_words: str,
               what: str = "the item") -> str:
    verdict = record.get("status")
    says = ("conforms to" if verdict == "pass" else "does not conform to")
    return (f"<p class=conformity><b>Statement of conformity:</b> {esc(what)} {says} "
            f"{specification(record, limits)} — under the decision rule: {esc(rule_words)}."
            "</p>")


def _due(value: str | None, overdue: Sequence[str], what: str) -> str:
    if not value:
        return "—"
    late = any(what in o for o in overdue)
    return f'<span class="warn">{esc(value)} — OVERDUE</span>' if late else esc(value)


def traceability(record: Mapping[str, Any], thermal: bool = False) -> str:
    """Each reference with what makes it traceable: its certificate's number and issuer,
    and when it is due again (an overdue date marked and warned)."""
    ref = record.get("reference_equipment") or {}
    stand = record.get("stand") or {}
    overdue = ref.get("overdue") or []
    rows = [[
        "stand", "—" if not stand else f"{esc(stand.get('map'))}, firmware "
        f"{esc(stand.get('firmware'))} at {esc(stand.get('endpoint'))}; asset "
        f"{esc(ref.get('stand_asset'))}",
        esc(ref.get("stand_certificate")), esc(ref.get("stand_certificate_issuer")),
        _due(ref.get("stand_calibration_due"), overdue, "stand"),
    ]]
    if ref.get("master_serial") or ref.get("master_calibration_due"):
        rows.append([
            "master probe", f"serial {esc(ref.get('master_serial'))} (qualifies the station)",
            "—" if not ref.get("master_certificate") else
            f"{esc(ref['master_certificate'])} · "
            f"{hash_code(ref.get('master_certificate_sha256'))}",
            esc(ref.get("master_certificate_issuer")),
            _due(ref.get("master_calibration_due"), overdue, "master probe"),
        ])
    if thermal:
        sleeve = record.get("sleeve") or {}
        rows.append([
            "thermal sleeve", f"TS-150, firmware {esc(sleeve.get('firmware'))} at "
            f"{esc(sleeve.get('endpoint'))}; asset {esc(ref.get('sleeve_asset'))}",
            esc(ref.get("sleeve_certificate")), esc(ref.get("sleeve_certificate_issuer")),
            _due(ref.get("sleeve_calibration_due"), overdue, "thermal sleeve"),
        ])
        probe = record.get("probe") or {}
        rows.append([
            "probe's thermometer", f"the probe's own temperature sensor (firmware "
            f"{esc(probe.get('firmware'))}): each plateau soaked until it agreed with the "
            "sleeve's air", "through the sleeve's certificate", "—", "—",
        ])
    q = record.get("qualification") or {}
    out = ("<h2>Reference equipment and traceability</h2>"
           + table(["reference", "identification", "certificate no.", "issued by",
                    "calibration due"], rows, text_columns=5)
           + kv([("station qualification", qualification_used(q) if q else "—")]))
    return out + "".join(f'<p class="warn">{esc(o)}</p>' for o in overdue)
