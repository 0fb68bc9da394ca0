"""Suspect runs and the recall list (ISO/IEC 17025 §7.10, nonconforming work).

When a check fails for the station's sake — its seat or its stand changed — every EOL of the
station since the last passing check or qualification that wrote a calibration to its
probe is **suspect**: a new revision of its record with ``suspect`` (``state`` open, the
``check_run``, ``since`` and ``reason``, and a ``trail`` of what was done about it), so the
index and the central store follow (``summary.suspect``), and its certificate rendered
again with an "UNDER REVIEW" mark on every page (rig.report.marks). A later passing check
does not clear a suspect: only a re-calibration of that probe (a later EOL of it that
wrote, ``clear_recalibrated``) or a quality account's electronic signature with a reason
(``clear``: its own credential or personal token, rig.people.signature), each appended to
the trail as a release is.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from rig.errors import BadInput
from rig.files import utc_now
from rig.people import AccountStore, sign
from rig.records.checks import Since
from rig.records.release import check_name, check_reason
from rig.records.store import RecordStore, RunFiles, RunSummary

Render = Callable[[RunFiles], None]


def _save(store: RecordStore, record: dict[str, Any], render: Render | None) -> None:
    files = RunFiles(store, record)
    files.dir = store.find(record["run_id"])
    if render is not None:
        try:
            render(files)
        except Exception as exc:  # the mark stands; the report is redrawn another time
            record.setdefault("warnings", []).append(f"report not rewritten: {exc}")
    files.save()


def wrote(record: Mapping[str, Any]) -> bool:
    """The run left its probe with a calibration of its own (what a recall is about)."""
    summary = record.get("summary") or {}
    return summary.get("coefficients_written") is True or summary.get(
        "probe_calibration") == "written"


def mark(
    store: RecordStore, runs: Sequence[RunSummary], check_run: str, since: Since, reason: str,
    render: Render | None = None,
) -> list[str]:
    """Mark the EOLs among ``runs`` that wrote a calibration suspect (those suspect already
    are left as they are); returns their run ids."""
    marked = []
    for r in runs:
        if r.procedure != "eol":
            continue
        record = store.load(r.run_id)
        if not wrote(record) or (record.get("suspect") or {}).get("state") == "open":
            continue
        at = utc_now()
        trail = list((record.get("suspect") or {}).get("trail") or [])
        trail.append({"action": "marked", "by": "rig check", "at": at, "reason": reason,
                      "check_run": check_run})
        record["suspect"] = {"state": "open", "check_run": check_run, "since": since.to_dict(),
                             "reason": reason, "marked_at": at, "trail": trail}
        record.setdefault("summary", {})["suspect"] = "open"
        _save(store, record, render)
        marked.append(r.run_id)
    return marked


def _close(record: dict[str, Any], by: str, reason: str, run: str | None,
           signature: Mapping[str, Any] | None = None) -> None:
    at = signature["at"] if signature else utc_now()
    signed = {} if signature is None else {
        "account": signature["account"], "role": signature["role"],
        "meaning": signature["meaning_words"], "method": signature["method"]}
    suspect = record["suspect"]
    suspect["trail"].append({"action": "cleared", "by": by, **signed, "at": at,
                             "reason": reason, **({"run": run} if run else {})})
    suspect.update(state="cleared", cleared={
        "by": by, "at": at, "reason": reason, "run": run,
        **({"account": signature["account"], "signature": dict(signature)}
           if signature else {})})
    record["summary"]["suspect"] = "cleared"


def clear(
    store: RecordStore, run_id: str, accounts: AccountStore, login: str, secret: str,
    reason: str, render: Render | None = None,
) -> dict[str, Any]:
    """Clear an open suspect by the electronic signature of a quality account (``login``
    and its ``secret``: its own credential or personal token) for ``reason`` (`rig runs
    clear-suspect`); returns the record as saved. Refused (``BadInput``) for a run that is
    not suspect, a wrong secret or an account without the quality role."""
    check_name(login, "--by")
    why = check_reason(reason)
    record = store.load(run_id)
    state = (record.get("suspect") or {}).get("state")
    if state != "open":
        raise BadInput(f"run {run_id} is not suspect"
                       + (f" (it was cleared: {record['suspect']['cleared']['reason']})"
                          if state == "cleared" else ""))
    signature = sign(accounts, login, secret, "cleared-suspect")
    _close(record, signature["name"], why, None, signature)
    _save(store, record, render)
    return record


def clear_recalibrated(
    store: RecordStore, serial: str, run_id: str, render: Render | None = None
) -> list[str]:
    """Clear the open suspects of ``serial``: run ``run_id`` calibrated that probe again."""
    cleared = []
    for r in store.list(serial=serial, limit=10_000):
        if r.suspect != "open" or r.run_id == run_id:
            continue
        record = store.load(r.run_id)
        if (record.get("suspect") or {}).get("state") != "open":
            continue
        _close(record, "rig eol", f"the probe was calibrated again in run {run_id}", run_id)
        _save(store, record, render)
        cleared.append(r.run_id)
    return cleared


def listing(store: RecordStore, include_cleared: bool = False) -> list[dict[str, Any]]:
    """The recall list, oldest first: each suspect run with its probe, why and since when,
    and what is known of where the probe went (its later runs at this station)."""
    rows = [r for r in store.after(None, "eol") if r.suspect == "open"
            or (include_cleared and r.suspect == "cleared")]
    out = []
    for r in rows:
        record = store.load(r.run_id)
        suspect = record.get("suspect") or {}
        later = [x for x in store.list(serial=r.serial, limit=10_000)
                 if x.started_at > r.started_at] if r.serial else []
        last = later[0] if later else None  # newest first
        out.append({
            "run_id": r.run_id, "serial": r.serial, "started_at": r.started_at,
            "ended_at": r.ended_at, "coefficients_crc": r.coefficients_crc,
            "state": suspect.get("state"), "check_run": suspect.get("check_run"),
            "since": suspect.get("since"), "reason": suspect.get("reason"),
            "marked_at": suspect.get("marked_at"), "cleared": suspect.get("cleared"),
            "last_seen": None if last is None else {
                "run_id": last.run_id, "station": last.station, "procedure": last.procedure,
                "status": last.status, "started_at": last.started_at},
        })
    return out
