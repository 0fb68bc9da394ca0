"""How the rows of a temperature calibration are grouped: plateaus of a thermal sleeve
(rows at one temperature, apart from the next by a jump) and the bins a sweep's rows fall
into (calib.thermal fits each group alone as its start, and reports its residuals per
group).

Pure: numpy only.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InputDataError

PLATEAU_GAP_C = 5.0  # rows further apart than this in temperature are different plateaus


def plateau_labels(temperature_c: ArrayLike, plateau: Sequence[str] | None = None) -> NDArray:
    """Each row's plateau index (0, 1, … in order of temperature): from the ``plateau``
    column when given, else rows sorted by temperature split where they jump by more than
    ``PLATEAU_GAP_C``."""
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
    labels[order] = jumps
    return labels
