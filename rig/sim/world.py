"""The physical world the simulated devices share.

The simulated stand knows where its axes truly are (including repeatability error,
ringing after a stop and the tilt of the probe mount), which differs from what it reports
in ACTUAL. The simulated probe must feel the true orientation, so both hold the same
World: the stand registers itself as the orientation source, the probe asks for the
gravity and field vectors in its own frame at the current clock time.
"""

from __future__ import annotations

import bisect
import functools
import threading
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from calib import frames
from rig.clock import Clock


class PastStates:
    """What a model stepped lazily (from wherever it was last asked to now) was at each
    time it was stepped to, so a question about an earlier time — a device thread that
    runs late asks for the samples it owes, after the station's own questions moved the
    model on — gets that time's state (linear in between), never the present's."""

    def __init__(self, keep: int = 1 << 15) -> None:
        self._keep = keep
        self._t: list[float] = []
        self._states: list[tuple[float, ...]] = []

    def add(self, t: float, state: tuple[float, ...]) -> None:
        self._t.append(t)
        self._states.append(state)
        if len(self._t) > 2 * self._keep:  # forget the oldest half: amortised O(1)
            del self._t[: self._keep], self._states[: self._keep]

    def at(self, t: float) -> tuple[float, ...] | None:
        """The state at ``t`` if ``t`` is before the last state added (else None)."""
        if not self._t or t >= self._t[-1]:
            return None
        k = bisect.bisect_right(self._t, t)
        if k == 0:
            return self._states[0]
        t0, t1 = self._t[k - 1], self._t[k]
        w = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        return tuple(a + w * (b - a)
                     for a, b in zip(self._states[k - 1], self._states[k], strict=True))


class OrientationSource(Protocol):
    def true_rotation(self, t: float) -> NDArray[np.float64]:
        """Probe-to-world rotation (3×3) at clock time ``t``, as the probe really sits."""


class AirSource(Protocol):
    def air_temperature_c(self, t: float) -> float:
        """The air temperature around the probe at clock time ``t`` (a thermal sleeve)."""


@dataclass(frozen=True)
class EarthField:
    """The local geomagnetic field in the world (magnetic NED) frame."""

    dip_deg: float = 58.0
    total_field_ut: float = 52.0

    def vector_ut(self) -> NDArray[np.float64]:
        return _reference_field(self.dip_deg, self.total_field_ut)


@functools.lru_cache(maxsize=64)
def _reference_field(dip_deg: float, total_field_ut: float) -> NDArray[np.float64]:
    """The field's vector, once per field (the simulated probe asks at every sample);
    read-only, so no caller can change what the next one gets."""
    b = frames.reference_field(dip_deg, total_field_ut)
    b.setflags(write=False)
    return b


class FixedPose:
    """An orientation source that never moves (a probe on the bench, without a stand)."""

    def __init__(self, pose: frames.Pose) -> None:
        self.pose = pose

    def true_rotation(self, t: float) -> NDArray[np.float64]:
        p = self.pose
        return frames.rotation_matrix(p.azimuth_deg, p.inclination_deg, p.toolface_deg)


@dataclass
class World:
    clock: Clock
    earth: EarthField = field(default_factory=EarthField)
    # Extra field in the world frame, µT: a steel cabinet or a magnet near the stand.
    disturbance_ut: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    source: OrientationSource = field(
        default_factory=lambda: FixedPose(frames.Pose(0.0, 0.0, 0.0))
    )
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    air: AirSource | None = None  # a simulated thermal sleeve around the probe; None: room

    def attach(self, source: OrientationSource) -> None:
        with self.lock:
            self.source = source

    def attach_air(self, air: AirSource | None) -> None:
        with self.lock:
            self.air = air

    def air_temperature_c(self, t: float, room_c: float) -> float:
        """The air at the probe at clock time ``t``: the sleeve's, or the room's."""
        with self.lock:
            air = self.air
        return room_c if air is None else air.air_temperature_c(t)

    def rotation(self, t: float | None = None) -> NDArray[np.float64]:
        with self.lock:
            source = self.source
        return source.true_rotation(self.clock.now() if t is None else t)

    def probe_vectors(
        self, t: float | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """What the probe's sensor axes feel at clock time ``t``: gravity (g) and the
        magnetic field (µT, disturbance included), from one orientation lookup (the
        simulated probe asks at every sample, and the lookup is the costly part)."""
        gravity_g, field_ut = self.probe_vectors_many([self.clock.now() if t is None else t])
        return gravity_g[0], field_ut[0]

    def probe_vectors_many(
        self, ts: list[float]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``probe_vectors`` at each of the clock times ``ts``, shape (n, 3) each."""
        with self.lock:
            source = self.source
        many = getattr(source, "true_rotations", None)  # a stand's: the chain in one go
        r = many(ts) if many else np.stack([source.true_rotation(t) for t in ts])
        b = np.einsum("nji,j->ni", r, self.earth.vector_ut() + self.disturbance_ut)
        seat = getattr(source, "seat_field_ut", None)  # a stand's seat may be magnetised
        return r[:, 2, :], b if seat is None else b + seat()
