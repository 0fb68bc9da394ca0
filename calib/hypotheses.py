"""What else could explain captures that do not fit: alternatives with a few more
parameters, each tested on the fit of every pose against the poses' noise.

Each alternative is a few columns ``X`` more in the joint model (calib.refine) — how the
readings would move were it true. Its score statistic on the fit ``r`` without it,
``t = xᵀ·M⁻¹·x`` with ``x = Xᵀ(I − H)·w`` and ``M = Xᵀ(I − H)·X`` in whitened units (H the
fit's hat matrix, w its residuals), is χ² with as many degrees of freedom as columns when
the alternative is false, and is the χ² it would take off the fit when it is true (exactly
for a linear model): so alternatives and the screening's explanations (calib.consistency)
are compared on one scale, the χ² each leaves plus the price of its parameters at the
false-alarm probability.

The stand's geometry (five terms, calib.stand) is fitted rather than scored, since a
qualification's covariance comes with it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames, stand
from calib.consistency import DEFAULT_FALSE_ALARM, fit_rows
from calib.diagnosis import sigmas
from calib.distributions import chi2 as chi2_dist
from calib.errors import CalibrationError
from calib.refine import N_PARAMS, PoseNoise, RawModel, Refinement, refine
from calib.stand import StandGeometry


@dataclass(frozen=True, eq=False)
class Score:
    """The score test of a few more parameters against a fit: the statistic (χ² with
    ``dof`` degrees of freedom when they are zero), their estimate and its covariance
    (raw units: counts per column unit), to first order."""

    statistic: float
    dof: int
    estimate: NDArray[np.float64]
    covariance: NDArray[np.float64]
    candidates: int = 1  # where it was the best of several (a change point): Bonferroni

    def price(self, false_alarm: float) -> float:
        """What its parameters cost: the χ² they must take off to pass the test."""
        return float(chi2_dist.isf(false_alarm / self.candidates, self.dof))

    def significant(self, false_alarm: float) -> bool:
        return self.statistic > self.price(false_alarm)


def whitened(r: Refinement, x: NDArray) -> NDArray[np.float64]:
    """Columns ``x`` (n, 6, k) of raw readings in the fit's whitened units."""
    return np.linalg.inv(np.linalg.cholesky(r.pose_covariance)) @ x


def score(r: Refinement, x: NDArray) -> Score | None:
    """The score test of the columns ``x`` (n, 6, k: how each pose's raw readings move
    per unit of each new parameter) against the fit ``r`` of the same rows; None when
    the columns are (nearly) within the fit's own (the poses cannot tell them)."""
    xw = whitened(r, x)
    u, w = r.hat_basis, r.whitened_residuals
    xu = np.einsum("nik,nip->kp", xw, u)
    xr = np.einsum("nik,ni->k", xw, w) - xu @ np.einsum("nip,ni->p", u, w)
    m = np.einsum("nik,nil->kl", xw, xw) - xu @ xu.T
    if not np.all(np.isfinite(m)) or np.linalg.cond(m) > 1e12:
        return None
    cov = np.linalg.inv(m)
    # the residuals are predicted − observed: the parameters that fit them undo them
    return Score(float(xr @ cov @ xr), x.shape[2], -cov @ xr, cov)


def fit_with(
    model: RawModel, theta: NDArray, observed: NDArray, noise: PoseNoise, free: NDArray,
    columns: Any, rounds: int = 4,
) -> float:
    """The χ² of the fit of every pose with the columns' parameters as well: by turns,
    the calibration refitted to the readings less what the parameters explain, and the
    parameters' score on that fit added (``columns(theta)`` gives the columns at a fit; the
    score is exact for a linear model, so a few turns converge)."""
    delta: NDArray | None = None
    th = np.asarray(theta, float)
    chi2 = np.inf
    for _ in range(rounds):
        x = columns(th)
        corrected = observed if delta is None else observed - x @ delta
        try:
            r = refine(model, th, corrected, noise, free, True)
        except CalibrationError:
            return chi2
        found = score(r, columns(r.theta))
        if found is None:
            return r.chi2
        th = r.theta
        delta = found.estimate if delta is None else delta + found.estimate
        chi2 = r.chi2 - found.statistic
    return float(chi2)


def temperature_columns(temperature_c: ArrayLike) -> NDArray[np.float64] | None:
    """Each reading's bias changing linearly with the probe's temperature (°C from the
    tour's mean): (n, 6, 6); None without a spread of temperatures."""
    t = np.asarray(temperature_c, float)
    if not np.ptp(t) > 0:
        return None
    return (t - t.mean())[:, None, None] * np.eye(6)


def temperature_statistic(r: Refinement, temperature_c: ArrayLike) -> tuple[float, int]:
    """Do the residuals follow the probe's temperature? The score statistic of six more
    parameters — each reading's bias changing linearly with the temperature of its pose
    (°C from the tour's mean) — against the fit ``r`` (its rows' temperatures given):
    χ²(6) when they do not follow it; and its degrees of freedom (0: no temperature
    spread to test)."""
    x = temperature_columns(temperature_c)
    found = None if x is None else score(r, x)
    return (0.0, 0) if found is None else (found.statistic, found.dof)


