"""People at the daemon: the page's sign-in into a session cookie (HttpOnly,
SameSite=Strict, Secure under TLS, expiring), who a request acts for — a session, or a
personal API token (``Authorization: Bearer rigp_…``, rig.people.tokens) — and what their
roles let them do. A client holding the station token is a machine: it may do anything
but sign (a signature takes the signer's own credential or personal token).

    POST /api/session        sign in {"login": id or badge, "credential"} → the cookie
    GET  /api/session        who this browser is signed in as
    POST /api/session/end    sign out
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from rig.daemon.errors import Forbidden, Unauthorized
from rig.daemon.guard import session_cookie
from rig.people import Account, SignInRefused
from rig.people.accounts import MAX_CREDENTIAL
from rig.people.sessions import COOKIE, Session
from rig.people.tokens import is_personal

if TYPE_CHECKING:
    from rig.daemon.service import StationService

# what each role may do at the page; a machine with the token may do all of it
RIGHTS = {
    "operate": ("operator", "engineer", "admin"),  # eol, thermal, qualify; answer, abort
    "procedures": ("engineer", "admin"),  # any other procedure
}
OPERATED = ("eol", "thermal", "qualify")


@dataclass(frozen=True)
class Actor:
    """Who a request acts for: an account — signed in at the page (``session``) or by
    its personal token (``token``) — or (``person`` None) a machine or an
    unauthenticated local client, named by what it says."""

    person: Account | None = None
    session: Session | None = None
    token: str | None = None  # the personal token's id

    @property
    def name(self) -> str | None:
        return None if self.person is None else self.person.name

    @property
    def account(self) -> str | None:
        return None if self.person is None else self.person.id

    def may(self, right: str) -> bool:
        if self.person is None:
            return True
        return any(self.person.has(role) for role in RIGHTS[right])

    def require(self, right: str, what: str) -> None:
        if not self.may(right):
            roles = " or ".join(RIGHTS[right])
            raise Forbidden(f"{self.name} ({self.account}) may not {what}: that takes the "
                            f"{roles} role")


def session_of(request: Request, service: StationService) -> Session | None:
    return service.sessions.get(session_cookie(request.headers.get("cookie")))


def bearer_of(request: Request) -> str | None:
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    return given.strip() or None if scheme.lower() == "bearer" else None


def actor_of(request: Request, service: StationService) -> Actor:
    """The request's account: its session, else its personal token (401 for one that is
    not valid: unknown, revoked, expired, or its account disabled), else nobody."""
    session = session_of(request, service)
    if session is not None:
        return Actor(session.account, session=session)
    given = bearer_of(request)
    if is_personal(given):
        try:
            account, token = service.people.tokens.verify(given or "")
        except SignInRefused as exc:
            raise Unauthorized(str(exc)) from None
        return Actor(account, token=token.id)
    return Actor()


class SignIn(BaseModel):
    """A badge (scanned) or a user name, and the PIN or password."""

    model_config = ConfigDict(extra="forbid", strict=True)

    login: str = Field(min_length=1, max_length=64)
    credential: str = Field(min_length=1, max_length=MAX_CREDENTIAL)


def _you(session: Session | None) -> dict[str, Any]:
    if session is None:
        return {"signed_in": False}
    a = session.account
    return {"signed_in": True, "account": a.id, "name": a.name, "roles": list(a.roles),
            "may_operate": any(a.has(r) for r in RIGHTS["operate"]),
            "may_release": a.has("quality")}


def add_routes(app: FastAPI, service: StationService) -> None:
    @app.post("/api/session", summary="Sign in: a badge or user name and its credential "
              "(a session cookie; refused over plain HTTP from another machine)")
    def sign_in(body: SignIn, request: Request, response: Response) -> dict[str, Any]:
        client = request.client.host if request.client else "unknown"
        try:
            session = service.sessions.sign_in(body.login, body.credential, client)
        except SignInRefused as exc:
            raise Unauthorized(str(exc)) from None
        response.set_cookie(
            COOKIE, session.token, max_age=int(service.sessions.lifetime_s), path="/",
            httponly=True, samesite="strict", secure=request.url.scheme == "https",
        )
        service.people.signed_in(session.account, _you(session)["may_operate"])
        return _you(session)

    @app.get("/api/session", summary="Who this browser is signed in as")
    def whoami(request: Request) -> dict[str, Any]:
        return _you(session_of(request, service))

    @app.post("/api/session/end", summary="Sign out")
    def sign_out(request: Request, response: Response) -> dict[str, Any]:
        session = service.sessions.sign_out(session_cookie(request.headers.get("cookie")))
        if session is not None:
            service.people.signed_out(session.account)
        response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict",
                               secure=request.url.scheme == "https")
        return _you(None)
