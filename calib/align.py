"""Stage 2: the rotation that stage 1 leaves unknown, for each sensor, exactly.

After stage 1 a sensor's readings map onto a sphere, ``u = S₀·(raw − b)``, but the
sphere's orientation against the probe frame is unknown: the calibration is ``Q·S₀``
for the rotation Q found here, against the stand's read-back poses.

- Start: the closed-form least-squares rotation between the sphere vectors and the
  reference vectors of the poses (Wahba's problem, solved by SVD). For the magnetometer
  with the dip unknown, the dip that lets the best rotation fit best (a 1-D search).
- Then ``scipy.optimize.least_squares`` on an exact rotation (a rotation vector about
  the start): the accelerometer against inclination and toolface, the magnetometer
  against azimuth and dip (dip a parameter when it is estimated). The residuals are
  angles scaled to arc lengths on the unit sphere (toolface by cos I, azimuth by cos D
  and cos I), so near-vertical poses, where toolface and azimuth are undefined, weigh
  what they can tell and nothing more.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.errors import FitFailedError, LeftHandedSensorError
from calib.frames import rotvec_matrix

# scipy is imported by the functions that use it: importing it costs every rig process ~0.7 s
if TYPE_CHECKING:
    from scipy.optimize import OptimizeResult


@dataclass(frozen=True, eq=False)
class Alignment:
    rotation: NDArray[np.float64]  # Q: probe-frame vector = Q · sphere vector
    dip_deg: float | None  # the magnetometer's dip, estimated or given; None for gravity
    iterations: int  # function evaluations of least_squares
    rms_residual_deg: float  # of the angle residuals above, in degrees of arc


def wahba(body: ArrayLike, reference: ArrayLike, sensor: str) -> NDArray[np.float64]:
    """The rotation R minimising Σ|reference − R·body|² (SVD solution).

    A sensor whose triad is left-handed (an inverted axis) fits a reflection far better
    than any rotation; that is refused rather than calibrated in.
    """
    u, s, vt = np.linalg.svd(np.asarray(reference, float).T @ np.asarray(body, float))
    d = np.sign(np.linalg.det(u @ vt))
    if d < 0 and s[2] > 0.1 * s[0]:
        raise LeftHandedSensorError(
            f"{sensor}: the axes form a left-handed triad (a reflection fits the poses, no "
            "rotation does): an axis is wired or mounted inverted"
        )
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _procrustes_score(correlation: NDArray) -> NDArray[np.float64]:
    """max over orthogonal R of Σ reference·(R·body), from ``Σ reference·bodyᵀ`` (3×3, or
    a stack of them (…, 3, 3): a score each, in one batched SVD).

    Reflections included, so that a left-handed sensor is found at its true dip (and
    then refused by ``wahba``) rather than fitted by a rotation at some other dip.
    """
    return np.sum(np.linalg.svd(correlation, compute_uv=False), axis=-1)


def _rotated(rotvec: NDArray, start: NDArray) -> NDArray:
    return rotvec_matrix(rotvec) @ start


def _checked(result: OptimizeResult, sensor: str) -> OptimizeResult:
    if not result.success or not np.all(np.isfinite(result.x)):
        raise FitFailedError(f"{sensor}: stage 2 did not converge ({result.message})")
    return result


def align_accelerometer(sphere_g: ArrayLike, gravity_ref: ArrayLike) -> Alignment:
    """Q for the accelerometer: ``Q·u`` against the poses' inclination and toolface."""
    from scipy.optimize import least_squares
    u = np.asarray(sphere_g, float)
    g = np.asarray(gravity_ref, float)
    inc_ref = np.radians(frames.inclination_deg(g))
    tf_ref = np.radians(frames.toolface_deg(g))
    tf_weight = np.where(np.isnan(tf_ref), 0.0, np.cos(inc_ref))
    tf_ref = np.nan_to_num(tf_ref)
    start = wahba(u, g, "accelerometer")

    def residuals(rotvec: NDArray) -> NDArray:
        v = u @ _rotated(rotvec, start).T
        d_inc = np.radians(frames.inclination_deg(v)) - inc_ref
        tf = np.arctan2(v[:, 1], v[:, 2])
        d_tf = np.angle(np.exp(1j * (tf - tf_ref)))
        return np.concatenate([d_inc, tf_weight * d_tf])

    result = _checked(least_squares(residuals, np.zeros(3), method="lm"), "accelerometer")
    return Alignment(
        _rotated(result.x, start),
        None,
        int(result.nfev),
        float(np.degrees(np.sqrt(np.mean(result.fun**2)))),
    )


