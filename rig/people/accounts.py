"""The station's accounts: who may sign in, with which roles, and their credentials as
argon2id hashes (argon2-cffi; never the credential itself, nowhere).

One SQLite file beside the records (``[people] accounts``, default
``<records_dir>/people.db``, created readable by its owner only), shared by `rig users`,
`rig runs release` and `rig serve`. An account's id is its user name (lower case); it is
never reused — a disabled account stays, so the records that name it keep meaning one
person. A sign-in takes the id or the badge and the credential (a PIN or a password);
``max_failures`` wrong credentials in a row lock the account for ``lockout_s``. Each
credential's hash costs what ``[people] argon2_*`` say (``hasher``): argon2-cffi's defaults,
never below OWASP's minimum for argon2id (``FLOOR``); a hash made at another cost is made
anew at the next right credential.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import sqlite3
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from argon2 import PasswordHasher, Type
from argon2.exceptions import InvalidHashError, VerificationError

from rig.errors import BadInput
from rig.files import utc_now

if TYPE_CHECKING:
    from rig.config import PeopleConfig, StationConfig

ROLES = ("operator", "quality", "engineer", "admin")
ROLE_WORDS = {
    "operator": "runs the EOL at the station, answers its questions, aborts",
    "engineer": "also any other procedure (qualify, thermal, fit, verify, write, gauge)",
    "quality": "signs releases of certificates (not of their own runs)",
    "admin": "everything an engineer may do",
}
ACCOUNT_ID = re.compile(r"[a-z][a-z0-9._-]{0,31}")
MIN_CREDENTIAL, MAX_CREDENTIAL = 4, 128
MAX_NAME = 64
# OWASP's minimum for argon2id (Password Storage Cheat Sheet): 19 MiB, 2 passes, 1 lane;
# the bounds of [people] argon2_* keep a station at or above it
FLOOR = {"memory_cost": 19456, "time_cost": 2, "parallelism": 1}

_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS accounts (id TEXT PRIMARY KEY, name TEXT NOT NULL, "
    "roles TEXT NOT NULL, badge TEXT UNIQUE, hash TEXT NOT NULL, disabled INTEGER NOT NULL "
    "DEFAULT 0, created_at TEXT NOT NULL, changed_at TEXT NOT NULL, failures INTEGER NOT "
    "NULL DEFAULT 0, locked_until REAL NOT NULL DEFAULT 0, last_sign_in TEXT)"
)
_COLUMNS = "id, name, roles, badge, disabled, created_at, last_sign_in, locked_until"


def argon2id(memory_kib: int = 65536, time_cost: int = 3, parallelism: int = 4
           ) -> PasswordHasher:
    """An argon2id hasher at this cost (the defaults: argon2-cffi's, RFC 9106's low-memory
    choice); refused below ``FLOOR`` in any of the three."""
    cost = {"memory_cost": memory_kib, "time_cost": time_cost, "parallelism": parallelism}
    weak = [f"{k} {v} < {FLOOR[k]}" for k, v in cost.items() if v < FLOOR[k]]
    if weak:
        raise BadInput(f"argon2id cost below OWASP's minimum: {', '.join(weak)}")
    return PasswordHasher(type=Type.ID, **cost)


def people_hasher(people: PeopleConfig) -> PasswordHasher:
    return argon2id(people.argon2_memory_kib, people.argon2_time_cost, people.argon2_parallelism)


class SignInRefused(BadInput):
    """Wrong login or credential, a disabled or a locked account (one message for the
    first two: which of them it was is not the caller's to learn)."""


@dataclass(frozen=True)
class Account:
    id: str
    name: str
    roles: tuple[str, ...]
    badge: str | None = None
    disabled: bool = False
    created_at: str = ""
    last_sign_in: str | None = None  # its credential last taken (UTC), at any door
    locked_until: float = 0.0  # after too many wrong credentials (the store's clock)

    def has(self, role: str) -> bool:
        return role in self.roles

    def state(self, now: float) -> str:
        if self.disabled:
            return "disabled"
        return "locked" if self.locked_until > now else "active"

    def person(self) -> dict[str, str]:
        """How the records name this person: the account id with its name."""
        return {"account": self.id, "name": self.name}

    def to_dict(self, now: float | None = None) -> dict[str, object]:
        return {"id": self.id, "name": self.name, "roles": list(self.roles),
                "badge": self.badge, "disabled": self.disabled,
                "state": self.state(time.time() if now is None else now),
                "created_at": self.created_at, "last_sign_in": self.last_sign_in}


def check_id(value: str) -> str:
    text = (value or "").strip().lower()
    if not ACCOUNT_ID.fullmatch(text):
        raise BadInput(f"account {value!r}: expected a user name of 1 … 32 characters, a "
                       "letter first, then letters, digits, '.', '_' or '-'")
    return text


def check_roles(roles: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    if not roles:
        raise BadInput(f"--role: at least one of {', '.join(ROLES)}")
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise BadInput(f"--role {unknown[0]!r}: expected one of {', '.join(ROLES)}")
    return tuple(r for r in ROLES if r in roles)  # one order, whatever was typed


def check_credential(value: str) -> str:
    if not MIN_CREDENTIAL <= len(value) <= MAX_CREDENTIAL or not value.isprintable():
        raise BadInput(f"the credential (PIN or password) needs {MIN_CREDENTIAL} … "
                       f"{MAX_CREDENTIAL} printable characters")
    return value


def _text(value: str | None, what: str, limit: int = MAX_NAME) -> str | None:
    if value is None:
        return None
    text = value.strip()
    if not text or len(text) > limit or not text.isprintable():
        raise BadInput(f"{what}: expected printable text of 1 … {limit} characters")
    return text


class AccountStore:
    def __init__(self, path: Path, *, now: Callable[[], float] = time.time,
                 max_failures: int = 5, lockout_s: float = 300.0,
                 hasher: PasswordHasher | None = None) -> None:
        self.path, self.now = Path(path), now
        self.max_failures, self.lockout_s = max_failures, lockout_s
        self.hasher = hasher or argon2id()
        self._dummy: str | None = None

    def _dummy_hash(self) -> str:
        """A hash to check an unknown login against, so it costs what a known one does
        (made at the first unknown login: most processes never need one)."""
        if self._dummy is None:
            self._dummy = self.hasher.hash("not-a-credential")
        return self._dummy

    @contextlib.contextmanager
    def db(self) -> Iterator[sqlite3.Connection]:
        """The accounts file (created its owner's only), its tables as this rig knows
        them; committed when the block ends."""
        if not self.path.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            os.close(os.open(self.path, os.O_CREAT | os.O_WRONLY, 0o600))  # its owner's only
        try:
            con = sqlite3.connect(self.path, timeout=10)
        except sqlite3.Error as exc:
            raise BadInput(f"accounts {self.path}: cannot open ({exc})") from None
        try:
            con.execute(_SCHEMA)
            if "last_sign_in" not in {r[1] for r in con.execute("PRAGMA table_info(accounts)")}:
                con.execute("ALTER TABLE accounts ADD COLUMN last_sign_in TEXT")  # before 31.3
            yield con
            con.commit()
        except sqlite3.DatabaseError as exc:
            raise BadInput(f"accounts {self.path}: {exc}") from None
        finally:
            con.close()

    def exists(self) -> bool:
        """Whether any account is enabled (the station then knows its people)."""
        if not self.path.exists():
            return False
        with self.db() as con:
            return con.execute("SELECT 1 FROM accounts WHERE disabled = 0").fetchone() is not None

    def admins(self) -> list[Account]:
        """The enabled admin accounts (once there is one, only an admin manages accounts)."""
        return [a for a in self.list() if a.has("admin") and not a.disabled]

    def add(self, account_id: str, credential: str, roles: tuple[str, ...] | list[str],
            name: str | None = None, badge: str | None = None) -> Account:
        aid, roles = check_id(account_id), check_roles(roles)
        name = _text(name, "--name") or aid
        badge = _text(badge, "--badge")
        digest = self.hasher.hash(check_credential(credential))
        at = utc_now()
        with self.db() as con:
            if con.execute("SELECT 1 FROM accounts WHERE id = ?", (aid,)).fetchone():
                raise BadInput(f"account {aid} exists already (ids are never reused, even "
                               "disabled)")
            if badge and con.execute("SELECT 1 FROM accounts WHERE badge = ?",
                                     (badge,)).fetchone():
                raise BadInput(f"--badge: badge {badge} belongs to another account")
            con.execute("INSERT INTO accounts (id, name, roles, badge, hash, created_at, "
                        "changed_at) VALUES (?, ?, ?, ?, ?, ?, ?)",
                        (aid, name, ",".join(roles), badge, digest, at, at))
        return Account(aid, name, roles, badge, False, at)

    def list(self) -> list[Account]:
        if not self.path.exists():
            return []
        with self.db() as con:
            rows = con.execute(f"SELECT {_COLUMNS} FROM accounts ORDER BY id").fetchall()
        return [_account(r) for r in rows]

    def get(self, account_id: str) -> Account | None:
        if not self.path.exists():
            return None
        with self.db() as con:
            row = con.execute(f"SELECT {_COLUMNS} FROM accounts WHERE id = ?",
                              (account_id,)).fetchone()
        return None if row is None else _account(row)

    def disable(self, account_id: str) -> Account:
        aid = check_id(account_id)
        with self.db() as con:
            done = con.execute("UPDATE accounts SET disabled = 1, changed_at = ? WHERE id = ?",
                               (utc_now(), aid)).rowcount
        if not done:
            raise BadInput(f"no account {aid}")
        found = self.get(aid)
        assert found is not None
        return found

    def passwd(self, account_id: str, credential: str) -> Account:
        """A new credential (and the account unlocked)."""
        aid = check_id(account_id)
        digest = self.hasher.hash(check_credential(credential))
        with self.db() as con:
            done = con.execute("UPDATE accounts SET hash = ?, failures = 0, locked_until = 0, "
                               "changed_at = ? WHERE id = ?", (digest, utc_now(), aid)).rowcount
        if not done:
            raise BadInput(f"no account {aid}")
        found = self.get(aid)
        assert found is not None
        return found

    def verify(self, login: str, credential: str) -> Account:
        """The account whose id or badge is ``login``, if ``credential`` is its own;
        ``SignInRefused`` otherwise (each wrong credential counted against the account)."""
        key = (login or "").strip()
        with self.db() as con:
            row = con.execute(
                f"SELECT {_COLUMNS}, hash, failures FROM accounts WHERE id = ? OR badge = ?",
                (key.lower(), key)).fetchone()
            if row is None:
                self._check(self._dummy_hash(), credential)
                raise SignInRefused("wrong name, badge or credential")
            account, digest, failures = _account(row[:8]), row[8], row[9]
            locked_until, now = account.locked_until, self.now()
            if account.disabled:
                raise SignInRefused(f"account {account.id} is disabled")
            if locked_until > now:
                raise SignInRefused(
                    f"account {account.id} is locked after {self.max_failures} wrong "
                    f"credentials: try again in {locked_until - now:.0f} s, or have it reset "
                    "(rig users passwd)")
            if not self._check(digest, credential):
                failures += 1
                lock = now + self.lockout_s if failures >= self.max_failures else 0.0
                con.execute("UPDATE accounts SET failures = ?, locked_until = ? WHERE id = ?",
                            (0 if lock else failures, lock, account.id))
                con.commit()
                raise SignInRefused("wrong name, badge or credential")
            if self.hasher.check_needs_rehash(digest):  # made at another cost: anew
                digest = self.hasher.hash(credential)
            at = utc_now()
            con.execute("UPDATE accounts SET failures = 0, hash = ?, last_sign_in = ? WHERE "
                        "id = ?", (digest, at, account.id))
        return dataclasses.replace(account, last_sign_in=at)

    def _check(self, digest: str, credential: str) -> bool:
        try:
            return self.hasher.verify(digest, credential)
        except (VerificationError, InvalidHashError):
            return False

    def find(self, login: str) -> Account | None:
        """The enabled account a machine names (id or badge) — no credential: only for
        what a client holding the station token says."""
        key = (login or "").strip()
        return next((a for a in self.list() if not a.disabled
                     and (a.id == key.lower() or (a.badge and a.badge == key))), None)


def _account(row: tuple) -> Account:
    return Account(row[0], row[1], tuple(row[2].split(",")), row[3], bool(row[4]), row[5],
                   row[6], float(row[7] or 0.0))


def accounts_path(config: StationConfig) -> Path:
    """Where the station's accounts are: ``[people] accounts``, else beside the records."""
    return config.people.accounts or config.records_dir / "people.db"


def account_store(config: StationConfig, now: Callable[[], float] = time.time) -> AccountStore:
    people = config.people
    return AccountStore(accounts_path(config), now=now, max_failures=people.max_failures,
                        lockout_s=people.lockout_s, hasher=people_hasher(people))
