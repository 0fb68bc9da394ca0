"""One run's report as one self-contained HTML document: a certificate's parts first when
the run is one, then the run report's sections in the order a reader wants them."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from rig import reasons
from rig.report.certificate import (
    certificate_body,
    certificate_head,
    certificate_number,
    is_certificate,
)
from rig.report.marks import PROMINENT_STYLE, banner, marks, prominent
from rig.report.markup import STYLE, esc, find_step, page_boxes
from rig.report.sections import (
    coefficients_table,
    fit_residuals,
    limits_table,
    prompts_table,
    steps_table,
    temperature_chart,
    unit_and_station,
    verification,
)
from rig.report.studies import (
    check_section,
    gauge_section,
    qualification_section,
    thermal_section,
)
from rig.report.thermal_certificate import thermal_certificate_body

if TYPE_CHECKING:  # rig.captures imports rig.records, which renders reports: no cycle
    from rig.captures import Captures


def render(
    record: Mapping[str, Any],
    coefficients: Mapping[str, Any] | None = None,
    captures: Captures | None = None,
    validation: Captures | None = None,
) -> str:
    status = str(record.get("status", "running"))
    # a verification U left unjudged is neither a pass nor a fail (calib.qc)
    shown = "too uncertain" if reasons.too_uncertain(record) else status
    serial = (record.get("probe") or {}).get("serial") or "unidentified"
    why, todo = reasons.reason(record), reasons.instruction(record)
    certificate = is_certificate(record)
    found = marks(record)
    number = certificate_number(record)
    title = (f"Calibration certificate {number}" if certificate
             else f"Run report {number}")
    out = [
        "<!doctype html><html lang=en><head><meta charset=utf-8>",
        f"<title>{esc(serial)} {esc(record.get('run_id'))} {esc(status.upper())}</title>",
        f"<style>{STYLE}{page_boxes(title, serial, banner(found))}"
        f"{PROMINENT_STYLE if found else ''}</style></head><body>",
    ]
    if certificate:
        out.append(certificate_head(record, number, (coefficients or {}).get("method")))
    out.append(prominent(found))  # above the verdict, and across every printed page
    out += [
        f"<h1>Probe {esc(serial)} — {esc(record.get('procedure'))} "
        f"<span class=muted>run {esc(record.get('run_id'))}</span></h1>",
        f'<div class=head><div class="verdict v-{esc(shown.replace(" ", "-"))}">'
        f"{esc(shown.upper())}</div>"
        f"<div>{f'<div class=reason>{esc(why)}</div>' if why else ''}"
        f"{f'<div class=todo>{esc(todo)}</div>' if todo else ''}</div></div>",
    ]
    if certificate and record.get("procedure") == "thermal":
        out.append(thermal_certificate_body(record, coefficients, captures, validation))
    elif certificate:
        out.append(certificate_body(record, coefficients, captures, validation))
    out.append(unit_and_station(record, coefficients))
    verify = find_step(record, "verify")
    vdata = (verify or {}).get("data") or {}
    poses = vdata.get("poses")
    # a verify step that ended before its check (an error mid-capture) has no per-pose list
    if isinstance(poses, list) and poses and all(isinstance(p, Mapping) for p in poses):
        out += [limits_table(verify), verification(vdata)]
    if record.get("procedure") == "qualify":
        out.append(qualification_section(record))
    if record.get("procedure") == "gauge":
        out.append(gauge_section(record))
    if record.get("procedure") == "check":
        out.append(check_section(record))
    if record.get("procedure") == "thermal":
        out.append(thermal_section(record))
    fit = (coefficients or {}).get("fit") or {}
    if fit.get("per_pose"):
        out.append(fit_residuals(fit, vdata.get("limits") or {}))
    if coefficients:
        out.append(coefficients_table(coefficients, record))
    temperature = temperature_chart(captures, validation)
    if temperature:
        out.append(temperature)
    if record.get("prompts"):
        out.append(prompts_table(record["prompts"]))
    out.append(steps_table(record))
    versions = ", ".join(f"{k} {v}" for k, v in (record.get("versions") or {}).items())
    out.append(f"<p class=muted><small>{esc(versions)}</small></p>")
    if certificate:
        out.append("<p class=muted><small>The results relate only to the item calibrated, "
                   "at the time of its calibration. This certificate may be reproduced in "
                   f"full only. End of certificate {esc(number)}.</small></p>")
    out.append("</body></html>")
    return "\n".join(out)
