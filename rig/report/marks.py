"""A run's state marks: what its certificate says on every page about the state the run is
in, derived from the record alone — "WITHDRAWN" once a quality account has withdrawn it,
"AWAITING RELEASE" while a second person has not released it, "UNDER REVIEW" while a
failed check of the station has put it in doubt.

One mechanism for every state: each mark is a function of the record (``MARKS``, in the
order they are shown); the certificate prints every mark that applies in its head (its
sentence) and in the top margin of every printed page (its banner), so no page on its own
looks valid when the run is not. A new state is one more function in ``MARKS``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from rig.report.markup import esc


@dataclass(frozen=True)
class Mark:
    key: str  # "awaiting-release"
    banner: str  # on every page: "AWAITING RELEASE"
    text: str  # in the certificate's head, the sentence after the banner


def withdrawn(record: Mapping[str, Any]) -> Mark | None:
    """A certificate withdrawn by a quality account's signature (rig runs withdraw)."""
    release = record.get("release") or {}
    if release.get("state") != "withdrawn":
        return None
    w = release.get("withdrawal") or {}
    return Mark("withdrawn", "WITHDRAWN",
                f"withdrawn at {w.get('at')} (UTC) by {w.get('name')} ({w.get('account')}, "
                f"{w.get('role')}): {w.get('reason')}; this certificate is no longer valid")


def awaiting_release(record: Mapping[str, Any]) -> Mark | None:
    """A passed EOL held until a second person releases it ([quality] require_release)."""
    if (record.get("release") or {}).get("state") != "awaiting":
        return None
    return Mark("awaiting-release", "AWAITING RELEASE",
                "not valid until a second person releases it (rig runs release)")


def under_review(record: Mapping[str, Any]) -> Mark | None:
    """A calibration a failed check of the station put in doubt, until it is cleared."""
    suspect = record.get("suspect") or {}
    if not isinstance(suspect, Mapping) or suspect.get("state") != "open":
        return None
    return Mark("under-review", "UNDER REVIEW",
                f"the station's check (run {suspect.get('check_run')}) failed after this "
                f"calibration: {suspect.get('reason')}; it is suspect until the probe is "
                "calibrated again or the suspicion is cleared (rig runs clear-suspect)")


MARKS: tuple[Callable[[Mapping[str, Any]], Mark | None], ...] = (
    withdrawn, awaiting_release, under_review)


def marks(record: Mapping[str, Any]) -> list[Mark]:
    """The marks that apply to this record, in ``MARKS`` order."""
    return [m for found in MARKS if (m := found(record)) is not None]


def head(found: list[Mark]) -> str:
    """The marks in the certificate's head: the banner, then its sentence."""
    return "".join(f'<div class="fail mark mark-{esc(m.key)}">{esc(m.banner)}: {esc(m.text)}'
                   "</div>" for m in found)


def banner(found: list[Mark]) -> str:
    """What every printed page's top margin says of the marks ("" without any)."""
    return " · ".join(m.banner for m in found)


def prominent(found: list[Mark]) -> str:
    """The marks where nobody can miss them: a red band above the verdict and a watermark
    across every page (a fixed element, which Chromium repeats on each printed page)."""
    if not found:
        return ""
    return (f"<div class=state-banner role=alert>{esc(banner(found))}</div>"
            f'<div class=state-mark aria-hidden="true">{esc(found[0].banner)}</div>')


PROMINENT_STYLE = (
    ".state-mark { position: fixed; top: 45%; left: 0; right: 0; text-align: center;"
    " transform: rotate(-24deg); font-size: 44px; font-weight: 800; color: #b3261e;"
    " opacity: .16; pointer-events: none; z-index: 9 }"
    ".state-banner { background: #b3261e; color: #fff; font-size: 1.5em; font-weight: 800;"
    " padding: .3em .6em; margin: 0 0 .6em; print-color-adjust: exact;"
    " -webkit-print-color-adjust: exact }"
)
