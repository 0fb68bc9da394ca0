"""``rig serve``: the station daemon — the HTTP API, the live event stream and the operator
page, over the station it holds for its whole life (see ``rig.daemon``)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import socket
import ssl
from pathlib import Path
from typing import Any

import typer
import uvicorn

from rig.cli.common import STATION_OPTION, exits_on_error, load_station, say
from rig.config import DaemonConfig
from rig.daemon import StationService, create_app
from rig.daemon.auth import check_bind, is_loopback, resolve_token
from rig.daemon.gate import AcceptGate, connection_bound
from rig.daemon.guard import fds_open, raise_fd_limit
from rig.errors import BadInput
from rig.hosts import allowed_hosts
from rig.interrupts import SIGNALS
from rig.library_log import fold_library_logs

LOG_LEVELS = ("critical", "error", "warning", "info", "debug")


class DaemonServer(uvicorn.Server):
    """uvicorn behind the accept gate (``rig.daemon.gate``: the sockets given are accepted
    from only while there is room), with the station shut down first when it is asked to
    stop: the run in progress is aborted and recorded and the event streams end, so that
    uvicorn's wait for open connections ends too (an event stream never would by itself)."""

    def __init__(self, config: uvicorn.Config, service: StationService, gate: AcceptGate) -> None:
        super().__init__(config)
        self.service, self.gate = service, gate

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets=[])  # the application's start; the gate accepts
        config = self.config
        counted = self.gate.counted(config.http_protocol_class)

        def protocol() -> asyncio.Protocol:
            return counted(config=config, server_state=self.server_state,
                           app_state=self.lifespan.state)

        for sock in sockets or []:
            self.gate.start(sock, protocol, ssl=config.ssl)  # TLS as uvicorn's own would

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        self.gate.close()
        await asyncio.to_thread(self.service.shut_down)
        await super().shutdown(sockets)


def gate_for(service: StationService, fd_limit: int | None) -> AcceptGate:
    """The accept gate of ``service`` (started: its devices open), bounded below the
    open-file limit ``fd_limit`` (``rig.daemon.gate.connection_bound``)."""
    d = service.config.daemon
    service.gate = AcceptGate(connection_bound(d.max_connections, fd_limit, fds_open(),
                                               d.reserved_fds, d.max_event_clients))
    return service.gate


