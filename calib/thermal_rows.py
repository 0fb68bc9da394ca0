"""The rows of a temperature calibration: how they group — plateaus of a thermal sleeve
(rows at one temperature, apart from the next by a jump) and the bins a sweep's rows fall
into (calib.thermal fits each group alone as its start, and reports its residuals per
group) — and how fast each row's thermometer was changing, which a thermometer that lags
the sensors' dies turns into a temperature error (``λ·dT/dt``, a first-order lag).

Pure: numpy only.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InputDataError

PLATEAU_GAP_C = 5.0  # rows further apart than this in temperature are different plateaus
# a group of rows spanning more than this is a sweep, not a plateau: it is cut into bins of
# at most SWEEP_BIN_C (each bin a calibration on its own, the fit's start)
SWEEP_SPAN_C = 10.0
SWEEP_BIN_C = 20.0
RATE_WINDOW_S = 120.0  # a row's rate: the slope of the thermometer over rows this close in time
# rows changing slower than this (°C/min) are soaked: a thermometer lag does not matter there
RATE_NEGLIGIBLE_C_PER_MIN = 0.05
# the lag is identifiable when rows at one temperature (within LAG_BIN_C) were taken at rates
# that differ by at least this (°C/min): up and down ramps, or a ramp and a hold
LAG_RATE_SPREAD_C_PER_MIN = 1.0
LAG_BIN_C = 5.0


def plateau_labels(temperature_c: ArrayLike, plateau: Sequence[str] | None = None) -> NDArray:
    """Each row's plateau index (0, 1, … in order of temperature): from the ``plateau``
    column when given, else rows sorted by temperature split where they jump by more than
    ``PLATEAU_GAP_C``; a group spanning more than ``SWEEP_SPAN_C`` (a sweep) is cut into
    equal bins of at most ``SWEEP_BIN_C``."""
    t = np.asarray(temperature_c, float)
    if plateau is not None:
        names = list(plateau)
        if len(names) != len(t):
            raise InputDataError(f"{len(t)} rows but {len(names)} plateau labels")
        uniq = sorted(set(names), key=lambda p: float(np.mean(t[[n == p for n in names]])))
        return np.array([uniq.index(n) for n in names], int)
    order = np.argsort(t, kind="stable")
    jumps = np.concatenate([[0], np.cumsum(np.diff(t[order]) > PLATEAU_GAP_C)])
    labels = np.empty(len(t), int)
    next_label = 0
    for group in range(int(jumps[-1]) + 1 if len(t) else 0):
        rows = order[jumps == group]
        lo, span = t[rows].min(), np.ptp(t[rows])
        bins = int(np.ceil(span / SWEEP_BIN_C)) if span > SWEEP_SPAN_C else 1
        k = np.minimum(((t[rows] - lo) / (span / bins if bins > 1 else 1.0)).astype(int), bins - 1)
        labels[rows] = next_label + k
        next_label += bins
    return labels


def temperature_rates(temperature_c: ArrayLike, time_s: ArrayLike) -> NDArray[np.float64]:
    """Each row's thermometer rate (°C/s): the least-squares slope of the temperature over
    the rows within ``RATE_WINDOW_S`` of it in time (0 where it has no such neighbour)."""
    t = np.asarray(temperature_c, float)
    x = np.asarray(time_s, float)
    if x.shape != t.shape or not np.all(np.isfinite(x)):
        raise InputDataError(f"row times: expected a finite time on each of the {len(t)} rows")
    order = np.argsort(x, kind="stable")
    xs, ts = x[order], t[order]
    lo = np.searchsorted(xs, xs - RATE_WINDOW_S / 2, side="left")
    hi = np.searchsorted(xs, xs + RATE_WINDOW_S / 2, side="right")
    rates = np.zeros(len(t))
    for i in range(len(xs)):
        wx, wt = xs[lo[i] : hi[i]], ts[lo[i] : hi[i]]
        dx = wx - wx.mean()
        if np.sum(dx**2) > 0:
            rates[order[i]] = float(np.sum(dx * (wt - wt.mean())) / np.sum(dx**2))
    return rates


def lag_identifiable(temperature_c: ArrayLike, rate_c_per_s: ArrayLike) -> bool:
    """Whether rows at one temperature were taken at rates far enough apart for a
    thermometer lag to show (up against down, ramp against hold): at one rate a lag only
    shifts every temperature alike, which the polynomials absorb."""
    t = np.asarray(temperature_c, float)
    r = np.asarray(rate_c_per_s, float) * 60.0
    bins = np.floor(t / LAG_BIN_C)
    return any(
        np.ptp(r[bins == b]) >= LAG_RATE_SPREAD_C_PER_MIN for b in np.unique(bins)
    )
