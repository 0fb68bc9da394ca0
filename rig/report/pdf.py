"""certificate.pdf: the report printed by headless Chromium (A4, the page boxes from
the report's own print stylesheet, nothing loaded from anywhere)."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rig.errors import BadInput
from rig.report.certificate import is_certificate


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
