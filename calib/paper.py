"""The seed's method (Zhang & Huang 2014, §2.2), kept faithfully for comparison.

What it does, per sensor (its eq. (1): ``G = R_s · T_s⁻¹ · diag(k)⁻¹ · (A − a)``):

1. The ellipsoid (shared with the two-stage method, calib.ellipsoid): bias ``a`` = the
   centre; ``K·Kᵀ = H⁻¹/|ω|²`` with H the normalised quadric matrix.
2. The small-angle decomposition of ``H⁻¹ = (a' d' e'; d' b' f'; e' f' c')``:
   ``k_x = √a'``, ``k_y = √b'``, ``k_z = √c'``, ``α = asin(d'/√(a'b'))``,
   ``γ = asin(e'/√(a'c'))`` and β from the remaining cross term (the printed formula is
   garbled in the source; the reading used, ``asin((a'f' − d'e')/√((a'b' − d'²)(a'c' − e'²)))``,
   is the one consistent with the paper's model). These values are exact for unit-row
   axes; APPROXIMATION: they are then put into the simplified non-orthogonality matrix
   ``T_s = (1 0 0; α 1 0; γ β 1)`` (sin → angle, cos → 1), and ``k_y``, ``k_z`` ignore
   the (1 + α²), (1 + β² + γ²) factors of ``T_s·T_sᵀ`` — errors of order angle².
3. APPROXIMATION: the misalignment as the linearised rotation
   ``R_s = (1 φ δ; −φ 1 θ; −δ −θ 1)`` (not orthogonal), three small angles found by a
   minimax optimiser (the paper uses MATLAB's fminimax; here its formulation, the
   epigraph "minimise t subject to −t ≤ eᵢ ≤ t", solved by SLSQP): the accelerometer's
   against inclination only — which cannot see a rotation about the tool axis, so the
   toolface is left with whatever misalignment that axis has — then the magnetometer's
   against azimuth, computed with the calibrated accelerometer.

Not in the paper, needed to run it: azimuth is skipped at poses above
``azimuth_max_inclination_deg`` (undefined at the vertical), and the reference dip, which
the method never uses, is reported as the median dip of the calibrated data when not given.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib import frames
from calib.ellipsoid import Ellipsoid
from calib.errors import FitFailedError

# scipy is imported by the functions that use it: importing it costs every rig process ~0.7 s


@dataclass(frozen=True)
class SmallAngleShape:
    """The paper's k (per axis) and α, β, γ (radians) from the ellipsoid."""

    k: tuple[float, float, float]
    alpha: float
    beta: float
    gamma: float

    def compensation(self) -> NDArray[np.float64]:
        """``K⁻¹ = T_s⁻¹ · diag(k)⁻¹`` with the simplified (small-angle) T_s."""
        t_s = np.array([[1.0, 0.0, 0.0], [self.alpha, 1.0, 0.0], [self.gamma, self.beta, 1.0]])
        return np.linalg.inv(t_s) @ np.diag(1.0 / np.asarray(self.k))


def small_angle_shape(ellipsoid: Ellipsoid, radius: float) -> SmallAngleShape:
    """The paper's decomposition of ``K·Kᵀ = H⁻¹/|ω|²`` (|ω| = radius)."""
    h_inv = np.linalg.inv(ellipsoid.shape) / radius**2
    a, b, c = np.diag(h_inv)
    d, e, f = h_inv[0, 1], h_inv[0, 2], h_inv[1, 2]
    return SmallAngleShape(
        (float(np.sqrt(a)), float(np.sqrt(b)), float(np.sqrt(c))),
        float(np.arcsin(d / np.sqrt(a * b))),
        float(np.arcsin((a * f - d * e) / np.sqrt((a * b - d * d) * (a * c - e * e)))),
        float(np.arcsin(e / np.sqrt(a * c))),
    )


def small_rotation(phi: float, theta: float, delta: float) -> NDArray[np.float64]:
    """The paper's linearised misalignment matrix (first order in the three angles)."""
    return np.array([[1.0, phi, delta], [-phi, 1.0, theta], [-delta, -theta, 1.0]])


# The paper's angles are small by assumption; bounding them keeps SLSQP from wandering
# off where the linearised matrix means nothing (it can, on 3° misalignments).
MAX_ANGLE_RAD = np.radians(10.0)


