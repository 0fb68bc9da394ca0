"""Clocks. All station timing (stand moves, settling, sampling, timeouts that belong to the
physics) goes through a Clock, so a dry run reports the durations the run would take on
real hardware whatever the host does.

- ``WallClock``: real time, for real hardware.
- ``ScaledClock``: time that runs ``scale`` times faster than the wall clock, for a
  simulated bench served to other processes (``rig sim``), which cannot share a clock.
- ``VirtualClock``: simulated time for in-process dry runs and the tests. It advances only
  when the station waits (``sleep``, ``wait``, ``wait_for``), never by itself, so how long
  a run takes in clock time does not depend on how fast or how loaded the host is. The
  simulated devices get its ``devices`` view: their waits follow the station's time and
  never advance it, except a device's own delays (a boot, a reply's latency), which pass
  as the station's sleeps do. ``scale`` paces it (at most that many clock seconds per wall
  second; 0 when made: as fast as the host can).

Network timeouts (a Modbus reply, an SDO answer) are wall time and do not use it.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from collections.abc import Callable
from typing import Protocol

# A virtual clock's waits look at their event (cancel, stop) at least this often, wall s.
EVENT_POLL_S = 0.02
# After a virtual clock has advanced to when data are due, the devices deliver them through
# the real stacks (threads, buses) in wall time, which a loaded host stretches without
# bound (a jump of 10 s of samples is a burst of 1000): what is missing counts as lost once
# this much wall time has passed without any delivery. Only a device that has really
# stopped (or a lost frame) ever waits it out.
GRACE_S = 1.0


class Clock(Protocol):
    scale: float  # clock seconds per wall second (a virtual clock's pace; inf: unpaced)
    virtual: bool  # time passes only when the station waits (a VirtualClock)

    def now(self) -> float:
        """Monotonic time in clock seconds."""

    def sleep(self, seconds: float) -> None:
        """Sleep for ``seconds`` of clock time."""

    def wait(self, event: threading.Event, seconds: float) -> bool:
        """Wait up to ``seconds`` of clock time for ``event``; True if it was set."""

    def wait_for(self, cond: threading.Condition, ready: Callable[[], bool], until: float) -> bool:
        """With ``cond`` held: wait until ``ready()`` (checked whenever ``cond`` is notified)
        or clock time ``until``, by when what makes it ready is due from a device on this
        clock. Returns ``ready()``."""

    def spent(self, seconds: float) -> None:
        """The station was held up ``seconds`` of wall time that the hardware takes as well
        (a request that timed out, a back-off): a virtual clock lets that time pass; on a
        wall-time clock it has passed already."""


def _wait_for_real(
    clock: WallClock | ScaledClock, cond: threading.Condition, ready: Callable[[], bool],
    until: float,
) -> bool:
    while not ready():
        remaining = until - clock.now()
        if remaining <= 0:
            return False
        cond.wait(min(remaining / clock.scale, 0.25))
    return True


class WallClock:
    """Real time, for real hardware."""

    scale = 1.0
    virtual = False

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(max(0.0, seconds))

    def wait_for(self, cond: threading.Condition, ready: Callable[[], bool], until: float) -> bool:
        return _wait_for_real(self, cond, ready, until)

    def spent(self, seconds: float) -> None:
        pass


class ScaledClock:
    """Time that runs ``scale`` times faster than the wall clock (``rig sim``)."""

    virtual = False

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

    def wait_for(self, cond: threading.Condition, ready: Callable[[], bool], until: float) -> bool:
        return _wait_for_real(self, cond, ready, until)

    def spent(self, seconds: float) -> None:
        pass


class VirtualClock:
    """Simulated time that passes only while someone waits on it.

    Every ``sleep``/``wait`` asks for time to reach a target; the clock runs towards the
    furthest target pending — at once when unpaced, at ``scale`` clock seconds per wall
    second when paced — and stops when no one waits (a station that computes, or waits in
    wall time for a reply, sees the clock stand still). A timer set with ``at`` runs in
    the station's wait that reaches its time, which stops there for it.
    """

    virtual = True

    def __init__(self, scale: float = 0.0, *, start_s: float = 0.0) -> None:
        """``scale``: the pace, clock seconds per wall second at most; 0: unpaced."""
        if not (scale >= 0 and math.isfinite(scale)):
            raise ValueError(f"time scale must be 0 (unpaced) or positive, got {scale}")
        self.scale = float(scale) if scale > 0 else math.inf
        self._cond = threading.Condition()
        self._t = float(start_s)  # clock time at ``_wall`` (when nothing runs: now)
        self._wall = time.monotonic()
        self._targets: list[float] = []  # what the station's waits in progress wait for
        self._device_targets: list[float] = []  # the devices' own delays in progress
        self._held = 0  # timers' actions running: the station's time stands meanwhile
        self._timers: list[tuple[float, int, Callable[[], None]]] = []
        self._sequence = itertools.count()
        self.devices = DeviceClock(self)

    # -------------------------------------------------------------- under the lock

    def _limit(self) -> float:
        """How far time may run now: the furthest target (the station's held at the next
        timer, which a station's wait has to run, and while its action runs; a device's
        delay passes it)."""
        limit = self._t
        if self._targets and not self._held:
            station = max(self._targets)
            if self._timers:
                station = min(station, max(self._timers[0][0], self._t))
            limit = max(limit, station)
        if self._device_targets:
            limit = max(limit, *self._device_targets)
        return limit

    def _now(self) -> float:
        limit = self._limit()
        if limit <= self._t:
            return self._t
        if math.isinf(self.scale):
            return limit
        return min(limit, self._t + (time.monotonic() - self._wall) * self.scale)

    def _rebase(self) -> None:
        """Fix the time reached before what it runs towards changes."""
        self._t, self._wall = self._now(), time.monotonic()

    def _advance(self, target: float, event: threading.Event | None, device: bool = False) -> bool:
        if event is not None and event.is_set():
            return True
        targets = self._device_targets if device else self._targets
        self._rebase()
        targets.append(target)
        self._cond.notify_all()
        early = after_timer = False  # ended by the event; right after a timer's action
        try:
            while True:
                if event is not None and event.is_set():
                    early = True
                    return True
                after_timer = False
                now = self._now()
                if not device and self._timers and self._timers[0][0] <= now:
                    self._rebase()  # at the timer's time
                    _, _, action = heapq.heappop(self._timers)
                    self._held += 1
                    self._cond.release()
                    try:
                        action()
                    finally:
                        self._cond.acquire()
                        self._held -= 1
                        self._wall = time.monotonic()
                    after_timer = True
                    continue
                if now >= target:
                    return False
                wall_s = (min(target, self._limit()) - now) / self.scale
                self._cond.wait(max(min(wall_s, EVENT_POLL_S), 1e-4))
        finally:
            # an event ends the wait where time was then (unpaced: where it last stood)
            held = early and (after_timer or math.isinf(self.scale))
            stop = self._t if held else self._now()
            targets.remove(target)
            self._t, self._wall = stop, time.monotonic()
            self._cond.notify_all()

    def _follow(self, deadline: float, event: threading.Event | None) -> bool:
        while True:
            if event is not None and event.is_set():
                return True
            now = self._now()
            if now >= deadline:
                return False
            running = self._limit() > now and not math.isinf(self.scale)
            wall_s = (min(deadline, self._limit()) - now) / self.scale if running else math.inf
            self._cond.wait(max(min(wall_s, EVENT_POLL_S), 1e-4))

    # -------------------------------------------------------------- the station's view

    def now(self) -> float:
        with self._cond:
            return self._now()

    def sleep(self, seconds: float) -> None:
        with self._cond:
            self._advance(self._now() + max(0.0, seconds), None)

    def sleep_until(self, t: float) -> None:
        with self._cond:
            self._advance(t, None)

    def wait(self, event: threading.Event, seconds: float) -> bool:
        with self._cond:
            return self._advance(self._now() + max(0.0, seconds), event)

    def wait_for(self, cond: threading.Condition, ready: Callable[[], bool], until: float) -> bool:
        """Advance to ``until`` (``cond`` released meanwhile, so the devices can deliver),
        then wait in wall time while the devices deliver (each notifies ``cond``) until
        ``ready()``, or until ``GRACE_S`` passes without a delivery. The clock stands
        meanwhile, so only what is due by ``until`` is still to come: the wait ends."""
        if ready():
            return True
        cond.release()
        try:
            self.sleep_until(until)
        finally:
            cond.acquire()
        while not ready():
            if not cond.wait(GRACE_S):
                return ready()
        return True

    def spent(self, seconds: float) -> None:
        self.sleep(seconds)

    def at(self, t: float, action: Callable[[], None]) -> None:
        """Run ``action`` when the clock reaches ``t``: in the station's wait that reaches
        it, which stops there for it (an event at an exact stand time; if a device's delay
        passes ``t``, in the station's next wait)."""
        with self._cond:
            heapq.heappush(self._timers, (t, next(self._sequence), action))
            self._cond.notify_all()


class DeviceClock:
    """A simulated device's view of a ``VirtualClock``.

    ``wait`` follows the station's time: it returns when the clock has reached the
    deadline (or the event is set) and never advances it. ``sleep`` is the device's own
    delay (a reboot, a reply's latency): it advances the clock as a station's sleep does,
    since the station, blocked on that device in wall time, would see the time pass."""

    virtual = True

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock

    @property
    def scale(self) -> float:
        return self.clock.scale

    def now(self) -> float:
        return self.clock.now()

    def sleep(self, seconds: float) -> None:
        clock = self.clock
        with clock._cond:
            clock._advance(clock._now() + max(0.0, seconds), None, device=True)

    def wait(self, event: threading.Event, seconds: float) -> bool:
        clock = self.clock
        with clock._cond:
            return clock._follow(clock._now() + max(0.0, seconds), event)

    def wait_until(self, event: threading.Event, t: float) -> bool:
        with self.clock._cond:
            return self.clock._follow(t, event)
