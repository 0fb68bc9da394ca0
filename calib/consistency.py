"""Consistency of captures in units of their noise: which poses disagree, and why.

The joint fit (calib.refine) whitens every pose's six readings by their noise, so each
pose's residual can be tested against what noise alone would give. ``screen`` finds every
inconsistent pose, not only the worst, by greedy exclusion with deletion statistics:

- the statistic of pose i is its residual as predicted by the fit of all the other poses,
  ``tᵢ = eᵢᵀ·(I − Hᵢᵢ)⁻¹·eᵢ`` in whitened units (H the hat matrix), χ² with 6 degrees of
  freedom when the pose is consistent, whatever its leverage;
- a probe that turned in its seat part-way (a change point in capture order) is one
  hypothesis among the others: three more parameters, a rotation of every later pose,
  with its likelihood-ratio statistic (χ², 3 degrees of freedom);
- each step takes the hypothesis with the smallest p-value, Bonferroni-corrected for the
  number of candidates, while it is below the false-alarm probability α (a turn must
  also explain clearly more than leaving out the worst pose); then the fit is repeated
  without the pose (or with the turn), and so on, at most n // 4 poses (at least 2):
  more than that is "too many" (unless they stand out no more than noise underestimated
  alike everywhere would make them: then the median gate below speaks);
- a gross fault (the reduced χ² of the first fit above 25) wrecks the least-squares fit
  and every statistic linearised about it: then the search also starts from a robust
  fit (Huber weights per pose) without the poses it puts far out, and the explanation
  with the smaller χ² plus its cost (each explanation at the threshold it passed) wins;
- excluded poses that the final fit predicts within the noise are let back in (a good
  pose may look bad next to a bad one), and the whole fit is gated on its χ²;
- the χ² gate is of the poses kept: noise larger than the captures say inflates every
  pose alike, and is then reported as such rather than as a list of "bad" poses (the
  median of the kept poses' statistics, against the distribution of the median of n
  independent χ²(6) values, is reported beside it, ``median_passed``, and not applied:
  the poses' statistics share one fit of 27 parameters, so on a small set — 10 poses, 60
  readings — they are far from independent and that gate fires much more often than its
  false-alarm probability on clean probes (1 in 250 on the default set), while the χ² of
  the whole fit, which judges the same thing, is calibrated);
- each excluded pose is explained: the accelerometer, the magnetometer or both disagree;
  whether a wrong stand read-back (an error of its angles, fitted) explains the residual,
  or only the magnetometer's does not fit (a disturbance of the field).

When the captures carry no noise (no ``*_std`` columns) each sensor's noise is estimated
from the residuals robustly (the median absolute deviation of the leverage-corrected
residuals), the per-pose tests use it, and the χ² gate does not apply.

With clean data the chance that anything is flagged is about 3α (a pose, a turn, the χ²
gate), so the default α = 1e-4 refuses a clean probe about 3 times in 10,000 (``rig
calib bench --faults`` measures it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq, least_squares
from scipy.special import gammaln, ndtri_exp

from calib import frames
from calib.distributions import binom
from calib.distributions import chi2 as chi2_dist
from calib.errors import CalibrationError
from calib.refine import N_PARAMS, PoseNoise, RawModel, Refinement, refine
from calib.stand import StandGeometry

DEFAULT_FALSE_ALARM = 1e-4
# A pose's residual is "explained" by a hypothesis (a read-back error, one sensor alone)
# when what is left of it is this likely as noise.
EXPLAINED_P = 0.01
# Below this no estimated noise is believed: the mean of 100,000 INTEGER16 samples.
NOISE_FLOOR_COUNTS = 1e-3
MAD_TO_SIGMA = 1.4826
AXES = ("azimuth", "inclination", "toolface")
SENSORS = ("accelerometer", "magnetometer")

Cause = Literal["read-back", "magnetic", "accelerometer", "disturbed"]


def log_sf(chi2: ArrayLike, dof: int) -> NDArray[np.float64]:
    """log P(χ²(dof) > chi2), finite far into the tail (where scipy's underflows to −∞,
    the leading term of the tail), so that gross faults still rank by size."""
    t = np.asarray(chi2, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_p = chi2_dist.logsf(t, dof)
        tail = -t / 2 + (dof / 2 - 1) * np.log(t / 2) - float(gammaln(dof / 2))
    return np.where(np.isfinite(log_p), log_p, tail)


def sigmas(chi2: ArrayLike, dof: int) -> Any:
    """The χ² as the equivalent normal deviate: ``z`` with ``P(|Z| > z)`` its p-value
    (a float for a float, an array for an array)."""
    log_p = log_sf(chi2, dof) - np.log(2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        y = -2.0 * log_p
        # beyond ndtri_exp's range: the Mills-ratio asymptote
        far = np.sqrt(np.abs(y - np.log(y) - np.log(2.0 * np.pi)))
        z = np.where(log_p < -700.0, far, -ndtri_exp(np.maximum(log_p, -700.0)))
    return float(z) if np.ndim(z) == 0 else z


@dataclass(frozen=True)
class PoseFinding:
    """One inconsistent pose: which sensor, how far out, and the likely cause."""

    pose: str
    row: int  # 0-based row in the captures
    sensor: Literal["accelerometer", "magnetometer", "both"]
    sigma: float  # both sensors together, as an equivalent normal deviate
    sensor_sigma: tuple[float, float]  # accelerometer, magnetometer alone
    cause: Cause
    readback_error_deg: tuple[float, float, float]  # the (A, I, T) error that fits best
    observation: str  # what is wrong and its likely cause, in the operator's words

    @property
    def message(self) -> str:
        """One sentence for the operator: the observation and what to do."""
        return f"{self.observation}; recapture it"

    def to_dict(self) -> dict:
        return {
            "pose": self.pose,
            "row": self.row + 1,
            "sensor": self.sensor,
            "sigma": self.sigma,
            "accelerometer_sigma": self.sensor_sigma[0],
            "magnetometer_sigma": self.sensor_sigma[1],
            "cause": self.cause,
            "readback_error_deg": dict(zip(AXES, self.readback_error_deg, strict=True)),
            "observation": self.observation,
            "message": self.message,
        }


@dataclass(frozen=True)
class ChangePoint:
    """The probe turned in its seat between two poses (in capture order)."""

    before: str  # the last pose before the turn
    after: str  # the first pose after it
    poses_after: int
    rotation_deg: tuple[float, float, float]  # rotation vector in the probe frame
    sigma: float
    message: str

    @property
    def angle_deg(self) -> float:
        return float(np.linalg.norm(self.rotation_deg))

    def to_dict(self) -> dict:
        return {
            "before": self.before,
            "after": self.after,
            "poses_after": self.poses_after,
            "rotation_deg": list(self.rotation_deg),
            "angle_deg": self.angle_deg,
            "sigma": self.sigma,
            "message": self.message,
        }


@dataclass(frozen=True, eq=False)
class Screening:
    """The outcome: the fit of the consistent poses and what was found."""

    refinement: Refinement  # of ``model`` on the retained rows
    model: RawModel
    retained: NDArray[np.int64]  # rows of the captures the final fit uses
    findings: tuple[PoseFinding, ...]
    change_point: ChangePoint | None
    noise: PoseNoise  # of all rows, as used (captured, or estimated)
    noise_known: bool
    false_alarm: float
    chi2_limit: float | None  # the gate (None when the noise was estimated)
    estimated_sigma_counts: tuple[float, float] | None = None
    median_chi2: float | None = None  # of the kept poses' statistics
    median_limit: float | None = None  # its gate (None when the noise was estimated)
    too_many: bool = False  # more poses were out than may be excluded: the data are suspect
    order: NDArray[np.int64] | None = None  # the rows in capture order

    @property
    def chi2_p_value(self) -> float:
        r = self.refinement
        return float(chi2_dist.sf(r.chi2, r.dof))

    @property
    def median_passed(self) -> bool:
        return self.median_limit is None or self.median_chi2 <= self.median_limit  # type: ignore[operator]

    @property
    def chi2_passed(self) -> bool:
        return self.chi2_limit is None or self.refinement.chi2 <= self.chi2_limit

    @property
    def consistent(self) -> bool:
        found = bool(self.findings) or self.change_point is not None or self.too_many
        # the median gate is reported, not applied: see the module's doc
        return not found and self.chi2_passed

    def to_dict(self) -> dict:
        r = self.refinement
        return {
            "false_alarm_probability": self.false_alarm,
            "noise": "captured" if self.noise_known else "estimated from the residuals",
            "estimated_sigma_counts": (
                None
                if self.estimated_sigma_counts is None
                else dict(zip(SENSORS, self.estimated_sigma_counts, strict=True))
            ),
            "stand_repeatability_deg": list(np.degrees(self.noise.stand_rad)),
            "chi2": r.chi2,
            "dof": r.dof,
            "chi2_limit": self.chi2_limit,
            "chi2_p_value": self.chi2_p_value,
            "chi2_passed": self.chi2_passed,
            "median_pose_chi2": self.median_chi2,
            "median_pose_chi2_limit": self.median_limit,
            "median_passed": self.median_passed,
            "poses_used": len(self.retained),
            "too_many": self.too_many,
            "inconsistent_poses": [f.to_dict() for f in self.findings],
            "change_point": None if self.change_point is None else self.change_point.to_dict(),
        }


# ---------------------------------------------------------------- statistics


def _hat_blocks(r: Refinement) -> NDArray:
    """Hᵢᵢ = Uᵢ·Uᵢᵀ (n, 6, 6) of the whitened Jacobian."""
    u = r.hat_basis
    return u @ np.swapaxes(u, 1, 2)


def deletion_statistics(r: Refinement) -> NDArray[np.float64]:
    """Per pose ``tᵢ = wᵢᵀ·(I − Hᵢᵢ)⁻¹·wᵢ``: χ²(6) when consistent (NaN when the fit
    depends on the pose alone, so that nothing else can check it)."""
    m = np.eye(6) - _hat_blocks(r)
    w = r.whitened_residuals
    testable = np.linalg.cond(m) < 1e8
    out = np.full(len(w), np.nan)
    if np.any(testable):
        x = np.linalg.solve(m[testable], w[testable][:, :, None])[:, :, 0]
        out[testable] = np.sum(w[testable] * x, axis=1)
    return out


def median_limit(n: int, dof: int, false_alarm: float) -> float:
    """c with P(the ⌈n/2⌉-th smallest of n χ²(dof) values > c) = ``false_alarm``: the
    k-th order statistic exceeds c when fewer than k values are below it."""
    k = (n + 1) // 2
    p = brentq(lambda q: binom.cdf(k - 1, n, q) - false_alarm, 1e-12, 1 - 1e-12)
    return float(chi2_dist.ppf(p, dof))


def _slip_columns(model: RawModel, theta: NDArray, white: NDArray) -> NDArray:
    """Whitened d(pred)/d(a turn of the probe in its seat), for every pose: (n, 6, 3)."""
    turned = model.with_slip(np.ones(len(model), bool))
    jac = turned.jacobian(np.concatenate([theta[:N_PARAMS], np.zeros(3)]))[:, :, N_PARAMS:]
    return white @ jac


def change_point_statistics(
    model: RawModel, r: Refinement, order: NDArray
) -> tuple[NDArray, NDArray]:
    """For each candidate k (in capture order, at least two poses on either side) the
    score statistic of "the probe turned before the k-th pose" (χ²(3) when it did not)
    and the turn (rotation vector, rad) it suggests; (m,) and (m, 3), NaN elsewhere."""
    n = len(model)
    white = np.linalg.inv(np.linalg.cholesky(r.pose_covariance))
    x_all = _slip_columns(model, r.theta, white)
    u = r.hat_basis[order]
    w = r.whitened_residuals[order]
    x = x_all[order]

    def tail_sums(a: NDArray) -> NDArray:  # over the poses from the k-th on, for every k
        return np.cumsum(a[::-1], axis=0)[::-1]

    # Xᵀ(I − H)·w and Xᵀ(I − H)·X, with H = U·Uᵀ
    xu = tail_sums(np.swapaxes(x, 1, 2) @ u)
    xr = tail_sums(np.einsum("nik,ni->nk", x, w)) - xu @ np.einsum("nip,ni->p", u, w)
    m = tail_sums(np.swapaxes(x, 1, 2) @ x) - xu @ np.swapaxes(xu, 1, 2)
    stats = np.full(n, np.nan)
    turns = np.full((n, 3), np.nan)
    ks = np.arange(2, n - 1)
    ok = ks[np.linalg.cond(m[ks]) < 1e12] if len(ks) else ks
    if len(ok):
        t = np.linalg.solve(m[ok], xr[ok][:, :, None])[:, :, 0]
        stats[ok] = np.sum(xr[ok] * t, axis=1)
        turns[ok] = t
    return stats, turns


def temperature_statistic(r: Refinement, temperature_c: ArrayLike) -> tuple[float, int]:
    """Do the residuals follow the probe's temperature? The score statistic of six more
    parameters — each reading's bias changing linearly with the temperature of its pose
    (°C from the tour's mean) — against the fit ``r`` (its rows' temperatures given):
    χ²(6) when they do not follow it; and its degrees of freedom (0: no temperature
    spread to test)."""
    t = np.asarray(temperature_c, float)
    dt = t - t.mean()
    if not np.ptp(t) > 0:
        return 0.0, 0
    white = np.linalg.inv(np.linalg.cholesky(r.pose_covariance))
    x = white * dt[:, None, None]  # whitened d(pred)/d(the six drift rates): (n, 6, 6)
    u, w = r.hat_basis, r.whitened_residuals
    xu = np.einsum("nik,nip->kp", x, u)
    xr = np.einsum("nik,ni->k", x, w) - xu @ np.einsum("nip,ni->p", u, w)
    m = np.einsum("nik,nil->kl", x, x) - xu @ xu.T
    if np.linalg.cond(m) > 1e12:
        return 0.0, 0
    return float(xr @ np.linalg.solve(m, xr)), 6


def worst_poses(r: Refinement, rows: NDArray, pose_ids: Sequence[str], k: int = 3) -> list[str]:
    """The ``k`` poses whose readings the fit ``r`` (of ``rows``) predicts worst: what a
    refusal of the whole fit points at (never none)."""
    t = deletion_statistics(r)
    order = np.argsort(-np.nan_to_num(t, nan=np.inf))
    return [str(pose_ids[rows[i]]) for i in order[:k]]


def estimate_noise(
    model: RawModel, theta0: NDArray, observed: NDArray, free: NDArray
) -> tuple[float, float]:
    """Each sensor's noise (counts, 1σ per axis) from an unweighted fit: the median
    absolute deviation of the residuals, each divided by √(1 − its leverage)."""
    n = len(model)
    r = refine(model, theta0, observed, PoseNoise.of(n, 1.0, 1.0), free, noise_known=False)
    lev = np.sum(r.hat_basis**2, axis=2)
    z = r.whitened_residuals / np.sqrt(np.clip(1.0 - lev, 1e-6, None))
    out = []
    for cols in (slice(0, 3), slice(3, 6)):
        mad = float(np.median(np.abs(z[:, cols])))
        out.append(max(MAD_TO_SIGMA * mad, NOISE_FLOOR_COUNTS))
    return out[0], out[1]


# ---------------------------------------------------------------- diagnosis


def _axis_words(delta_deg: NDArray) -> str:
    """What was wrong with the stand's read-back (it read ``true − delta``), in words: its
    dominant axis, or all three."""
    wrong = -np.asarray(delta_deg)
    size = np.abs(wrong)
    k = int(np.argmax(size))
    if size[k] ** 2 >= 0.8 * float(np.sum(size**2)):
        return f"the stand's {AXES[k]} read-back were {size[k]:.2f}° too {_high(wrong[k])}"
    parts = ", ".join(f"{AXES[i]} {wrong[i]:+.2f}°" for i in range(3))
    return f"the stand's read-back were off by {parts}"


def _wrapped_deg(x: NDArray) -> NDArray:
    return np.degrees(np.angle(np.exp(1j * np.asarray(x, float))))


def _high(value: float) -> str:
    return "high" if value > 0 else "low"


def readback_error(
    model: RawModel, theta: NDArray, observed: NDArray, covariance: NDArray
) -> tuple[NDArray, float]:
    """The error of a pose's read-back (A, I, T, rad) that explains its readings best, and
    the χ² left (3 degrees of freedom): exact, however large the error. ``model`` is the
    one pose's, ``observed`` its six readings, ``covariance`` their covariance (6×6)."""
    s_a, b_a = theta[0:9].reshape(3, 3), theta[9:12]
    s_m, b_m = theta[12:21].reshape(3, 3), theta[21:24]
    g = s_a @ (observed[:3] - b_a)
    b = s_m @ (observed[3:] - b_m)
    seen = np.radians([frames.azimuth_deg(g, b), frames.inclination_deg(g), frames.toolface_deg(g)])
    g0, b0 = model.vectors(theta)
    expected = np.radians(
        [frames.azimuth_deg(g0[0], b0[0]), frames.inclination_deg(g0[0]),
         frames.toolface_deg(g0[0])]
    )
    start = np.angle(np.exp(1j * np.nan_to_num(seen - expected)))
    white = np.linalg.inv(np.linalg.cholesky(covariance))

    def residual(delta: NDArray) -> NDArray:
        moved = model.with_poses(model.poses_rad + delta[None, :])
        return white @ (moved.predict(theta)[0] - observed)

    result = least_squares(residual, start, method="lm")
    return result.x, float(np.sum(result.fun**2))


