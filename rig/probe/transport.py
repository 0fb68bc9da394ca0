"""One small transport abstraction under the probe driver (CANopen or serial).

A transport reads and writes objects as bytes (the object dictionary's encodings),
starts and stops streaming, and delivers whole samples to a ``SampleQueue``. Everything
above it (identity, capture, calibration write-back) is the driver's and is the same
for both.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass
from typing import Protocol

from rig.clock import Clock
from rig.probe.errors import ProbeError, ProbeTimeout

COUNTER_MODULO = 1 << 16  # 0x2000:08 is UNSIGNED16 and wraps
# samples older than a stream's start arrive with its first frames (in flight, buffered);
# one still arriving this much clock time after the start is not stale: its counter is wrong
STALE_WINDOW_S = 1.0


@dataclass(frozen=True)
class RawSample:
    """One whole sample as the probe sent it (its counter not unwrapped)."""

    counter: int
    acc: tuple[int, int, int]  # counts
    mag: tuple[int, int, int]
    temperature_raw: int | None  # 0.01 °C; None until the first temperature arrived
    host_time_s: float  # station clock when the sample became whole


class Transport(Protocol):
    name: str  # where the probe is, for messages: "CAN virtual:rig-sim node 0x21"
    retries: int
    samples: SampleQueue

    def detect(self, timeout_s: float) -> bool:
        """True if the probe shows up within ``timeout_s`` (wall time)."""

    def read_object(self, index: int, subindex: int) -> bytes: ...

    def write_object(self, index: int, subindex: int, data: bytes) -> None: ...

    def start_stream(self) -> None:
        """Reset ``samples`` and make the probe stream."""

    def stop_stream(self) -> None: ...

    def close(self) -> None: ...


class SampleQueue:
    """Whole samples between the receiving thread and the reader, counters unwrapped.

    A stream's samples count from ``start(base, …)``: ``base`` is the counter of the
    probe's latest sample once the stream was on (read from 0x2000:08), so every sample up
    to it — buffered in the OS or the bus, in flight from an earlier stream, taken before
    the stand reached the pose — is stale and never delivered (``stale`` counts them).
    Unwrapping happens on arrival, so a gap is measured against the previous sample
    received whatever the reader does; a reader that falls ``maxlen`` samples behind loses
    the oldest ones, which then show up as gaps (never silently).

    ``take(n)`` delivers the samples of the next ``n`` sample periods (counters), however
    many of them arrived: a dropped sample leaves its slot empty.
    """

    def __init__(self, maxlen: int = 1 << 15, modulo: int = COUNTER_MODULO) -> None:
        """``modulo``: the probe's counter wraps there (``ProbeCapabilities.counter_modulo``)."""
        self._modulo = modulo
        self._items: collections.deque[tuple[int, RawSample]] = collections.deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self._early: list[RawSample] = []  # arrived before start(): sorted out by it
        self._started = False
        self._fresh = False  # a sample of this stream has arrived
        self._last = 0  # the last counter accepted (as sent) …
        self._unwrapped = 0  # … and unwrapped
        self._seen = 0  # the highest unwrapped counter any frame has shown
        self._next = 0  # the first counter of the next window
        self._base = 0
        self._t_on = 0.0
        self._period_s = 0.01
        self._error: ProbeError | None = None
        self.overflowed = 0
        self.duplicates = 0
        self.stale = 0

    def reset(self) -> None:
        """Forget everything: a stream is about to start."""
        with self._cond:
            self._items.clear()
            self._early.clear()
            self._started = self._fresh = False
            self._error = None

    def start(self, base: int, t_on: float, rate_hz: float) -> None:
        """The stream is on: samples after counter ``base`` (its latest sample at clock time
        ``t_on``) are this stream's, one every 1 / ``rate_hz`` of clock time."""
        with self._cond:
            self._started, self._fresh = True, False
            self._last = self._unwrapped = self._seen = self._base = base % self._modulo
            self._next = self._base + 1
            self._t_on, self._period_s = t_on, 1.0 / rate_hz
            early, self._early = self._early, []
            for sample in early:
                self._accept(sample)
            self._cond.notify_all()

    def put(self, sample: RawSample) -> None:
        with self._cond:
            if not self._started:
                if len(self._early) < self._maxlen:
                    self._early.append(sample)
                return
            self._accept(sample)
            self._cond.notify_all()

    def saw(self, counter: int) -> None:
        """A frame of the sample with this counter arrived (whole or not): every sample
        before it has arrived or is lost (the probe sends in order). The sample itself is
        not over yet: its other frames may still be on their way."""
        with self._cond:
            if self._started:
                step = (counter - self._last) % self._modulo
                if 0 < step < self._modulo // 2:
                    self._seen = max(self._seen, self._unwrapped + step - 1)
                self._cond.notify_all()  # a delivery: the devices are still at it

    def _accept(self, sample: RawSample) -> None:
        step = (sample.counter - self._last) % self._modulo
        if not self._fresh and (step == 0 or step >= self._modulo // 2):
            if sample.host_time_s - self._t_on > STALE_WINDOW_S:
                # older than the stream's start, yet still coming: its counter does not
                # count on from the latest sample (narrower than it claims, or restarted)
                self._error = self._error or ProbeError(
                    f"sample counter went back from {self._last} to {sample.counter} and "
                    f"does not count on ({self.stale} samples since the stream started, all "
                    "older than its start): a counter that wraps sooner than the probe "
                    "claims, or the probe restarted it"
                )
                return
            self.stale += 1  # taken before this stream began
            return
        if step == 0:
            self.duplicates += 1
            return
        if step >= self._modulo // 2:
            self._error = ProbeError(
                f"sample counter went back from {self._last} to {sample.counter}: "
                "the probe restarted its counter (rebooted?)"
            )
            return
        self._fresh = True
        self._unwrapped += step
        self._last = sample.counter
        self._seen = max(self._seen, self._unwrapped)
        self._items.append((self._unwrapped, sample))
        if len(self._items) > self._maxlen:
            self._items.popleft()
            self.overflowed += 1

    @property
    def taken_until(self) -> int:
        """The last sample period (unwrapped counter) of the windows taken so far."""
        with self._cond:
            return self._next - 1

    def fail(self, error: ProbeError) -> None:
        """Wake the reader with ``error`` (the probe rebooted, the line died…)."""
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def _due(self, counter: int) -> float:
        """Clock time by which the sample with this (unwrapped) counter has been taken."""
        return self._t_on + (counter - self._base) * self._period_s + 1e-6

    def take(
        self, n: int, timeout_s: float, clock: Clock
    ) -> tuple[list[tuple[int, RawSample]], int]:
        """The samples of the next ``n`` sample periods as (unwrapped counter, sample), and
        the counter of the first period; waits up to ``timeout_s`` of clock time.

        It waits until a frame shows the last period is over (a frame of its sample, or of
        a later one): first until that sample is due (on a virtual clock the wait then
        takes the same clock time however fast the samples travel); if it was lost, one
        period more (the next sample shows it) while samples keep coming, else until the
        timeout. Samples that arrived before an error are still delivered; once they run
        short, the error (or ``ProbeTimeout``) is raised."""
        with self._cond:
            if not self._started:
                raise ProbeError("no stream: the samples are taken between start() and stop")
            first, top = self._next, self._next + n - 1
            deadline = clock.now() + timeout_s
            after = top  # the sample whose time is waited for
            until = self._due(after)

            def ready() -> bool:
                return self._seen >= top or self._error is not None

            while self._seen < top:
                if self._error is not None:
                    raise self._error
                if clock.now() >= deadline:
                    arrived = sum(1 for c, _ in self._items if first <= c <= top)
                    raise ProbeTimeout(
                        f"{arrived} of {n} samples arrived within {timeout_s:.1f} s "
                        "(is the probe streaming?)"
                    )
                if clock.wait_for(self._cond, ready, min(until, deadline)):
                    continue
                if clock.now() < min(until, deadline):
                    continue
                # due, and nothing shows the window is over: a sample lost while the
                # others keep coming (look one period further), or a stream that stopped
                if self._seen >= after - 2:
                    after += 1
                    until = self._due(after)
                else:
                    until = deadline
            window = []
            while self._items and self._items[0][0] <= top:
                item = self._items.popleft()
                if item[0] >= first:
                    window.append(item)
            self._next = top + 1
            return window, first
