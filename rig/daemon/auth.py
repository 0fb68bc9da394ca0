"""Who may change anything: a bearer token, from the ``RIG_TOKEN`` environment variable or
else ``[daemon] token`` in the station config. Reading (status, runs, reports, events) is
open to whoever can reach the daemon; starting, aborting and the simulator's fixture need
the token when one is configured. Without a token the daemon only listens on loopback.
"""

from __future__ import annotations

import hmac
import ipaddress
from collections.abc import Mapping

from rig.errors import BadInput

MIN_TOKEN_LENGTH = 16
TOKEN_HINT = 'python -c "import secrets; print(secrets.token_urlsafe(24))"'


def resolve_token(configured: str | None, environ: Mapping[str, str]) -> str | None:
    """The token in force: ``RIG_TOKEN`` if set and not empty, else the config's."""
    from_env = environ.get("RIG_TOKEN") or None
    token, source = (from_env, "RIG_TOKEN") if from_env else (configured, "[daemon] token")
    if token is None:
        return None
    if len(token) < MIN_TOKEN_LENGTH or not token.isprintable() or token.strip() != token:
        raise BadInput(
            f"{source}: a token needs at least {MIN_TOKEN_LENGTH} printable characters "
            f"without surrounding spaces (make one with {TOKEN_HINT})"
        )
    return token


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1, localhost — and an IPv4 loopback address mapped into IPv6
    (``::ffff:127.0.0.1``: an IPv4 client of a dual-stack socket)."""
    if host == "localhost":
        return True
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return False  # a host name: it may resolve to anything
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def check_bind(host: str, token: str | None) -> None:
    """Refuse to listen beyond this machine without a token."""
    if token is None and not is_loopback(host):
        raise BadInput(
            f"refusing to listen on {host} without a token: anyone on the network could "
            f"start and abort runs. Set RIG_TOKEN or [daemon] token (make one with "
            f"{TOKEN_HINT}), or listen on 127.0.0.1"
        )


def token_matches(given: str | None, token: str) -> bool:
    """Constant-time comparison (the time taken says nothing about the token)."""
    return given is not None and hmac.compare_digest(given.encode(), token.encode())