def diagnose(
    pid: str,
    row: int,
    residual: NDArray,
    covariance: NDArray,
    model: RawModel,
    theta: NDArray,
    observed: NDArray,
) -> PoseFinding:
    """Why pose ``pid`` disagrees, from its prediction residual (observed − predicted, 6),
    that residual's covariance (noise + the fit's own uncertainty, 6×6), the pose's model
    and readings (to fit the read-back error that would explain them)."""
    e = residual
    vinv = np.linalg.inv(covariance)
    t = float(e @ vinv @ e)
    t_s = []
    for cols in (slice(0, 3), slice(3, 6)):
        c = covariance[cols, cols]
        t_s.append(float(e[cols] @ np.linalg.solve(c, e[cols])))
    p_s = [float(chi2_dist.sf(x, 3)) for x in t_s]
    # the stand's angles that explain the readings best (the probe's true pose − read-back)
    delta, left = readback_error(model, theta, observed, covariance)
    p_rot = float(chi2_dist.sf(left, 3))
    delta_deg = _wrapped_deg(delta)
    acc_ok, mag_ok = p_s[0] >= 1e-3, p_s[1] >= 1e-3
    sensor: Literal["accelerometer", "magnetometer", "both"] = (
        "magnetometer" if acc_ok and not mag_ok else
        "accelerometer" if mag_ok and not acc_ok else "both"
    )
    sigma = sigmas(t, 6)
    z = (sigmas(t_s[0], 3), sigmas(t_s[1], 3))
    where = f"pose {pid}"
    cause: Cause
    if sensor == "magnetometer":
        cause = "magnetic"
        also = (
            f", or the stand's azimuth read-back was {abs(delta_deg[0]):.2f}° off"
            if p_rot >= EXPLAINED_P
            else ""
        )
        message = (
            f"{where}: the magnetometer disagrees with the other poses by {z[1]:.1f} σ while "
            f"the accelerometer agrees — a magnetic disturbance at this pose{also}"
        )
    elif p_rot >= EXPLAINED_P:
        cause = "read-back"
        message = (
            f"{where}: the {_sensor_words(sensor)} by {sigma:.1f} σ, as if "
            f"{_axis_words(delta_deg)} — the stand's read-back was likely wrong"
        )
    elif sensor == "accelerometer":
        cause = "accelerometer"
        message = (
            f"{where}: the accelerometer disagrees with the other poses by {z[0]:.1f} σ while "
            "the magnetometer agrees — the probe was likely knocked or vibrating during "
            "this pose"
        )
    else:
        cause = "disturbed"
        message = (
            f"{where}: both sensors disagree with the other poses by {sigma:.1f} σ in a way "
            "no error of the stand's angles explains — the probe likely moved during this "
            "pose or the field was disturbed"
        )
    return PoseFinding(
        pid, row, sensor, sigma, z, cause, tuple(float(x) for x in delta_deg), message
    )


