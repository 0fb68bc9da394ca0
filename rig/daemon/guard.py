"""What every request to the daemon passes before the API sees it (a plain ASGI
middleware, so nothing has been parsed yet):

1. **Host.** The ``Host`` header must name the daemon as its clients reach it — loopback
   (``localhost``, ``127.0.0.1``, ``::1``), the address it listens on, and the names in
   ``[daemon] allowed_hosts`` — else 400. A web page elsewhere cannot then reach the
   daemon through a name it made resolve to this machine (DNS rebinding).
2. **Credentials never cross a network in clear**: from anywhere but loopback over plain
   HTTP, a request carrying the token, a sign-in and a release (a signature) are refused
   (403): ``[daemon] tls_certificate`` and ``tls_key`` make the daemon speak HTTPS.
3. For every request that changes anything (any method but GET, HEAD and OPTIONS):
   **the token**, **a signed-in session** (its cookie) or **a personal token** (an
   account's own, as the bearer; when a token is configured) before a byte of the body is
   read, else 401 — a sign-in and a signature (release, withdraw, clear-suspect), which
   carry their own credential, need none of them; a personal token that is not valid
   (unknown, revoked, expired, its account disabled) is refused (401) whatever the request;
   **``Content-Type: application/json``**, else 415 (a form or a ``text/plain`` POST that
   a browser sends cross-origin without asking never qualifies); a body of at most
   ``MAX_BODY_BYTES``, else 413 — read here, bounded, and handed on.
4. **Reading** from anywhere but loopback needs the token, a session or a personal token
   too (when a token is configured), unless ``[daemon] public_reads = true``: what the
   station does is not any peer's. The page's event stream sends its session cookie as
   every request does.
5. **File descriptors.** A request that comes while fewer than ``[daemon] reserved_fds``
   descriptors are left below the open-file limit is refused (503, ``Retry-After``): those
   are the runs' records' (``raise_fd_limit`` lifts the soft limit at start).
6. Every answer gets ``X-Content-Type-Options: nosniff``, ``X-Frame-Options: DENY``,
   ``Referrer-Policy: no-referrer`` and, unless the route set its own, a
   ``Content-Security-Policy`` that allows nothing and no framing.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import resource
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from http.cookies import CookieError, SimpleCookie
from typing import Any

from rig.daemon.auth import is_loopback, token_matches
from rig.people.sessions import COOKIE
from rig.people.tokens import is_personal

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

MAX_BODY_BYTES = 64 * 1024  # the largest request the API takes is a few hundred bytes
READING = frozenset({"GET", "HEAD", "OPTIONS"})
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
API_POLICY = "default-src 'none'; frame-ancestors 'none'"
SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
)
# a credential in the body: a sign-in, a signature on a run
SIGNING = re.compile(r"/api/session|/api/runs/[^/]+/(release|withdraw|clear-suspect)")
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


def session_cookie(header: str | None) -> str | None:
    """The session cookie's value in a ``Cookie`` header (None: none, or not parsable)."""
    try:
        morsel = SimpleCookie(header or "").get(COOKIE)
    except CookieError:
        return None
    return None if morsel is None else morsel.value


def _bearer(authorization: str | None) -> str | None:
    scheme, _, credentials = (authorization or "").partition(" ")
    return credentials.strip() if scheme.lower() == "bearer" and credentials.strip() else None


FD_LIMIT_WANTED = 65536  # the soft open-file limit `rig serve` asks for (systemd's is 1024)


def raise_fd_limit(wanted: int = FD_LIMIT_WANTED) -> int:
    """Lift the soft open-file limit towards ``wanted`` (as far as the hard limit allows);
    returns the soft limit in force."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    return soft


def fds_open() -> int:
    """Descriptors this process has open (0: not known on this system)."""
    try:
        return len(os.listdir("/proc/self/fd")) - 1  # less the one listing them
    except OSError:
        return 0


def fds_left() -> int | None:
    """Descriptors this process may still open (None: not known on this system)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    used = fds_open()
    return None if soft == resource.RLIM_INFINITY or not used else soft - used