def listen(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port`` (port 0: a free one), or a clear error."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise BadInput(f"cannot listen on {host}: {exc.strerror}") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(128)
    except OSError as exc:
        sock.close()
        raise BadInput(f"cannot listen on {host}:{port}: {exc.strerror}") from None
    return sock


def url_of(sock: socket.socket, tls: bool = False) -> str:
    host, port = sock.getsockname()[:2]
    return f"{'https' if tls else 'http'}://{f'[{host}]' if ':' in host else host}:{port}/"


def tls_files(daemon: DaemonConfig) -> dict[str, str]:
    """uvicorn's TLS settings from ``[daemon] tls_certificate`` and ``tls_key`` (both or
    neither), each checked to be a readable PEM file, and the pair to belong together."""
    cert, key = daemon.tls_certificate, daemon.tls_key
    if cert is None and key is None:
        return {}
    if cert is None or key is None:
        raise BadInput("[daemon] tls_certificate and tls_key: give both (the certificate "
                       "and its private key, PEM) or neither")
    for what, path in (("tls_certificate", cert), ("tls_key", key)):
        try:
            head = path.read_bytes()[:4096]
        except OSError as exc:
            raise BadInput(f"[daemon] {what} {path}: cannot read it ({exc.strerror})") from None
        if b"-----BEGIN " not in head:
            raise BadInput(f"[daemon] {what} {path}: not a PEM file")
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(cert, key)
    except (ssl.SSLError, ValueError) as exc:
        raise BadInput(f"[daemon] tls_certificate {cert} and tls_key {key}: {exc}") from None
    return {"ssl_certfile": str(cert), "ssl_keyfile": str(key)}


def serve(
    station: Path = STATION_OPTION,
    sim: bool = typer.Option(
        False, "--sim",
        help="Serve a simulated bench in-process. Its fixture starts empty: insert a probe "
        "from the page or with POST /api/sim/probe.",
    ),
    host: str = typer.Option(
        None, "--host", help="Address to listen on (default: [daemon] host, 127.0.0.1)."
    ),
    port: int = typer.Option(
        None, "--port", min=0, max=65535,
        help="Port to listen on (default: [daemon] port, 8080; 0: any free port).",
    ),
    auto_start: bool = typer.Option(
        None, "--auto-start/--no-auto-start",
        help="Start the EOL when a probe is put in (default: [daemon] auto_start).",
    ),
    log_level: str = typer.Option("info", "--log-level", help=f"One of {', '.join(LOG_LEVELS)}."),
) -> None:
    """Run the station daemon: it holds the station (a second `rig serve` or `rig eol` is
    refused), watches the fixture, runs one procedure at a time, and serves the API
    (/openapi.json), the event stream (/api/events) and the operator page (/).
    SIGTERM or Ctrl-C stop it cleanly: a run in progress is aborted and recorded."""
    if log_level not in LOG_LEVELS:
        expected = ", ".join(LOG_LEVELS)
        raise typer.BadParameter(f"expected one of {expected}", param_hint="--log-level")
    config = load_station(station)
    host = config.daemon.host if host is None else host
    port = config.daemon.port if port is None else port
    # the daemon's own log at the level asked; the libraries' chatter only from warnings up
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s:     %(name)s: %(message)s")
    logging.getLogger("rig").setLevel(log_level.upper())
    fold_library_logs()  # a silent stand: one warning per cause, not an ERROR per request
    with exits_on_error():
        token = resolve_token(config.daemon.token, os.environ)
        check_bind(host, token)
        tls = tls_files(config.daemon)
        fd_limit = raise_fd_limit()  # event-stream clients must never starve the records
        sock = listen(host, port)
        service = StationService(config, sim=sim, token=token, auto_start=auto_start)
        try:
            service.start()
            gate = gate_for(service, fd_limit)
        except BaseException:
            service.close()
            sock.close()
            raise
    previous: dict[int, Any] = {}
    try:
        url = url_of(sock, bool(tls))
        typer.echo(f"rig serve: listening on {url}", err=False)
        notes = [
            f"station {config.name!r}" + (" (simulated bench)" if sim else ""),
            f"open files up to {fd_limit}, connections up to {gate.bound}",
            f"records {config.records_dir}",
            "auto start on" if service.auto_start else "auto start off",
            "token required to change anything" if token else "no token (loopback only)",
            "TLS" if tls else "plain HTTP: credentials from this machine only",
            "clients may name it "
            + ", ".join(sorted(allowed_hosts(host, config.daemon.allowed_hosts))),
        ]
        say("{}", "; ".join(notes), err=True)
        if token is None and is_loopback(host):
            say("[yellow]anyone on this machine can start and abort runs: set RIG_TOKEN to "
                "require a token[/]", err=True)
        server = DaemonServer(
            # each request in the log only when debugging: at info the station's own lines
            uvicorn.Config(create_app(service, listen_host=host), log_level=log_level,
                           lifespan="on", access_log=log_level == "debug", **tls),
            service, gate,
        )
        # uvicorn has SIGTERM and Ctrl-C while it serves and hands them on after its
        # shutdown; from then until the station is closed (the run recorded, the lock
        # released) they change nothing, and the process ends normally (exit 0)
        previous = {s: signal.signal(s, lambda signum, frame: None) for s in SIGNALS}
        with contextlib.suppress(KeyboardInterrupt):
            server.run(sockets=[sock])
    finally:
        try:
            service.close()
            sock.close()
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
