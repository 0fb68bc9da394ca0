"""Host names as the daemon compares them: the one normal form of a name or an address
(``Host`` headers, ``[daemon] allowed_hosts``) and the names a daemon answers to. Plain
text rules, so the station config validates its hosts without the daemon."""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Iterable

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
_NAME = re.compile(r"[a-z0-9]([a-z0-9-]{0,62}[a-z0-9])?(\.[a-z0-9]([a-z0-9-]{0,62}[a-z0-9])?)*")


def normal_host(text: str) -> str | None:
    """A host name or address in the one form ``Host`` headers are compared in (lower
    case, no trailing dot, IPv6 compressed without brackets); None if it is neither."""
    name = text.strip().lower().removesuffix(".")
    if name.startswith("[") and name.endswith("]"):
        name = name[1:-1]
    try:
        return str(ipaddress.ip_address(name))
    except ValueError:
        pass
    return name if len(name) <= 253 and _NAME.fullmatch(name) else None


def host_of(header: str | None) -> str | None:
    """The host part of a ``Host`` header (``name``, ``name:port``, ``[v6]:port``)."""
    m = re.fullmatch(r"(\[[^\]]*\]|[^:\[\]]*)(:[0-9]{1,5})?", header or "")
    return normal_host(m.group(1)) if m and m.group(1) else None


def allowed_hosts(listen_host: str, configured: Iterable[str]) -> frozenset[str]:
    """Loopback, the address the daemon listens on (unless it is a wildcard), and the
    configured names."""
    names = {*LOOPBACK_NAMES, *configured}
    listen = normal_host(listen_host)
    if listen is not None and listen not in ("0.0.0.0", "::"):
        names.add(listen)
    return frozenset(n for n in map(normal_host, names) if n is not None)
