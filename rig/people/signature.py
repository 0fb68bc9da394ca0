"""An electronic signature (21 CFR 11.50/11.200 in spirit): the signer proves who they are
at the moment of signing — their own credential, or one of their personal API tokens
(rig.people.tokens) — holds the role the act needs, and the signature records who
(account id and name), the role, what it means, when, and how they proved it. A release
is signed by someone other than the person who performed the run: another account, not
another spelling of the same name. The station's token is a machine's: it is neither."""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

from rig.errors import BadInput
from rig.files import utc_now
from rig.people.accounts import Account, AccountStore, SignInRefused
from rig.people.tokens import PersonalTokens, is_personal

MEANINGS = {
    "released": "reviewed the results and released the certificate: it is valid from now",
    "withdrawn": "withdrew the certificate: it is no longer valid from now",
    "cleared-suspect": "reviewed the calibration a failed check put under review and "
                       "cleared it: its certificate stands",
}
CREDENTIAL_METHOD = "own credential entered at signing (argon2id)"


def names(account: Account, login: str) -> bool:
    """Whether ``login`` (a user name or a badge, as typed) names ``account``."""
    key = (login or "").strip()
    return key.lower() == account.id or (account.badge is not None and key == account.badge)


def authenticate(accounts: AccountStore, login: str, secret: str) -> tuple[Account, str]:
    """The account ``login`` names, if ``secret`` is its own credential or one of its
    personal tokens, and how it was proved; ``SignInRefused`` otherwise."""
    if not accounts.exists():
        raise SignInRefused("this station has no accounts: a signature takes a quality "
                            "account's own credential (rig users add NAME --role quality)")
    if is_personal(secret):
        account, token = PersonalTokens(accounts).verify(secret)
        if not names(account, login):
            raise SignInRefused(f"personal token {token.id} is not {login.strip()}'s")
        return account, f"personal API token {token.id} ({token.label})"
    return accounts.verify(login, secret), CREDENTIAL_METHOD


def sign(accounts: AccountStore, login: str, secret: str, meaning: str,
         role: str = "quality") -> dict[str, Any]:
    """The signature of the account ``login`` names, if ``secret`` is its own credential
    or personal token and it holds ``role``; ``BadInput`` (``SignInRefused``) otherwise."""
    account, method = authenticate(accounts, login, secret)
    if not account.has(role):
        raise BadInput(f"{account.name} ({account.id}) does not hold the {role} role: "
                       f"only a {role} account signs this")
    return {**account.person(), "role": role, "meaning": meaning,
            "meaning_words": MEANINGS.get(meaning, meaning), "at": utc_now(),
            "method": method}


def trail_entry(signature: Mapping[str, Any], reason: str) -> dict[str, Any]:
    """A signature as the record's audit trail keeps it, with the signer's reason."""
    return {"action": signature["meaning"], "by": signature["name"],
            "account": signature["account"], "role": signature["role"],
            "meaning": signature["meaning_words"], "at": signature["at"],
            "method": signature["method"], "reason": reason}


def _folded(text: Any) -> str:
    """A name as people spell it differently: case, spaces and punctuation ignored."""
    return re.sub(r"[\W_]+", "", str(text or "")).casefold()


def performed_by(record: Mapping[str, Any], account: Account) -> bool:
    """Whether ``account`` is the person who performed the run: its account, or the name
    the run recorded against the account's id, name and badge in any spelling ("C. Op",
    "c.op", "COp") — one person with a second account under their name is still them."""
    if record.get("operator_account") == account.id:
        return True
    name = _folded(record.get("operator"))
    return bool(name) and name in {_folded(account.id), _folded(account.name),
                                   _folded(account.badge)}
