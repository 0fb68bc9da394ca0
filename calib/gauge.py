"""Gauge study: how repeatable a measurement is, against its tolerance.

The station's verification measures, at each validation pose, the calibrated probe's
INC, TF and AZ errors (and |G|, |B|, dip); repeated on one probe, those numbers scatter
by the measurement system's repeatability (the stand, the sensors' noise, the fit). As in
a measurement-system analysis (AIAG MSA, type 1 and the %GRR to tolerance), the
repeatability σ is the pooled within-part standard deviation — here within each pose,
over the repetitions — and ``%GRR = 100 · 6σ / (USL − LSL)``: the share of the tolerance
band the measurement's own spread takes (for a ± limit the band is twice the limit). Under
10 % a measurement system is acceptable, 10–30 % conditionally, above 30 % not
(``category``). The number of distinct categories, ``ndc = ⌊1.41 · σ_parts / σ_GRR⌋``
(at least 1), says how many groups of parts — here poses — the measurement tells apart
(AIAG asks ≥ 5 where the parts' own spread matters); σ_parts is the spread of the pose
means with the repeatability's share taken out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

SPREAD_SIGMAS = 6.0  # the 99.73 % spread of a normal measurement
ACCEPTABLE_PERCENT = 10.0  # AIAG MSA: %GRR ≤ 10 % acceptable,
CONDITIONAL_PERCENT = 30.0  # 10–30 % conditionally acceptable, > 30 % unacceptable
CATEGORIES = ("acceptable", "conditionally acceptable", "unacceptable")
NDC_FACTOR = 1.41  # √2: the 97 % confidence that two parts ndc apart differ


@dataclass(frozen=True)
class Repeatability:
    sigma: float  # pooled within-pose standard deviation (NaN: nothing repeated)
    dof: int  # its degrees of freedom: Σ (repetitions at a pose − 1)
    mean_range: float  # the mean over poses of (largest − smallest), for a look at outliers


def repeatability(values: ArrayLike) -> Repeatability:
    """Repeatability of measurements ``values`` (repetitions × poses; NaN where a
    repetition did not measure that pose): each pose's sample variance, pooled by its
    degrees of freedom."""
    v = np.asarray(values, float)
    if v.ndim == 1:
        v = v[:, None]
    if v.ndim != 2:
        raise ValueError("values: expected repetitions × poses")
    ok = np.isfinite(v)
    n = ok.sum(axis=0)
    used = n >= 2
    if not used.any():
        return Repeatability(float("nan"), 0, float("nan"))
    x = np.where(ok, v, 0.0)[:, used]
    n_used = n[used]
    mean = x.sum(axis=0) / n_used
    ss = (np.where(ok[:, used], (x - mean) ** 2, 0.0)).sum(axis=0)
    dof = int((n_used - 1).sum())
    spans = np.nanmax(v[:, used], axis=0) - np.nanmin(v[:, used], axis=0)
    return Repeatability(float(np.sqrt(ss.sum() / dof)), dof, float(spans.mean()))


def grr_percent(sigma: float, tolerance_width: float) -> float | None:
    """``100 · 6σ / (USL − LSL)``; None without a tolerance band."""
    if not (tolerance_width > 0) or not np.isfinite(sigma):
        return None
    return float(100.0 * SPREAD_SIGMAS * sigma / tolerance_width)


def category(grr: float | None) -> str | None:
    """The AIAG MSA category of a %GRR (None: not measured)."""
    if grr is None or not np.isfinite(grr):
        return None
    if grr <= ACCEPTABLE_PERCENT:
        return CATEGORIES[0]
    return CATEGORIES[1] if grr <= CONDITIONAL_PERCENT else CATEGORIES[2]


def worst_category(categories: list[str | None]) -> str | None:
    """The category of a system of several measurements: its worst one's."""
    known = [CATEGORIES.index(c) for c in categories if c is not None]
    return CATEGORIES[max(known)] if known else None


def part_sigma(values: ArrayLike, repeat_sigma: float) -> float:
    """The spread of the parts (poses) themselves: the variance of the pose means less the
    repeatability's share of it (σ²/n), never below 0; NaN with fewer than two poses."""
    v = np.asarray(values, float)
    if v.ndim == 1:
        v = v[:, None]
    ok = np.isfinite(v)
    n = ok.sum(axis=0)
    used = n >= 1
    if used.sum() < 2 or not np.isfinite(repeat_sigma):
        return float("nan")
    means = np.where(ok, v, 0.0)[:, used].sum(axis=0) / n[used]
    var = float(np.var(means, ddof=1)) - repeat_sigma**2 * float(np.mean(1.0 / n[used]))
    return float(np.sqrt(max(var, 0.0)))


def distinct_categories(values: ArrayLike, repeat_sigma: float) -> int | None:
    """``ndc = ⌊1.41 · σ_parts / σ_GRR⌋``, at least 1 (None: nothing to judge it by)."""
    parts = part_sigma(values, repeat_sigma)
    if not (np.isfinite(parts) and np.isfinite(repeat_sigma)) or repeat_sigma <= 0:
        return None
    return max(1, int(np.floor(NDC_FACTOR * parts / repeat_sigma)))
