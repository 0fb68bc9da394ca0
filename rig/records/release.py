"""Releasing a certificate (``[quality] require_release``): a passed EOL's certificate is
held "awaiting release" until it is released by an electronic signature
(rig.people.signature): an account holding the quality role enters its own credential at
that moment, and it is not the account that performed the calibration (nor its name in
another spelling). The signature — account, name, role, meaning, time — is appended to the
record's ``release.trail`` with the reason, the record is saved as a new revision (so the
index and the central store follow) and the report and its PDF are rendered again.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rig.errors import BadInput
from rig.people import AccountStore, performed_by, sign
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
    store: RecordStore, run_id: str, accounts: AccountStore, login: str, credential: str,
    reason: str, render: Callable[[RunFiles], None] | None = None,
) -> dict[str, Any]:
    """Release the held certificate of ``run_id``, signed by the account ``login`` names
    with its ``credential``, for ``reason``; returns the record as saved. Refused
    (``BadInput``) for a run that awaits no release, a wrong credential, an account
    without the quality role, or the account that performed the run. ``render`` writes
    the report (and its PDF) anew."""
    check_name(login, "--by")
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
    signature = sign(accounts, login, credential, "released")
    account = accounts.get(signature["account"])
    assert account is not None
    if performed_by(record, account):
        raise BadInput(
            f"run {run_id} was performed by {record.get('operator')}: {account.name} "
            f"({account.id}) cannot release it; a second person releases it"
        )
    record["release"]["trail"].append({
        "action": "released", "by": signature["name"], "account": signature["account"],
        "role": signature["role"], "meaning": signature["meaning_words"],
        "at": signature["at"], "reason": why,
    })
    record["release"].update(state="released", by=signature["name"],
                             account=signature["account"], at=signature["at"],
                             signature=signature)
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
