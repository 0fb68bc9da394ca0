"""The noise of a capture as it is: the standard error of a window's mean from its
samples' autocorrelation, and the axes whose noise is not a working sensor's.

A vibrating stand or probe adds noise correlated over many samples: the window's mean
then scatters far more than σ/√n of independent samples says, and every pose looks
inconsistent with the others. ``window_noise`` gives each channel's sample standard
deviation and the standard error of its mean:

- the samples' autocorrelation at lags 1 … n/4 (each corrected for the bias of an
  estimated mean, about −(1 + 3ρ)/n); when the lag-1 value is within what independent
  samples give (below ``2/√n``) the samples are taken as independent, σ/√n;
- otherwise the autocorrelation is that of white noise plus a correlated part (AR(1)):
  ρₖ = a·φᵏ, with φ = r₂/r₁ and a = r₁/φ (each clipped to [0, 1)); the variance of the
  mean is then (σ²/n)·f with f = (1 − a) + a·(1 + 2 Σₖ (1 − k/n)·φᵏ) (exact for a
  finite window), and the sample variance, biased low by correlated samples
  (E[s²] = σ²·(n − f)/(n − 1)), is corrected alike. ``n / f`` is the effective sample size.

``axis_faults`` compares each axis's noise across the poses of a tour with the other
axes of its sensor and with the sensor's expected noise: an axis whose samples do not
move at all over most poses is stuck (dead); one that is alive elsewhere and holds one
reading with no noise over some poses in a row is stuck there (partly stuck: it stopped
answering and kept its last value); one that sits at the same extreme value with no noise
at some poses is clipped at a rail there; one whose noise is ``NOISY_RATIO`` times its
sensor's other axes (or its expected noise) is noisy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CAUSES, SensorAxisError

SENSORS = ("accelerometer", "magnetometer")
AXES = ("x", "y", "z")
# An axis whose noise is this many times its sensor's other axes' (or its expected
# noise) is refused: a sensor's axes differ by tens of percent, not by a factor 4.
NOISY_RATIO = 4.0
# Below this sample std (counts) the samples did not move: INTEGER16 rounding of a live
# sensor with noise of a count or more never gives that over a window.
STILL_STD_COUNTS = 0.05
STUCK_FRACTION = 0.5  # of the poses with no noise: the axis is stuck
# An axis whose typical sample std is this or more is alive: no window of it is still by
# chance (INTEGER16 rounding stills a quieter one now and then).
LIVE_STD_COUNTS = 1.0
QUANTISATION_STD_COUNTS = 1.0 / np.sqrt(12.0)  # of INTEGER16 counts
MAX_F = 1e4  # at most this variance factor (n/f ≥ 1 sample for any window in use)


@dataclass(frozen=True)
class WindowNoise:
    """Per channel: sample std (corrected for correlation), standard error of the mean,
    effective sample size."""

    std: NDArray[np.float64]
    se: NDArray[np.float64]
    effective_samples: NDArray[np.float64]


def ar1_variance_factor(phi: float, n: int) -> float:
    """n·Var(mean)/σ² of n samples of an AR(1) process with coefficient ``phi``."""
    k = np.arange(1, n)
    return float(1.0 + 2.0 * np.sum((1.0 - k / n) * phi**k))


def variance_factor(x: NDArray) -> float:
    """n·Var(mean)/σ² of samples (n,) or (n, channels) that share one correlation shape
    (the axes of one sensor, pooled: their autocovariances summed), from their
    autocorrelation; exactly 1 for samples that look independent."""
    d = np.asarray(x, float)
    d = (d - d.mean(axis=0)).reshape(len(d), -1)
    n = len(d)
    c0 = float(np.sum(d * d)) / n
    if n < 8 or c0 <= 0.0:
        return 1.0
    m1 = float(np.sum(d[:-1] * d[1:])) / (n - 1) / c0
    m2 = float(np.sum(d[:-2] * d[2:])) / (n - 2) / c0
    if m1 + 1.0 / n <= 2.0 / np.sqrt(n * d.shape[1]):
        return 1.0
    # the estimated mean takes f/n of the variance off every lag: ρₖ = rₖ·(1 − f/n) + f/n
    f = 1.0
    for _ in range(20):
        v = min(f / n, 0.9)
        r1, r2 = m1 * (1.0 - v) + v, m2 * (1.0 - v) + v
        phi = float(np.clip(r2 / r1, r1, 0.995)) if r2 > 0 else float(min(r1, 0.995))
        a = float(np.clip(r1 / phi, 0.0, 1.0))
        f_new = min((1.0 - a) + a * ar1_variance_factor(phi, n), MAX_F, 0.9 * n)
        if abs(f_new - f) < 1e-3 * f:
            return f_new
        f = f_new
    return f


def window_noise(samples: ArrayLike, group: int = 1) -> WindowNoise:
    """The noise of a window of samples (n, channels); ``group`` channels in a row share
    one correlation shape (3: each sensor's axes)."""
    x = np.asarray(samples, float)
    n = len(x)
    s = x.std(axis=0, ddof=1)
    f = np.repeat([variance_factor(x[:, j : j + group])
                   for j in range(0, x.shape[1], group)], group)
    std = s * np.sqrt((n - 1) / np.maximum(n - f, 1.0))
    return WindowNoise(std, std * np.sqrt(f / n), n / f)


def mean_standard_error(std: ArrayLike, samples: ArrayLike, effective: ArrayLike) -> NDArray:
    """The standard error of a window's mean from its sample std (counts), its samples and
    its effective samples (``n(n − f)/((n − 1)f)``, so that std/√effective is the
    error): widened, when the samples were correlated, by √(ν/(ν − 2)) with ν = 2·effective
    — an error estimated from a correlated window rests on few independent values, and
    a χ² of means weighted by it would be that much too large on average. Never below
    the quantisation of INTEGER16 counts."""
    std = np.maximum(np.asarray(std, float), QUANTISATION_STD_COUNTS)
    n = np.asarray(samples, float)
    eff = np.clip(np.asarray(effective, float), 1.0, n)
    nu = 2.0 * eff
    widen = np.where(eff < n - 1e-9, nu / np.maximum(nu - 2.0, 1.0), 1.0)
    return std * np.sqrt(widen / eff)


def pooled_effective_samples(effective: ArrayLike, samples: ArrayLike) -> NDArray:
    """Each pose's effective samples with the correlation of the whole tour: the vibration
    of a stand is the same at every pose, and one window's estimate of it is noisy, so
    each pose's variance factor f is taken as the larger of its own, when that stands
    out, and the median of the tour's; an independent window stays as it is."""
    eff = np.asarray(effective, float)
    n = np.broadcast_to(np.asarray(samples, float), eff.shape)
    f = n * n / (eff * (n - 1) + n)  # from eff = n(n − f)/((n − 1)f)
    tour = float(np.median(f))
    pooled = np.where(f > 2.0 * tour, f, tour)
    return np.clip(n * (n - pooled) / ((n - 1) * pooled), 1.0, n)


# ---------------------------------------------------------------- axes that are not sensors

AxisKind = Literal["stuck", "clipped", "noisy"]


@dataclass(frozen=True)
class AxisFault:
    sensor: str  # accelerometer or magnetometer
    axis: str  # x, y or z
    kind: AxisKind
    rows: tuple[int, ...]  # the poses (rows) that show it
    ratio: float  # noisy: its noise over the reference; else 0
    reference: str  # what it was compared with

    @property
    def name(self) -> str:
        return f"{self.sensor} {self.axis}"


def _held(rows: NDArray, mean: NDArray, std: NDArray, rank: NDArray) -> bool:
    """Whether the still poses ``rows`` of one axis hold one reading: the same mean at
    poses taken one after the other, the value the pose before them read (within its
    noise) — an axis that stopped answering and kept its last value."""
    if not len(rows):
        return False
    ranks = np.sort(rank[rows])
    if np.any(np.diff(ranks) != 1) or np.ptp(mean[rows]) > 0.5:
        return False
    before = np.flatnonzero(rank == ranks[0] - 1)
    return not len(before) or abs(mean[rows[0]] - mean[before[0]]) <= 4.0 * max(
        std[before[0]], 1.0)


def axis_faults(
    acc_std: ArrayLike,
    mag_std: ArrayLike,
    acc: ArrayLike,
    mag: ArrayLike,
    expected_std_counts: tuple[float | None, float | None] = (None, None),
    order: ArrayLike | None = None,
) -> tuple[AxisFault, ...]:
    """Stuck, clipped and noisy axes from the captures' per-pose sample std (n, 3) and
    means (n, 3) of each sensor; ``expected_std_counts`` the per-sample noise each sensor
    should have (the probe's datasheet, or what the station has seen of its model);
    ``order``: the rows in capture order (default as given). An axis with no noise at
    most poses is stuck; at some poses, it is stuck there when it holds one reading over
    them and is alive elsewhere (noise of a count or more: rounding never stills it),
    clipped when it sits at its extreme value."""
    out: list[AxisFault] = []
    for sensor, std, mean, expected in zip(
        SENSORS, (acc_std, mag_std), (acc, mag), expected_std_counts, strict=True
    ):
        std, mean = np.asarray(std, float), np.asarray(mean, float)
        n = len(std)
        rank = np.empty(n, int)
        rank[np.arange(n) if order is None else np.asarray(order)] = np.arange(n)
        dead = std < STILL_STD_COUNTS
        typical = np.median(std, axis=0)  # each axis's noise over the tour
        for k in range(3):
            rows = np.flatnonzero(dead[:, k])
            if len(rows) >= max(1, STUCK_FRACTION * n):
                out.append(AxisFault(sensor, AXES[k], "stuck", tuple(int(i) for i in rows),
                                     0.0, "no noise at most poses"))
                continue
            if len(rows):
                alive = typical[k] >= LIVE_STD_COUNTS
                if alive and _held(rows, mean[:, k], std[:, k], rank):
                    out.append(AxisFault(sensor, AXES[k], "stuck", tuple(int(i) for i in rows),
                                         0.0, "one reading held over poses in a row"))
                    continue
                # no noise at a pose and at the axis's extreme value: against a rail
                lo, hi = mean[:, k].min(), mean[:, k].max()
                rail = rows[(np.abs(mean[rows, k] - hi) < 0.5) | (np.abs(mean[rows, k] - lo) < 0.5)]
                if len(rail):
                    out.append(AxisFault(sensor, AXES[k], "clipped",
                                         tuple(int(i) for i in rail), 0.0, "a rail"))
                    continue
                if alive:
                    out.append(AxisFault(sensor, AXES[k], "stuck", tuple(int(i) for i in rows),
                                         0.0, "no noise at these poses"))
                    continue
            others = float(np.max(np.delete(typical, k)))
            for ref, words in ((others, "the other axes"), (expected, "its expected noise")):
                if ref is not None and ref > 0 and typical[k] > NOISY_RATIO * ref:
                    noisy = np.flatnonzero(std[:, k] > NOISY_RATIO * ref)
                    out.append(AxisFault(sensor, AXES[k], "noisy",
                                         tuple(int(i) for i in noisy),
                                         float(typical[k] / ref), words))
                    break
    return tuple(out)


def axis_refusal(
    faults: Sequence[AxisFault], pose_ids: Sequence[str], mean_counts: Sequence[NDArray]
) -> SensorAxisError:
    """The refusal of captures with faulty axes, naming each axis, what is wrong, the
    poses that show it and the action (``mean_counts``: each sensor's means (n, 3))."""
    sentences = []
    for f in faults:
        rows = list(f.rows) or list(range(len(pose_ids)))
        names = ", ".join(str(pose_ids[i]) for i in rows[:6]) + (
            f" and {len(rows) - 6} more" if len(rows) > 6 else "")
        what = {
            "stuck": f"is stuck: its readings do not change within a pose ({len(rows)} of "
                     f"{len(pose_ids)} poses"
                     + (", one reading held over them)" if "held" in f.reference else ")"),
            "clipped": "is clipped at a rail: it reads "
                       f"{mean_counts[SENSORS.index(f.sensor)][rows[0], AXES.index(f.axis)]:.0f} "
                       "counts with no noise",
            "noisy": f"is {f.ratio:.1f} times as noisy as {f.reference}",
        }[f.kind]
        sentences.append(f"the {f.name} axis {what} at poses {names}")
    cause = f"{faults[0].kind} axis"
    message = "; ".join(sentences) + f" — {CAUSES[cause]}"
    poses = sorted({str(pose_ids[i]) for f in faults for i in (f.rows or range(len(pose_ids)))},
                   key=list(map(str, pose_ids)).index)
    details = {
        "cause": cause,
        "poses": poses,
        "axes": [{"sensor": f.sensor, "axis": f.axis, "kind": f.kind, "ratio": f.ratio,
                  "reference": f.reference, "poses": [str(pose_ids[i]) for i in f.rows]}
                 for f in faults],
    }
    return SensorAxisError(message, details)
