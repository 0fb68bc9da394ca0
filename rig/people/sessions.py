"""Signed-in people at the daemon: a session is a random cookie value (never a name or
an id) that the daemon maps to an account until it expires or its holder signs out.
Sessions live in the daemon's memory only: a restart signs everyone out. Sign-ins are
limited per client too: ``CLIENT_FACTOR × max_failures`` wrong ones from one address in
``lockout_s`` make it wait, whichever accounts (or unknown names) it tried — a station's
tablet is shared, so one person's typos do not lock the next one out."""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from rig.people.accounts import Account, AccountStore, SignInRefused

COOKIE = "rig_session"
CLIENT_FACTOR = 3


@dataclass(frozen=True)
class Session:
    token: str
    account: Account
    expires: float  # the daemon's clock (time.time)


class Sessions:
    def __init__(self, accounts: AccountStore, *, lifetime_s: float,
                 max_failures: int = 5, lockout_s: float = 300.0,
                 now: Callable[[], float] = time.time) -> None:
        self.accounts, self.lifetime_s, self.now = accounts, lifetime_s, now
        self.max_failures, self.lockout_s = max_failures, lockout_s
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}
        self._failures: dict[str, list[float]] = {}  # client → times of its wrong sign-ins

    def sign_in(self, login: str, credential: str, client: str) -> Session:
        now = self.now()
        with self._lock:
            recent = [t for t in self._failures.get(client, []) if now - t < self.lockout_s]
            self._failures[client] = recent
            if len(recent) >= CLIENT_FACTOR * self.max_failures:
                wait = self.lockout_s - (now - recent[0])
                raise SignInRefused(f"too many wrong sign-ins from {client}: try again in "
                                    f"{wait:.0f} s")
        try:
            account = self.accounts.verify(login, credential)
        except SignInRefused:
            with self._lock:
                self._failures.setdefault(client, []).append(now)
            raise
        session = Session(secrets.token_urlsafe(32), account, now + self.lifetime_s)
        with self._lock:
            self._failures.pop(client, None)
            self._sessions = {k: s for k, s in self._sessions.items() if s.expires > now}
            self._sessions[session.token] = session
        return session

    def get(self, token: str | None) -> Session | None:
        """The live session of a cookie value; an account disabled since is signed out."""
        if not token:
            return None
        with self._lock:
            session = self._sessions.get(token)
            if session is None:
                return None
            if session.expires <= self.now():
                del self._sessions[token]
                return None
        now = self.accounts.get(session.account.id)
        if now is None or now.disabled:
            self.sign_out(token)
            return None
        return session

    def sign_out(self, token: str | None) -> Session | None:
        with self._lock:
            return self._sessions.pop(token or "", None)

    def end_for(self, account_id: str) -> None:
        with self._lock:
            self._sessions = {k: s for k, s in self._sessions.items()
                              if s.account.id != account_id}
