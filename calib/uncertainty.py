"""Uncertainty in the verdict: expanded uncertainties of the verification errors, the
decision rule, and the chance that the calibrated probe exceeds a limit anywhere.

The error of a verification quantity at a validation pose (INC, TF, AZ, |G|, |B|, dip)
is a function of the fit's parameters θ (the coefficients, the dip, the stand's offsets
that correct the read-back), of the pose's averaged raw readings and of the stand's true
angles. Its standard uncertainty ``u`` combines, to first order (GUM), the fit's
covariance of θ, the validation capture's own noise (std / √samples per reading) and
the stand's repeatability (per axis and move); the expanded uncertainty is ``U = k·u``
with k = 2 (about 95 %).

Decision rules (after ISO 14253-1 and JCGM 106, for a tolerance ±L):

- ``"simple"``: conforms when ``|error| ≤ L`` (shared risk: the uncertainty is reported
  but does not move the acceptance limit);
- ``"guarded"``: conforms only when ``|error| + U ≤ L`` (the acceptance zone shrunk by U:
  conformance proven at about 97.5 %, one-sided; a good probe may be rejected, a bad one
  is rarely accepted).

``exceedance`` answers a different question: given the fit's covariance alone, how
likely is it that the calibrated probe's error exceeds each limit somewhere in the whole
orientation space, not only at the validation poses? With δ ~ N(0, Σ) the coefficients'
estimation error, the error at orientation q is ``G(q)·δ`` (G the gradient of the
calibrated angle with respect to the 24 coefficients); the probability that
``max_q |G(q)·δ| > L`` over a dense grid is estimated by Monte Carlo draws of δ, and
bounded above by the union bound ``Σ_q 2·Φ(−L/σ_q)``; the bound is reported when too few
draws exceed the limit to estimate it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames, stand
from calib.distributions import norm
from calib.errors import InputDataError
from calib.refine import (
    AZIMUTH_ZERO_PARAM,
    DIP_PARAM,
    INCLINATION_ZERO_PARAM,
    N_PARAMS,
    PARAMETER_NAMES,
    RawModel,
)
from calib.seat import as_seat
from calib.stand import N_GEOMETRY, StandGeometry

COVERAGE_FACTOR = 2.0
DECISION_RULES = ("simple", "guarded")
Decision = Literal["simple", "guarded"]
MIN_EXCEEDING_DRAWS = 20  # fewer: report the union bound instead of the estimate


# The parts of a fit's covariance (``fit.covariance.parts``) beyond what the captures'
# stated noise gives, and the words each source of U is named by
COVARIANCE_PARTS = ("vibration", "warm-up")
SOURCE_WORDS = {
    "fit": "the fit's covariance",
    "vibration": "vibration (noise slower than a capture window)",
    "warm-up": "the probe's warm-up during the tour",
    "validation": "the validation captures' noise",
    "stand": "the stand's repeatability",
}


@dataclass(frozen=True, eq=False)
class FitState:
    """The parameters of a fit (27, calib.refine) and their covariance (27×27; zero
    where a parameter was held or no covariance is known)."""

    theta: NDArray[np.float64]
    covariance: NDArray[np.float64]
    total_field: float
    has_covariance: bool
    # the seat the coefficients were fitted in (``fit.seat``): the probe sat at
    # R(read-back)·seat, its coefficients are against its housing; None: against the stand
    seat: NDArray[np.float64] | None = None
    # the stand's geometry the fit held (``fit.stand.geometry.held``, calib.stand's five)
    geometry: NDArray[np.float64] = field(default_factory=lambda: np.zeros(N_GEOMETRY))
    # what of ``covariance`` the vibration and the warm-up add (COVARIANCE_PARTS, 27×27)
    parts: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    # the noise the capture windows could not see (``fit.excess_variance``): 1σ added to
    # every reading of each sensor (counts), which validation captures have as well
    excess_sigma_counts: tuple[float, float] = (0.0, 0.0)

    @property
    def offsets_deg(self) -> tuple[float, float]:
        return (
            float(np.degrees(self.theta[AZIMUTH_ZERO_PARAM])),
            float(np.degrees(self.theta[INCLINATION_ZERO_PARAM])),
        )


def fit_state(
    acc_matrix: ArrayLike,
    acc_bias: ArrayLike,
    mag_matrix: ArrayLike,
    mag_bias: ArrayLike,
    dip_deg: float,
    total_field: float,
    fit: Mapping[str, Any],
) -> FitState:
    """The state of a coefficients document: the 24 numbers, its reference dip, the
    stand's offsets of its ``fit`` block (0 when absent), its covariance (if any, with
    its parts), the seat it was fitted in (``fit.seat.matrix``, if any) and the excess
    noise it found (``fit.excess_variance``)."""
    stand = fit.get("stand") or {}
    seat = fit.get("seat")
    seat_matrix = None
    if seat is not None:
        if not isinstance(seat, Mapping) or "matrix" not in seat:
            raise InputDataError("fit.seat: expected an object with the seat's matrix")
        seat_matrix = as_seat(seat["matrix"], "fit.seat.matrix")
    theta = RawModel.pack(
        acc_matrix,
        acc_bias,
        mag_matrix,
        mag_bias,
        dip_deg,
        _number(stand.get("azimuth_zero_deg")),
        _number(stand.get("inclination_zero_deg")),
    )
    cov = np.zeros((N_PARAMS, N_PARAMS))
    parts: dict[str, NDArray] = {}
    block = fit.get("covariance")
    has = False
    if isinstance(block, Mapping):
        names = block.get("parameters")
        idx = _indices(names)
        matrix = _square(block.get("matrix"), idx)
        if idx is not None and matrix is not None:
            cov[np.ix_(idx, idx)] = matrix
            has = True
            for name, part in (block.get("parts") or {}).items():
                m = _square(part, idx)
                if name in COVARIANCE_PARTS and m is not None:
                    parts[name] = np.zeros((N_PARAMS, N_PARAMS))
                    parts[name][np.ix_(idx, idx)] = m
    held = (stand.get("geometry") or {}).get("held") if isinstance(stand, Mapping) else None
    geometry = (np.zeros(N_GEOMETRY) if held is None
                else StandGeometry.from_dict(held, "fit.stand.geometry.held").vector())
    excess = fit.get("excess_variance") or {}
    sigma = excess.get("sigma_counts") if isinstance(excess, Mapping) else None
    tau = (0.0, 0.0)
    if isinstance(sigma, Mapping) and excess.get("applied"):
        tau = (_number(sigma.get("accelerometer")), _number(sigma.get("magnetometer")))
    return FitState(theta, cov, total_field, has, seat_matrix, geometry, parts, tau)


def _indices(names: Any) -> list[int] | None:
    if isinstance(names, list) and names and all(n in PARAMETER_NAMES for n in names):
        return [PARAMETER_NAMES.index(n) for n in names]
    return None


def _square(matrix: Any, idx: list[int] | None) -> NDArray | None:
    """A covariance block of the parameters ``idx``, checked (None when it is not one)."""
    if idx is None:
        return None
    try:
        m = np.asarray(matrix, dtype=float)
    except (TypeError, ValueError):
        return None
    if m.shape != (len(idx), len(idx)) or not np.all(np.isfinite(m)):
        return None
    return m


def _number(value: Any) -> float:
    return float(value) if isinstance(value, int | float) and np.isfinite(value) else 0.0


def errors(
    theta: NDArray, raw: NDArray, poses_deg: NDArray, total_field: float,
    seat: NDArray | None = None, geometry: NDArray | None = None,
) -> NDArray[np.float64]:
    """Verification errors (n, 6) — INC, TF, AZ (°), |G| − 1 (g), (|B| − F)/F, dip − D
    (°) — of raw readings (n, 6) at read-back poses corrected by θ's stand offsets and the
    stand's ``geometry`` (calib.stand; None: the ideal stand), and the seat's rotation (the
    probe at R·seat)."""
    return _errors_against(theta, raw, _reference(theta, poses_deg, seat, geometry),
                           total_field)


def _reference(
    theta: NDArray, poses_deg: NDArray, seat: NDArray | None, geometry: NDArray | None
) -> NDArray[np.float64]:
    """INC, TF and AZ (n, 3, °) of the read-back poses corrected by θ's stand offsets (and
    the geometry and the seat): all ``errors`` takes of the poses, and of θ only its
    offsets."""
    r = stand.rotation(
        poses_deg, np.zeros(N_GEOMETRY) if geometry is None else geometry,
        *np.degrees([theta[AZIMUTH_ZERO_PARAM], theta[INCLINATION_ZERO_PARAM]]),
    )
    if seat is not None:
        r = r @ seat
    g_ref, north = r[:, 2, :], r[:, 0, :]
    return np.column_stack([frames.inclination_deg(g_ref), frames.toolface_deg(g_ref),
                            frames.azimuth_deg(g_ref, north)])


def _errors_against(
    theta: NDArray, raw: NDArray, reference: NDArray, total_field: float
) -> NDArray[np.float64]:
    s_a, b_a = theta[0:9].reshape(3, 3), theta[9:12]
    s_m, b_m = theta[12:21].reshape(3, 3), theta[21:24]
    g = (raw[:, :3] - b_a) @ s_a.T
    b = (raw[:, 3:] - b_m) @ s_m.T
    att = frames.attitude(g, b)
    return np.column_stack(
        [
            att.inclination_deg - reference[:, 0],
            frames.wrap_deg(att.toolface_deg - reference[:, 1]),
            frames.wrap_deg(att.azimuth_deg - reference[:, 2]),
            np.linalg.norm(g, axis=1) - 1.0,
            np.linalg.norm(b, axis=1) / total_field - 1.0,
            frames.dip_deg(g, b) - np.degrees(theta[DIP_PARAM]),
        ]
    )


def _steps(theta: NDArray) -> NDArray:
    steps = np.full(N_PARAMS, 1e-3)  # biases, counts
    steps[0:9] = 1e-6 * np.linalg.norm(theta[0:9])
    steps[12:21] = 1e-6 * np.linalg.norm(theta[12:21])
    steps[DIP_PARAM:] = 1e-7  # radians
    return steps


def _wrapped_difference(up: NDArray, down: NDArray) -> NDArray:
    d = up - down
    d[:, 1:3] = frames.wrap_deg(d[:, 1:3])  # TF and AZ
    return d


def uncertainty_budget(
    state: FitState,
    raw: ArrayLike,
    poses_deg: ArrayLike,
    raw_sigma: ArrayLike | None,
    stand_repeatability_deg: float,
) -> dict[str, NDArray[np.float64]]:
    """Each source's share of the variance of each verification error (n, 6), by
    ``SOURCE_WORDS`` key: the fit's covariance without its parts (``fit``), the
    vibration (its part of the covariance and the excess noise of these readings), the
    warm-up's part, the readings' standard errors ``raw_sigma`` (n, 6 counts; None: not
    known, left out) and the stand's repeatability (1σ per axis and move). Only the
    sources present are keys."""
    raw = np.asarray(raw, float)
    poses = np.asarray(poses_deg, float)
    th = state.theta

    references: dict[tuple[bytes, float, float], NDArray] = {}

    def err(theta: NDArray, x: NDArray, p: NDArray) -> NDArray:
        # the reference angles of each pose set at each pair of stand offsets, once: the
        # ~70 evaluations below see 11 such pairs (the poses' rotations and angles were
        # half of each evaluation's time)
        key = (p.tobytes(), float(theta[AZIMUTH_ZERO_PARAM]), float(theta[INCLINATION_ZERO_PARAM]))
        if key not in references:
            references[key] = _reference(theta, p, state.seat, state.geometry)
        return _errors_against(theta, x, references[key], state.total_field)

    out: dict[str, NDArray] = {}
    if state.has_covariance:
        grads = np.zeros((len(raw), 6, N_PARAMS))
        for k, h in enumerate(_steps(th)):
            up, down = th.copy(), th.copy()
            up[k] += h
            down[k] -= h
            grads[:, :, k] = _wrapped_difference(err(up, raw, poses), err(down, raw, poses)) / (
                2 * h)
        base = state.covariance - sum(state.parts.values(), np.zeros_like(state.covariance))
        out["fit"] = np.einsum("nqi,ij,nqj->nq", grads, base, grads)
        for name, part in state.parts.items():
            out[name] = np.einsum("nqi,ij,nqj->nq", grads, part, grads)
    tau = np.repeat(state.excess_sigma_counts, 3)
    if raw_sigma is not None or np.any(tau > 0):
        sig = np.zeros((len(raw), 6)) if raw_sigma is None else np.asarray(raw_sigma, float)
        stated, excess = np.zeros((len(raw), 6)), np.zeros((len(raw), 6))
        for c in range(6):
            h = np.zeros_like(raw)
            h[:, c] = 1e-3
            d = _wrapped_difference(err(th, raw + h, poses), err(th, raw - h, poses)) / 2e-3
            stated += (d * sig[:, c : c + 1]) ** 2
            excess += (d * tau[c]) ** 2
        if raw_sigma is not None:
            out["validation"] = stated
        if np.any(tau > 0):
            out["vibration"] = out.get("vibration", 0.0) + excess
    if stand_repeatability_deg > 0:
        var = np.zeros((len(raw), 6))
        for a in range(3):
            h = np.zeros_like(poses)
            h[:, a] = 1e-4
            d = _wrapped_difference(err(th, raw, poses + h), err(th, raw, poses - h)) / 2e-4
            var += (d * stand_repeatability_deg) ** 2
        out["stand"] = var
    return out


def standard_uncertainty(
    state: FitState,
    raw: ArrayLike,
    poses_deg: ArrayLike,
    raw_sigma: ArrayLike | None,
    stand_repeatability_deg: float,
) -> NDArray[np.float64]:
    """u of each verification error (n, 6): the square root of ``uncertainty_budget``'s
    sum."""
    budget = uncertainty_budget(state, raw, poses_deg, raw_sigma, stand_repeatability_deg)
    n = len(np.asarray(raw))
    return np.sqrt(sum(budget.values(), np.zeros((n, 6))))


def conforms(error: ArrayLike, expanded: ArrayLike, limit: float, rule: Decision) -> NDArray:
    """Per value: inside ±limit by the decision rule (NaN errors, not checked, conform)."""
    e = np.abs(np.asarray(error, float))
    u = np.asarray(expanded, float)
    margin = e if rule == "simple" else e + u
    return np.isnan(e) | (margin <= limit)


# ---------------------------------------------------------------- the whole orientation space


def _angle_gradients(
    theta: NDArray, grid: NDArray, total_field: float, max_inclination_deg: float
) -> dict[str, NDArray]:
    """d(calibrated INC, TF, AZ)/d(the 24 coefficients) at the grid orientations, for the
    probe as fitted (its raw readings predicted by θ): (m, 24) each, steep rows dropped
    for TF and AZ. The reference does not move with the coefficients: only the
    calibrated angles are differenced."""
    raw = RawModel.for_poses(grid, total_field).predict(theta)
    steep = np.abs(grid[:, 1]) > max_inclination_deg

    def angles(th: NDArray) -> NDArray:
        return _calibrated_angles(th, raw)

    grads = np.zeros((len(grid), 3, 24))
    for k, h in enumerate(_steps(theta)[:24]):
        up, down = theta.copy(), theta.copy()
        up[k] += h
        down[k] -= h
        d = angles(up) - angles(down)
        d[:, 1:] = frames.wrap_deg(d[:, 1:])
        grads[:, :, k] = d / (2 * h)
    out = {"inc": grads[:, 0]}
    for name, col in (("tf", 1), ("az", 2)):
        g = grads[~steep, col]
        out[name] = g[np.all(np.isfinite(g), axis=1)]
    return out


def grid_sigmas(
    state: FitState, grid: NDArray, max_inclination_deg: float = 80.0
) -> dict[str, NDArray[np.float64]]:
    """1σ of the calibrated INC, TF and AZ at each grid orientation (m,) from the fit's
    covariance of the coefficients alone (TF and AZ NaN above ``max_inclination_deg``):
    what the coefficients' own estimation error makes of each angle anywhere."""
    grid = np.asarray(grid, float)
    raw = RawModel.for_poses(grid, state.total_field).predict(state.theta)
    cov = state.covariance[:24, :24]
    th = state.theta
    grads = np.zeros((len(grid), 3, 24))
    for k, h in enumerate(_steps(th)[:24]):
        up, down = th.copy(), th.copy()
        up[k] += h
        down[k] -= h
        d = _calibrated_angles(up, raw) - _calibrated_angles(down, raw)
        d[:, 1:] = frames.wrap_deg(d[:, 1:])
        grads[:, :, k] = d / (2 * h)
    sigma = np.sqrt(np.einsum("mqi,ij,mqj->mq", grads, cov, grads))
    steep = np.abs(grid[:, 1]) > max_inclination_deg
    sigma[steep, 1:] = np.nan
    return {"inc": sigma[:, 0], "tf": sigma[:, 1], "az": sigma[:, 2]}


