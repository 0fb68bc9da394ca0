"""Writing a run's report.html (and certificate.pdf) into its directory: at the end of a
run (the runner's ``finalize`` hook) and again after a release."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.errors import BadInput
from rig.report.certificate import is_certificate
from rig.report.document import render
from rig.report.pdf import pdf_renderer, print_pdf

if TYPE_CHECKING:  # rig.captures imports rig.records, which renders reports: no cycle
    from rig.captures import Captures
    from rig.records.store import RunFiles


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
    from its own directory or the runs it came from — and its certificate.pdf, whenever
    it has one (printed on request with ``pdf = "off"``): a PDF that Chromium cannot
    print anew is removed, never left saying the state before."""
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

    old_pdf = files.path("certificate.pdf")
    had_pdf = old_pdf.exists()
    write_files(files, artifact, "auto" if pdf == "off" and had_pdf else pdf)
    html_path = files.path("report.html")
    if had_pdf and old_pdf.stat().st_mtime_ns < html_path.stat().st_mtime_ns:
        old_pdf.unlink()
        files.record.pop("certificate", None)
        files.record.setdefault("warnings", []).append(
            "certificate.pdf removed: it showed the certificate before this change and could "
            "not be printed anew (rig runs certificate prints it)")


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
    # "report" in the record says its report.html is the one drawn from it; null: it could
    # not be written and is owed (the next start, or the daemon, draws it)
    files.record["report"] = None
    report = files.write("report.html", render(
        files.record, coefficients, found["captures.csv"], found["validation.csv"]))
    files.record["report"] = "report.html"
    browser = pdf_renderer(pdf)
    if browser is not None and is_certificate(files.record):
        try:
            print_pdf(report, files.path("certificate.pdf"), browser)
            files.record["certificate"] = "certificate.pdf"
        except BadInput as exc:  # the HTML report stands; its print stylesheet does it
            files.record.setdefault("warnings", []).append(str(exc))
