"""Releasing a certificate (``[quality] require_release``): a passed EOL's certificate is
held "awaiting release" until a second, named person — not the one who performed the
calibration — releases it, with a reason. Each action is appended to the record's
``release.trail`` (who, when, why), the record is saved as a new revision (so the index
and the central store follow) and the report is rendered again to say who released it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rig.errors import BadInput
from rig.files import utc_now
from rig.records.store import RecordStore, RunFiles

MAX_NAME = 64
MAX_REASON = 500


def check_name(value: str | None, what: str) -> str:
    """A person's name or badge as it is recorded: printable, not blank, not too long."""
    text = (value or "").strip()
    if not text:
        raise BadInput(f"{what}: a name is required")
    if len(text) > MAX_NAME or not text.isprintable():
        raise BadInput(f"{what}: expected a printable name of at most {MAX_NAME} characters")
    return text


def release(
    store: RecordStore, run_id: str, by: str, reason: str,
    render: Callable[[RunFiles], None] | None = None,
) -> dict[str, Any]:
    """Release the held certificate of ``run_id`` by ``by`` for ``reason``; returns the
    record as saved. Refused (``BadInput``) for a run that awaits no release, or when the
    person releasing it is the one who performed it. ``render`` writes the report anew."""
    who = check_name(by, "--by")
    why = (reason or "").strip()
    if not why or len(why) > MAX_REASON or not why.isprintable():
        raise BadInput(f"--reason: expected a printable reason of 1 … {MAX_REASON} characters")
    run_dir = store.find(run_id)
    record = store.load(run_id)
    state = (record.get("release") or {}).get("state")
    if state != "awaiting":
        raise BadInput(
            f"run {run_id} awaits no release"
            + (f" (it is {state})" if state else " (it was not held for release)")
        )
    performer = str(record.get("operator") or "")
    if who.casefold() == performer.strip().casefold():
        raise BadInput(
            f"run {run_id} was performed by {performer}: a second person releases it"
        )
    at = utc_now()
    record["release"]["trail"].append(
        {"action": "released", "by": who, "at": at, "reason": why}
    )
    record["release"].update(state="released", by=who, at=at)
    record.setdefault("summary", {})["release"] = "released"
    files = RunFiles(store, record)
    files.dir = run_dir
    if render is not None:
        try:
            render(files)
        except Exception as exc:  # the release stands; the report is redrawn another time
            record.setdefault("warnings", []).append(f"report not rewritten: {exc}")
    files.save()
    return record