def _calibrated_angles(theta: NDArray, raw: NDArray) -> NDArray:
    g = (raw[:, :3] - theta[9:12]) @ theta[0:9].reshape(3, 3).T
    b = (raw[:, 3:] - theta[21:24]) @ theta[12:21].reshape(3, 3).T
    att = frames.attitude(g, b)
    return np.column_stack([att.inclination_deg, att.toolface_deg, att.azimuth_deg])


def exceedance(
    state: FitState,
    limits_deg: Mapping[str, float],
    max_inclination_deg: float = 80.0,
    draws: int = 4000,
    seed: int = 0,
    grid: NDArray | None = None,
) -> dict[str, dict[str, Any]]:
    """Per quantity ("inc", "tf", "az" → its ± limit, degrees): the probability that the
    calibrated probe's error exceeds the limit anywhere on the grid (TF and AZ up to
    ``max_inclination_deg``), from the fit's covariance of the coefficients."""
    if not state.has_covariance:
        return {}
    grid = frames.orientation_grid(30.0, 10.0, 30.0) if grid is None else grid
    grads = _angle_gradients(state.theta, grid, state.total_field, max_inclination_deg)
    cov = state.covariance[:24, :24]
    eig, vec = np.linalg.eigh(cov)
    root = vec * np.sqrt(np.clip(eig, 0.0, None))  # cov = root·rootᵀ
    z: NDArray | None = None
    out: dict[str, dict[str, Any]] = {}
    for name, limit in limits_deg.items():
        g = grads[name]
        sigma = np.sqrt(np.einsum("mi,ij,mj->m", g, cov, g))
        bound = float(min(1.0, np.sum(2.0 * norm.sf(limit / np.maximum(sigma, 1e-300)))))
        # the draws can only report the bound when it expects at most 2 of them beyond the
        # limit (they need MIN_EXCEEDING_DRAWS): then none are drawn (most runs, ~0.3 s each)
        drawn = draws if bound * draws > 2.0 else 0
        exceeding = 0
        if drawn:
            if z is None:
                z = np.random.default_rng(seed).standard_normal((24, draws))
            gr = g @ root
            worst = np.concatenate(  # the largest |error| of each draw, in chunks of draws
                [np.max(np.abs(gr @ z[:, k : k + 500]), axis=0) for k in range(0, draws, 500)]
            )
            exceeding = int(np.sum(worst > limit))
        estimated = exceeding >= MIN_EXCEEDING_DRAWS
        out[name] = {
            "limit_deg": float(limit),
            "probability": exceeding / draws if estimated else bound,
            "method": "monte carlo" if estimated else "union bound (an upper bound)",
            "union_bound": bound,
            "draws": drawn,
            "draws_exceeding": exceeding,
            "max_sigma_deg": float(np.max(sigma)),
            "orientations": len(g),
        }
    return out
