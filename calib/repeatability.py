"""The stand's repeatability: how far each move's true angles scatter about the read-back,
told apart from the probe's noise and from what the fit itself leaves.

``stand_scatter`` estimates it from a whole fit (a qualification's: calib.seat's reversal
on the joint model of calib.refine): every pose's six readings have the covariance of
their stated noise plus the stand's repeatability seen through the pose
(``C = N + D·diag(σ_A², σ_I², σ_T²)·Dᵀ``, D the readings' derivatives by the pose's true
angles), and the three variances are those of greatest restricted likelihood (REML: the
residuals' likelihood with the fit's own parameters integrated out, so what the fit
absorbs of the scatter is not mistaken for its absence, nor its leverage for noise). The
misfit at trial variances is that of the fit weighted by them — the fit's residuals less
what its parameters take up under that weighting — not of the fit as it was weighted (by
the configured repeatability): otherwise the estimate leans towards the configured value
(fits weighted by 10 mdeg read a 3 mdeg stand 7 % high on average). An
azimuth error moves the field alone and only along one direction per pose, an
inclination error gravity and the field: the structure, not the size of the residuals,
tells the stand from the sensors. Each variance's 68 % interval is where the restricted
likelihood, the other two held at their best, is within one unit of χ² of its peak.

``revisit_repeatability`` is the older, narrower estimate from poses visited twice (kept
for the record beside it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.errors import InputDataError
from calib.refine import PoseNoise, RawModel

# scipy is imported by the functions that use it: importing it costs every rig process ~0.7 s

AXES = ("azimuth", "inclination", "toolface")


@dataclass(frozen=True)
class StandScatter:
    """The stand's repeatability per axis (1σ of a move's true angle, degrees), its 68 %
    interval and 95 % upper bound, from a whole fit."""

    sigma_deg: NDArray[np.float64]  # (3,) azimuth, inclination, toolface
    interval_deg: NDArray[np.float64]  # (3, 2)
    upper_deg: NDArray[np.float64]  # (3,) one-sided 95 %
    poses: int

    @property
    def se_deg(self) -> NDArray[np.float64]:
        """Half the 68 % interval: the estimate's standard uncertainty."""
        return (self.interval_deg[:, 1] - self.interval_deg[:, 0]) / 2.0


# -2·log L rises by this at the edges of a 68 % interval, and at a one-sided 95 % bound
_INTERVAL = 1.0
_UPPER = 2.705543454095404  # chi2.ppf(0.90, 1) = z(0.95)²: a constant, not a scipy call at import


@dataclass(frozen=True, eq=False)
class _Residuals:
    """What the restricted likelihood needs of a fit, computed once: each pose's residuals
    (n, 6), the Jacobian of its free parameters (n, 6, p), the sensors' variances (n, 6)
    and each stand axis' outer product of the readings' derivatives (n, 3, 6, 6)."""

    e: NDArray[np.float64]
    jac: NDArray[np.float64]
    sensor: NDArray[np.float64]
    axes: NDArray[np.float64]

    @classmethod
    def of(cls, model: RawModel, theta: NDArray, observed: NDArray, noise: PoseNoise,
           free: NDArray) -> _Residuals:
        d = model.pose_derivatives(theta)  # (n, 3, 6): by the true A, I, T
        return cls(model.predict(theta) - observed, model.jacobian(theta)[:, :, free],
                   np.hstack([noise.acc_counts, noise.mag_counts]) ** 2,
                   np.einsum("nai,naj->naij", d, d))

    def cost(self, variances: NDArray) -> float:
        """−2·log L of the residuals with the fit's parameters integrated out, at stand
        variances (rad², three axes)."""
        cov = np.einsum("naij,a->nij", self.axes, np.maximum(variances, 0.0))
        cov[:, range(6), range(6)] += self.sensor
        chol = np.linalg.cholesky(cov)
        # the residuals and the Jacobian whitened by L⁻¹ in one batched product (a search
        # asks ~200 times: two general solves by the triangular L were most of it)
        white = np.linalg.inv(chol) @ np.concatenate([self.e[:, :, None], self.jac], axis=2)
        white_e = white[:, :, 0]
        white_j = white[:, :, 1:].reshape(-1, self.jac.shape[2])
        logdet = 2.0 * float(np.sum(np.log(np.diagonal(chol, axis1=1, axis2=2))))
        info = white_j.T @ white_j
        scale = np.sqrt(np.diag(info))
        info_chol = np.linalg.cholesky(info / np.outer(scale, scale))
        # the residuals of the fit weighted by these variances, not by the fit's own: the
        # part of e the parameters take up under this weighting is no misfit
        taken = np.linalg.solve(info_chol, (white_j.T @ white_e.ravel()) / scale)
        logdet_info = 2.0 * float(np.sum(np.log(np.diagonal(info_chol))))
        return (logdet + float(np.sum(white_e**2)) - float(np.sum(taken**2)) + logdet_info
                + 2.0 * float(np.sum(np.log(scale))))