@dataclass(frozen=True)
class Minimax:
    angles_rad: tuple[float, float, float]  # φ, θ, δ
    max_error_deg: float
    iterations: int
    # SLSQP's status 0, or 8 ("positive directional derivative for linesearch"): at the
    # kink of a minimax optimum no descent direction is left, which is where it stops
    converged: bool
    # SLSQP failed outright (incompatible constraints, a singular matrix): not even the
    # iteration limit (9), where it may cycle about the kink with a usable answer
    failed: bool = False
    message: str = ""


def minimax_angles(error_deg: Callable[[NDArray], NDArray], sensor: str) -> Minimax:
    """min over (φ, θ, δ) of max |error| by SLSQP on the epigraph, from zero (as fminimax)."""
    from scipy.optimize import minimize

    def errors(x: NDArray) -> NDArray:
        return error_deg(small_rotation(*x[:3]))

    t0 = float(np.max(np.abs(errors(np.zeros(4)))))
    result = minimize(
        lambda x: x[3],
        np.array([0.0, 0.0, 0.0, t0]),
        jac=lambda x: np.array([0.0, 0.0, 0.0, 1.0]),
        method="SLSQP",
        bounds=[(-MAX_ANGLE_RAD, MAX_ANGLE_RAD)] * 3 + [(0.0, None)],
        constraints=[
            {"type": "ineq", "fun": lambda x: x[3] - errors(x)},
            {"type": "ineq", "fun": lambda x: x[3] + errors(x)},
        ],
        options={"maxiter": 200, "ftol": 1e-12},
    )
    if not np.all(np.isfinite(result.x)):
        raise FitFailedError(f"{sensor}: the minimax optimiser failed ({result.message})")
    x = result.x
    return Minimax(
        (float(x[0]), float(x[1]), float(x[2])),
        float(np.max(np.abs(errors(x)))),
        int(result.nit),
        int(result.status) in (0, 8),
        int(result.status) not in (0, 8, 9),
        str(result.message),
    )


@dataclass(frozen=True, eq=False)
class PaperFit:
    acc_matrix: NDArray[np.float64]
    mag_matrix: NDArray[np.float64]
    acc_shape: SmallAngleShape
    mag_shape: SmallAngleShape
    acc_minimax: Minimax
    mag_minimax: Minimax


def fit_paper(
    acc_ellipsoid: Ellipsoid,
    mag_ellipsoid: Ellipsoid,
    acc_raw: NDArray,
    mag_raw: NDArray,
    gravity_ref: NDArray,
    north_ref: NDArray,
    total_field: float,
    azimuth_max_inclination_deg: float = 80.0,
) -> PaperFit:
    """The two matrices of the seed's method; the biases are the ellipsoid centres."""
    acc_shape = small_angle_shape(acc_ellipsoid, 1.0)
    omega_g = (acc_raw - acc_ellipsoid.center) @ acc_shape.compensation().T
    inc_ref = frames.inclination_deg(gravity_ref)

    def inc_error(r_s: NDArray) -> NDArray:
        return frames.inclination_deg(omega_g @ r_s.T) - inc_ref

    acc_mm = minimax_angles(inc_error, "accelerometer")
    acc_matrix = small_rotation(*acc_mm.angles_rad) @ acc_shape.compensation()
    g_cal = (acc_raw - acc_ellipsoid.center) @ acc_matrix.T

    mag_shape = small_angle_shape(mag_ellipsoid, total_field)
    omega_b = (mag_raw - mag_ellipsoid.center) @ mag_shape.compensation().T
    keep = np.abs(inc_ref) <= azimuth_max_inclination_deg
    az_ref = frames.azimuth_deg(gravity_ref, north_ref)[keep]

    def az_error(r_s: NDArray) -> NDArray:
        az = frames.azimuth_deg(g_cal[keep], omega_b[keep] @ r_s.T)
        return frames.wrap_deg(az - az_ref)

    mag_mm = minimax_angles(az_error, "magnetometer")
    mag_matrix = small_rotation(*mag_mm.angles_rad) @ mag_shape.compensation()
    return PaperFit(acc_matrix, mag_matrix, acc_shape, mag_shape, acc_mm, mag_mm)