def nonlinear_columns(model: RawModel, theta: NDArray) -> NDArray[np.float64]:
    """Each accelerometer output off by a term in the square of its own reading (the
    predicted counts from its bias, per 10⁴ counts): (n, 6, 3)."""
    u = (model.predict(theta)[:, :3] - theta[9:12]) / 1e4
    x = np.zeros((len(model), 6, 3))
    x[:, range(3), range(3)] = u**2
    return x


def fixture_columns(model: RawModel, theta: NDArray) -> NDArray[np.float64]:
    """A field fixed to the cradle (the frame the toolface axis turns in: it turns with
    azimuth and inclination, not with toolface), across the tool axis, in the magnetometer's
    counts per unit field: (n, 6, 2). Along the axis it is the probe's own bias."""
    rx = np.swapaxes(frames.rot_x(model.poses_rad[:, 2]), 1, 2)  # Rx(T)ᵀ
    wm = np.linalg.inv(theta[12:21].reshape(3, 3))
    x = np.zeros((len(model), 6, 2))
    x[:, 3:6, :] = (wm @ rx)[:, :, 1:3]
    return x


# a symmetric, traceless gradient of a field (curl- and divergence-free): five shapes
_GRADIENTS = np.array([
    [[1, 0, 0], [0, -1, 0], [0, 0, 0]],
    [[1, 0, 0], [0, 0, 0], [0, 0, -1]],
    [[0, 1, 0], [1, 0, 0], [0, 0, 0]],
    [[0, 0, 1], [0, 0, 0], [1, 0, 0]],
    [[0, 0, 0], [0, 0, 1], [0, 1, 0]],
], float)


def gradient_columns(model: RawModel, theta: NDArray) -> NDArray[np.float64]:
    """A field that changes across the space the magnetometer moves through as the stand
    turns it (a magnetised object near the stand: its field's gradient, the magnetometer
    off the stand's centre along the probe): B = G·p in the world, p = R·x̂, seen as
    Rᵀ·G·R·x̂ — five columns of a symmetric traceless G, in counts per unit field:
    (n, 6, 5). A uniform field is the site's field turned and scaled: no test."""
    r = stand.rotation(np.degrees(model.poses_rad), model.geometry,
                       *np.degrees([theta[25], theta[26]]))
    wm = np.linalg.inv(theta[12:21].reshape(3, 3))
    seen = np.einsum("nji,kjl,nl->nki", r, _GRADIENTS, r[:, :, 0])  # Rᵀ·G_k·R·x̂
    x = np.zeros((len(model), 6, 5))
    x[:, 3:6, :] = np.swapaxes(seen @ wm.T, 1, 2)
    return x


def jump_score(r: Refinement, order: NDArray) -> tuple[Score | None, int | None]:
    """The magnetometer's bias stepping before one pose of the capture order (the probe's
    magnetisation changed): the best candidate's score (three parameters, Bonferroni over
    the candidates, each with at least two poses on either side) and its position in
    ``order`` (the rows of ``r`` in capture order)."""
    n = len(order)
    best: tuple[Score, int] | None = None
    x_all = np.zeros((n, 6, 3))
    x_all[:, 3:6, :] = np.eye(3)
    xw = whitened(r, x_all)[order]
    u = r.hat_basis[order]
    w = r.whitened_residuals[order]

    def tail_sums(a: NDArray) -> NDArray:  # over the poses from the k-th on, for every k
        return np.cumsum(a[::-1], axis=0)[::-1]

    xu = tail_sums(np.swapaxes(xw, 1, 2) @ u)
    xr = tail_sums(np.einsum("nik,ni->nk", xw, w)) - xu @ np.einsum("nip,ni->p", u, w)
    m = tail_sums(np.swapaxes(xw, 1, 2) @ xw) - xu @ np.swapaxes(xu, 1, 2)
    ks = [k for k in range(2, n - 1) if np.linalg.cond(m[k]) < 1e12]
    for k in ks:
        cov = np.linalg.inv(m[k])
        t = float(xr[k] @ cov @ xr[k])
        if best is None or t > best[0].statistic:
            best = (Score(t, 3, -cov @ xr[k], cov, len(ks)), k)
    return (None, None) if best is None else best


def sensor_chi2(r: Refinement) -> tuple[tuple[float, int], tuple[float, int]]:
    """Each sensor's χ² alone and its degrees of freedom (its readings less the
    parameters it determines: its own twelve, and the dip and the azimuth zero for the
    magnetometer)."""
    n = len(r.whitened_residuals)
    n_acc = int(np.sum(r.free[:12]))
    n_mag = int(np.sum(r.free[:N_PARAMS])) - n_acc
    dof = (max(3 * n - n_acc, 1), max(3 * n - n_mag, 1))
    return ((r.reduced_chi2[0] * dof[0], dof[0]), (r.reduced_chi2[1] * dof[1], dof[1]))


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
        r = fit_rows(free_model, th, observed, noise, fr, True, rows)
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