def stand_scatter(
    model: RawModel, theta: NDArray, observed: NDArray, noise: PoseNoise, free: NDArray
) -> StandScatter:
    """The stand's repeatability from the fit ``theta`` of ``model`` to ``observed`` (the
    parameters ``free``), the sensors' noise being ``noise``'s (its stand part is where
    the search starts)."""
    from scipy.optimize import minimize
    unit = np.radians(1e-3) ** 2  # the variances in mdeg², for the optimiser
    fitted = _Residuals.of(model, np.asarray(theta, float), observed, noise, free)

    def cost(x: NDArray) -> float:
        return fitted.cost(np.asarray(x) * unit)

    start = np.maximum(noise.stand_rad**2, unit) / unit
    best = minimize(cost, start, method="L-BFGS-B", bounds=[(0.0, 1e6)] * 3,
                    options={"ftol": 1e-12, "gtol": 1e-8})
    v = np.maximum(best.x, 0.0)
    floor = cost(v)
    interval = np.zeros((3, 2))
    upper = np.zeros(3)
    for k in range(3):
        def along(x: float, k: int = k) -> float:
            trial = v.copy()
            trial[k] = x
            return cost(trial) - floor

        interval[k] = (_edge(along, v[k], -_INTERVAL), _edge(along, v[k], _INTERVAL))
        upper[k] = _edge(along, v[k], _UPPER)
    to_deg = np.sqrt(np.maximum(np.column_stack([v, interval, upper]), 0.0)) * 1e-3
    return StandScatter(to_deg[:, 0], to_deg[:, 1:3], to_deg[:, 3], len(observed))


def _edge(rise: Any, at: float, level: float) -> float:
    """Where ``rise`` (≥ 0, 0 at ``at``) reaches |level|: below ``at`` for a negative level
    (0 when it never does there), above it for a positive one."""
    from scipy.optimize import brentq
    target = abs(level)
    if level < 0:
        if at <= 0 or rise(0.0) < target:
            return 0.0
        return float(brentq(lambda x: rise(x) - target, 0.0, at, xtol=1e-6))
    hi = max(2.0 * at, 1.0)
    while rise(hi) < target:
        hi *= 4.0
    return float(brentq(lambda x: rise(x) - target, at, hi, xtol=1e-6))


# ---------------------------------------------------------------- from revisits


@dataclass(frozen=True)
class Repeatability:
    """The stand's repeatability per axis (azimuth, inclination, toolface), 1σ of one
    move's true angle, degrees: from poses visited twice, the sensors' noise taken out."""

    sigma_deg: NDArray[np.float64]  # (3,) maximum likelihood, ≥ 0
    upper_deg: NDArray[np.float64]  # (3,) its one-sided 95 % upper bound (profile likelihood)
    spread_deg: NDArray[np.float64]  # (3,) rms(Δ)/√2: the same with the noise left in
    pairs: NDArray[np.int64]  # (3,) revisits that measured each axis


UPPER_BOUND_DELTA = _UPPER / 2  # one-sided 95 %: the likelihood 1.35 lower


