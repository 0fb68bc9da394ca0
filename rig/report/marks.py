"""A certificate's state marks: what a reader must see on every page before anything
else — AWAITING RELEASE, UNDER REVIEW, WITHDRAWN. One mechanism for all of them: each
source in ``SOURCES`` reads the record and says its mark (or nothing); the document prints
the marks in a banner above the verdict, in the top centre of every printed page (a CSS
page margin box) and across every page (a fixed watermark, which Chromium repeats on
each printed page)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from rig.report.markup import css_string, esc


def _release(record: Mapping[str, Any]) -> str | None:
    if (record.get("release") or {}).get("state") == "awaiting":
        return "AWAITING RELEASE — not valid until released"
    return None


def _review(record: Mapping[str, Any]) -> str | None:
    review = record.get("review") or {}
    if review.get("state") == "under review":
        return "UNDER REVIEW — " + str(review.get("reason") or "its results are in question")
    return None


def _withdrawn(record: Mapping[str, Any]) -> str | None:
    withdrawn = record.get("withdrawn") or {}
    if withdrawn:
        return "WITHDRAWN — " + str(withdrawn.get("reason") or "not valid")
    return None


# the sources, strongest first: a withdrawn certificate says so before anything else
SOURCES: list[Callable[[Mapping[str, Any]], str | None]] = [_withdrawn, _review, _release]


def state_marks(record: Mapping[str, Any]) -> list[str]:
    return [mark for source in SOURCES if (mark := source(record))]


def page_mark_css(marks: Sequence[str]) -> str:
    """The marks at the top centre of every printed page, and the watermark's style."""
    if not marks:
        return ""
    font = "font: 700 9px system-ui, sans-serif; color: #b3261e"
    return (f"@page {{ @top-center {{ content: {css_string(' · '.join(marks))}; {font} }} }}"
            ".state-mark { position: fixed; top: 45%; left: 0; right: 0; text-align: center;"
            " transform: rotate(-24deg); font-size: 44px; font-weight: 800; color: #b3261e;"
            " opacity: .16; pointer-events: none; z-index: 9 }"
            ".state-banner { background: #b3261e; color: #fff; font-size: 1.5em;"
            " font-weight: 800; padding: .3em .6em; margin: 0 0 .6em;"
            " print-color-adjust: exact; -webkit-print-color-adjust: exact }")


def banner(marks: Sequence[str]) -> str:
    """Above the verdict, and (fixed) across every page."""
    if not marks:
        return ""
    words = " · ".join(marks)
    return (f"<div class=state-banner role=alert>{esc(words)}</div>"
            f'<div class=state-mark aria-hidden="true">{esc(marks[0].split(" — ")[0])}</div>')
