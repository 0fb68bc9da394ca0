"""Checks: what a calibration gives at known poses, against limits, with a verdict.

Per pose: the inclination, toolface and azimuth errors against the stand's read-back
(toolface and azimuth skipped above a configurable |inclination|, where they are
undefined or meaningless), ``|G| − 1 g``, ``|B| −`` the reference total field and the dip
deviation. ``Limits`` has the same field names and defaults as the station config's
``[limits]`` section, so ``Limits(**dataclasses.asdict(config.limits))`` works.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.errors import InputDataError
from calib.inputs import INTEGER16_LIMIT, observations
from calib.model import ProbeCoefficients


@dataclass(frozen=True)
class Limits:
    """± limits; toolface and azimuth are checked only up to the given |inclination|."""

    inclination_deg: float = 0.1
    azimuth_deg: float = 1.5
    toolface_deg: float = 0.5
    azimuth_max_inclination_deg: float = 80.0
    toolface_max_inclination_deg: float = 80.0
    gravity_g: float = 0.005  # | |G| − 1 g |
    field_fraction: float = 0.01  # | |B| − F | / F
    dip_deg: float = 0.5  # against the coefficients' reference dip

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise InputDataError(f"limit {name}: expected a number ≥ 0, got {value!r}")


@dataclass(frozen=True, eq=False)
class PoseErrors:
    """Per-pose errors (n,) in degrees, g and the field's unit; NaN where not checked."""

    inc_err_deg: NDArray[np.float64]
    tf_err_deg: NDArray[np.float64]
    az_err_deg: NDArray[np.float64]
    gravity_err_g: NDArray[np.float64]
    field_err: NDArray[np.float64]  # µT, or fraction of the field when it is normalised
    dip_err_deg: NDArray[np.float64]


def pose_errors(
    gravity_cal: ArrayLike,
    field_cal: ArrayLike,
    rotations: ArrayLike,
    dip_deg: float,
    total_field: float,
    limits: Limits = Limits(),
) -> PoseErrors:
    """Errors of calibrated vectors (n, 3) against poses given as rotations (n, 3, 3)."""
    g = np.asarray(gravity_cal, float)
    b = np.asarray(field_cal, float)
    r = np.asarray(rotations, float)
    g_ref, north_ref = r[:, 2, :], r[:, 0, :]
    inc_ref = frames.inclination_deg(g_ref)
    a = frames.attitude(g, b)
    steep = np.abs(inc_ref)
    tf_err = frames.wrap_deg(a.toolface_deg - frames.toolface_deg(g_ref))
    az_err = frames.wrap_deg(a.azimuth_deg - frames.azimuth_deg(g_ref, north_ref))
    return PoseErrors(
        a.inclination_deg - inc_ref,
        np.where(steep <= limits.toolface_max_inclination_deg, tf_err, np.nan),
        np.where(steep <= limits.azimuth_max_inclination_deg, az_err, np.nan),
        np.linalg.norm(g, axis=1) - 1.0,
        np.linalg.norm(b, axis=1) - total_field,
        frames.dip_deg(g, b) - dip_deg,
    )


def _max_abs(x: NDArray) -> float | None:
    x = np.abs(x[~np.isnan(x)])
    return float(x.max()) if len(x) else None


@dataclass(frozen=True, eq=False)
class CheckResult:
    pose_ids: tuple[str, ...]
    poses_deg: NDArray[np.float64]
    errors: PoseErrors
    limits: Limits
    total_field_ut: float | None
    pose_pass: NDArray[np.bool_]
    failures: tuple[str, ...]  # one line per failed pose and quantity

    @property
    def verdict(self) -> str:
        return "pass" if not self.failures else "fail"

    @property
    def passed(self) -> bool:
        return not self.failures

    def max_abs(self, name: str) -> float | None:
        """Largest |error| of one PoseErrors field over the checked poses."""
        return _max_abs(getattr(self.errors, name))

    def to_dict(self) -> dict:
        e = self.errors
        fu = self.total_field_ut

        def num(x: float) -> float | None:
            return None if np.isnan(x) else float(x)

        poses = []
        for i, pid in enumerate(self.pose_ids):
            field = float(e.field_err[i])
            poses.append(
                {
                    "pose": pid,
                    "azimuth_deg": float(self.poses_deg[i, 0]),
                    "inclination_deg": float(self.poses_deg[i, 1]),
                    "toolface_deg": float(self.poses_deg[i, 2]),
                    "inc_err_deg": num(e.inc_err_deg[i]),
                    "tf_err_deg": num(e.tf_err_deg[i]),
                    "az_err_deg": num(e.az_err_deg[i]),
                    "gravity_err_g": num(e.gravity_err_g[i]),
                    "field_err_ut": field if fu is not None else None,
                    "field_err_fraction": field / fu if fu is not None else field,
                    "dip_err_deg": num(e.dip_err_deg[i]),
                    "pass": bool(self.pose_pass[i]),
                }
            )
        field_max = self.max_abs("field_err")
        return {
            "verdict": self.verdict,
            "max_inc_err_deg": self.max_abs("inc_err_deg"),
            "max_tf_err_deg": self.max_abs("tf_err_deg"),
            "max_az_err_deg": self.max_abs("az_err_deg"),
            "max_gravity_err_g": self.max_abs("gravity_err_g"),
            "max_field_err_fraction": (
                None if field_max is None else field_max / (fu if fu is not None else 1.0)
            ),
            "max_dip_err_deg": self.max_abs("dip_err_deg"),
            "limits": asdict(self.limits),
            "failures": list(self.failures),
            "poses": poses,
        }


def check(
    coefficients: ProbeCoefficients,
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    limits: Limits = Limits(),
    pose_ids: Sequence[str] | None = None,
    saturation_counts: float = INTEGER16_LIMIT,
) -> CheckResult:
    """Apply the coefficients to captured readings and compare with the poses and limits."""
    obs = observations(poses_deg, acc_raw, mag_raw, pose_ids, saturation_counts)
    ref = coefficients.reference
    total = 1.0 if ref.total_field_ut is None else ref.total_field_ut
    g = coefficients.accelerometer.apply(obs.acc)
    b = coefficients.magnetometer.apply(obs.mag)
    e = pose_errors(g, b, obs.rotations(), ref.dip_deg, total, limits)
    tests = (
        ("INC", e.inc_err_deg, limits.inclination_deg, "°"),
        ("TF", e.tf_err_deg, limits.toolface_deg, "°"),
        ("AZ", e.az_err_deg, limits.azimuth_deg, "°"),
        ("|G|", e.gravity_err_g, limits.gravity_g, " g"),
        ("|B|", e.field_err / total, limits.field_fraction, " of the field"),
        ("dip", e.dip_err_deg, limits.dip_deg, "°"),
    )
    ok = np.ones(len(obs), dtype=bool)
    failures = []
    for i in range(len(obs)):
        for name, err, limit, unit in tests:
            if not np.isnan(err[i]) and abs(err[i]) > limit:
                ok[i] = False
                failures.append(
                    f"{obs.where(i)}: {name} error {err[i]:+.4g}{unit} outside ±{limit:g}{unit}"
                )
    return CheckResult(
        obs.pose_ids, obs.poses_deg, e, limits, ref.total_field_ut, ok, tuple(failures)
    )