class Guard:
    def __init__(
        self, app: ASGIApp, *, hosts: frozenset[str], token: Callable[[], str | None],
        max_body_bytes: int = MAX_BODY_BYTES, public_reads: bool = False,
        reserved_fds: int = 0, fds_left: Callable[[], int | None] = fds_left,
        session: Callable[[str | None], bool] = lambda cookie: False,
        personal: Callable[[str | None], str | None] = lambda bearer: None,
    ) -> None:
        self.app, self.hosts, self.token, self.max_body_bytes = app, hosts, token, max_body_bytes
        self.public_reads, self.reserved_fds, self.fds_left = public_reads, reserved_fds, fds_left
        self.session, self.personal = session, personal

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
        send = _with_security_headers(send)
        if host_of(headers.get("host")) not in self.hosts:
            await _answer(send, 400, "this daemon is not reached by that name (Host header); "
                          "add it to [daemon] allowed_hosts if it is one of the station's")
            return
        left = self.fds_left() if self.reserved_fds else None
        if left is not None and left < self.reserved_fds:
            await _answer(send, 503, f"the daemon is short of file descriptors ({left} left, "
                          f"{self.reserved_fds} are kept for the records): try again later",
                          {"retry-after": "5", "connection": "close"})
            return
        client = (scope.get("client") or ("",))[0]
        if scope.get("scheme") != "https" and not is_loopback(client) and (
                "authorization" in headers
                or (scope["method"] == "POST" and SIGNING.fullmatch(scope["path"]))):
            await _answer(send, 403, "credentials never cross the network in clear: this "
                          "daemon speaks plain HTTP, so a token, a sign-in or a release is "
                          "taken from this machine only (set [daemon] tls_certificate and "
                          "tls_key, and use https://)")
            return
        signed_in = self.session(session_cookie(headers.get("cookie")))
        given = _bearer(headers.get("authorization"))
        if (refused := self.personal(given)) is not None:  # a person's token, not valid
            await _answer(send, 401, refused, {"www-authenticate": "Bearer"})
            return
        if scope["method"] in READING:
            token = self.token()
            if not self.public_reads and token is not None and not is_loopback(client) and \
                    not signed_in and not token_matches(given, token) and \
                    not is_personal(given):
                await _answer(send, 401, "reading from another machine needs a sign-in or the "
                              "station token (Authorization: Bearer <token>), or [daemon] "
                              "public_reads = true", {"www-authenticate": "Bearer"})
                return
        else:
            # a sign-in and a release carry their own credential: no token is asked of them
            refusal = self._refusal(headers, signed_in or bool(SIGNING.fullmatch(scope["path"])))
            if refusal is not None:
                await _answer(send, *refusal)
                return
            body = await self._body(receive, headers)
            if body is None:
                await _answer(send, 413, f"a request body is at most {self.max_body_bytes} bytes")
                return
            receive = _replay(body, receive)
        await self.app(scope, receive, send)

    def _refusal(self, headers: dict[str, str], person: bool
                 ) -> tuple[int, str, dict[str, str]] | None:
        token = self.token()
        given = _bearer(headers.get("authorization"))
        if token is not None and not (person and given is None) and \
                not token_matches(given, token) and not is_personal(given):
            message = ("this request needs a sign-in or the station token: Authorization: "
                       "Bearer <token>" if given is None else "wrong token")
            return 401, message, {"www-authenticate": "Bearer"}
        media_type = headers.get("content-type", "").partition(";")[0].strip().lower()
        if media_type != "application/json":
            return 415, "a request that changes anything must be Content-Type: application/json", {}
        length = headers.get("content-length")
        if length is not None and not re.fullmatch(r"[0-9]{1,18}", length.strip()):
            return 400, "Content-Length is not a number", {}
        if length is not None and int(length) > self.max_body_bytes:
            return 413, f"a request body is at most {self.max_body_bytes} bytes", {}
        return None

    async def _body(self, receive: Receive, headers: dict[str, str]) -> bytes | None:
        """The whole body, or None once it exceeds the limit (nothing more is read)."""
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break  # the client went away; the app sees an empty body and the disconnect
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    """The body read already, then what the client does next (its disconnect)."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if sent:
            return await receive()
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    return replay


def _with_security_headers(send: Send) -> Send:
    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start":
            headers = list(message.get("headers", []))
            present = {k.lower() for k, _ in headers}
            headers += [(k, v) for k, v in SECURITY_HEADERS if k not in present]
            if b"content-security-policy" not in present:
                headers.append((b"content-security-policy", API_POLICY.encode()))
            message["headers"] = headers
        await send(message)

    return wrapped


async def _answer(
    send: Send, status: int, detail: str, extra: dict[str, str] | None = None
) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    headers += [(k.encode(), v.encode()) for k, v in (extra or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
