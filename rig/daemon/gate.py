"""The accept gate: `rig serve` holds at most a bounded number of connections at once, and
the bound is enforced before ``accept`` — while it is reached the listening socket is not
read, so clients beyond it wait in the kernel's backlog (or are refused by it) and take
none of the daemon's file descriptors. The bound lies below the open-file limit with
``[daemon] reserved_fds`` to spare (``connection_bound``), so no number of clients that
connect and hold can leave a run's records without descriptors.

A connection that has sent nothing within ``FIRST_BYTES_S`` of being accepted is closed,
so clients that connect and say nothing cannot keep the gate shut.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import resource
import socket
from collections.abc import Callable
from ssl import SSLContext
from typing import Any

from rig.errors import BadInput

log = logging.getLogger("rig.daemon")

FIRST_BYTES_S = 10.0  # wall: a client has this long to begin its request
API_PLACES = 8  # connections kept for the API beside the event streams
SERVER_FDS = 16  # the server's own beside its connections (its loop, its threads' pipes)


def connection_bound(
    max_connections: int, fd_limit: int | None, fds_open: int, reserved_fds: int,
    max_event_clients: int,
) -> int:
    """The most connections the daemon holds at once: ``[daemon] max_connections``, less
    if the open-file limit leaves less room beside the descriptors open now and the
    records' reserve. Refused (``BadInput``) when that room cannot hold the event streams
    and a few API requests beside them."""
    room = (max_connections if fd_limit is None or fd_limit == resource.RLIM_INFINITY
            else fd_limit - fds_open - reserved_fds - SERVER_FDS)
    bound = min(max_connections, room)
    if bound < max_event_clients + API_PLACES:
        raise BadInput(
            f"the open-file limit ({fd_limit}) leaves room for {max(room, 0)} connections "
            f"beside the {fds_open} descriptors open and the {reserved_fds} kept for the "
            f"records ([daemon] reserved_fds): fewer than [daemon] max_event_clients "
            f"({max_event_clients}) and {API_PLACES} for the API; raise the limit "
            "(LimitNOFILE) or lower max_event_clients"
            if room < max_connections else
            f"[daemon] max_connections ({max_connections}) must leave {API_PLACES} "
            f"connections for the API beside max_event_clients ({max_event_clients})"
        )
    return bound


class AcceptGate:
    """Accepts on ``sock`` while fewer than ``bound`` connections are open; each connection
    is handed to a protocol from the factory given to ``serve``."""

    def __init__(self, bound: int) -> None:
        self.bound = bound
        self.open = 0  # connections accepted and not yet closed
        self.accepted = 0  # since the start
        self.idle_closed = 0  # closed for sending nothing in FIRST_BYTES_S
        self._room = asyncio.Event()
        self._room.set()
        self._task: asyncio.Task[None] | None = None
        self._ssl: SSLContext | None = None
        self._handing: set[asyncio.Task[None]] = set()  # connections being handed over

    def start(
        self, sock: socket.socket, factory: Callable[[], asyncio.Protocol],
        ssl: SSLContext | None = None,
    ) -> None:
        """Serve ``sock`` on the running loop (until ``close``), each connection through
        ``ssl`` when there is one (its handshake on a task of its own: a slow client never
        holds up the next accept)."""
        sock.setblocking(False)
        self._ssl = ssl
        self._task = asyncio.get_running_loop().create_task(self._serve(sock, factory))

    def close(self) -> None:
        """Accept no more (the connections open are the server's to end)."""
        if self._task is not None:
            self._task.cancel()

    def counted(self, base: type[asyncio.Protocol]) -> type[asyncio.Protocol]:
        """``base`` (the server's HTTP protocol) that gives its place back when its
        connection is lost and closes a connection that says nothing."""
        gate = self

        class Counted(base):  # type: ignore[valid-type, misc]
            _first: asyncio.TimerHandle | None = None
            _made = False  # connection_made ran: connection_lost gives the place back

            def connection_made(self, transport: Any) -> None:
                self._made = True
                loop = asyncio.get_running_loop()
                self._first = loop.call_later(FIRST_BYTES_S, gate._idle, transport)
                super().connection_made(transport)

            def data_received(self, data: bytes) -> None:
                if self._first is not None:
                    self._first.cancel()
                    self._first = None
                super().data_received(data)

            def connection_lost(self, exc: Exception | None) -> None:
                if self._first is not None:
                    self._first.cancel()
                try:
                    super().connection_lost(exc)
                finally:
                    if self._made:
                        self._made = False
                        gate._release()

        return Counted

    def _idle(self, transport: asyncio.BaseTransport) -> None:
        self.idle_closed += 1
        transport.close()

    def _release(self) -> None:
        self.open -= 1
        if self.open < self.bound:
            self._room.set()

    async def _serve(self, sock: socket.socket, factory: Callable[[], asyncio.Protocol]) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await self._room.wait()
            try:
                conn = await _accept(loop, sock)
            except ConnectionAbortedError:
                continue  # the client gave up in the backlog
            except OSError as exc:
                if exc.errno == errno.EBADF:
                    return  # the socket was closed: the server stops
                # short of descriptors for another cause than connections: wait, say so
                log.warning("accept: %s; accepting again in 1 s", exc.strerror or exc)
                await asyncio.sleep(1.0)
                continue
            self.open += 1
            self.accepted += 1
            if self.open >= self.bound:
                self._room.clear()
            task = loop.create_task(self._hand_over(loop, conn, factory))
            self._handing.add(task)
            task.add_done_callback(self._handing.discard)

    async def _hand_over(
        self, loop: asyncio.AbstractEventLoop, conn: socket.socket,
        factory: Callable[[], asyncio.Protocol],
    ) -> None:
        made: list[asyncio.Protocol] = []

        def protocol() -> asyncio.Protocol:
            made.append(factory())
            return made[-1]

        try:
            await loop.connect_accepted_socket(
                protocol, conn, ssl=self._ssl,
                ssl_handshake_timeout=FIRST_BYTES_S if self._ssl is not None else None)
        except (OSError, TimeoutError, asyncio.CancelledError):  # gone before its protocol
            with contextlib.suppress(OSError):
                conn.close()
            if not (made and getattr(made[0], "_made", False)):
                self._release()


async def _accept(loop: asyncio.AbstractEventLoop, sock: socket.socket) -> socket.socket:
    """The next connection on ``sock``, accepted in this task once the socket is readable.
    Not ``loop.sock_accept``: cancelled (the gate closing) while its reader callback was
    already queued, Python 3.11's accepts a connection for nobody and logs an
    InvalidStateError; here nothing is accepted once the wait is cancelled."""
    while True:
        try:
            conn, _ = sock.accept()
        except (BlockingIOError, InterruptedError):
            pass
        else:
            conn.setblocking(False)
            return conn
        readable = loop.create_future()
        loop.add_reader(sock.fileno(), _set_once, readable)
        try:
            await readable
        finally:
            loop.remove_reader(sock.fileno())


def _set_once(readable: asyncio.Future[None]) -> None:
    if not readable.done():  # cancelled meanwhile: the reader is being removed
        readable.set_result(None)
