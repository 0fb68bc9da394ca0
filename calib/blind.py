"""Blind directions: what a coefficient error can do that verification does not see.

Verification passes when every validation pose's INC, TF, AZ, |G|, |B| and dip error is
within its limit. Linearised (``calib.information``), the errors are ``g·δ`` for a
coefficient error δ (24 numbers; the fit's own stand offsets and dip shift the AZ, INC and
dip errors of every validation pose alike, so they are free too). A coefficient error is
*blind* if it passes verification while the probe is out of a limit somewhere:
``blind_directions`` finds, per output, the largest error anywhere in the orientation
space under the constraint that every validation pose passes (linear programs over δ,
alternating with a search over orientations), and reports it against the limit. An output
that some coefficient error changes while no validation measurement sees it is unbounded:
a validation set with such a direction is refused. ``calib.design`` chooses validation
poses on the ellipsoidal counterpart of that worst case (``validation_matrix``: the mean
over the orientation space of gᵀQ⁻¹g, Q the validation measurements' Gram matrix in units
of their limits).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.information import (
    DEFAULT_LIMITS,
    OUTPUTS,
    JointModel,
    Noise,
    limit_of,
    output_gradients,
)
from calib.qc import Limits

# scipy is imported by the functions that use it: importing it costs every rig process ~0.7 s
if TYPE_CHECKING:
    from scipy.optimize import OptimizeResult


def validation_rows(
    poses_deg: ArrayLike, noise: Noise, limits: Limits
) -> tuple[NDArray[np.float64], list[tuple[int, str]]]:
    """(m, 27) the verification measurements at validation poses, each in units of its
    limit, as linear functions of the 24 coefficients and the fit's own azimuth zero,
    inclination zero and dip (which shift every pose's AZ, INC and dip error alike); and
    which (pose, output) each row is."""
    p = np.asarray(poses_deg, float).reshape(-1, 3)
    model = JointModel(dip=False, stand_offsets=False)
    grad, defined = output_gradients(p, noise, model, limits.azimuth_max_inclination_deg)
    rows, which = [], []
    shifts = {"az": 24, "inc": 25, "dip": 26}
    for i in range(len(p)):
        for k, name in enumerate(OUTPUTS):
            if not defined[i, k]:
                continue
            row = np.zeros(27)
            row[:24] = grad[i, k]
            if name in shifts:
                row[shifts[name]] = -1.0
            rows.append(row / limit_of(limits, name))
            which.append((i, name))
    return np.array(rows).reshape(-1, 27), which


def validation_problem_rows(candidates: NDArray, noise: Noise, limits: Limits) -> NDArray:
    """(N, 27, 6) each candidate's validation rows as columns (zero where undefined)."""
    model = JointModel(dip=False, stand_offsets=False)
    grad, defined = output_gradients(candidates, noise, model, limits.azimuth_max_inclination_deg)
    u = np.zeros((len(candidates), 27, 6))
    u[:, :24, :] = np.swapaxes(grad, 1, 2)
    for name, col in (("az", 24), ("inc", 25), ("dip", 26)):
        u[:, col, OUTPUTS.index(name)] = -1.0
    for k, name in enumerate(OUTPUTS):
        u[:, :, k] /= limit_of(limits, name)
    u[~np.repeat(defined[:, None, :], 27, axis=1)] = 0.0
    return u


def validation_matrix(noise: Noise, limits: Limits, grid: tuple[NDArray, NDArray]) -> NDArray:
    """M of the validation criterion: mean over the orientation space of Σ gᵀQ⁻¹g over
    the outputs, each in units of its limit."""
    o, w = grid
    model = JointModel(dip=False, stand_offsets=False)
    grad, defined = output_gradients(o, noise, model, limits.azimuth_max_inclination_deg)
    m = np.zeros((27, 27))
    for k, name in enumerate(OUTPUTS):
        wk = np.where(defined[:, k], w, 0.0)
        wk = wk / wk.sum()
        g = grad[:, k] / limit_of(limits, name)
        m[:24, :24] += np.einsum("n,np,nq->pq", wk, g, g)
    return m


@dataclass(frozen=True)
class BlindOutput:
    worst: float  # the largest error anywhere with every validation pose passing (unit)
    ratio: float  # worst / limit (inf: unbounded)
    pose_deg: tuple[float, float, float]  # where
    # the coefficient error (27: the 24 coefficients in calib.refine's order, normalised
    # units, then the fit's azimuth zero, inclination zero and dip, °) that does it; for an
    # unbounded output a unit direction no validation measurement sees
    error: NDArray[np.float64] = field(default_factory=lambda: np.zeros(27), compare=False)

    @property
    def unbounded(self) -> bool:
        return not np.isfinite(self.ratio)


@dataclass(frozen=True)
class BlindReport:
    outputs: dict[str, BlindOutput]

    @property
    def blind(self) -> tuple[str, ...]:
        """The outputs that a coefficient error can change unseen by verification."""
        return tuple(k for k, v in self.outputs.items() if v.unbounded)

    def to_dict(self) -> dict:
        return {
            k: {
                "worst": v.worst if np.isfinite(v.worst) else None,
                "over_limit": v.ratio if np.isfinite(v.ratio) else None,
                "pose_deg": list(v.pose_deg),
            }
            for k, v in self.outputs.items()
        }


def blind_directions(
    validation_deg: ArrayLike,
    noise: Noise = Noise(),
    limits: Limits = DEFAULT_LIMITS,
    grid: NDArray | None = None,
    starts: int = 8,
) -> BlindReport:
    """Per output, the largest error anywhere in the orientation space that a coefficient
    error can cause while every validation pose passes (linearised).

    For a fixed orientation it is a linear program over the coefficient error; over the
    orientations the maximum is found by alternating: the program at an orientation gives
    an error vector, the grid gives the orientation where that vector is worst, until the
    value stops growing, from the ``starts`` orientations the ellipsoidal bound ranks worst.
    """
    from scipy.optimize import linprog
    if not len(np.asarray(validation_deg, float).reshape(-1, 3)):
        raise ValueError("blind directions need at least one validation pose")
    rows, _ = validation_rows(validation_deg, noise, limits)
    o = grid if grid is not None else frames.orientation_grid(15.0, 5.0, 30.0)
    model = JointModel(dip=False, stand_offsets=False)
    grad, defined = output_gradients(o, noise, model, limits.azimuth_max_inclination_deg)
    g_all = np.zeros((len(o), 6, 27))
    g_all[:, :, :24] = grad
    _, sv, vt = np.linalg.svd(rows, full_matrices=True)
    rank = int(np.sum(sv > 1e-9 * sv[0])) if len(sv) else 0
    null = vt[rank:].T  # directions no validation measurement sees
    gram_inv = np.linalg.pinv(rows.T @ rows, rcond=1e-12, hermitian=True)
    a_ub = np.vstack([rows, -rows])
    b_ub = np.ones(2 * len(rows))
    out = {}
    for k, name in enumerate(OUTPUTS):
        keep = np.flatnonzero(defined[:, k])
        g = g_all[keep, k]  # (n, 27)
        scale = np.linalg.norm(g, axis=1)
        leak = np.linalg.norm(g @ null, axis=1) / np.maximum(scale, 1e-300) if null.size else 0.0
        if np.any(leak > 1e-6):
            worst = int(np.argmax(leak))
            unseen = null @ (null.T @ g[worst])  # the part of the gradient no pose sees
            out[name] = BlindOutput(
                np.inf,
                np.inf,
                tuple(float(x) for x in o[keep[worst]]),  # type: ignore[arg-type]
                unseen / np.linalg.norm(unseen),
            )
            continue
        ellipsoid = np.sqrt(np.maximum(np.einsum("np,pq,nq->n", g, gram_inv, g), 0.0))
        best_value, best_at, best_error = 0.0, int(keep[0]), np.zeros(27)
        # the starts' alternations meet at the same orientations (the default validation
        # set: 114 programs, 31 of them distinct): each orientation's program once
        solved: dict[int, OptimizeResult] = {}
        for start in np.argsort(ellipsoid)[::-1][:starts]:
            at, value, error = int(start), -1.0, np.zeros(27)
            while True:
                if at not in solved:
                    solved[at] = linprog(-g[at], A_ub=a_ub, b_ub=b_ub, bounds=(None, None),
                                         method="highs")
                res = solved[at]
                if res.status != 0:  # cannot happen once every output is seen; be safe
                    raise ValueError(f"blind-direction program failed: {res.message}")
                if -res.fun <= value * (1 + 1e-9):
                    break
                # where this error is worst: at least as bad as at the program's orientation
                effect = g @ res.x
                at = int(np.argmax(np.abs(effect)))
                value, error = float(abs(effect[at])), res.x * np.sign(effect[at])
            if value > best_value:
                best_value, best_at, best_error = value, int(keep[at]), error
        limit = limit_of(limits, name)
        out[name] = BlindOutput(
            best_value,
            best_value / limit,
            tuple(float(x) for x in o[best_at]),  # type: ignore[arg-type]
            best_error,
        )
    return BlindReport(out)
