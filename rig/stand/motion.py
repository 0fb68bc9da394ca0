"""Trapezoidal motion profiles of one stand axis: pure functions of time.

The simulated stand moves its axes along these profiles. How long a move takes (the
driver's timeout, the tours of ``rig posesets``, the cycle-time bound) is
``calib.tour.trapezoid_time_s``, the same trapezoid; the tests hold these profiles to it.
Units are whatever the caller uses consistently (the stand's position counts, counts/s,
counts/s²); times are clock seconds.

A profile is a sequence of constant-acceleration segments that ends at rest. A move may
start with the axis already moving (a new target while it travels, or a stop): then the
profile first brakes if it must, and never exceeds the maximum speed or acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Segment:
    t0: float
    p0: float
    v0: float
    a: float
    duration: float

    @property
    def t1(self) -> float:
        return self.t0 + self.duration

    def position(self, t: float) -> float:
        s = t - self.t0
        return self.p0 + self.v0 * s + 0.5 * self.a * s * s

    def velocity(self, t: float) -> float:
        return self.v0 + self.a * (t - self.t0)

    def times_at(self, x: float) -> list[float]:
        """Times within the segment at which the position equals ``x``."""
        c = self.p0 - x
        if self.a == 0:
            roots = [] if self.v0 == 0 else [-c / self.v0]
        else:
            disc = self.v0 * self.v0 - 2.0 * self.a * c
            if disc < 0:
                return []
            r = math.sqrt(disc)
            roots = [(-self.v0 - r) / self.a, (-self.v0 + r) / self.a]
        eps = 1e-12 * max(1.0, self.duration)
        return sorted(self.t0 + s for s in roots if -eps <= s <= self.duration + eps)


@dataclass(frozen=True)
class Profile:
    """Where an axis is from ``t0`` on: the segments, then at rest at ``end_position``."""

    t0: float
    start_position: float
    segments: tuple[Segment, ...] = ()

    @property
    def end_time(self) -> float:
        return self.segments[-1].t1 if self.segments else self.t0

    @property
    def end_position(self) -> float:
        return (
            self.segments[-1].position(self.segments[-1].t1)
            if self.segments
            else (self.start_position)
        )

    @property
    def distance(self) -> float:
        """Total path length (a reversal counts both ways)."""
        return sum(abs(s.position(s.t1) - s.p0) for s in self.segments)

    def _segment(self, t: float) -> Segment | None:
        for s in self.segments:
            if t < s.t1:
                return s
        return None

    def position(self, t: float) -> float:
        if t <= self.t0:
            return self.start_position
        s = self._segment(t)
        return self.end_position if s is None else s.position(t)

    def velocity(self, t: float) -> float:
        if t < self.t0:
            return 0.0 if not self.segments else self.segments[0].v0
        s = self._segment(t)
        return 0.0 if s is None else s.velocity(t)

    def moving(self, t: float) -> bool:
        return self.t0 <= t < self.end_time

    def times_at(self, x: float) -> list[float]:
        """Every time the path passes through ``x`` (sorted)."""
        return sorted({t for s in self.segments for t in s.times_at(x)})


def at_rest(t0: float, position: float) -> Profile:
    return Profile(t0, position)


def plan_move(
    t0: float, p0: float, v0: float, target: float, speed: float, accel: float
) -> Profile:
    """The time-optimal profile from position ``p0`` moving at ``v0`` to rest at ``target``."""
    if speed <= 0 or accel <= 0:
        raise ValueError(f"speed and acceleration must be positive, got {speed}, {accel}")
    segments: list[Segment] = []
    t, p, v = t0, p0, v0
    d = target - p
    braking = v * abs(v) / (2.0 * accel)  # signed distance needed to stop from v
    if v != 0 and (d * v < 0 or abs(braking) > abs(d)):
        # moving away from the target, or too fast to stop in time: brake first
        a = -math.copysign(accel, v)
        seg = Segment(t, p, v, a, abs(v) / accel)
        segments.append(seg)
        t, p, v = seg.t1, seg.position(seg.t1), 0.0
        d = target - p
    if d == 0 and v == 0:
        return Profile(t0, p0, tuple(segments))
    sign = math.copysign(1.0, d)
    u0, dist = abs(v), abs(d)
    # faster than the maximum speed (lowered meanwhile): brake to it, cruise, stop
    peak = speed if u0 > speed else min(speed, math.sqrt(accel * dist + 0.5 * u0 * u0))
    ramp = (peak - u0) / accel if peak >= u0 else (u0 - peak) / accel
    ramp_dist = abs(peak * peak - u0 * u0) / (2.0 * accel)
    stop_dist = peak * peak / (2.0 * accel)
    cruise = max(0.0, dist - ramp_dist - stop_dist) / peak if peak > 0 else 0.0
    for a_abs, duration in (
        (accel if peak >= u0 else -accel, ramp),
        (0.0, cruise),
        (-accel, peak / accel),
    ):
        if duration > 0:
            seg = Segment(t, p, sign * u0, sign * a_abs, duration)
            segments.append(seg)
            t, p, u0 = seg.t1, seg.position(seg.t1), abs(seg.velocity(seg.t1))
    return _land(Profile(t0, p0, tuple(segments)), target)


def plan_stop(t0: float, p0: float, v0: float, accel: float) -> Profile:
    """Decelerate from ``v0`` to rest."""
    if v0 == 0:
        return at_rest(t0, p0)
    return Profile(t0, p0, (Segment(t0, p0, v0, -math.copysign(accel, v0), abs(v0) / accel),))


def _land(profile: Profile, target: float) -> Profile:
    """Remove the rounding residue of the last segment so the profile ends exactly at target."""
    if not profile.segments:
        return profile
    *head, last = profile.segments
    residue = target - last.position(last.t1)
    return Profile(
        profile.t0,
        profile.start_position,
        (*head, Segment(last.t0, last.p0 + residue, last.v0, last.a, last.duration)),
    )