def _sensor_words(sensor: str) -> str:
    if sensor == "both":
        return "accelerometer and the magnetometer disagree with the other poses"
    return f"{sensor} disagrees with the other poses"


# ---------------------------------------------------------------- the screening


def _fit(
    model: RawModel,
    theta0: NDArray,
    observed: NDArray,
    noise: PoseNoise,
    free: NDArray,
    noise_known: bool,
    rows: NDArray,
) -> Refinement:
    return refine(
        model.take(rows), theta0, observed[rows], noise.take(rows), free, noise_known
    )


TOO_MANY_RATIO = 5.0  # the least excluded pose's χ² against the kept poses' median
GROSS_REDUCED_CHI2 = 25.0  # above: the least-squares fit is wrecked; try a robust one too


def _slip_model(
    model: RawModel, free: NDArray, order: NDArray, slip_at: int | None
) -> tuple[RawModel, NDArray]:
    """The model with the poses from capture position ``slip_at`` on turned, and its free
    parameters."""
    if slip_at is None:
        return model, free
    after = np.zeros(len(model), bool)
    after[order[slip_at:]] = True
    return model.with_slip(after), np.concatenate([free, [True] * 3])


def _greedy(
    model: RawModel,
    r: Refinement,
    observed: NDArray,
    noise: PoseNoise,
    free: NDArray,
    noise_known: bool,
    order: NDArray,
    excluded: list[int],
    limit: int,
    false_alarm: float,
) -> tuple[list[int], int | None, Refinement, bool]:
    """From the fit ``r`` without ``excluded``: exclude a pose or add a turn in the seat,
    whichever is most significant, while one is and at most ``limit`` poses are out;
    returns what was left out, where the turn is (capture position), the last fit, and
    whether yet another explanation was wanted past the limit."""
    n = len(model)
    excluded = list(excluded)
    slip_at: int | None = None
    while True:
        rows = np.array([i for i in range(n) if i not in excluded])
        # p-values compared as logarithms: a gross fault underflows any p-value to 0
        t = deletion_statistics(r)
        log_p = np.where(np.isfinite(t), log_sf(np.nan_to_num(t), 6), np.nan)
        log_p += np.log(len(rows))
        best_pose = int(np.nanargmin(log_p)) if np.any(np.isfinite(log_p)) else None
        best = (log_p[best_pose], "pose", best_pose) if best_pose is not None else None
        if slip_at is None:
            kept_order = np.array([i for i in order if i not in excluded])
            local = {row: j for j, row in enumerate(rows)}
            stats, _ = change_point_statistics(
                model.take(rows), r, np.array([local[i] for i in kept_order])
            )
            candidates = int(np.sum(np.isfinite(stats)))
            if candidates:
                k = int(np.nanargmax(stats))
                p_slip = float(log_sf(stats[k], 3)) + np.log(candidates)
                # a turn must explain significantly more than leaving out the worst pose:
                # a fault near the end is one bad pose, not a turn of the last few
                worst = float(t[best_pose]) if best_pose is not None else 0.0
                better = stats[k] - worst > float(chi2_dist.isf(false_alarm, 3))
                if better and (best is None or p_slip < best[0]):
                    best = (p_slip, "slip", int(kept_order[k]))
        if best is None or not best[0] < np.log(false_alarm):
            return excluded, slip_at, r, False
        if best[1] == "pose" and len(excluded) >= limit:
            return excluded, slip_at, r, True
        if best[1] == "pose":
            excluded.append(int(rows[best[2]]))
        else:
            slip_at = int(np.flatnonzero(order == best[2])[0])
        if slip_at is not None:
            # a "turn" of fewer than two kept poses (or after fewer than two) is not one:
            # those poses are simply out
            kept = [i for i in order if i not in excluded]
            after = [i for i in kept if int(np.flatnonzero(order == i)[0]) >= slip_at]
            if len(after) < 2 or len(kept) - len(after) < 2:
                excluded += after if len(after) < 2 else [i for i in kept if i not in after]
                slip_at = None
        m, fr = _slip_model(model, free, order, slip_at)
        th = np.concatenate([r.theta[:N_PARAMS], r.theta[N_PARAMS:] if m.slip is not None
                             and len(r.theta) > N_PARAMS else np.zeros(m.n_params - N_PARAMS)])
        rows = np.array([i for i in range(n) if i not in excluded])
        r = _fit(m, th, observed, noise, fr, noise_known, rows)


