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

The rooms: ``markup`` (HTML primitives), ``certificate`` (what a certificate adds),
``marks`` (the state marks on every page), ``sections`` (the run report's sections),
``studies`` (qualification, gauge study, intermediate check, thermal run), ``document``
(one document of them), ``filing`` (written into the run's directory) and ``pdf``
(printed by Chromium).
"""

from rig.report.certificate import (
    CERTIFIED,
    DECISION_RULES,
    certificate_number,
    is_certificate,
)
from rig.report.document import render
from rig.report.filing import rewrite_report, write_files, write_report
from rig.report.pdf import PDF_TIMEOUT_S, certificate_pdf, pdf_renderer, print_pdf

__all__ = [
    "CERTIFIED", "DECISION_RULES", "PDF_TIMEOUT_S", "certificate_number", "certificate_pdf",
    "is_certificate", "pdf_renderer", "print_pdf", "render", "rewrite_report", "write_files",
    "write_report",
]
