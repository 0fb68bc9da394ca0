"""The certificate's state after its run, changed only by an electronic signature
(rig.people.signature: an account's own credential or personal token at that moment, and
the role the act needs) — each act appended to the record's ``release.trail``, the record
saved as a new revision (so the index and the central store follow) and the report and
its PDF rendered again:

- **release** (``[quality] require_release``): a passed EOL's certificate is held
  "awaiting release" until an account holding the quality role releases it — never the
  account that performed the calibration, nor its name in another spelling;
- **withdrawal**: an issued certificate (released, or never held) or one still awaiting
  release is withdrawn by a quality account, with a reason: ``release.state`` becomes
  "withdrawn" (what was released stays in the record), every page of the certificate says
  WITHDRAWN, and nothing releases it again.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rig.errors import BadInput
from rig.people import AccountStore, performed_by, sign
from rig.people.signature import trail_entry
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


def check_reason(value: str | None) -> str:
    why = (value or "").strip()
    if not why or len(why) > MAX_REASON or not why.isprintable():
        raise BadInput(f"--reason: expected a printable reason of 1 … {MAX_REASON} characters")
    return why


def release(
    store: RecordStore, run_id: str, accounts: AccountStore, login: str, secret: str,
    reason: str, render: Callable[[RunFiles], None] | None = None,
) -> dict[str, Any]:
    """Release the held certificate of ``run_id``, signed by the account ``login`` names
    with ``secret`` (its credential or personal token), for ``reason``; returns the
    record as saved. Refused (``BadInput``) for a run that awaits no release, a wrong
    secret, an account without the quality role, or the account that performed the run.
    ``render`` writes the report (and its PDF) anew."""
    check_name(login, "--by")
    why = check_reason(reason)
    record = store.load(run_id)
    state = (record.get("release") or {}).get("state")
    if state != "awaiting":
        raise BadInput(
            f"run {run_id} awaits no release"
            + (f" (it is {state})" if state else " (it was not held for release)")
        )
    signature = sign(accounts, login, secret, "released")
    account = accounts.get(signature["account"])
    assert account is not None
    if performed_by(record, account):
        raise BadInput(
            f"run {run_id} was performed by {record.get('operator')}: {account.name} "
            f"({account.id}) cannot release it; a second person releases it"
        )
    record["release"]["trail"].append(trail_entry(signature, why))
    record["release"].update(state="released", by=signature["name"],
                             account=signature["account"], at=signature["at"],
                             signature=signature)
    record.setdefault("summary", {})["release"] = "released"
    return _saved(store, run_id, record, render)


def withdrawable(record: dict[str, Any]) -> str | None:
    """Why the run's certificate cannot be withdrawn (None: it can)."""
    from rig.report.certificate import is_certificate  # the report renders records

    if not is_certificate(record):
        return "its report is no certificate (only a concluded EOL, verification or " \
               "temperature calibration has one)"
    if (record.get("release") or {}).get("state") == "withdrawn":
        return "its certificate is withdrawn already"
    return None


def withdraw(
    store: RecordStore, run_id: str, accounts: AccountStore, login: str, secret: str,
    reason: str, render: Callable[[RunFiles], None] | None = None,
) -> dict[str, Any]:
    """Withdraw the certificate of ``run_id``, signed by a quality account (``login`` and
    its ``secret``) for ``reason``; returns the record as saved (``release.withdrawal``
    is the signature). Refused (``BadInput``) for a run without a certificate, one
    withdrawn already, a wrong secret or an account without the quality role."""
    check_name(login, "--by")
    why = check_reason(reason)
    record = store.load(run_id)
    refusal = withdrawable(record)
    if refusal is not None:
        raise BadInput(f"run {run_id} cannot be withdrawn: {refusal}")
    signature = sign(accounts, login, secret, "withdrawn")
    held = record.get("release")
    release_of = held if isinstance(held, dict) else {"trail": []}
    release_of.setdefault("trail", []).append(trail_entry(signature, why))
    release_of.update(state="withdrawn", withdrawal={**signature, "reason": why})
    record["release"] = release_of
    record.setdefault("summary", {})["release"] = "withdrawn"
    return _saved(store, run_id, record, render)


def _saved(store: RecordStore, run_id: str, record: dict[str, Any],
           render: Callable[[RunFiles], None] | None) -> dict[str, Any]:
    """The signed record as a new revision, its report (and PDF) rendered anew first."""
    files = RunFiles(store, record)
    files.dir = store.find(run_id)
    if render is not None:
        try:
            render(files)
        except Exception as exc:  # the signature stands; the report is redrawn another time
            record.setdefault("warnings", []).append(f"report not rewritten: {exc}")
    files.save()
    return record
