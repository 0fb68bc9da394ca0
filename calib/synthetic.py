"""Synthetic probes with known errors: the truth that the calibrator must recover.

Used by the Monte Carlo benchmark, by the tests and by the simulated probe, so that all
three draw errors the same way.

Error model of one sensor (``raw = W·v + b``): the sensor's three sensitive axes are unit
vectors, the rows of ``T·Rᵀ``. ``T`` is lower-triangular with unit rows: the x axis is the
reference, the y axis leans towards x by the non-orthogonality angle α, the z axis leans
towards y by β and towards x by γ:

    T = [[1,      0,            0          ],
         [sin α,  cos α,        0          ],
         [sin γ,  sin β·cos γ,  cos β·cos γ]]

``R`` is the misalignment: the rotation of the whole triad against the probe frame, from a
rotation vector. Each axis has its own sensitivity ``k·(1 + scale)``. So
``W = diag(k·(1 + scale)) · T · Rᵀ``, exactly, with no small-angle approximation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from calib.model import ProbeCoefficients, ReferenceField, SensorCalibration

ACC_COUNTS_PER_G = 10_000  # the INC-3AM's nominal sensitivities (0x2100)
MAG_COUNTS_PER_UT = 200
FULL_SCALE_COUNTS = 32_767  # INTEGER16 outputs


def nonorthogonality_matrix(alpha_deg: float, beta_deg: float, gamma_deg: float) -> NDArray:
    a, b, c = np.radians([alpha_deg, beta_deg, gamma_deg])
    return np.array(
        [
            [1.0, 0.0, 0.0],
            [np.sin(a), np.cos(a), 0.0],
            [np.sin(c), np.sin(b) * np.cos(c), np.cos(b) * np.cos(c)],
        ]
    )


@dataclass(frozen=True)
class SensorErrors:
    """The errors of one 3-axis sensor, in the parametrisation above."""

    scale: tuple[float, float, float]  # relative: 0.05 is +5 %
    nonorthogonality_deg: tuple[float, float, float]  # α, β, γ
    misalignment_deg: tuple[float, float, float]  # rotation vector of the triad, degrees
    bias_counts: tuple[float, float, float]

    def matrix(self, counts_per_unit: float) -> NDArray[np.float64]:
        """W: raw counts per unit of the physical vector (g or µT)."""
        d = np.diag(counts_per_unit * (1.0 + np.asarray(self.scale)))
        t = nonorthogonality_matrix(*self.nonorthogonality_deg)
        r = Rotation.from_rotvec(np.radians(self.misalignment_deg)).as_matrix()
        return d @ t @ r.T

    def calibration(self, counts_per_unit: float, unit: str) -> SensorCalibration:
        """The exact calibration of this sensor: S = W⁻¹ and its bias."""
        return SensorCalibration(
            np.linalg.inv(self.matrix(counts_per_unit)), np.asarray(self.bias_counts), unit
        )


def draw_sensor_errors(
    rng: np.random.Generator,
    full_scale_counts: float = FULL_SCALE_COUNTS,
    bias_fraction: float = 0.05,
    scale_fraction: float = 0.05,
    nonorthogonality_deg: float = 2.0,
    misalignment_deg: float = 3.0,
) -> SensorErrors:
    """Errors drawn uniformly within the given bounds (the defaults are the bench's)."""

    def u(bound: float) -> tuple[float, float, float]:
        return tuple(float(x) for x in rng.uniform(-bound, bound, 3))  # type: ignore[return-value]

    return SensorErrors(
        scale=u(scale_fraction),
        nonorthogonality_deg=u(nonorthogonality_deg),
        misalignment_deg=u(misalignment_deg),
        bias_counts=u(bias_fraction * full_scale_counts),
    )


@dataclass(frozen=True)
class ProbeTruth:
    """A probe whose errors are known exactly."""

    accelerometer: SensorErrors
    magnetometer: SensorErrors
    acc_counts_per_g: float = ACC_COUNTS_PER_G
    mag_counts_per_ut: float = MAG_COUNTS_PER_UT

    def raw(self, gravity_g: ArrayLike, field_ut: ArrayLike) -> tuple[NDArray, NDArray]:
        """Noise-free raw counts (unrounded) for physical vectors of shape (..., 3)."""
        wa = self.accelerometer.matrix(self.acc_counts_per_g)
        wm = self.magnetometer.matrix(self.mag_counts_per_ut)
        acc = np.asarray(gravity_g, dtype=float) @ wa.T + np.asarray(self.accelerometer.bias_counts)
        mag = np.asarray(field_ut, dtype=float) @ wm.T + np.asarray(self.magnetometer.bias_counts)
        return acc, mag

    def coefficients(
        self, dip_deg: float, total_field_ut: float | None, serial: str | None = None
    ) -> ProbeCoefficients:
        """The exact coefficients of this probe (what a perfect calibration would give)."""
        return ProbeCoefficients(
            accelerometer=self.accelerometer.calibration(self.acc_counts_per_g, "g"),
            magnetometer=self.magnetometer.calibration(self.mag_counts_per_ut, "uT"),
            reference=ReferenceField(dip_deg, total_field_ut),
            method="truth",
            serial=serial,
        )


def draw_probe_truth(rng: np.random.Generator, **bounds: float) -> ProbeTruth:
    """A probe with both sensors' errors drawn by ``draw_sensor_errors(rng, **bounds)``."""
    return ProbeTruth(draw_sensor_errors(rng, **bounds), draw_sensor_errors(rng, **bounds))