def _penalised(path: tuple, n: int, alpha: float) -> float:
    """χ² of a path's final fit plus what its explanations cost: each excluded pose and
    a turn in the seat at the threshold it had to pass (a path that ran out of
    exclusions last)."""
    excluded, slip_at, r, too_many = path
    if too_many:
        return np.inf
    cost = len(excluded) * float(chi2_dist.isf(alpha / n, 6))
    if slip_at is not None:
        cost += float(chi2_dist.isf(alpha / n, 3))
    return r.chi2 + cost


def _far_out(
    model: RawModel,
    r: Refinement,
    observed: NDArray,
    noise: PoseNoise,
    free: NDArray,
    noise_known: bool,
    false_alarm: float,
    rounds: int = 10,
) -> list[int]:
    """The poses a robust fit (iteratively reweighted, Huber weights on each pose's
    whitened distance) puts beyond the per-pose threshold, worst first."""
    n = len(model)
    c = np.sqrt(float(chi2_dist.isf(0.01, 6)))
    theta = r.theta
    d = np.sqrt(np.sum(r.whitened_residuals**2, axis=1))
    for _ in range(rounds):
        w = np.minimum(1.0, c / np.maximum(d, 1e-12))
        scaled = PoseNoise(
            noise.acc_counts / np.sqrt(w)[:, None],
            noise.mag_counts / np.sqrt(w)[:, None],
            noise.stand_rad,
        )
        rr = refine(model, theta, observed, scaled, free, noise_known)
        theta = rr.theta
        e = model.predict(theta) - observed
        white = np.linalg.inv(np.linalg.cholesky(model.covariance(theta, noise)))
        d = np.sqrt(np.sum(np.einsum("nij,nj->ni", white, e) ** 2, axis=1))
    limit = float(chi2_dist.isf(false_alarm / n, 6))
    far = np.flatnonzero(d**2 > limit)
    return [int(i) for i in far[np.argsort(-d[far])]]


