"""Why one pose disagrees with the others, in units of its noise: the sensor it is in, how
many σ, and its likely cause in the operator's words.

``diagnose`` takes a pose's residual as the fit of the other poses predicts it and its
covariance (the pose's noise and the fit's own uncertainty): the accelerometer, the
magnetometer or both disagree; whether a wrong stand read-back (an error of its angles,
fitted exactly, however large) explains the residual, or only the magnetometer's does not
fit (a disturbance of the field). ``sigmas`` and ``log_sf`` say how far out a χ² is, also
far into the tail where scipy's p-values underflow.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.distributions import chi2 as chi2_dist
from calib.refine import RawModel

# scipy is imported by the functions that use it: importing it costs every rig process ~0.7 s

# A pose's residual is "explained" by a hypothesis (a read-back error, one sensor alone)
# when what is left of it is this likely as noise.
EXPLAINED_P = 0.01
AXES = ("azimuth", "inclination", "toolface")

Cause = Literal["read-back", "magnetic", "accelerometer", "disturbed"]


def log_sf(chi2: ArrayLike, dof: int) -> NDArray[np.float64]:
    """log P(χ²(dof) > chi2), finite far into the tail (where scipy's underflows to −∞,
    the leading term of the tail), so that gross faults still rank by size."""
    from scipy.special import gammaln
    t = np.asarray(chi2, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_p = chi2_dist.logsf(t, dof)
        tail = -t / 2 + (dof / 2 - 1) * np.log(t / 2) - float(gammaln(dof / 2))
    return np.where(np.isfinite(log_p), log_p, tail)


def sigmas(chi2: ArrayLike, dof: int) -> Any:
    """The χ² as the equivalent normal deviate: ``z`` with ``P(|Z| > z)`` its p-value
    (a float for a float, an array for an array)."""
    from scipy.special import ndtri_exp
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
    from scipy.optimize import least_squares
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
