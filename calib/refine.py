"""The joint model: every coefficient, the field's direction and the stand's zero offsets,
fitted together by maximum likelihood on the raw readings.

The model is the sensor error model itself, seen through the stand: the reading of pose i
is ``raw_i = S⁻¹·v_i + b + noise``, where v_i is the ideal gravity or field vector at the
pose the probe truly had, and the stand's read-back (A, I, T) is wrong by fixed zero
offsets of its axes:

- ``azimuth_zero``: the magnetic azimuth the probe has when the stand reads azimuth 0
  (the stand's azimuth zero against magnetic north); with the dip it is the direction
  of the field in the stand's frame;
- ``inclination_zero``: the true inclination when the stand reads inclination 0;
- a toolface zero offset is a rotation about the tool axis common to both sensors: it is
  their misalignment, absorbed in S (the calibrated toolface is the stand's).

So ``R = Rz(A + azimuth_zero) · Ry(I + inclination_zero) · Rx(T)``, gravity ``Rᵀ·(0,0,1)``
and the field ``F·Rᵀ·(cos D, 0, sin D)``, exactly, with no small-angle approximation. The
calibrated azimuth stays referenced to magnetic north.

Parameters (``PARAMETER_NAMES``): ``[S_acc (9, row-major), b_acc (3), S_mag (9),
b_mag (3), dip, azimuth_zero, inclination_zero]``, angles in radians; any of them can be
held fixed. A model built with ``slip`` adds three more: the rotation vector (probe
frame, radians) by which the probe turned in its seat before the poses it marks (the
change-point hypothesis of calib.consistency).

The noise of a pose (``PoseNoise``) is the noise of each averaged reading plus the stand's
repeatability: the true angles of each move scatter about the read-back, which moves both
sensors' readings together. Each pose's six readings are whitened by the Cholesky factor
of their 6×6 covariance, so the solution is the maximum-likelihood estimate for Gaussian
noise, its covariance is the inverse Fisher information (``fisher_information``: the
Cramér–Rao bound, which calib.bench and pose-set design use), and the residuals are in
units of the noise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import stand
from calib.errors import FitFailedError
from calib.frames import rotvec_matrix
from calib.stand import N_GEOMETRY

# scipy is imported by the functions that use it: importing it costs every rig process ~0.7 s
if TYPE_CHECKING:
    from scipy.optimize import OptimizeResult

ACC_PARAMS = slice(0, 12)
MAG_PARAMS = slice(12, 24)
DIP_PARAM = 24
AZIMUTH_ZERO_PARAM = 25
INCLINATION_ZERO_PARAM = 26
N_PARAMS = 27
SLIP_PARAMS = slice(27, 30)

PARAMETER_NAMES: tuple[str, ...] = (
    *(f"{s}.{k}" for s in ("accelerometer", "magnetometer") for k in (
        *(f"matrix[{i}][{j}]" for i in range(3) for j in range(3)),
        *(f"bias[{i}]" for i in range(3)),
    )),
    "dip",
    "azimuth_zero",
    "inclination_zero",
)

_SKEW = np.array(
    [
        [[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],  # about x
        [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],  # about y
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]],  # about z
    ]
)


def _skew(v: NDArray) -> NDArray:
    """[v]× for vectors (..., 3): ``[v]× · w = v × w``."""
    return np.einsum("kij,...k->...ij", _SKEW, v)


def _right_jacobian(rotvec: NDArray) -> NDArray:
    """J_r of SO(3) for the rotation vector θ: ``Exp(θ + δ) ≈ Exp(θ)·Exp(J_r·δ)``."""
    phi = float(np.linalg.norm(rotvec))
    k = _skew(rotvec)
    if phi < 1e-8:
        return np.eye(3) - 0.5 * k
    return (
        np.eye(3)
        - (1.0 - np.cos(phi)) / phi**2 * k
        + (phi - np.sin(phi)) / phi**3 * (k @ k)
    )


@dataclass(frozen=True, eq=False)
class PoseNoise:
    """The noise of each pose's readings: 1σ of each averaged reading (counts, (n, 3) per
    sensor) and of each stand axis' true angle about its read-back (radians: azimuth,
    inclination, toolface)."""

    acc_counts: NDArray[np.float64]
    mag_counts: NDArray[np.float64]
    stand_rad: NDArray[np.float64]

    @classmethod
    def of(
        cls, n: int, acc_counts: ArrayLike, mag_counts: ArrayLike, stand_deg: ArrayLike = 0.0
    ) -> PoseNoise:
        """Scalars or (n, 3) arrays for the sensors, a scalar or three values for the stand."""
        return cls(
            np.broadcast_to(np.asarray(acc_counts, float), (n, 3)),
            np.broadcast_to(np.asarray(mag_counts, float), (n, 3)),
            np.broadcast_to(np.radians(np.asarray(stand_deg, float)), (3,)),
        )

    def take(self, rows: NDArray) -> PoseNoise:
        return PoseNoise(self.acc_counts[rows], self.mag_counts[rows], self.stand_rad)


@dataclass(frozen=True, eq=False)
class RawModel:
    """Predicted raw readings of a set of poses as a function of the parameter vector.

    The stand's geometry (calib.stand) is held at ``geometry`` (five numbers: radians,
    then fractions), or with ``fit_geometry`` estimated as five more parameters (after the
    turn's, ``geometry_params``); with ``seat_field`` three more follow: a field fixed to
    the seat (in the frame of the stand's last axis, the unit of ``total_field``), which a
    probe turned in its seat sees turned (``seat_field_params``).
    """

    poses_rad: NDArray[np.float64]  # (n, 3) the stand's read-back A, I, T
    total_field: float  # µT, or 1 when normalised
    slip: NDArray[np.bool_] | None = None  # poses taken after the probe turned in its seat
    geometry: NDArray[np.float64] = field(default_factory=lambda: np.zeros(N_GEOMETRY))
    fit_geometry: bool = False
    seat_field: bool = False
    # the last θ's rotations: a step of the solver asks for the same ones up to three
    # times (the residuals, then the Jacobian's vectors and derivatives)
    _last_rotations: list = field(default_factory=list, init=False, repr=False)

    @classmethod
    def for_poses(
        cls, poses_deg: ArrayLike, total_field: float, geometry: ArrayLike | None = None
    ) -> RawModel:
        g = np.zeros(N_GEOMETRY) if geometry is None else np.asarray(geometry, float)
        return cls(np.radians(np.asarray(poses_deg, float)), float(total_field), geometry=g)

    def __len__(self) -> int:
        return len(self.poses_rad)

    @property
    def n_params(self) -> int:
        return (N_PARAMS + 3 * (self.slip is not None) + N_GEOMETRY * self.fit_geometry
                + 3 * self.seat_field)

    @property
    def geometry_params(self) -> slice:
        start = N_PARAMS + 3 * (self.slip is not None)
        return slice(start, start + N_GEOMETRY * self.fit_geometry)

    @property
    def seat_field_params(self) -> slice:
        start = self.geometry_params.stop
        return slice(start, start + 3 * self.seat_field)

    def take(self, rows: NDArray) -> RawModel:
        """The model of a subset of the poses."""
        slip = None if self.slip is None else self.slip[rows]
        return replace(self, poses_rad=self.poses_rad[rows], slip=slip)

    def with_slip(self, after: NDArray[np.bool_]) -> RawModel:
        return replace(self, slip=np.asarray(after, bool))

    def with_poses(self, poses_rad: NDArray) -> RawModel:
        return replace(self, poses_rad=poses_rad)

    @staticmethod
    def pack(
        s_acc: ArrayLike,
        b_acc: ArrayLike,
        s_mag: ArrayLike,
        b_mag: ArrayLike,
        dip_deg: float,
        azimuth_zero_deg: float = 0.0,
        inclination_zero_deg: float = 0.0,
    ) -> NDArray[np.float64]:
        """The parameter vector (27) of these coefficients, field direction and offsets."""
        angles = np.radians([dip_deg, azimuth_zero_deg, inclination_zero_deg])
        parts = [np.ravel(s_acc), b_acc, np.ravel(s_mag), b_mag, angles]
        return np.concatenate([np.asarray(x, float) for x in parts])

    def stand_geometry(self, theta: NDArray) -> NDArray[np.float64]:
        """The five geometry numbers at ``theta``: estimated, or held."""
        return theta[self.geometry_params] if self.fit_geometry else self.geometry

    def _slip_rotation(self, theta: NDArray) -> NDArray | None:
        if self.slip is None:
            return None
        return rotvec_matrix(theta[SLIP_PARAMS])

    def _rotations(self, theta: NDArray) -> tuple[NDArray, NDArray]:
        """R and its derivatives (calib.stand.rotation_derivatives) at ``theta``: read-only,
        and computed again only when the numbers they depend on changed."""
        geometry = self.stand_geometry(theta)
        key = (geometry.tobytes(), theta[AZIMUTH_ZERO_PARAM], theta[INCLINATION_ZERO_PARAM])
        last = self._last_rotations
        if last and last[0] == key:
            return last[1]
        r, d_r = stand.rotation_derivatives(self.poses_rad, geometry, key[1], key[2])
        r.setflags(write=False)
        d_r.setflags(write=False)
        last[:] = [key, (r, d_r)]
        return r, d_r

    def _turned(self, v: NDArray, theta: NDArray) -> NDArray:
        """Vectors (n, …, 3) of the stand's last frame as the probe sees them after a turn in
        its seat (R_true = R·M, so v_true = Mᵀ·v)."""
        turn = self._slip_rotation(theta)
        if turn is None:
            return v
        mask = self.slip.reshape((-1,) + (1,) * (v.ndim - 1))
        return np.where(mask, v @ turn, v)

    def vectors(self, theta: NDArray) -> tuple[NDArray, NDArray]:
        """The ideal gravity (g) and field vectors (n, 3) the probe's frame sees."""
        r, _ = self._rotations(theta)
        d = theta[DIP_PARAM]
        g = r[:, 2, :]
        b = self.total_field * (np.cos(d) * r[:, 0, :] + np.sin(d) * g)
        if self.seat_field:
            b = b + theta[self.seat_field_params]
        return self._turned(g, theta), self._turned(b, theta)

    @staticmethod
    def matrices(theta: NDArray) -> tuple[NDArray, NDArray]:
        """W = S⁻¹ of the accelerometer and the magnetometer."""
        return np.linalg.inv(theta[0:9].reshape(3, 3)), np.linalg.inv(theta[12:21].reshape(3, 3))

    def predict(self, theta: NDArray) -> NDArray[np.float64]:
        """Raw readings (n, 6): accelerometer x, y, z then magnetometer x, y, z."""
        g, b = self.vectors(theta)
        wa, wm = self.matrices(theta)
        return np.hstack([g @ wa.T + theta[9:12], b @ wm.T + theta[21:24]])

    def _vector_derivatives(self, theta: NDArray) -> NDArray:
        """d(g, b)/d(A, I, T, D, the two axis tilts): (n, 6, 6), in the probe frame
        before W (A, I, T: the effective angles, zero offsets and scale included)."""
        r, d_r = self._rotations(theta)
        d = theta[DIP_PARAM]
        f = self.total_field
        m = f * np.array([np.cos(d), 0.0, np.sin(d)])
        m_dip = f * np.array([-np.sin(d), 0.0, np.cos(d)])
        out = np.zeros((len(self), 6, 6))
        rows = [0, 1, 2, 4, 5]
        out[:, rows, :3] = d_r[:, :, 2, :]  # (dR/dα)ᵀ·ẑ
        out[:, rows, 3:] = np.einsum("najk,j->nak", d_r, m)  # (dR/dα)ᵀ·m
        out[:, 3, 3:] = np.einsum("njk,j->nk", r, m_dip)
        turned = self._turned(out.reshape(len(self), 6, 2, 3), theta)
        return turned.reshape(len(self), 6, 6)

    def pose_derivatives(self, theta: NDArray) -> NDArray[np.float64]:
        """d(predicted raw)/d(the pose's true A, I, T): (n, 3, 6)."""
        dv = self._vector_derivatives(theta)[:, :3, :]
        wa, wm = self.matrices(theta)
        return np.concatenate([dv[..., :3] @ wa.T, dv[..., 3:] @ wm.T], axis=-1)

    def jacobian(self, theta: NDArray) -> NDArray[np.float64]:
        """d(predicted raw)/dθ: (n, 6, p)."""
        n, p = len(self), self.n_params
        g, b = self.vectors(theta)
        wa, wm = self.matrices(theta)
        jac = np.zeros((n, 6, p))
        for rows, start, w, v in ((slice(0, 3), 0, wa, g), (slice(3, 6), 12, wm, b)):
            y = v @ w.T
            # d(S⁻¹)/dS_kl = −S⁻¹·E_kl·S⁻¹, so d(pred_ij)/dS_kl = −W_jk·y_il
            d_s = w[None, :, :, None] * y[:, None, None, :]
            jac[:, rows, start : start + 9] = -d_s.reshape(n, 3, 9)
            jac[:, rows, start + 9 : start + 12] = np.eye(3)
        dv = self._vector_derivatives(theta)
        w_dv = np.concatenate([dv[..., :3] @ wa.T, dv[..., 3:] @ wm.T], axis=-1)  # (n, 6, 6)
        jac[:, :, DIP_PARAM] = w_dv[:, 3]
        jac[:, :, AZIMUTH_ZERO_PARAM] = w_dv[:, 0]
        jac[:, :, INCLINATION_ZERO_PARAM] = w_dv[:, 1]
        if self.slip is not None:
            # Exp(θ + δ) = Exp(θ)·Exp(J_r(θ)·δ), and a further turn ω moves v by [v]×·ω
            rows, jr = self.slip, _right_jacobian(theta[SLIP_PARAMS])
            jac[rows, 0:3, SLIP_PARAMS] = wa @ _skew(g[rows]) @ jr
            jac[rows, 3:6, SLIP_PARAMS] = wm @ _skew(b[rows]) @ jr
        if self.fit_geometry:
            k = self.geometry_params.start
            jac[:, :, k] = w_dv[:, 4]
            jac[:, :, k + 1] = w_dv[:, 5]
            for axis in range(3):  # a scale error moves each angle by (read-back) · k
                jac[:, :, k + 2 + axis] = w_dv[:, axis] * self.poses_rad[:, axis, None]
        if self.seat_field:
            eye = self._turned(np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), theta)
            # d(b)/dh: row j of eye is db/dh_j; the magnetometer's reading is W·b
            jac[:, 3:6, self.seat_field_params] = np.swapaxes(eye @ wm.T, 1, 2)
        return jac

    def covariance(self, theta: NDArray, noise: PoseNoise) -> NDArray[np.float64]:
        """The 6×6 covariance of each pose's readings (n, 6, 6): sensor noise plus the
        stand's repeatability, which moves both sensors together."""
        var = np.hstack([noise.acc_counts, noise.mag_counts]) ** 2
        cov = np.zeros((len(self), 6, 6))
        cov[:, range(6), range(6)] = var
        d = self.pose_derivatives(theta) * noise.stand_rad[None, :, None]
        return cov + np.swapaxes(d, 1, 2) @ d


def whitening(cov: NDArray) -> NDArray[np.float64]:
    """Per pose ``L⁻¹`` with ``L·Lᵀ = cov``: whitened residuals are ``L⁻¹·e``, (n, 6, 6)."""
    return np.linalg.inv(np.linalg.cholesky(cov))


def fisher_information(
    poses_deg: ArrayLike,
    theta: ArrayLike,
    total_field: float,
    noise: PoseNoise,
    free: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """The Fisher information of captures at ``poses_deg`` about the parameters ``theta``
    (27: ``RawModel.pack``; angles in radians): ``Σᵢ Jᵢᵀ·Σᵢ⁻¹·Jᵢ``, (27, 27), or only the
    rows and columns of the parameters ``free`` (a boolean mask or indices) marks as
    estimated. Its inverse is the Cramér–Rao bound of the joint fit (``refine``)."""
    model = RawModel.for_poses(poses_deg, total_field)
    th = np.asarray(theta, float)
    jac = model.jacobian(th)
    if free is not None:
        jac = jac[:, :, np.arange(N_PARAMS)[np.asarray(free)]]
    white = (whitening(model.covariance(th, noise)) @ jac).reshape(-1, jac.shape[2])
    return white.T @ white


@dataclass(frozen=True, eq=False)
class Refinement:
    theta: NDArray[np.float64]
    covariance: NDArray[np.float64]  # of theta (zero rows/columns for fixed parameters)
    free: NDArray[np.bool_]
    iterations: int
    condition_number: float  # of the column-equilibrated, whitened Jacobian
    chi2: float  # Σ whitened residual², over all readings
    dof: int  # readings − estimated parameters
    reduced_chi2: tuple[float, float]  # accelerometer, magnetometer (each alone)
    rms_residual_counts: tuple[float, float]
    whitened_residuals: NDArray[np.float64]  # (n, 6)
    whitened_jacobian: NDArray[np.float64]  # (n, 6, free parameters)
    hat_basis: NDArray[np.float64]  # (n, 6, free) orthonormal columns U: H = U·Uᵀ
    pose_covariance: NDArray[np.float64]  # (n, 6, 6) the noise model at the solution

    def standard_errors(self) -> NDArray[np.float64]:
        return np.sqrt(np.diag(self.covariance))


def _inverse_normal(jac: NDArray) -> tuple[NDArray, NDArray, float]:
    """(JᵀJ)⁻¹ and an orthonormal basis U of J's columns (``H = U·Uᵀ``), both from the
    column-equilibrated normal matrix, and the condition number of the equilibrated J
    (2–5 for a good pose set, so squaring it costs no accuracy)."""
    scale = 1.0 / np.linalg.norm(jac, axis=0)
    jn = jac * scale
    eig, vec = np.linalg.eigh(jn.T @ jn)
    inv = (scale[:, None] * (vec / eig) @ vec.T) * scale[None, :]
    return inv, jn @ (vec / np.sqrt(eig)), float(np.sqrt(eig[-1] / eig[0]))


def solve_lm(
    residuals: Callable[[NDArray], NDArray],
    x0: NDArray,
    jacobian: Callable[[NDArray], NDArray],
    fit_name: str,
    singular: str,
    **tolerances: float,
) -> OptimizeResult:
    """Levenberg–Marquardt from ``x0`` (scaled by the Jacobian's columns), with a matrix
    that becomes singular (``singular`` names it) or no convergence a FitFailedError that
    names ``fit_name``; ``tolerances`` go to scipy (ftol, xtol, gtol)."""
    from scipy.optimize import least_squares
    try:
        result = least_squares(
            residuals, x0, jac=jacobian, method="lm", x_scale="jac", **tolerances
        )
    except np.linalg.LinAlgError as exc:
        raise FitFailedError(f"{fit_name} failed: {singular} became singular ({exc})") from exc
    if not result.success or not np.all(np.isfinite(result.x)):
        raise FitFailedError(f"{fit_name} did not converge ({result.message})")
    return result


def refine(
    model: RawModel,
    theta0: NDArray,
    observed: NDArray,
    noise: PoseNoise,
    free: NDArray[np.bool_] | None = None,
    noise_known: bool = True,
) -> Refinement:
    """Least squares from ``theta0``: ``observed`` raw readings (n, 6), ``free`` the
    parameters to estimate (the others stay at their ``theta0`` values; default all).

    The noise model is evaluated at ``theta0`` (it depends on S only through the stand's
    repeatability, a second-order effect). With ``noise_known`` the covariance is scaled
    up (never down) by the reduced χ², so an optimistic noise model cannot make the
    standard errors optimistic; else (a noise estimated from these residuals) it is
    scaled by it.
    """
    p = model.n_params
    free = np.ones(p, bool) if free is None else np.asarray(free, bool)
    theta0 = np.asarray(theta0, float)
    white = whitening(model.covariance(theta0, noise))
    n = len(model)

    def full(x: NDArray) -> NDArray:
        theta = theta0.copy()
        theta[free] = x
        return theta

    def residuals(x: NDArray) -> NDArray:
        e = model.predict(full(x)) - observed
        return np.einsum("nij,nj->ni", white, e).ravel()

    def jacobian(x: NDArray) -> NDArray:
        jac = model.jacobian(full(x))[:, :, free]
        return (white @ jac).reshape(6 * n, -1)

    result = solve_lm(residuals, theta0[free], jacobian, "the joint fit", "a calibration matrix")
    theta = full(result.x)
    jac = jacobian(result.x)
    inv, basis, condition = _inverse_normal(jac)
    r = result.fun.reshape(n, 6)
    cov_model = model.covariance(theta, noise)
    e = model.predict(theta) - observed
    chi2_sensor = []
    for rows in (slice(0, 3), slice(3, 6)):
        w = whitening(cov_model[:, rows, rows])
        z = np.einsum("nij,nj->ni", w, e[:, rows])
        chi2_sensor.append(float(np.sum(z**2)))
    n_acc = int(np.sum(free[ACC_PARAMS]))
    n_mag = int(np.sum(free)) - n_acc
    reduced = (
        chi2_sensor[0] / max(3 * n - n_acc, 1),
        chi2_sensor[1] / max(3 * n - n_mag, 1),
    )
    dof = 6 * n - int(np.sum(free))
    factors = np.array(reduced) if not noise_known else np.maximum(1.0, reduced)
    f = np.full(p, factors[1])
    f[ACC_PARAMS] = factors[0]
    f[INCLINATION_ZERO_PARAM] = factors.max()  # seen by both sensors
    f = f[free]
    cov = np.zeros((p, p))
    cov[np.ix_(free, free)] = inv * np.sqrt(f[:, None] * f[None, :])
    return Refinement(
        theta=theta,
        covariance=cov,
        free=free,
        iterations=int(result.nfev),
        condition_number=condition,
        chi2=float(np.sum(r**2)),
        dof=dof,
        reduced_chi2=reduced,
        rms_residual_counts=(
            float(np.sqrt(np.mean(e[:, :3] ** 2))),
            float(np.sqrt(np.mean(e[:, 3:] ** 2))),
        ),
        whitened_residuals=r,
        whitened_jacobian=jac.reshape(n, 6, -1),
        hat_basis=basis.reshape(n, 6, -1),
        pose_covariance=cov_model,
    )


def direct_start(
    poses_deg: ArrayLike, acc_raw: ArrayLike, mag_raw: ArrayLike, total_field: float
) -> NDArray[np.float64]:
    """A start for ``refine`` from the poses alone, whether or not the readings determine
    an ellipsoid: ``raw = W·v + b`` is linear in W and b for known v, solved by least
    squares, the accelerometer's at once and the magnetometer's for each dip on a 1° grid
    (keeping the best); the stand's offsets start at zero.

    Raises ``numpy.linalg.LinAlgError`` when a W is singular (the poses do not span three
    directions): the caller refuses such a pose set.
    """
    model = RawModel.for_poses(poses_deg, total_field)
    theta = np.zeros(N_PARAMS)
    acc, mag = np.asarray(acc_raw, float), np.asarray(mag_raw, float)

    def solve(v: NDArray, raw: NDArray) -> tuple[NDArray, NDArray, float]:
        design = np.hstack([v, np.ones((len(v), 1))])
        x, *_ = np.linalg.lstsq(design, raw, rcond=None)
        return x[:3].T, x[3], float(np.sum((design @ x - raw) ** 2))

    g, north = model.vectors(theta)  # at dip 0 the field is F·north
    w_a, b_a, _ = solve(g, acc)
    # every dip of the grid at once: the least-squares misfit of [b, 1] against the
    # readings is what a batched QR's projection leaves (179 single solves, each with its
    # own rotations, were most of a roll reversal)
    dips = np.radians(np.arange(-89.0, 90.0, 1.0))
    b = (np.cos(dips)[:, None, None] * north
         + np.sin(dips)[:, None, None] * (model.total_field * g))
    q, _ = np.linalg.qr(np.concatenate([b, np.ones((*b.shape[:2], 1))], axis=2))
    misfit = mag - q @ (np.swapaxes(q, 1, 2) @ mag)
    dip = dips[int(np.argmin(np.sum(misfit**2, axis=(1, 2))))]
    theta[DIP_PARAM] = dip
    w_m, b_m, _ = solve(model.vectors(theta)[1], mag)
    s_a, s_m = np.linalg.inv(w_a), np.linalg.inv(w_m)
    return RawModel.pack(s_a, b_a, s_m, b_m, np.degrees(dip))
