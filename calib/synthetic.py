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

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.frames import rotvec_matrix
from calib.model import ProbeCoefficients, ReferenceField, SensorCalibration

ACC_COUNTS_PER_G = 10_000  # the simulated bench's default probe's nominal sensitivities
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
        r = rotvec_matrix(np.radians(self.misalignment_deg))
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

    @functools.cached_property
    def _matrices(self) -> tuple[NDArray, NDArray]:
        """Both sensors' W, once per truth (a simulated probe asks at every sample)."""
        return (self.accelerometer.matrix(self.acc_counts_per_g),
                self.magnetometer.matrix(self.mag_counts_per_ut))

    def raw(self, gravity_g: ArrayLike, field_ut: ArrayLike) -> tuple[NDArray, NDArray]:
        """Noise-free raw counts (unrounded) for physical vectors of shape (..., 3)."""
        wa, wm = self._matrices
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


# ---------------------------------------------------------------- temperature


@dataclass(frozen=True)
class SensorDrift:
    """How one sensor's errors move with its temperature about a reference: row k−1 of
    each is the coefficient of (T − T_ref)^k, per axis — bias in counts, scale relative
    (1e-4 is 100 ppm), misalignment as a rotation vector in degrees. Smooth by
    construction (a polynomial, as the datasheet says)."""

    bias_counts: tuple[tuple[float, float, float], ...] = ()
    scale: tuple[tuple[float, float, float], ...] = ()
    misalignment_deg: tuple[tuple[float, float, float], ...] = ()

    def _sum(self, terms: tuple, dt: NDArray) -> NDArray:
        if not terms:
            return np.zeros((len(dt), 3))
        powers = dt[:, None] ** np.arange(1, len(terms) + 1)
        return powers @ np.asarray(terms, float)

    def matrices(
        self, errors: SensorErrors, counts_per_unit: float, dt: NDArray
    ) -> tuple[NDArray, NDArray]:
        """W (n, 3, 3) and b (n, 3) at temperature offsets ``dt`` (°C from the reference)."""
        scale = np.asarray(errors.scale) + self._sum(self.scale, dt)
        rotvec = np.asarray(errors.misalignment_deg) + self._sum(self.misalignment_deg, dt)
        t = nonorthogonality_matrix(*errors.nonorthogonality_deg)
        d = counts_per_unit * (1.0 + scale)
        w = d[:, :, None] * t[None] @ np.swapaxes(rotvec_matrix(np.radians(rotvec)), 1, 2)
        return w, np.asarray(errors.bias_counts) + self._sum(self.bias_counts, dt)


@dataclass(frozen=True)
class ThermalTruth:
    """A probe whose errors at every temperature are known exactly."""

    probe: ProbeTruth
    accelerometer: SensorDrift = SensorDrift()
    magnetometer: SensorDrift = SensorDrift()
    reference_c: float = 25.0

    def raw(
        self, gravity_g: ArrayLike, field_ut: ArrayLike, temperature_c: ArrayLike
    ) -> tuple[NDArray, NDArray]:
        """Noise-free raw counts of physical vectors (n, 3) at temperatures (n,)."""
        g = np.atleast_2d(np.asarray(gravity_g, float))
        f = np.atleast_2d(np.asarray(field_ut, float))
        dt = np.broadcast_to(np.asarray(temperature_c, float) - self.reference_c, (len(g),))
        p = self.probe
        wa, ba = self.accelerometer.matrices(p.accelerometer, p.acc_counts_per_g, dt)
        wm, bm = self.magnetometer.matrices(p.magnetometer, p.mag_counts_per_ut, dt)
        return np.einsum("nij,nj->ni", wa, g) + ba, np.einsum("nij,nj->ni", wm, f) + bm

    def coefficients_at(self, temperature_c: float) -> ProbeCoefficients:
        """The exact layout-1 coefficients of this probe at one temperature."""
        p = self.probe
        dt = np.array([temperature_c - self.reference_c])
        wa, ba = self.accelerometer.matrices(p.accelerometer, p.acc_counts_per_g, dt)
        wm, bm = self.magnetometer.matrices(p.magnetometer, p.mag_counts_per_ut, dt)
        return ProbeCoefficients(
            accelerometer=SensorCalibration(np.linalg.inv(wa[0]), ba[0], "g"),
            magnetometer=SensorCalibration(np.linalg.inv(wm[0]), bm[0], "uT"),
            reference=ReferenceField(np.nan, None),
            method="truth",
        )


@dataclass(frozen=True)
class DriftBounds:
    """Bounds of the linear temperature coefficients drawn for each sensor (typical MEMS
    accelerometer and fluxgate figures), and of the curvature: the quadratic and cubic
    terms move each quantity by up to ``curvature`` of what the linear term moves it over
    ``span_c``."""

    acc_bias_mg_per_c: float = 0.05
    mag_bias_nt_per_c: float = 5.0
    acc_scale_ppm_per_c: float = 100.0
    mag_scale_ppm_per_c: float = 200.0
    misalignment_mdeg_per_c: float = 1.0
    curvature: float = 0.3
    span_c: float = 80.0


def draw_drift(
    rng: np.random.Generator, bias_counts_per_c: float, scale_per_c: float,
    misalignment_deg_per_c: float, curvature: float, span_c: float,
) -> SensorDrift:
    """A sensor's drift: each linear coefficient uniform within ± its bound (drawn first,
    so a probe's linear drift does not depend on the curvature), the quadratic and cubic
    terms within ± curvature of the linear bound over the span."""
    bounds = (bias_counts_per_c, scale_per_c, misalignment_deg_per_c)
    linear = [rng.uniform(-1.0, 1.0, 3) * bound for bound in bounds]
    out = []
    for bound, first in zip(bounds, linear, strict=True):
        higher = rng.uniform(-1.0, 1.0, (2, 3)) * curvature * bound
        rows = (first, higher[0] / span_c, higher[1] / span_c**2)
        out.append(tuple(tuple(float(x) for x in r) for r in rows))
    return SensorDrift(*out)


def draw_thermal_truth(
    rng: np.random.Generator, bounds: DriftBounds = DriftBounds(), reference_c: float = 25.0,
    probe: ProbeTruth | None = None,
) -> ThermalTruth:
    """A probe (drawn by ``draw_probe_truth`` unless given) with drifts within ``bounds``."""
    probe = probe if probe is not None else draw_probe_truth(rng)
    acc = draw_drift(
        rng, bounds.acc_bias_mg_per_c * 1e-3 * probe.acc_counts_per_g,
        bounds.acc_scale_ppm_per_c * 1e-6, bounds.misalignment_mdeg_per_c * 1e-3,
        bounds.curvature, bounds.span_c,
    )
    mag = draw_drift(
        rng, bounds.mag_bias_nt_per_c * 1e-3 * probe.mag_counts_per_ut,
        bounds.mag_scale_ppm_per_c * 1e-6, bounds.misalignment_mdeg_per_c * 1e-3,
        bounds.curvature, bounds.span_c,
    )
    return ThermalTruth(probe, acc, mag, reference_c)
