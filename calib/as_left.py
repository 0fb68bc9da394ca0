"""The as-left check: a probe's own calibrated output after a write, judged against the
physics of the poses it was taken at and against the coefficients that were written
(``procedures.write`` asks the probe; this is the arithmetic).

- ``judge``: per pose, the mean of the probe's output against gravity, the reference field
  and the stand's pose (as the verification: ``calib.qc.pose_errors`` with the fit's stand
  offsets and seat, the same limits, beyond which an error must also pass by more than
  its own short window's noise to fail (``NOISE_FALSE_FAIL``): the verification
  judged this calibration already, on longer windows, and a good probe near a limit must
  not fail on the as-left window's noise), and each sample's output against the written
  coefficients applied to that same sample's raw counts (the probe applies what was
  written: they differ by rounding only, whatever the noise).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from calib import qc, uncertainty
from calib.model import ProbeCoefficients
from calib.noise import variance_factor
from calib.quantities import QUANTITIES
from calib.thermal_coefficients import ThermalCoefficients

# The probe's own output and the host's arithmetic on the same sample's raw counts: they
# differ by the probe's rounding (REAL32, or ten digits of text), far below these.
AGREE_GRAVITY_G = 1e-3
AGREE_FIELD_FRACTION = 1e-3
# An error past its limit fails once it is past by more than the window's noise allows: the
# standard error of its mean (the quantity's scatter over the window's own samples) times
# Student's t for this chance — a good probe whose true error sits at a limit fails on
# noise once in 1,000 windows per quantity; one well inside it, never.
NOISE_FALSE_FAIL = 1e-3


@dataclass(frozen=True, eq=False)
class AsLeft:
    """The as-left check's result, pose by pose."""

    pose_ids: tuple[str, ...]
    poses_deg: NDArray[np.float64]  # (n, 3) the stand's read-back
    gravity_g: NDArray[np.float64]  # (n, 3) the probe's own output, mean of its samples
    field_ut: NDArray[np.float64]
    samples: tuple[int, ...]
    errors: qc.PoseErrors
    total_field: float  # the reference field the field errors are fractions of
    gravity_disagreement_g: NDArray[np.float64]  # (n,) the largest |probe − coefficients|
    field_disagreement: NDArray[np.float64]  # (n,) the same, a fraction of the field
    noise_allowance: NDArray[np.float64]  # (n, quantities) beyond a limit, before a fail
    applies: bool  # the probe's output is what the written coefficients give
    failures: tuple[str, ...]

    @property
    def passed(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict[str, Any]:
        def value(x: float) -> float | None:
            return None if math.isnan(x) else float(x)

        poses = []
        for i, pid in enumerate(self.pose_ids):
            entry: dict[str, Any] = {
                "pose": pid,
                "readback_deg": [float(x) for x in self.poses_deg[i]],
                "gravity_g": [float(x) for x in self.gravity_g[i]],
                "field_ut": [float(x) for x in self.field_ut[i]],
                "samples": self.samples[i],
                "gravity_disagreement_g": float(self.gravity_disagreement_g[i]),
                "field_disagreement_fraction": float(self.field_disagreement[i]),
                "noise_allowance": {q.record_key: value(float(self.noise_allowance[i, k]))
                                    for k, q in enumerate(QUANTITIES)},
            }
            for q in QUANTITIES:
                entry[q.record_key] = value(self._error(q, i))
            poses.append(entry)
        maxima = {}
        for q in QUANTITIES:
            errors = [abs(e) for i in range(len(self.pose_ids))
                      if not math.isnan(e := self._error(q, i))]
            maxima[q.max_key] = max(errors) if errors else None
        return {
            "verdict": "pass" if self.passed else "fail",
            "applies_what_was_written": self.applies,
            **maxima,
            "max_gravity_disagreement_g": float(np.max(self.gravity_disagreement_g)),
            "max_field_disagreement_fraction": float(np.max(self.field_disagreement)),
            "failures": list(self.failures),
            "poses": poses,
        }

    def _error(self, q: Any, i: int) -> float:
        err = float(getattr(self.errors, q.error_field)[i])
        return err / self.total_field if q.unit == "fraction" else err


def judge(
    coefficients: ProbeCoefficients | ThermalCoefficients,
    pose_ids: Sequence[str],
    poses_deg: ArrayLike,
    gravity_g: Sequence[ArrayLike],
    field_ut: Sequence[ArrayLike],
    acc_raw: Sequence[ArrayLike],
    mag_raw: Sequence[ArrayLike],
    temperature_c: Sequence[ArrayLike],
    limits: qc.Limits,
) -> AsLeft:
    """Judge the probe's output at each pose: ``gravity_g``, ``field_ut`` (m, 3) per pose
    as the probe calibrated its samples, ``acc_raw``, ``mag_raw`` (m, 3) and
    ``temperature_c`` (m,) those samples' raw counts and temperatures; ``poses_deg`` the
    stand's read-back (n, 3)."""
    layout1 = (coefficients.at(coefficients.reference_c)
               if isinstance(coefficients, ThermalCoefficients) else coefficients)
    ref = layout1.reference
    total = 1.0 if ref.total_field_ut is None else float(ref.total_field_ut)
    a, m = layout1.accelerometer, layout1.magnetometer
    state = uncertainty.fit_state(a.matrix, a.bias, m.matrix, m.bias, ref.dip_deg, total,
                                  coefficients.fit)
    poses = np.asarray(poses_deg, float).reshape(-1, 3)
    g_mean = np.array([np.mean(np.asarray(x, float), axis=0) for x in gravity_g])
    b_mean = np.array([np.mean(np.asarray(x, float), axis=0) for x in field_ut])
    rotations = qc.attitudes(state, poses)
    errors = qc.pose_errors(g_mean, b_mean, rotations, ref.dip_deg, total, limits)
    allowance = np.array([
        _noise_allowance(np.asarray(g, float), np.asarray(b, float), rotations[i], ref.dip_deg,
                         total, limits)
        for i, (g, b) in enumerate(zip(gravity_g, field_ut, strict=True))
    ])
    off_g, off_b = [], []
    for g, b, acc, mag, t in zip(gravity_g, field_ut, acc_raw, mag_raw, temperature_c,
                                 strict=True):
        if isinstance(coefficients, ThermalCoefficients):
            host_g, host_b = coefficients.apply(acc, mag, t)
        else:
            host_g, host_b = a.apply(acc), m.apply(mag)
        off_g.append(float(np.max(np.abs(np.asarray(g, float) - host_g))))
        off_b.append(float(np.max(np.abs(np.asarray(b, float) - host_b))) / total)
    failures = []
    applies = True
    for i, pid in enumerate(pose_ids):
        if off_g[i] > AGREE_GRAVITY_G or off_b[i] > AGREE_FIELD_FRACTION:
            applies = False
            failures.append(
                f"pose {pid}: the probe's own output differs from the written coefficients "
                f"applied to the same samples by up to {off_g[i]:.4g} g and "
                f"{off_b[i]:.3%} of the field (it does not apply what was written)"
            )
        for k, q in enumerate(QUANTITIES):
            err = float(getattr(errors, q.error_field)[i])
            err = err / total if q.unit == "fraction" else err
            limit = getattr(limits, q.limit_key)
            noise = float(np.nan_to_num(allowance[i, k]))
            if not math.isnan(err) and abs(err) > limit + noise:
                beyond = f" by more than its window's noise ({noise:.2g})" if noise else ""
                failures.append(f"pose {pid}: the probe's own {q.label} error "
                                f"{err:+.4g}{q.symbol} outside ±{limit:g}{q.symbol}{beyond}")
    return AsLeft(
        tuple(pose_ids), poses, g_mean, b_mean, tuple(len(np.asarray(x)) for x in gravity_g),
        errors, total, np.array(off_g), np.array(off_b), allowance, applies, tuple(failures),
    )


def _noise_allowance(
    g: NDArray[np.float64], b: NDArray[np.float64], rotation: NDArray[np.float64],
    dip_deg: float, total: float, limits: qc.Limits,
) -> NDArray[np.float64]:
    """How far past its limit noise may take each quantity's mean over one pose's samples
    (``g``, ``b`` (m, 3)), from the samples' own errors and their correlation
    (``calib.noise.variance_factor``) (``NOISE_FALSE_FAIL``); 0 with
    fewer than 2 samples, NaN where the quantity is not checked."""
    m = len(g)
    if m < 2:
        return np.zeros(len(QUANTITIES))
    each = qc.pose_errors(g, b, np.repeat(rotation[None], m, axis=0), dip_deg, total, limits)
    out = []
    for q in QUANTITIES:
        err = np.asarray(getattr(each, q.error_field), float)
        err = err / total if q.unit == "fraction" else err
        # NaN where not checked; samples that are correlated (vibration) count for fewer
        f = variance_factor(err) if not np.isnan(err).any() else 1.0
        se = float(np.std(err, ddof=1)) * math.sqrt(f / m)
        out.append(float(stats.t.isf(NOISE_FALSE_FAIL, m - 1)) * se)
    return np.array(out)