def screen(
    model: RawModel,
    theta0: NDArray,
    observed: NDArray,
    pose_ids: Sequence[str],
    noise: PoseNoise | None,
    free: NDArray[np.bool_],
    *,
    order: NDArray | None = None,
    false_alarm: float = DEFAULT_FALSE_ALARM,
    max_excluded: int | None = None,
) -> Screening:
    """Fit, find every inconsistent pose and a change point, explain each, gate on χ².

    ``observed`` (n, 6) raw readings; ``noise`` None: estimated from the residuals;
    ``order`` the capture order of the rows (default: row order); ``max_excluded``
    (default n // 4, at least 2) how many poses may be excluded (``too_many`` says more
    were out: the data as a whole cannot be trusted).
    """
    n = len(model)
    order = np.arange(n) if order is None else np.asarray(order)
    limit = max(2, n // 4) if max_excluded is None else max_excluded
    noise_known = noise is not None
    estimated = None
    if noise is None:
        estimated = estimate_noise(model, theta0, observed, free)
        noise = PoseNoise.of(n, estimated[0], estimated[1])
    theta = np.asarray(theta0, float)
    first = _fit(model, theta, observed, noise, free, noise_known, np.arange(n))
    paths = [_greedy(model, first, observed, noise, free, noise_known, order, [], limit,
                     false_alarm)]
    if first.chi2 / max(first.dof, 1) > GROSS_REDUCED_CHI2:
        # a gross fault wrecks the least-squares fit and every statistic linearised about
        # it: start again from a robust fit, without the poses it puts far out
        far = _far_out(model, first, observed, noise, free, noise_known, false_alarm)
        if far and len(far) <= limit:
            start = _fit(model, first.theta, observed, noise, free, noise_known,
                         np.array([i for i in range(n) if i not in far]))
            paths.append(_greedy(model, start, observed, noise, free, noise_known, order,
                                 far, limit, false_alarm))
    best = min(paths, key=lambda p: _penalised(p, n, false_alarm))
    if not np.isfinite(_penalised(best, n, false_alarm)):
        best = paths[0]
    excluded, slip_at, r, too_many = best
    theta = r.theta
    m, fr = _slip_model(model, free, order, slip_at)
    rows = np.array([i for i in range(n) if i not in excluded])
    # let back in what the final fit predicts within the noise
    readmit = [
        i for i in excluded
        if chi2_dist.sf(_prediction(m, r, observed, noise, fr, i)[2], 6) * n >= false_alarm
    ]
    if readmit:
        excluded = [i for i in excluded if i not in readmit]
        rows = np.array([i for i in range(n) if i not in excluded])
        r = _fit(m, theta, observed, noise, fr, noise_known, rows)
        theta = r.theta
    findings = []
    for i in sorted(excluded, key=lambda i: int(np.flatnonzero(order == i)[0])):
        e, cov, _ = _prediction(m, r, observed, noise, fr, i)
        one = m.take(np.array([i]))
        findings.append(diagnose(str(pose_ids[i]), i, e, cov, one, r.theta, observed[i]))
    change = None
    if slip_at is not None:
        change = _change_point(m, r, order, slip_at, pose_ids)
    gate = median = limit_median = None
    if noise_known:
        gate = float(chi2_dist.isf(false_alarm, r.dof))
        t = deletion_statistics(r)
        t = t[np.isfinite(t)]
        if len(t):
            median = float(np.sort(t)[(len(t) + 1) // 2 - 1])
            limit_median = median_limit(len(t), 6, false_alarm)
    if too_many and not excluded:
        too_many = False  # every pose was let back in: the χ² and median gates speak
    if too_many and median is not None and excluded:
        # out of exclusions: many bad poses stand out from the rest by far; noise larger
        # than the captures say lifts every pose alike (then the median gate speaks)
        least = min(_prediction(m, r, observed, noise, fr, i)[2] for i in excluded)
        too_many = least > TOO_MANY_RATIO * median
    return Screening(
        refinement=r,
        model=m.take(rows),
        retained=rows,
        findings=tuple(findings),
        change_point=change,
        noise=noise,
        noise_known=noise_known,
        false_alarm=false_alarm,
        chi2_limit=gate,
        estimated_sigma_counts=estimated,
        median_chi2=median,
        median_limit=limit_median,
        too_many=too_many,
        order=order,
    )


def _prediction(
    model: RawModel,
    r: Refinement,
    observed: NDArray,
    noise: PoseNoise,
    free: NDArray,
    row: int,
) -> tuple[NDArray, NDArray, float]:
    """The residual of a pose the fit did not use (observed − predicted), its covariance
    (the pose's noise and the fit's uncertainty) and its χ²."""
    one = model.take(np.array([row]))
    e = observed[row] - one.predict(r.theta)[0]
    jac = one.jacobian(r.theta)[0][:, free]
    cov = one.covariance(r.theta, noise.take(np.array([row])))[0]
    cov = cov + jac @ r.covariance[np.ix_(free, free)] @ jac.T
    return e, cov, float(e @ np.linalg.solve(cov, e))


def _change_point(
    model: RawModel, r: Refinement, order: NDArray, at: int, pose_ids: Sequence[str]
) -> ChangePoint:
    from calib.refine import SLIP_PARAMS

    turn = r.theta[SLIP_PARAMS]
    cov = r.covariance[SLIP_PARAMS, SLIP_PARAMS]
    t = float(turn @ np.linalg.solve(cov, turn))
    sigma = sigmas(t, 3)
    before, after = str(pose_ids[order[at - 1]]), str(pose_ids[order[at]])
    deg = tuple(float(x) for x in np.degrees(turn))
    angle = float(np.linalg.norm(deg))
    message = (
        f"the probe turned {angle:.2f}° in its seat between poses {before} and {after} "
        f"(the {len(order) - at} poses from {after} on disagree with those before by "
        f"{sigma:.1f} σ): reseat the probe and calibrate it again"
    )
    return ChangePoint(before, after, len(order) - at, deg, sigma, message)  # type: ignore[arg-type]


# ---------------------------------------------------------------- the stand's geometry

# what each geometry term is, in the operator's words (value in degrees or ppm)
_GEOMETRY_WORDS = (
    "the inclination axis {:+.3f}° off perpendicular to the azimuth axis",
    "the toolface axis {:+.3f}° off perpendicular to the inclination axis",
    "the azimuth encoder's scale {:+.0f} ppm off",
    "the inclination encoder's scale {:+.0f} ppm off",
    "the toolface encoder's scale {:+.0f} ppm off",
)


@dataclass(frozen=True, eq=False)
class StandFinding:
    """The stand's geometry as a probe's captures show it, against the geometry the fit
    held (the station's qualification, or the ideal stand)."""

    estimate: NDArray[np.float64]  # (5) calib.stand's vector: radians, fractions
    held: NDArray[np.float64]  # (5)
    covariance: NDArray[np.float64]  # (5, 5) of estimate − held (both uncertainties)
    statistic: float  # the difference's Wald χ² (5 degrees of freedom)
    false_alarm: float
    refinement: Refinement  # the fit with the geometry free
    chi2_limit: float  # that fit's χ² gate
    qualified: bool  # the held geometry is a qualification's

    @property
    def sigma(self) -> float:
        return float(sigmas(self.statistic, len(self.estimate)))

    @property
    def significant(self) -> bool:
        return bool(chi2_dist.sf(self.statistic, len(self.estimate)) < self.false_alarm)

    @property
    def fits(self) -> bool:
        """The captures fit within their noise once the geometry is free."""
        return self.refinement.chi2 <= self.chi2_limit

    def cost(self) -> float:
        """χ² of the fit plus what the five terms cost (as calib.consistency's paths)."""
        return self.refinement.chi2 + float(chi2_dist.isf(self.false_alarm, len(self.estimate)))

    def terms(self) -> list[str]:
        """The terms that differ (beyond 3 σ), the largest first, in words."""
        d = self.estimate - self.held
        se = np.sqrt(np.diag(self.covariance))
        z = np.abs(d) / np.where(se > 0, se, np.inf)
        shown = np.where(np.arange(len(d)) < 2, np.degrees(d), 1e6 * d)
        out = [(z[k], _GEOMETRY_WORDS[k].format(shown[k])) for k in range(len(d)) if z[k] > 3]
        return [text for _, text in sorted(out, reverse=True)]

    @property
    def message(self) -> str:
        terms = self.terms() or ["its geometry"]
        against = "its qualification" if self.qualified else "the ideal stand the fit assumes"
        return (
            f"the stand no longer matches its qualification: its captures show "
            f"{', '.join(terms)} (against {against}, {self.sigma:.1f} σ) — "
            "qualify the station (rig qualify), then calibrate the probe again"
            if self.qualified else
            f"the stand is not the ideal stand the fit assumes (no qualification applied): "
            f"its captures show {', '.join(terms)} ({self.sigma:.1f} σ) — qualify the "
            "station (rig qualify), then calibrate the probe again"
        )

    def to_dict(self) -> dict[str, Any]:
        se = np.sqrt(np.diag(self.covariance))
        return {
            "estimate": StandGeometry.of_vector(self.estimate).to_dict(),
            "held": StandGeometry.of_vector(self.held).to_dict(),
            "difference_se": StandGeometry.of_vector(se).to_dict(),
            "sigma": self.sigma,
            "significant": self.significant,
            "chi2": self.refinement.chi2,
            "chi2_limit": self.chi2_limit,
            "qualified": self.qualified,
        }


MAX_GEOMETRY_CONDITION = 1e5  # beyond: these poses do not determine the stand's geometry


def stand_geometry_test(
    model: RawModel,
    theta: NDArray,
    observed: NDArray,
    noise: PoseNoise,
    free: NDArray,
    rows: NDArray,
    held_covariance: NDArray | None = None,
    false_alarm: float = DEFAULT_FALSE_ALARM,
    qualified: bool = False,
) -> StandFinding | None:
    """The fit of ``rows`` with the stand's geometry free as well (from ``theta``, 27), its
    geometry against the one ``model`` holds (with that one's ``held_covariance``); None
    when these poses do not determine the geometry (or the fit fails)."""
    free_model = replace(model, fit_geometry=True)
    held = np.asarray(model.geometry, float)
    th = np.concatenate([np.asarray(theta, float)[:N_PARAMS], held])
    fr = np.concatenate([np.asarray(free, bool)[:N_PARAMS], np.ones(len(held), bool)])
    try:
        r = _fit(free_model, th, observed, noise, fr, True, rows)
    except (CalibrationError, np.linalg.LinAlgError):
        return None
    if not np.isfinite(r.condition_number) or r.condition_number > MAX_GEOMETRY_CONDITION:
        return None
    g = free_model.geometry_params
    d = r.theta[g] - held
    cov = r.covariance[g, g] + (0.0 if held_covariance is None else held_covariance)
    try:
        t = float(d @ np.linalg.solve(cov, d))
    except np.linalg.LinAlgError:
        return None
    return StandFinding(
        r.theta[g], held, cov, t, false_alarm, r, float(chi2_dist.isf(false_alarm, r.dof)),
        qualified,
    )



def screening_cost(s: Screening) -> float:
    """A screening's χ² plus what its explanations cost (``_penalised``'s terms)."""
    if s.too_many:
        return np.inf
    n = len(s.noise.acc_counts)
    cost = len(s.findings) * float(chi2_dist.isf(s.false_alarm / n, 6))
    if s.change_point is not None:
        cost += float(chi2_dist.isf(s.false_alarm / n, 3))
    return s.refinement.chi2 + cost
