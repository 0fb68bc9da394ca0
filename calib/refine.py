"""Joint refinement: all 24 coefficients (and the dip) by least squares on the raw readings.

The model is the sensor error model itself: the reading of pose i is
``raw_i = S⁻¹·v_i + b + noise`` with v_i the pose's ideal gravity or field vector. The
residuals are in raw counts, divided by the noise of each mean when it is known, so the
solution is the maximum-likelihood estimate for Gaussian noise on the averaged readings,
and the Jacobian gives the coefficients' covariance (and the Cramér–Rao bound that
calib.bench compares against). The parameters are the stored numbers themselves (the
entries of S and b), so their standard errors are those of the coefficients file.

The two sensors share no parameter (the dip belongs to the magnetometer), so the
Jacobian is block-diagonal and the covariance of each sensor is scaled by its own
residual variance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from calib.errors import FitFailedError

ACC_PARAMS = slice(0, 12)
MAG_PARAMS = slice(12, 24)
DIP_PARAM = 24


@dataclass(frozen=True, eq=False)
class RawModel:
    """Predicted raw readings of a set of poses as a function of the parameter vector.

    Parameters: ``[S_acc (9, row-major), b_acc (3), S_mag (9), b_mag (3)]`` and, when the
    dip is estimated, ``dip`` in radians at index 24.
    """

    gravity: NDArray[np.float64]  # (n, 3) ideal accelerometer output, g
    north: NDArray[np.float64]  # (n, 3) Rᵀ·(1, 0, 0) per pose
    total_field: float  # µT, or 1 when normalised
    dip_deg: float | None  # None: a parameter

    @classmethod
    def for_rotations(
        cls, rotations: NDArray, total_field: float, dip_deg: float | None
    ) -> RawModel:
        return cls(rotations[:, 2, :], rotations[:, 0, :], total_field, dip_deg)

    @property
    def n_params(self) -> int:
        return 24 if self.dip_deg is not None else 25

    def pack(
        self, s_acc: ArrayLike, b_acc: ArrayLike, s_mag: ArrayLike, b_mag: ArrayLike, dip_deg: float
    ) -> NDArray:
        """The parameter vector of these coefficients (the dip only if it is estimated)."""
        head = [np.ravel(s_acc), b_acc, np.ravel(s_mag), b_mag]
        tail = [] if self.dip_deg is not None else [[np.radians(dip_deg)]]
        return np.concatenate([np.asarray(x, float) for x in head + tail])

    def dip_rad(self, theta: NDArray) -> float:
        return float(theta[DIP_PARAM]) if self.dip_deg is None else np.radians(self.dip_deg)

    def field(self, theta: NDArray) -> NDArray:
        """The ideal field per pose: ``F·Rᵀ·(cos D, 0, sin D)``; gravity is Rᵀ·(0, 0, 1)."""
        d = self.dip_rad(theta)
        return self.total_field * (np.cos(d) * self.north + np.sin(d) * self.gravity)

    def predict(self, theta: NDArray) -> tuple[NDArray, NDArray]:
        """Raw accelerometer and magnetometer readings, each (n, 3)."""
        wa = np.linalg.inv(theta[0:9].reshape(3, 3))
        wm = np.linalg.inv(theta[12:21].reshape(3, 3))
        return (
            self.gravity @ wa.T + theta[9:12],
            self.field(theta) @ wm.T + theta[21:24],
        )

    def jacobian(self, theta: NDArray) -> NDArray:
        """d(predicted raw)/dθ, (6n, p): the accelerometer rows, then the magnetometer rows."""
        n, p = len(self.gravity), self.n_params
        jac = np.zeros((2, n, 3, p))
        for k, (start, vectors) in enumerate(((0, self.gravity), (12, self.field(theta)))):
            w = np.linalg.inv(theta[start : start + 9].reshape(3, 3))
            y = vectors @ w.T
            # d(S⁻¹)/dS_kl = −S⁻¹·E_kl·S⁻¹, so d(pred_ij)/dS_kl = −W_jk·y_il
            jac[k, :, :, start : start + 9] = -np.einsum("jk,il->ijkl", w, y).reshape(n, 3, 9)
            jac[k, :, :, start + 9 : start + 12] = np.eye(3)
            if start == 12 and self.dip_deg is None:
                d = theta[DIP_PARAM]
                dv = self.total_field * (-np.sin(d) * self.north + np.cos(d) * self.gravity)
                jac[k, :, :, DIP_PARAM] = dv @ w.T
        return jac.reshape(6 * n, p)


@dataclass(frozen=True, eq=False)
class Refinement:
    theta: NDArray[np.float64]
    covariance: NDArray[np.float64]  # of theta, in the units of theta (dip in rad²)
    iterations: int
    condition_number: float  # of the column-equilibrated, weighted Jacobian
    reduced_chi2: tuple[float, float]  # accelerometer, magnetometer
    rms_residual_counts: tuple[float, float]

    def standard_errors(self) -> NDArray[np.float64]:
        return np.sqrt(np.diag(self.covariance))


def refine(
    model: RawModel,
    theta0: NDArray,
    acc_raw: NDArray,
    mag_raw: NDArray,
    acc_sigma: NDArray | None = None,
    mag_sigma: NDArray | None = None,
) -> Refinement:
    """Least squares from ``theta0`` (stages 1 and 2); sigmas are per reading, (n, 3) counts.

    Without sigmas the residuals are unweighted and each sensor's noise is estimated from
    its residuals; with them, the covariance is scaled up (never down) by the reduced χ²,
    so an optimistic noise estimate cannot make the standard errors optimistic.
    """
    weights = 1.0 / np.concatenate(
        [
            (np.ones_like(acc_raw) if acc_sigma is None else acc_sigma).ravel(),
            (np.ones_like(mag_raw) if mag_sigma is None else mag_sigma).ravel(),
        ]
    )
    observed = np.concatenate([acc_raw.ravel(), mag_raw.ravel()])
    n = len(acc_raw)

    def residuals(theta: NDArray) -> NDArray:
        pa, pm = model.predict(theta)
        return (np.concatenate([pa.ravel(), pm.ravel()]) - observed) * weights

    def jacobian(theta: NDArray) -> NDArray:
        jac = model.jacobian(theta)
        jac *= weights[:, None]
        return jac

    try:
        result = least_squares(residuals, theta0, jac=jacobian, method="lm", x_scale="jac")
    except np.linalg.LinAlgError as exc:
        raise FitFailedError(
            f"joint refinement: a calibration matrix became singular ({exc})"
        ) from exc
    if not result.success or not np.all(np.isfinite(result.x)):
        raise FitFailedError(f"joint refinement did not converge ({result.message})")
    theta = result.x
    jac = jacobian(theta)
    scale = 1.0 / np.linalg.norm(jac, axis=0)
    _, sv, vt = np.linalg.svd(jac * scale, full_matrices=False)
    cov = (scale[:, None] * (vt.T / sv**2) @ vt) * scale[None, :]
    r = result.fun
    p_acc, p_mag = 12, model.n_params - 12
    chi2 = (
        float(r[: 3 * n] @ r[: 3 * n]) / max(3 * n - p_acc, 1),
        float(r[3 * n :] @ r[3 * n :]) / max(3 * n - p_mag, 1),
    )
    factors = [chi2[0] if acc_sigma is None else max(1.0, chi2[0])]
    factors.append(chi2[1] if mag_sigma is None else max(1.0, chi2[1]))
    f = np.full(model.n_params, factors[1])
    f[ACC_PARAMS] = factors[0]
    cov = cov * np.sqrt(f[:, None] * f[None, :])
    pa, pm = model.predict(theta)
    return Refinement(
        theta,
        cov,
        int(result.nfev),
        float(sv[0] / sv[-1]),
        chi2,
        (
            float(np.sqrt(np.mean((pa - acc_raw) ** 2))),
            float(np.sqrt(np.mean((pm - mag_raw) ** 2))),
        ),
    )
