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
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.diagnosis import PoseFinding, diagnose, log_sf, sigmas
from calib.distributions import binom
from calib.distributions import chi2 as chi2_dist
from calib.refine import N_PARAMS, PoseNoise, RawModel, Refinement, refine

# scipy is imported by the functions that use it: importing it costs every rig process ~0.7 s

DEFAULT_FALSE_ALARM = 1e-4
# Below this no estimated noise is believed: the mean of 100,000 INTEGER16 samples.
NOISE_FLOOR_COUNTS = 1e-3
MAD_TO_SIGMA = 1.4826
SENSORS = ("accelerometer", "magnetometer")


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
    from scipy.optimize import brentq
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


# ---------------------------------------------------------------- the screening


def fit_rows(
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
        r = fit_rows(m, th, observed, noise, fr, noise_known, rows)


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
    first = fit_rows(model, theta, observed, noise, free, noise_known, np.arange(n))
    paths = [_greedy(model, first, observed, noise, free, noise_known, order, [], limit,
                     false_alarm)]
    if first.chi2 / max(first.dof, 1) > GROSS_REDUCED_CHI2:
        # a gross fault wrecks the least-squares fit and every statistic linearised about
        # it: start again from a robust fit, without the poses it puts far out
        far = _far_out(model, first, observed, noise, free, noise_known, false_alarm)
        if far and len(far) <= limit:
            start = fit_rows(model, first.theta, observed, noise, free, noise_known,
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
        r = fit_rows(m, theta, observed, noise, fr, noise_known, rows)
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



def screening_cost(s: Screening) -> float:
    """A screening's χ² plus what its explanations cost (``_penalised``'s terms)."""
    if s.too_many:
        return np.inf
    n = len(s.noise.acc_counts)
    cost = len(s.findings) * float(chi2_dist.isf(s.false_alarm / n, 6))
    if s.change_point is not None:
        cost += float(chi2_dist.isf(s.false_alarm / n, 3))
    return s.refinement.chi2 + cost