def _repeat_sigma(d: NDArray, noise2: NDArray) -> tuple[float, float]:
    """σ ≥ 0 maximising the likelihood of differences ``d`` ~ N(0, 2σ² + noise2), and
    the σ above it where the likelihood has fallen by ``UPPER_BOUND_DELTA``."""
    from scipy.optimize import brentq, minimize_scalar

    def nll(s: float) -> float:
        v = 2 * s * s + noise2
        if np.any(v <= 0):  # no noise and no spread: impossible unless every d is 0
            return float("inf")
        return float(np.sum(np.log(v) + d * d / v)) / 2

    top = float(np.sqrt(np.max(d * d))) + 1e-12
    best = minimize_scalar(nll, bounds=(0.0, top), method="bounded",
                           options={"xatol": top * 1e-9})
    s, floor = float(best.x), float(best.fun)
    if nll(0.0) <= floor:
        s, floor = 0.0, nll(0.0)
    hi = max(2 * s, top)
    while nll(hi) - floor < UPPER_BOUND_DELTA:
        hi *= 2
    upper = brentq(lambda x: nll(x) - floor - UPPER_BOUND_DELTA, s, hi, xtol=top * 1e-9)
    return s, float(upper)


def revisit_repeatability(
    first_err_deg: ArrayLike,
    second_err_deg: ArrayLike,
    first_noise_deg: ArrayLike | None = None,
    second_noise_deg: ArrayLike | None = None,
) -> Repeatability:
    """From the probe's attitude errors against the stand's read-back at k poses visited
    twice ((k, 3): azimuth, inclination, toolface; NaN where an axis is not seen), and the
    1σ of each error from the sensors' noise: each difference of two visits is two moves'
    repeatability errors and two noises, ``Δ ~ N(0, 2σ² + n₁² + n₂²)``; σ by maximum
    likelihood, so the poses the sensors see an axis best count most."""
    e1, e2 = np.asarray(first_err_deg, float), np.asarray(second_err_deg, float)
    if e1.shape != e2.shape or e1.ndim != 2 or e1.shape[1] != 3:
        raise InputDataError("revisits: expected two (k, 3) arrays of errors")
    d = frames.wrap_deg(e2 - e1)
    n1 = np.zeros_like(e1) if first_noise_deg is None else np.asarray(first_noise_deg, float)
    n2 = np.zeros_like(e2) if second_noise_deg is None else np.asarray(second_noise_deg, float)
    ok = np.isfinite(d) & np.isfinite(n1) & np.isfinite(n2)
    sigma, upper, spread = np.full(3, np.nan), np.full(3, np.nan), np.full(3, np.nan)
    for axis in range(3):
        rows = ok[:, axis]
        if not rows.any():
            continue
        da = d[rows, axis]
        spread[axis] = np.sqrt(np.mean(da**2) / 2)
        sigma[axis], upper[axis] = _repeat_sigma(da, n1[rows, axis] ** 2 + n2[rows, axis] ** 2)
    return Repeatability(sigma, upper, spread, ok.sum(axis=0).astype(np.int64))


def attitude_noise_deg(
    s_acc: ArrayLike,
    b_acc: ArrayLike,
    s_mag: ArrayLike,
    b_mag: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    acc_sigma: ArrayLike,
    mag_sigma: ArrayLike,
) -> NDArray[np.float64]:
    """1σ of the azimuth, inclination and toolface (n, 3) that calibrated readings give,
    from the noise of the (averaged) raw readings, linearised."""
    s_a, s_m = np.asarray(s_acc, float), np.asarray(s_mag, float)
    raw = np.hstack([np.asarray(acc_raw, float), np.asarray(mag_raw, float)])
    sigma = np.hstack([np.asarray(acc_sigma, float), np.asarray(mag_sigma, float)])

    def angles(x: NDArray) -> NDArray:
        a = frames.attitude((x[:, :3] - b_acc) @ s_a.T, (x[:, 3:] - b_mag) @ s_m.T)
        return np.stack([a.azimuth_deg, a.inclination_deg, a.toolface_deg], axis=1)

    base = angles(raw)
    var = np.zeros_like(base)
    for k in range(6):
        step = np.zeros_like(raw)
        step[:, k] = 1e-3 * np.maximum(sigma[:, k], 1e-9)
        diff = frames.wrap_deg(angles(raw + step) - angles(raw - step)) / (2 * step[:, [k]])
        var += (diff * sigma[:, [k]]) ** 2
    return np.sqrt(var)

