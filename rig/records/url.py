"""The central store's URL without loading the PostgreSQL client (``rig eol`` never pays
for psycopg): its credentials masked for showing, and a check of its shape when a station
config is loaded. libpq itself checks it whole where it is used (``rig records …``,
``rig config show``, every sync), in ``rig.records.central.check_url``.
"""

from __future__ import annotations

import re

from rig.errors import ConfigError

_SECRET_KEYS = ("password", "sslpassword")
_URI = re.compile(r"postgres(?:ql)?://(?P<netloc>[^/?#]*)(?P<path>/[^?#]*)?(?:\?(?P<query>[^#]*))?")
_HOST = re.compile(r"(\[[0-9A-Fa-f:.%a-zA-Z]*\]|[^:\[\],]*)(:\d{0,5})?")
_KEYWORD = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*('(?:[^'\\]|\\.)*'|[^'\s]*)\s*")
_ESCAPE = re.compile(r"%(?![0-9A-Fa-f]{2})")


def mask_url(text: str) -> str:
    """``text`` with every password in it (URL userinfo, ``password=`` in a query or a
    ``key=value`` string) replaced by ``***``: safe to print or log."""
    text = re.sub(r"(://[^:/?#@\s]*:)[^@/?#\s]*@", r"\1***@", text)
    keys = "|".join(_SECRET_KEYS)
    text = re.sub(rf"(?i)(\b(?:{keys})\s*=\s*)('(?:[^'\\]|\\.)*'|[^\s&]*)", r"\1***", text)
    return text


def check_url_shape(value: str, path: str, where: str) -> None:
    """Refuse what cannot be a libpq connection string: another scheme, a host list or
    port that does not parse, a bad %-escape, a ``key=value`` string that is not one.
    Never names the password."""
    if "://" in value:
        scheme = value.split("://", 1)[0]
        m = _URI.fullmatch(value)
        if m is None:
            what = "a postgresql:// URL" if scheme.startswith("postgres") else (
                f"a postgresql:// URL or libpq key=value string, not {scheme}://")
            raise ConfigError(where, path, f"expected {what}")
        hosts = m["netloc"].rsplit("@", 1)[-1]
        for host in hosts.split(",") if hosts else ():
            h = _HOST.fullmatch(host)
            if h is None or (h[2] and not (h[2][1:] and int(h[2][1:]) <= 65535)):
                raise ConfigError(where, path, f"not a valid PostgreSQL URL: host {host!r}")
        if _ESCAPE.search(value):
            raise ConfigError(where, path, "not a valid PostgreSQL URL: a bad %-escape")
        for item in (m["query"] or "").split("&"):
            if item and "=" not in item:
                raise ConfigError(where, path, f"not a valid PostgreSQL URL: query {item!r}")
        return
    rest = value.strip()
    while rest:
        m = _KEYWORD.match(rest)
        if m is None or m.end() == 0:
            raise ConfigError(
                where, path, "not a valid PostgreSQL URL: expected postgresql://… or key=value …"
            )
        rest = rest[m.end():]
