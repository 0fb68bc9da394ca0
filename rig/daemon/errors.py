"""The requests the daemon refuses, each with its HTTP status (the API answers
``{"detail": "<what is wrong>", …}``): 400 bad request, 401 no or a wrong token, no
sign-in or a refused one, 403 not this account's to do (its roles) or a credential over
plain HTTP from another machine, 404 no such run or prompt, 409 busy or not ready, 503
unavailable (devices, records, stopping)."""

from __future__ import annotations

from typing import Any


class DaemonError(Exception):
    """A request the daemon refuses; ``status_code`` is its HTTP status."""

    status_code = 500

    def __init__(self, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.extra = extra


class BadRequest(DaemonError):
    status_code = 400


class Unauthorized(DaemonError):
    status_code = 401


class Forbidden(DaemonError):
    status_code = 403


class Busy(DaemonError):
    status_code = 409


class NotReady(DaemonError):
    status_code = 409


class NotFound(DaemonError):
    status_code = 404


class Unavailable(DaemonError):
    status_code = 503
