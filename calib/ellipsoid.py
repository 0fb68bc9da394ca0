"""Stage 1, per sensor: the ellipsoid that the raw readings lie on.

The readings of a sensor over many orientations lie on ``(x − b)ᵀ·M·(x − b) = 1``; the
centre b is the bias and M gives scale and non-orthogonality. What the ellipsoid cannot
see is a rotation: with ``L·Lᵀ = M⁻¹/r²`` (Cholesky, L lower-triangular) the matrix
``S₀ = L⁻¹`` maps the readings onto the sphere of radius r, and every ``Q·S₀`` with Q
orthogonal does too. Stage 2 (calib.align) finds Q. Nothing here assumes small angles:
``S₀⁻¹ = L = diag(k)·T(α, β, γ)`` exactly, in the synthetic error model's terms.

The fit is the general quadric by linear least squares (the algebraic fit of the seed),
done in whitened coordinates so that it is well conditioned and independent of the
sensor's scale and offset. Before fitting, the geometry of the readings is checked:
whether they span three dimensions at all (``spread``), and whether they determine a
single quadric (``quadric_margin``) — so a pose set that sweeps gravity through one
plane, or around two circles, is refused from the data, whatever its size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import DegenerateGeometryError, InputDataError, NotAnEllipsoidError

MIN_READINGS = 9  # a quadric has 9 degrees of freedom
# Refusal thresholds on the geometry (dimensionless, see ``Geometry``). A well spread
# pose set scores about 0.3–1 on both; a planar or two-circle set scores at the noise
# level (1e-3 and below for averaged readings). Near the spread threshold the bench's
# noise (0.2 mg, 0.02 % of the field) already gives inclination errors of about 0.05°,
# more than twice those of a good set; below it they grow quickly.
MIN_SPREAD = 0.02
MIN_QUADRIC_MARGIN = 0.01


@dataclass(frozen=True)
class Geometry:
    """How well a sensor's readings determine its ellipsoid.

    ``spread``: smallest over largest eigenvalue of the covariance of the readings (1 for
    readings spread evenly over the ellipsoid, 0 when they lie in a plane).
    ``quadric_margin``: the RMS distance (in whitened units) of the readings from the
    best quadric other than their own ellipsoid (0 when a second quadric passes through
    all of them, e.g. two circles; about 0.3 or more for a good pose set).
    """

    spread: float
    quadric_margin: float


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """``(x − center)ᵀ·shape·(x − center) = 1`` in raw counts; ``shape`` positive definite."""

    center: NDArray[np.float64]
    shape: NDArray[np.float64]
    geometry: Geometry

    def sphere_map(self, radius: float) -> NDArray[np.float64]:
        """S₀, lower-triangular-inverse: ``|S₀·(x − center)| = radius`` on the ellipsoid."""
        lower = np.linalg.cholesky(np.linalg.inv(self.shape)) / radius
        return np.linalg.inv(lower)

    def condition(self) -> float:
        """Ratio of the longest to the shortest semi-axis."""
        eig = np.linalg.eigvalsh(self.shape)
        return float(np.sqrt(eig[-1] / eig[0]))

    def radial_residuals(self, raw: ArrayLike) -> NDArray[np.float64]:
        """Per reading, the relative distance from the ellipsoid (0 on it)."""
        d = np.asarray(raw, dtype=float) - self.center
        return np.sqrt(np.einsum("ni,ij,nj->n", d, self.shape, d)) - 1.0


def _whiten(raw: NDArray[np.float64], sensor: str) -> tuple[NDArray, NDArray, float]:
    """Mean, whitening matrix P (z = P·(x − mean)) and the covariance spread."""
    mean = raw.mean(axis=0)
    cov = np.cov(raw - mean, rowvar=False, bias=True)
    eig, vec = np.linalg.eigh(cov)
    spread = float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0
    if spread < MIN_SPREAD:
        plane = "a line or a point" if eig[-2] < MIN_SPREAD * eig[-1] else "a plane"
        raise DegenerateGeometryError(
            f"{sensor}: the readings span only {plane} (spread {spread:.2g}, need at least "
            f"{MIN_SPREAD}): the poses turn the sensor about one axis only, e.g. all at one "
            "toolface or one inclination; add poses that tilt it out of that plane"
        )
    return mean, vec @ np.diag(eig**-0.5) @ vec.T, spread


def _design(z: NDArray[np.float64]) -> NDArray[np.float64]:
    # An orthonormal basis of quadratic forms (√2 on cross terms), so the singular values
    # do not depend on how the readings are rotated.
    x, y, w = z.T
    r2 = np.sqrt(2.0)
    return np.column_stack(
        [x * x, y * y, w * w, r2 * x * y, r2 * x * w, r2 * y * w, x, y, w, np.ones_like(x)]
    )


def fit_ellipsoid(raw: ArrayLike, sensor: str) -> Ellipsoid:
    """The ellipsoid through the readings (n, 3), refusing data that cannot determine one."""
    x = np.asarray(raw, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputDataError(f"{sensor}: expected readings of shape (n, 3), got {x.shape}")
    if len(x) < MIN_READINGS:
        raise InputDataError(
            f"{sensor}: {len(x)} poses, but the ellipsoid fit needs at least {MIN_READINGS}"
        )
    mean, p, spread = _whiten(x, sensor)
    z = (x - mean) @ p.T
    _, sv, vt = np.linalg.svd(_design(z), full_matrices=False)
    margin = float(sv[-2] / np.sqrt(len(z)))
    geometry = Geometry(spread, margin)
    if margin < MIN_QUADRIC_MARGIN:
        raise DegenerateGeometryError(
            f"{sensor}: the readings do not determine an ellipsoid (quadric margin "
            f"{margin:.2g}, need at least {MIN_QUADRIC_MARGIN}): they lie on more than one "
            "quadric: too few distinct directions, or only two circles (e.g. the poses use "
            "only two inclinations, or two toolfaces); add poses in between"
        )
    c = vt[-1]
    r2 = np.sqrt(2.0)
    a = np.array(
        [
            [c[0], c[3] / r2, c[4] / r2],
            [c[3] / r2, c[1], c[5] / r2],
            [c[4] / r2, c[5] / r2, c[2]],
        ]
    )
    g = c[6:9] / 2.0
    try:
        center_z = -np.linalg.solve(a, g)
    except np.linalg.LinAlgError:
        raise NotAnEllipsoidError(
            f"{sensor}: the readings fit a paraboloid or a cylinder, not an ellipsoid"
        ) from None
    rho = center_z @ a @ center_z - c[9]
    shape_z = a / rho
    eig = np.linalg.eigvalsh(shape_z)
    if not np.all(eig > 0):
        raise NotAnEllipsoidError(
            f"{sensor}: the readings fit a hyperboloid, not an ellipsoid (the quadric's "
            f"eigenvalues {np.array2string(eig, precision=3)} are not all positive): "
            "an axis may be dead or stuck, or the readings belong to different sensors"
        )
    center = mean + np.linalg.solve(p, center_z)
    return Ellipsoid(center, p.T @ shape_z @ p, geometry)