def estimate_dip_deg(sphere_b: ArrayLike, rotations: ArrayLike) -> float:
    """The dip (−90° … 90°) for which the field vectors fit the poses best."""
    from scipy.optimize import minimize_scalar
    u = np.asarray(sphere_b, float)
    r = np.asarray(rotations, float)
    # Rᵀ·(1,0,0) and Rᵀ·(0,0,1) in the probe frame: the field is cos D·north + sin D·down
    north, down = r[:, 0, :].T @ u, r[:, 2, :].T @ u

    def correlation(dip_deg: ArrayLike) -> NDArray:  # one dip (3, 3), or a grid (k, 3, 3)
        d = np.radians(np.asarray(dip_deg, float))[..., None, None]
        return np.cos(d) * north + np.sin(d) * down

    def score(dip_deg: float) -> float:
        return -float(_procrustes_score(correlation(dip_deg)))

    grid = np.arange(-89.0, 89.5, 1.0)
    # the whole 1° grid in one batched SVD (178 single calls cost a fifth of a fit)
    best = grid[np.argmax(_procrustes_score(correlation(grid)))]
    lo, hi = max(best - 1.0, -90.0), min(best + 1.0, 90.0)
    return float(minimize_scalar(score, bounds=(lo, hi), method="bounded").x)


def align_magnetometer(
    sphere_b: ArrayLike,
    gravity_cal: ArrayLike,
    rotations: ArrayLike,
    dip_deg: float | None,
) -> Alignment:
    """Q for the magnetometer against the poses' azimuth and the dip (given or estimated).

    ``sphere_b`` are the unit-field vectors of stage 1, ``gravity_cal`` the calibrated
    accelerometer readings (used to level the field, as the probe will), ``rotations``
    the poses' probe-to-world rotations.
    """
    from scipy.optimize import least_squares
    u = np.asarray(sphere_b, float)
    g = np.asarray(gravity_cal, float)
    r = np.asarray(rotations, float)
    estimate = dip_deg is None
    dip0 = estimate_dip_deg(u, r) if estimate else float(dip_deg)
    d0 = np.radians(dip0)
    start = wahba(u, np.cos(d0) * r[:, 0, :] + np.sin(d0) * r[:, 2, :], "magnetometer")
    g_ref = r[:, 2, :]
    inc_ref = np.radians(frames.inclination_deg(g_ref))
    az_ref = np.radians(frames.azimuth_deg(g_ref, r[:, 0, :]))
    az_weight = np.where(np.isnan(az_ref), 0.0, np.cos(inc_ref))
    az_ref = np.nan_to_num(az_ref)
    level = _levelling(g)

    def residuals(x: NDArray) -> NDArray:
        dip = x[3] if estimate else d0
        h = np.einsum("nij,nj->ni", level, u @ _rotated(x[:3], start).T)
        d_az = np.angle(np.exp(1j * (np.arctan2(-h[:, 1], h[:, 0]) - az_ref)))
        d_dip = np.arctan2(h[:, 2], np.hypot(h[:, 0], h[:, 1])) - dip
        return np.concatenate([np.cos(dip) * az_weight * d_az, d_dip])

    x0 = np.array([0.0, 0.0, 0.0, d0] if estimate else [0.0, 0.0, 0.0])
    result = _checked(least_squares(residuals, x0, method="lm"), "magnetometer")
    return Alignment(
        _rotated(result.x[:3], start),
        float(np.degrees(result.x[3])) if estimate else float(dip_deg),
        int(result.nfev),
        float(np.degrees(np.sqrt(np.mean(result.fun**2)))),
    )


def _levelling(g: NDArray) -> NDArray:
    """Per pose ``Ry(I)·Rx(T)`` from gravity: the probe frame into the horizontal frame."""
    i = np.radians(frames.inclination_deg(g))
    t = np.arctan2(g[:, 1], g[:, 2])
    return frames.rot_y(i) @ frames.rot_x(t)
