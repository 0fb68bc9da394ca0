"""The check of temperature-compensated coefficients: every captured row judged by
calib.qc with the coefficients at its own temperature, and the verdict per temperature.

Pure: numpy only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import qc
from calib.errors import InputDataError
from calib.inputs import INTEGER16_LIMIT, observations
from calib.thermal_coefficients import ThermalCoefficients
from calib.thermal_rows import plateau_labels, temperature_rates

_LIMITS = qc.Limits()


def _nanmax(x: NDArray) -> float | None:
    x = x[~np.isnan(x)]
    return float(np.max(x)) if len(x) else None


def peaks(e: qc.PoseErrors, rows: NDArray) -> dict[str, float | None]:
    def peak(x: NDArray) -> float | None:
        x = x[rows]
        x = x[~np.isnan(x)]
        return float(np.max(np.abs(x))) if len(x) else None

    def rms(x: NDArray) -> float | None:
        x = x[rows]
        x = x[~np.isnan(x)]
        return float(np.sqrt(np.mean(x**2))) if len(x) else None

    return {
        "rms_inc_err_deg": rms(e.inc_err_deg), "max_inc_err_deg": peak(e.inc_err_deg),
        "rms_tf_err_deg": rms(e.tf_err_deg), "max_tf_err_deg": peak(e.tf_err_deg),
        "rms_az_err_deg": rms(e.az_err_deg), "max_az_err_deg": peak(e.az_err_deg),
    }


@dataclass(frozen=True, eq=False)
class ThermalCheck:
    """calib.qc's check of every row at its own temperature, and its verdict per
    temperature (the rows grouped into plateaus)."""

    result: qc.CheckResult
    temperature_c: NDArray[np.float64]
    labels: NDArray

    @property
    def passed(self) -> bool:
        return self.result.passed

    def per_temperature(self) -> list[dict[str, Any]]:
        out = []
        for p in range(int(self.labels.max()) + 1 if len(self.labels) else 0):
            rows = np.flatnonzero(self.labels == p)
            e = self.result.errors
            u = self.result.expanded_uncertainty[rows, :3]  # INC, TF, AZ (k = 2)
            out.append({
                "temperature_c": float(np.mean(self.temperature_c[rows])),
                "poses": len(rows),
                "pass": bool(np.all(self.result.pose_pass[rows])),
                **peaks(e, rows),
                "max_u": {key: _nanmax(u[:, k]) for k, key in enumerate(("inc", "tf", "az"))},
            })
        return out

    def to_dict(self) -> dict[str, Any]:
        doc = self.result.to_dict()
        for row, t in zip(doc["poses"], self.temperature_c, strict=True):
            row["temperature_c"] = float(t)
        doc["per_temperature"] = self.per_temperature()
        return doc


def check_thermal(
    coefficients: ThermalCoefficients,
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    temperature_c: ArrayLike,
    limits: qc.Limits = _LIMITS,
    pose_ids: Sequence[str] | None = None,
    *,
    plateau: Sequence[str] | None = None,
    saturation_counts: float = INTEGER16_LIMIT,
    acc_sigma_counts: ArrayLike | None = None,
    mag_sigma_counts: ArrayLike | None = None,
    stand_repeatability_deg: float = 0.0,
    time_s: ArrayLike | None = None,
) -> ThermalCheck:
    """Judge captures against /2 coefficients at each row's temperature (calib.qc.check
    of the equivalent raw readings at T0; the readings' own noise scaled with them). With
    the rows' times (``time_s``) and a fit that estimated or was given the thermometer's
    lag (``fit.thermometer_lag``), each row's temperature has that lag undone first. Rows
    outside the range the coefficients are valid for are refused: a calibration is not
    judged where it was not made."""
    obs = observations(poses_deg, acc_raw, mag_raw, pose_ids, saturation_counts)
    temps = np.array(temperature_c, dtype=float)
    if temps.shape != (len(obs),) or not np.all(np.isfinite(temps)):
        raise InputDataError(
            f"temperature_c: expected a finite temperature on each of the {len(obs)} rows"
        )
    lag_s = float((coefficients.fit.get("thermometer_lag") or {}).get("lag_s") or 0.0)
    if time_s is not None and lag_s:
        temps = temps + lag_s * temperature_rates(temps, time_s)
    outside = np.flatnonzero((temps < coefficients.min_c) | (temps > coefficients.max_c))
    if len(outside):
        shown = ", ".join(f"{obs.pose_ids[i]} ({temps[i]:.1f} °C)" for i in outside[:5])
        more = f" and {len(outside) - 5} more" if len(outside) > 5 else ""
        raise InputDataError(
            f"{len(outside)} row(s) outside the temperature range the coefficients are "
            f"valid for, {coefficients.min_c:g} … {coefficients.max_c:g} °C: {shown}{more}"
        )
    acc, mag = coefficients.equivalent_raw(obs.acc, obs.mag, temps)
    result = qc.check(
        coefficients.at(coefficients.reference_c), obs.poses_deg, acc, mag, limits,
        obs.pose_ids, saturation_counts=np.inf,
        acc_sigma_counts=acc_sigma_counts, mag_sigma_counts=mag_sigma_counts,
        stand_repeatability_deg=stand_repeatability_deg, exceedance=False,
    )
    return ThermalCheck(result, temps, plateau_labels(temps, plateau))
