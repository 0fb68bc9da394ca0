"""A probe's own history: the hard iron of its calibration against the one before.

A magnetometer's bias ``b`` (counts) through its ``S`` is the probe's hard iron in the
field's unit, ``h = S·b`` (µT, its housing's frame): a field the probe carries with it.
Between two calibrations of one probe it changes only when the probe's own iron changed
(rework, a knock, a magnetised part) — or the seat it was calibrated in did, whose field
every probe's fit takes for its own bias. ``shift`` is the change since the calibration
before, with its covariance from both fits, and its χ² (3 degrees of freedom) against the
false-alarm probability; ``shared`` asks whether the shifts of several returning probes
are one field (their weighted mean significant, each consistent with it): what a
magnetised seat does to every probe that comes back.

Pure functions of the coefficients and their covariance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.distributions import chi2
from calib.information import covariance as inverse
from calib.seat import propagate


def hard_iron(s_mag: ArrayLike, b_mag: ArrayLike, cov: ArrayLike | None = None,
              scale: float = 1e3) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``h = scale·S·b`` (``scale``: from S's unit to the one wanted — 1000 from µT to nT)
    and its covariance from that of the magnetometer's 12 numbers (S row-major, then b;
    None: unknown, zero)."""
    x = np.concatenate([np.ravel(np.asarray(s_mag, float)), np.asarray(b_mag, float)])

    def h(v: NDArray) -> NDArray:
        return v[:9].reshape(3, 3) @ v[9:] * scale

    c = np.zeros((12, 12)) if cov is None else np.asarray(cov, float)
    return propagate(h, x, c)


@dataclass(frozen=True)
class Shift:
    """A probe's hard iron now against its calibration before."""

    change_nt: tuple[float, float, float]
    covariance_nt: tuple[tuple[float, ...], ...]
    chi2: float
    chi2_limit: float

    @property
    def significant(self) -> bool:
        return self.chi2 > self.chi2_limit

    @property
    def size_nt(self) -> float:
        return float(np.linalg.norm(self.change_nt))

    @property
    def sigmas(self) -> float:
        return float(np.sqrt(self.chi2))


def shift(now: tuple[ArrayLike, ArrayLike], then: tuple[ArrayLike, ArrayLike],
          false_alarm: float) -> Shift:
    """The change of a probe's hard iron (``hard_iron``'s values and covariances)."""
    d = np.asarray(now[0], float) - np.asarray(then[0], float)
    c = np.asarray(now[1], float) + np.asarray(then[1], float)
    inv, _ = inverse(c)
    return Shift(tuple(d.tolist()), tuple(tuple(r) for r in c.tolist()),  # type: ignore[arg-type]
                 float(d @ inv @ d), float(chi2.isf(false_alarm, 3)))


@dataclass(frozen=True)
class Shared:
    """The field several probes' shifts have in common."""

    mean_nt: tuple[float, float, float]
    se_nt: tuple[float, float, float]
    chi2: float  # of the mean against nothing (3 degrees of freedom)
    spread_chi2: float  # of the shifts about the mean (3·(n − 1))
    probes: int


def shared(shifts: Sequence[Shift], false_alarm: float) -> Shared | None:
    """The shift the probes share, when there is one: at least two probes, their
    weighted mean significant against nothing, and each consistent with the mean (their
    spread about it no more than their noise); else None."""
    if len(shifts) < 2:
        return None
    weights = [inverse(np.array(s.covariance_nt))[0] for s in shifts]
    total = sum(weights)
    cov, _ = inverse(total)
    mean = cov @ sum(w @ np.array(s.change_nt) for w, s in zip(weights, shifts, strict=True))
    t = float(mean @ total @ mean)
    spread = float(sum((np.array(s.change_nt) - mean) @ w @ (np.array(s.change_nt) - mean)
                       for w, s in zip(weights, shifts, strict=True)))
    dof = 3 * (len(shifts) - 1)
    if t <= chi2.isf(false_alarm, 3) or spread > chi2.isf(false_alarm, dof):
        return None
    return Shared(tuple(mean.tolist()), tuple(np.sqrt(np.diag(cov)).tolist()),  # type: ignore[arg-type]
                  t, spread, len(shifts))
