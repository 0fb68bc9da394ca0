"""An electronic signature (21 CFR 11.50/11.200 in spirit): the signer enters their own
credential at the moment of signing, holds the role the act needs, and the signature
records who (account id and name), the role, what it means and when. A release is
signed by someone other than the person who performed the run: another account, not
another spelling of the same name."""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

from rig.errors import BadInput
from rig.files import utc_now
from rig.people.accounts import Account, AccountStore

MEANINGS = {
    "released": "reviewed the results and released the certificate: it is valid from now",
}


def sign(accounts: AccountStore, login: str, credential: str, meaning: str,
         role: str = "quality") -> dict[str, Any]:
    """The signature of the account ``login`` names, if ``credential`` is its own and it
    holds ``role``; ``BadInput`` (``SignInRefused``) otherwise."""
    account = accounts.verify(login, credential)
    if not account.has(role):
        raise BadInput(f"{account.name} ({account.id}) does not hold the {role} role: "
                       f"only a {role} account signs this")
    return {**account.person(), "role": role, "meaning": meaning,
            "meaning_words": MEANINGS.get(meaning, meaning), "at": utc_now(),
            "method": "own credential entered at signing (argon2id)"}


def _folded(text: Any) -> str:
    """A name as people spell it differently: case, spaces and punctuation ignored."""
    return re.sub(r"[\W_]+", "", str(text or "")).casefold()


def performed_by(record: Mapping[str, Any], account: Account) -> bool:
    """Whether ``account`` is the person who performed the run: its account when the run
    names one, else the name it recorded, against the account's id, name and badge in
    any spelling ("C. Op", "c.op", "COp")."""
    performer = record.get("operator_account")
    if performer:
        return performer == account.id
    name = _folded(record.get("operator"))
    return bool(name) and name in {_folded(account.id), _folded(account.name),
                                   _folded(account.badge)}
