"""Clocks. All station timing (stand moves, settling, sampling, timeouts that belong to the
physics) goes through a Clock, so the simulated bench can run faster than real time while
every duration the station reports is the duration it would take on real hardware.

Network timeouts (a Modbus reply, an SDO answer) are wall time and do not use it.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    scale: float  # clock seconds per wall second

    def now(self) -> float:
        """Monotonic time in clock seconds."""

    def sleep(self, seconds: float) -> None:
        """Sleep for ``seconds`` of clock time."""

    def wait(self, event: threading.Event, seconds: float) -> bool:
        """Wait up to ``seconds`` of clock time for ``event``; True if it was set."""


class WallClock:
    """Real time, for real hardware."""

    scale = 1.0

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(max(0.0, seconds))


class ScaledClock:
    """Time that runs ``scale`` times faster than the wall clock (the simulated bench)."""

    def __init__(self, scale: float = 1.0) -> None:
        if not scale > 0:
            raise ValueError(f"time scale must be positive, got {scale}")
        self.scale = float(scale)
        self._wall0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._wall0) * self.scale

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds) / self.scale)

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(max(0.0, seconds) / self.scale)
