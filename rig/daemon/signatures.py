"""Signatures on a run through the API (rig.records.release): each is signed by a person,
whoever asks — their account (user name or badge), and their own credential in the body
or their personal API token as the bearer (rig.people.tokens); the station's token is a
machine's and signs nothing. No station token is needed beside them (the guard lets a
signature through as it does a sign-in; never over plain HTTP from another machine).

    POST /api/runs/{id}/release         release a certificate awaiting release
    POST /api/runs/{id}/withdraw        withdraw a certificate
    POST /api/runs/{id}/clear-suspect   clear a calibration a failed check put under review
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI, Request
from pydantic import BaseModel, ConfigDict, Field, field_validator

from rig.daemon.errors import Unauthorized
from rig.daemon.signin import bearer_of
from rig.people.accounts import MAX_CREDENTIAL
from rig.people.tokens import is_personal
from rig.records import validate_run_id
from rig.records.release import release, withdraw
from rig.records.suspects import clear

if TYPE_CHECKING:
    from rig.daemon.service import StationService


class Signature(BaseModel):
    """An electronic signature: the signer's account (user name or badge), their own
    credential — or their personal token as the request's bearer — and the reason."""

    model_config = ConfigDict(extra="forbid", strict=True)

    by: str = Field(min_length=1, max_length=64, description="The signer's account or badge.")
    credential: str | None = Field(
        None, min_length=1, max_length=MAX_CREDENTIAL,
        description="The signer's own PIN or password (or personal token); left out: the "
        "personal token the request carries (Authorization: Bearer rigp_…).")
    reason: str = Field(min_length=1, max_length=500)

    @field_validator("by", "reason")
    @classmethod
    def _printable(cls, value: str) -> str:
        if not value.isprintable() or not value.strip():
            raise ValueError("must be printable text, not blank")
        return value


def secret_of(body: Signature, request: Request) -> str:
    """What proves the signer: the credential given, else the personal token the request
    carries; never the station's token."""
    if body.credential is not None:
        return body.credential
    bearer = bearer_of(request)
    if is_personal(bearer):
        return bearer or ""
    raise Unauthorized(
        "not signed: a signature takes the signer's own credential (\"credential\") or "
        "their personal token (Authorization: Bearer rigp_…)"
        + ("; the station's token is a machine's and signs nothing" if bearer else ""))


# each act: what signs it, the part of the record it answers, what it does
ACTS: dict[str, tuple[Callable[..., dict[str, Any]], str, str]] = {
    "release": (release, "release", "Release a certificate awaiting release ([quality] "
                "require_release): a quality account other than the performer's"),
    "withdraw": (withdraw, "release", "Withdraw a certificate: a quality account's "
                 "signature and reason; every page of it says WITHDRAWN from then on"),
    "clear-suspect": (clear, "suspect", "Clear a calibration a failed check put under "
                      "review: a quality account's signature and reason"),
}


def add_routes(app: FastAPI, service: StationService) -> None:
    for name, (act, answer, summary) in ACTS.items():
        _route(app, service, name, act, answer, summary)


def _route(app: FastAPI, service: StationService, name: str,
           act: Callable[..., dict[str, Any]], answer: str, summary: str) -> None:
    @app.post(f"/api/runs/{{run_id}}/{name}", summary=summary, name=name)
    def signed(run_id: str, body: Signature, request: Request) -> dict[str, Any]:
        record = service.sign(validate_run_id(run_id), act, body.by, secret_of(body, request),
                              body.reason)
        return record[answer]
