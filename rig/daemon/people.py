"""Who is at the station, as the daemon knows it: the station's accounts and the sessions
signed in at the page (rig.people), and the operator at the station — the last person
who signed in at the page and may operate, or whom a machine named — in whose name runs,
answers and aborts are recorded when a request names no one."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from rig.config import StationConfig
from rig.daemon.errors import Forbidden, NotReady
from rig.errors import RigError
from rig.files import utc_now
from rig.people import Account, account_store
from rig.people.sessions import Sessions
from rig.people.tokens import PersonalTokens, is_personal
from rig.records.release import check_name

log = logging.getLogger("rig.daemon")


class StationPeople:
    def __init__(self, config: StationConfig, publish: Callable[[], None]) -> None:
        self.config, self._publish = config, publish
        self.accounts = account_store(config)
        self.tokens = PersonalTokens(self.accounts)
        people = config.people
        self.sessions = Sessions(self.accounts, lifetime_s=people.session_h * 3600.0,
                                 max_failures=people.max_failures, lockout_s=people.lockout_s)
        self._lock = threading.Lock()
        self._operator: dict[str, Any] | None = None  # {"name", "account", "since"}

    def personal(self, bearer: str | None) -> str | None:
        """Why ``bearer``, a personal token, is refused (None: it is valid, or no personal
        token) — the guard's question before anything is read."""
        if not is_personal(bearer):
            return None
        try:
            self.tokens.verify(bearer or "")
        except RigError as exc:
            return str(exc)
        return None

    def known(self) -> bool:
        """Whether the station has accounts: then people sign in with their credential."""
        try:
            return self.accounts.exists()
        except RigError:
            return False

    def status(self) -> dict[str, Any]:
        with self._lock:
            operator = dict(self._operator or {"name": None, "account": None, "since": None})
        return {"operator": {**operator, "required": self.config.operator.require_identity},
                "accounts": self.known(),
                "tls": self.config.daemon.tls_certificate is not None}

    def at_station(self) -> dict[str, Any] | None:
        with self._lock:
            return None if self._operator is None else dict(self._operator)

    def operator(self) -> str | None:
        at = self.at_station()
        return None if at is None else at["name"]

    def identify(self, name: str | None) -> dict[str, Any]:
        """The operator at the station as a machine names them (``POST /api/operator``
        with the token), or the page without accounts: a badge or a name; with accounts
        it must be one of theirs (a person signs in with a credential instead). None:
        signed out."""
        operator = None
        if name is not None:
            named, account = self.named(check_name(name, "operator"))
            operator = {"name": named, "account": account, "since": utc_now()}
        with self._lock:
            self._operator = operator
        log.info("operator: %s", operator["name"] if operator else "signed out")
        self._publish()
        return dict(operator or {"name": None, "account": None, "since": None})

    def signed_in(self, account: Account, may_operate: bool) -> None:
        """A sign-in at the page: one who may operate is the operator at the station."""
        log.info("signed in: %s (%s)", account.id, ", ".join(account.roles))
        if may_operate:
            with self._lock:
                self._operator = {**account.person(), "since": utc_now()}
            self._publish()

    def signed_out(self, account: Account) -> None:
        log.info("signed out: %s", account.id)
        with self._lock:
            if self._operator is not None and self._operator.get("account") == account.id:
                self._operator = None
        self._publish()

    def named(self, name: str) -> tuple[str, str | None]:
        """A name a machine gives: the account it names (id or badge) with its name; with
        accounts, a name that is none of theirs is refused."""
        if not self.known():
            return name, None
        account = self.accounts.find(name)
        if account is None:
            raise Forbidden(f"{name!r} is not an account of this station: people sign in "
                            "with their credential (rig users list)")
        return account.name, account.id

    def who(self, named: str | None, client: str) -> tuple[str, str | None]:
        """Who does something (name, account id): the name given, else the operator at the
        station, else the API client — refused (``NotReady``) with ``[operator]
        require_identity``."""
        if named is not None:
            return self.named(check_name(named, "by"))
        operator = self.at_station()
        if operator is not None:
            return operator["name"], operator.get("account")
        if self.config.operator.require_identity:
            raise NotReady("sign in first: your badge or name, then your PIN ([operator] "
                           "require_identity)")
        return f"API client {client}", None
