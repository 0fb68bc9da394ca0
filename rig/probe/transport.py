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


@dataclass(frozen=True)
class RawSample:
    """One whole sample as the probe sent it (counter still 16-bit)."""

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

    Unwrapping happens on arrival, so a gap is measured against the previous sample
    received whatever the reader does; a reader that falls ``maxlen`` samples behind
    loses the oldest ones, which then show up as counter gaps (never silently).
    """

    def __init__(self, maxlen: int = 1 << 15) -> None:
        self._items: collections.deque[tuple[int, RawSample]] = collections.deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self._last: int | None = None
        self._unwrapped = 0
        self._error: ProbeError | None = None
        self.overflowed = 0
        self.duplicates = 0

    def reset(self) -> None:
        with self._cond:
            self._items.clear()
            self._last = None
            self._error = None

    def put(self, sample: RawSample) -> None:
        with self._cond:
            if self._last is None:
                self._unwrapped = sample.counter
            else:
                step = (sample.counter - self._last) % COUNTER_MODULO
                if step == 0:
                    self.duplicates += 1
                    return
                if step >= COUNTER_MODULO // 2:
                    self._error = ProbeError(
                        f"sample counter went back from {self._last} to {sample.counter}: "
                        "the probe restarted its counter (rebooted?)"
                    )
                    self._cond.notify_all()
                    return
                self._unwrapped += step
            self._last = sample.counter
            self._items.append((self._unwrapped, sample))
            if len(self._items) > self._maxlen:
                self._items.popleft()
                self.overflowed += 1
            self._cond.notify_all()

    def fail(self, error: ProbeError) -> None:
        """Wake the reader with ``error`` (the probe rebooted, the line died…)."""
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def take(self, n: int, timeout_s: float, clock: Clock) -> list[tuple[int, RawSample]]:
        """The next ``n`` samples (unwrapped counter, sample), waiting up to ``timeout_s``
        of clock time. Samples that arrived before an error are still delivered; once
        they run short, the error (or ``ProbeTimeout``) is raised."""
        deadline = clock.now() + timeout_s
        with self._cond:
            while len(self._items) < n:
                if self._error is not None:
                    raise self._error
                remaining = deadline - clock.now()
                if remaining <= 0:
                    raise ProbeTimeout(
                        f"{len(self._items)} of {n} samples arrived within {timeout_s:.1f} s "
                        "(is the probe streaming?)"
                    )
                self._cond.wait(min(remaining / clock.scale, 0.25))
            return [self._items.popleft() for _ in range(n)]
