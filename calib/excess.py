"""What the fit's covariance carries beyond the captures' stated noise: noise the capture
windows cannot see, and the probe's warm-up during the tour.

**Noise the windows cannot see** (a stand that sways slower than a window, 1/f noise): it
moves a window's mean without showing in its samples, so every pose scatters more than
its standard error says, alike. ``estimate_excess`` finds, per sensor, the variance τ²
that added to every reading makes the fit's χ² what its degrees of freedom expect
(Paule–Mandel: ``Σ eᵀ(C + τ²I)⁻¹e = ν`` for each sensor's readings, the fit repeated with
the new noise), and its 68 % interval from the χ² distribution of that sum (the values
of τ² at which the sum is the 16 % and 84 % points of χ²(ν)). The fit with τ added is
then the fit of record: its covariance carries the excess, and so does every validation
reading's uncertainty (the same stand, the same time).

**The warm-up**: a probe whose temperature moves during the tour drifts; a fit without a
drift term absorbs part of it into the coefficients and is right for the probe at one
temperature of the tour only. ``warm_up`` estimates each reading's bias drift (counts
per °C, the score of calib.hypotheses on the fit) and adds to the covariance what it
leaves unknown about the probe anywhere in the tour's range of temperatures: what the
drift pulled into the coefficients, ``B·δ`` (B the fit's response to the drift's
columns), and the bias' own change ``δ·(T − T̄)`` for T uniform over the range — with
the drift's second moment ``μμᵀ + Σ`` of its estimate against a prior of what probes drift
(``DRIFT_PRIOR_MG_PER_C``, ``DRIFT_PRIOR_NT_PER_C``, 1σ per axis; μ, Σ the posterior's
mean and covariance): a drift the poses resolve counts as measured, with its uncertainty;
one a short tour over a few tenths of a degree cannot resolve counts as such probes
drift, over that short range.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.consistency import fit_rows
from calib.diagnosis import sigmas
from calib.distributions import chi2 as chi2_dist
from calib.hypotheses import score, sensor_chi2, temperature_columns, whitened
from calib.refine import N_PARAMS, PoseNoise, RawModel, Refinement

# scipy is imported by the functions that use it: importing it costs every rig process ~0.7 s

SENSORS = ("accelerometer", "magnetometer")
# Beyond this ratio of the readings' scatter to their stated noise the captures are not
# taken for noisy ones: the stand or the probe shakes (refused, naming vibration).
MAX_EXCESS_RATIO = 4.0
# A bias drift a probe has before its captures tell (1σ per axis): twice the typical MEMS
# accelerometer's and fluxgate's (calib.synthetic.DriftBounds: 0.05 mg/°C, 5 nT/°C)
DRIFT_PRIOR_MG_PER_C = 0.1
DRIFT_PRIOR_NT_PER_C = 10.0
NORMALISED_FIELD_UT = 50.0  # the field a normalised fit is taken to be in, for the prior


@dataclass(frozen=True, eq=False)
class ExcessVariance:
    """Per sensor the noise added to every reading (1σ, counts) and its 68 % interval; the
    ratio of each sensor's readings' scatter to their stated noise; the fit before."""

    sigma_counts: tuple[float, float]
    interval_counts: tuple[tuple[float, float], tuple[float, float]]
    ratio: tuple[float, float]
    chi2: float  # of the fit at the stated noise
    dof: int
    noise: PoseNoise  # the stated noise with the excess added (every row)

    @property
    def birge_ratio(self) -> float:
        """√(χ²/ν) of the fit at the stated noise."""
        return float(np.sqrt(self.chi2 / max(self.dof, 1)))

    @property
    def applied(self) -> bool:
        return any(s > 0 for s in self.sigma_counts)

    def to_dict(self) -> dict[str, Any]:
        return {
            "applied": self.applied,
            "sigma_counts": dict(zip(SENSORS, self.sigma_counts, strict=True)),
            "interval_68_counts": {s: list(i) for s, i in
                                   zip(SENSORS, self.interval_counts, strict=True)},
            "ratio": dict(zip(SENSORS, self.ratio, strict=True)),
            "birge_ratio": self.birge_ratio,
            "chi2": self.chi2,
            "dof": self.dof,
        }


def _sensor_sum(e: NDArray, cov: NDArray) -> tuple[NDArray, NDArray]:
    """Per pose the eigenvalues of a sensor's 3×3 covariance and the squared projections
    of its residuals on their vectors: Σ proj/(λ + τ²) is eᵀ(C + τ²I)⁻¹e."""
    lam, vec = np.linalg.eigh(cov)
    return lam, np.einsum("nij,ni->nj", vec, e) ** 2


def _tau2(lam: NDArray, proj: NDArray, target: float) -> float:
    """τ² ≥ 0 with Σ proj/(λ + τ²) = target (0 when the sum is below it already)."""
    from scipy.optimize import brentq

    def f(t2: float) -> float:
        return float(np.sum(proj / (lam + t2))) - target

    if f(0.0) <= 0:
        return 0.0
    hi = float(np.max(lam)) + 1.0
    while f(hi) > 0:
        hi *= 4.0
    return float(brentq(f, 0.0, hi, xtol=1e-12 * hi))


def estimate_excess(
    model: RawModel, theta: NDArray, observed: NDArray, noise: PoseNoise, free: NDArray,
    rows: NDArray, rounds: int = 3,
) -> tuple[ExcessVariance, Refinement]:
    """The excess variance of each sensor on the fit of ``rows`` (from ``theta``), and the
    fit with it added to the noise."""
    r = fit_rows(model, theta, observed, noise, free, True, rows)
    chi2, dof = r.chi2, r.dof
    part = model.take(rows)
    stated = noise.take(rows)
    tau2 = np.zeros(2)
    lam_proj: list[tuple[NDArray, NDArray]] = []
    for _ in range(rounds):
        e = part.predict(r.theta) - observed[rows]
        cov = part.covariance(r.theta, stated)
        dofs = [d for _, d in sensor_chi2(r)]
        lam_proj = [_sensor_sum(e[:, c], cov[:, c, c]) for c in (slice(0, 3), slice(3, 6))]
        tau2 = np.array([_tau2(lam, proj, d) for (lam, proj), d in zip(lam_proj, dofs,
                                                                       strict=True)])
        r = fit_rows(model, r.theta, observed, _with_excess(noise, tau2), free, True, rows)
    dofs = [d for _, d in sensor_chi2(r)]
    interval = tuple(
        (float(np.sqrt(_tau2(lam, proj, chi2_dist.ppf(0.84, d)))),
         float(np.sqrt(_tau2(lam, proj, chi2_dist.ppf(0.16, d)))))
        for (lam, proj), d in zip(lam_proj, dofs, strict=True)
    )
    ratio = tuple(
        float(np.sqrt(1.0 + t2 / np.mean(s**2)))
        for t2, s in zip(tau2, (stated.acc_counts, stated.mag_counts), strict=True)
    )
    found = ExcessVariance(
        (float(np.sqrt(tau2[0])), float(np.sqrt(tau2[1]))), interval,  # type: ignore[arg-type]
        ratio, chi2, dof, _with_excess(noise, tau2),  # type: ignore[arg-type]
    )
    return found, r


def _with_excess(noise: PoseNoise, tau2: NDArray) -> PoseNoise:
    return PoseNoise(np.sqrt(noise.acc_counts**2 + tau2[0]),
                     np.sqrt(noise.mag_counts**2 + tau2[1]), noise.stand_rad)


@dataclass(frozen=True, eq=False)
class WarmUp:
    """The probe's drift over the tour and what it adds to the fit's covariance."""

    span_c: float
    drift_counts_per_c: NDArray[np.float64]  # (6) each reading's bias, per °C
    drift_covariance: NDArray[np.float64]  # (6, 6)
    statistic: float  # its score, χ²(6) when the probe does not drift
    covariance: NDArray[np.float64]  # (27, 27): the part it adds

    def to_dict(self) -> dict[str, Any]:
        se = np.sqrt(np.diag(self.drift_covariance))
        return {
            "span_c": self.span_c,
            "drift_counts_per_c": {"accelerometer": self.drift_counts_per_c[:3].tolist(),
                                   "magnetometer": self.drift_counts_per_c[3:].tolist()},
            "drift_se_counts_per_c": {"accelerometer": se[:3].tolist(),
                                      "magnetometer": se[3:].tolist()},
            "chi2": self.statistic,
            "sigma": float(sigmas(self.statistic, 6)),
        }


def drift_prior_counts_per_c(theta: NDArray, total_field: float) -> NDArray[np.float64]:
    """1σ of a probe's bias drift per reading before its captures say anything (counts per
    °C): ``DRIFT_PRIOR_MG_PER_C`` and ``DRIFT_PRIOR_NT_PER_C`` through the fitted
    sensitivities (a normalised field taken as ``NORMALISED_FIELD_UT``)."""
    k_acc = float(np.cbrt(abs(np.linalg.det(np.linalg.inv(theta[0:9].reshape(3, 3))))))
    k_mag = float(np.cbrt(abs(np.linalg.det(np.linalg.inv(theta[12:21].reshape(3, 3))))))
    per_ut = k_mag / NORMALISED_FIELD_UT if total_field == 1.0 else k_mag
    return np.repeat([DRIFT_PRIOR_MG_PER_C * 1e-3 * k_acc,
                      DRIFT_PRIOR_NT_PER_C * 1e-3 * per_ut], 3)


def warm_up(
    r: Refinement, temperature_c: ArrayLike, prior_counts_per_c: ArrayLike
) -> WarmUp | None:
    """The drift of the fit ``r``'s readings with the temperatures of its rows, and the
    covariance it adds (None without a spread of temperatures, or when the poses cannot
    tell a drift from the calibration). The drift is estimated against a prior of
    ``prior_counts_per_c`` (1σ per reading): a tour over a few tenths of a degree cannot
    resolve a drift, and then the drift is what such probes do, not what the poses could
    not exclude."""
    t = np.asarray(temperature_c, float)
    x = temperature_columns(t)
    found = None if x is None else score(r, x)
    if found is None or x is None:
        return None
    precision = np.linalg.inv(found.covariance)
    posterior = np.linalg.inv(precision + np.diag(1.0 / np.asarray(prior_counts_per_c) ** 2))
    mean = posterior @ precision @ found.estimate
    m = len(t)
    jac = r.whitened_jacobian.reshape(6 * m, -1)
    xw = whitened(r, x).reshape(6 * m, 6)
    response = np.zeros((len(r.free), 6))
    response[np.flatnonzero(r.free)] = np.linalg.lstsq(jac, xw, rcond=None)[0]
    b = response[:N_PARAMS]
    p = np.zeros((N_PARAMS, 6))
    p[range(9, 12), range(3)] = 1.0  # the accelerometer's biases
    p[range(21, 24), range(3, 6)] = 1.0
    d = np.outer(mean, mean) + posterior  # the drift's second moment, its uncertainty in it
    lo, hi = float(t.min()), float(t.max())
    e1 = (lo + hi) / 2.0 - float(t.mean())
    e2 = (hi - lo) ** 2 / 12.0 + e1**2
    part = b @ d @ b.T + e2 * (p @ d @ p.T) - e1 * (b @ d @ p.T + p @ d @ b.T)
    return WarmUp(hi - lo, mean, posterior, found.statistic, (part + part.T) / 2.0)
