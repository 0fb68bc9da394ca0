"""Fan-out of the daemon's events to server-sent-event clients.

Publishers are threads (the runner's event callback, the probe watcher); subscribers are
SSE responses on the server's event loop. Each subscriber has its own bounded queue on its
own loop: ``publish`` never blocks and never waits for a client. A client that falls
``queue_size`` events behind is cut off with an ``overflow`` event (its browser reconnects
and resumes from the history with ``Last-Event-ID``), so a slow client can neither block
the runner nor make the daemon hold an unbounded backlog for it.

Every event gets a sequence number (the SSE ``id``); the last ``history_size`` events are
kept so a reconnecting client misses nothing that is still in the history.
"""

from __future__ import annotations

import asyncio
import collections
import json
import threading
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass
from typing import Any

from calib.model import json_safe


@dataclass(frozen=True)
class Published:
    seq: int
    kind: str  # the SSE event name: a runner event kind, "status", "probe_inserted", …
    data: Mapping[str, Any]

    def sse(self) -> str:
        """The event as an SSE frame (one ``data:`` line: the JSON has no newlines)."""
        body = json.dumps(json_safe(dict(self.data)), allow_nan=False, separators=(",", ":"))
        return f"id: {self.seq}\nevent: {self.kind}\ndata: {body}\n\n"


_CLOSED = object()  # the hub closed: end the stream
_OVERFLOW = object()  # this client fell too far behind: end the stream


class Subscription:
    """One client's view of the hub: an async iterator of ``Published`` events."""

    def __init__(self, hub: EventHub, loop: asyncio.AbstractEventLoop, size: int) -> None:
        self._hub = hub
        self._loop = loop
        self._queue: asyncio.Queue[Any] = asyncio.Queue(maxsize=size + 1)  # +1: the end marker
        self._size = size
        self.overflowed = False
        self.ended = False

    def offer(self, item: Any) -> None:
        """On the subscriber's loop: queue an event, or end the stream if it is too far
        behind (the end marker always fits: the queue keeps one place for it)."""
        if self.ended:
            return
        if item is _CLOSED or item is _OVERFLOW:
            self.ended = True
        elif self._queue.qsize() >= self._size:
            self.overflowed = self.ended = True
            item = _OVERFLOW
        self._queue.put_nowait(item)

    def deliver(self, item: Any) -> bool:
        """From any thread; False once the subscriber's loop is gone."""
        try:
            self._loop.call_soon_threadsafe(self.offer, item)
        except RuntimeError:  # the loop is closed: the client is gone
            return False
        return True

    async def next(self, timeout_s: float) -> Published | None:
        """The next event, or None after ``timeout_s`` without one (time for a keep-alive).
        Raises ``StopAsyncIteration`` when the stream is over."""
        try:
            item = await asyncio.wait_for(self._queue.get(), timeout_s)
        except TimeoutError:
            return None
        if item is _CLOSED or item is _OVERFLOW:
            raise StopAsyncIteration
        return item

    def close(self) -> None:
        self._hub.unsubscribe(self)


class HubFull(Exception):
    """As many clients as the hub takes are subscribed."""


class EventHub:
    def __init__(
        self, queue_size: int = 256, history_size: int = 512, max_subscribers: int = 64
    ) -> None:
        self.queue_size = queue_size
        self.max_subscribers = max_subscribers
        self._lock = threading.Lock()
        self._seq = 0
        self._history: collections.deque[Published] = collections.deque(maxlen=history_size)
        self._subscribers: set[Subscription] = set()
        self.closed = False
        self.overflows = 0  # clients cut off for falling behind (diagnostics)

    def publish(self, kind: str, data: Mapping[str, Any]) -> Published:
        with self._lock:
            self._seq += 1
            event = Published(self._seq, kind, data)
            self._history.append(event)
            gone = [s for s in self._subscribers if not s.deliver(event)]
            self._subscribers.difference_update(gone)
        return event

    def subscribe(self, last_seen: int | None = None) -> tuple[Subscription, list[Published], int]:
        """A new subscription on the running loop, the events after ``last_seen`` still in
        the history (none for a fresh client), and the last sequence number published.
        Atomic with ``publish``: nothing is missed or delivered twice between the backlog
        and the live events. ``HubFull`` when ``max_subscribers`` are subscribed."""
        sub = Subscription(self, asyncio.get_running_loop(), self.queue_size)
        with self._lock:
            if not self.closed and len(self._subscribers) >= self.max_subscribers:
                raise HubFull(f"{len(self._subscribers)} event-stream clients already")
            backlog = [] if last_seen is None else [e for e in self._history if e.seq > last_seen]
            if self.closed:
                sub.offer(_CLOSED)
            else:
                self._subscribers.add(sub)
            return sub, backlog, self._seq

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subscribers.discard(sub)
            if sub.overflowed:
                self.overflows += 1

    @property
    def subscribers(self) -> int:
        with self._lock:
            return len(self._subscribers)

    def close(self) -> None:
        """End every stream (the daemon is stopping); later subscribers end at once."""
        with self._lock:
            self.closed = True
            for sub in self._subscribers:
                sub.deliver(_CLOSED)
            self._subscribers.clear()


async def sse_stream(
    hub: EventHub,
    snapshot: Callable[[], Mapping[str, Any]],
    last_seen: int | None,
    keepalive_s: float,
    subscribed: tuple[Subscription, list[Published], int] | None = None,
) -> AsyncIterator[str]:
    """The text of one SSE response: the backlog after ``last_seen`` (a reconnecting
    client), a ``status`` event with the state now, then live events, with a comment line
    every ``keepalive_s`` of silence (it keeps proxies from closing the connection and
    finds clients that went away)."""
    sub, backlog, seq = subscribed or hub.subscribe(last_seen)
    try:
        yield "retry: 2000\n\n"
        for event in backlog:
            yield event.sse()
        yield Published(seq, "status", snapshot()).sse()
        while True:
            try:
                event = await sub.next(keepalive_s)
            except StopAsyncIteration:
                if sub.overflowed:
                    yield "event: overflow\ndata: {}\n\n"
                return
            yield ": keep-alive\n\n" if event is None else event.sse()
    finally:
        sub.close()
