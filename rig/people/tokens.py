"""Personal API tokens: a token bound to one account, for a script or a tool that acts as
that person — the daemon's API takes it as ``Authorization: Bearer``, and a signature
(`rig runs release`, `rig runs withdraw`) takes it in place of the credential, for the roles
the account holds. The station's ``[daemon] token`` is a machine's and signs nothing.

A token is ``rigp_<id>_<secret>``: the id names it (in lists, for revoking), the secret is
32 random bytes. It is shown once, when it is issued (`rig users token add`); the accounts
file keeps its SHA-256 only — a secret of 256 random bits needs no slow hash to resist a
guess, and so a request it authenticates costs no argon2id. A token ends when it expires,
is revoked, or its account is disabled."""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import hmac
import re
import secrets
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass

from rig.errors import BadInput
from rig.files import utc_now
from rig.people.accounts import Account, AccountStore, SignInRefused, check_id

PREFIX = "rigp_"
TOKEN = re.compile(r"rigp_([a-z0-9]{10})_([A-Za-z0-9_-]{43})")
TOKEN_ID = re.compile(r"[a-z0-9]{10}")
MAX_DAYS = 3650
USED_EVERY_S = 60.0  # last_used_at is written at most this often per token

_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS tokens (id TEXT PRIMARY KEY, account TEXT NOT NULL, "
    "label TEXT NOT NULL, digest TEXT NOT NULL, created_at TEXT NOT NULL, expires_at TEXT "
    "NOT NULL, revoked_at TEXT, last_used_at TEXT)"
)
_COLUMNS = "id, account, label, created_at, expires_at, revoked_at, last_used_at"


@dataclass(frozen=True)
class PersonalToken:
    """What the station keeps of a token (never its secret)."""

    id: str
    account: str
    label: str
    created_at: str
    expires_at: str
    revoked_at: str | None = None
    last_used_at: str | None = None

    def state(self, now: float) -> str:
        if self.revoked_at:
            return "revoked"
        return "expired" if _epoch(self.expires_at) <= now else "active"

    def to_dict(self, now: float) -> dict[str, object]:
        return {"id": self.id, "account": self.account, "label": self.label,
                "state": self.state(now), "created_at": self.created_at,
                "expires_at": self.expires_at, "revoked_at": self.revoked_at,
                "last_used_at": self.last_used_at}


def is_personal(text: str | None) -> bool:
    """Whether ``text`` has the shape of a personal token (not whether it is valid)."""
    return bool(text) and str(text).startswith(PREFIX)


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _epoch(iso: str) -> float:
    return datetime.datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def _iso(epoch: float) -> str:
    return datetime.datetime.fromtimestamp(epoch, datetime.UTC).isoformat(
        timespec="seconds").replace("+00:00", "Z")


class PersonalTokens:
    """The personal tokens in a station's accounts file."""

    def __init__(self, accounts: AccountStore) -> None:
        self.accounts = accounts

    @contextlib.contextmanager
    def _db(self) -> Iterator[sqlite3.Connection]:
        """The accounts file's connection, with the tokens table in it."""
        with self.accounts.db() as con:
            con.execute(_SCHEMA)
            yield con

    def issue(self, account_id: str, label: str, days: int = 90) -> tuple[PersonalToken, str]:
        """A new token for the account: what is kept of it, and the token itself (shown
        once: it is not kept)."""
        aid = check_id(account_id)
        account = self.accounts.get(aid)
        if account is None or account.disabled:
            raise BadInput(f"no account {aid}" if account is None
                           else f"account {aid} is disabled: it gets no token")
        text = (label or "").strip()
        if not text or len(text) > 64 or not text.isprintable():
            raise BadInput("--label: expected printable text of 1 … 64 characters (what the "
                           "token is for)")
        if not 1 <= days <= MAX_DAYS:
            raise BadInput(f"--days: expected 1 … {MAX_DAYS}")
        token_id = "".join(secrets.choice("abcdefghijklmnopqrstuvwxyz0123456789")
                           for _ in range(10))
        secret = f"{PREFIX}{token_id}_{secrets.token_urlsafe(32)}"
        kept = PersonalToken(token_id, aid, text, utc_now(),
                             _iso(self.accounts.now() + days * 86400.0))
        with self._db() as con:
            con.execute("INSERT INTO tokens (id, account, label, digest, created_at, "
                        "expires_at) VALUES (?, ?, ?, ?, ?, ?)",
                        (kept.id, kept.account, kept.label, _digest(secret),
                         kept.created_at, kept.expires_at))
        return kept, secret

    def list(self, account_id: str | None = None) -> list[PersonalToken]:
        if not self.accounts.path.exists():
            return []
        with self._db() as con:
            if account_id is None:
                rows = con.execute(f"SELECT {_COLUMNS} FROM tokens ORDER BY account, "
                                   "created_at").fetchall()
            else:
                rows = con.execute(f"SELECT {_COLUMNS} FROM tokens WHERE account = ? ORDER "
                                   "BY created_at", (check_id(account_id),)).fetchall()
        return [PersonalToken(*r) for r in rows]

    def get(self, token_id: str) -> PersonalToken | None:
        if not TOKEN_ID.fullmatch(token_id or ""):
            raise BadInput(f"token id {token_id!r}: expected the 10 letters and digits "
                           "`rig users token list` shows")
        with self._db() as con:
            row = con.execute(f"SELECT {_COLUMNS} FROM tokens WHERE id = ?",
                              (token_id,)).fetchone()
        return None if row is None else PersonalToken(*row)

    def revoke(self, token_id: str) -> PersonalToken:
        found = self.get(token_id)
        if found is None:
            raise BadInput(f"no token {token_id}")
        if found.revoked_at is None:
            with self._db() as con:
                con.execute("UPDATE tokens SET revoked_at = ? WHERE id = ?",
                            (utc_now(), token_id))
        got = self.get(token_id)
        assert got is not None
        return got

    def verify(self, text: str) -> tuple[Account, PersonalToken]:
        """The account a valid token acts for, and the token; ``SignInRefused`` for one
        that is unknown, revoked, expired, or whose account is disabled."""
        m = TOKEN.fullmatch(text or "")
        if m is None or not self.accounts.path.exists():
            raise SignInRefused("not a personal token of this station")
        with self._db() as con:
            row = con.execute(f"SELECT {_COLUMNS}, digest FROM tokens WHERE id = ?",
                              (m.group(1),)).fetchone()
            if row is None or not hmac.compare_digest(row[-1], _digest(text)):
                raise SignInRefused("not a personal token of this station")
            token = PersonalToken(*row[:-1])
            now = self.accounts.now()
            if token.state(now) != "active":
                raise SignInRefused(f"personal token {token.id} is {token.state(now)}")
            used = token.last_used_at
            if used is None or now - _epoch(used) >= USED_EVERY_S:
                con.execute("UPDATE tokens SET last_used_at = ? WHERE id = ?",
                            (_iso(now), token.id))
        account = self.accounts.get(token.account)
        if account is None or account.disabled:
            raise SignInRefused(f"personal token {token.id}: account {token.account} is "
                                "disabled")
        return account, token

