"""The seat's tilt by roll reversal, and the master probe against its certificate.

A probe sits in the stand's seat rotated by ``M`` against the stand's last (toolface)
axis: ``R_housing = R_stand · M``. Its sensors' own misalignment against the housing is
part of their W. From one mounting a fit sees only the product — the fitted coefficients
are against the seat, ``S_fit = M · S`` — so a seat tilt is calibrated into every probe.

Roll reversal separates them. The probe is captured in the seat, turned by hand about its
own axis by about 180° and captured again: ``R_housing = R_stand · M · Rx(φ)``. The
probe's own misalignment turns with it, the seat's does not. In the joint model
(calib.refine, one set of coefficients for both halves) the second half is the first seen
through the turn ``P = M · Rx(φ) · Mᵀ`` (``RawModel.with_slip``): a rotation by φ about
``u = M · x̂``, the housing's axis in the stand's frame. Its axis is the seat's tilt,
whatever the angle the operator turned (φ is estimated too).

``M`` = swing · twist: the swing (a rotation about an axis across the tool axis, taking
x̂ to u) is the **tilt**, two components about the probe's y and z axes; the twist (a
rotation about the tool axis) is a toolface zero — indistinguishable from the stand's
toolface zero and from the probe's own roll, it is reported (against the master probe's
certificate) and not corrected. A known tilt turns the seat-referenced coefficients of
any probe into coefficients against its housing, exactly: ``S = swingᵀ · S_fit``.

Everything here is a pure function of numbers: the captures, their noise, the master's
certificate coefficients.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.distributions import chi2
from calib.errors import CalibrationError, DegenerateGeometryError, InputDataError
from calib.frames import matrix_rotvec, rotvec_matrix
from calib.refine import (
    AZIMUTH_ZERO_PARAM,
    DIP_PARAM,
    INCLINATION_ZERO_PARAM,
    N_PARAMS,
    SLIP_PARAMS,
    PoseNoise,
    RawModel,
    Refinement,
    direct_start,
    refine,
)

X_AXIS = np.array([1.0, 0.0, 0.0])
# A turn this small leaves its axis (the seat's tilt) undetermined: nothing is fitted.
MIN_TURN_DEG = 20.0


class NotTurnedError(CalibrationError):
    """The probe was not turned in its seat between the halves (or hardly)."""

    def __init__(self, turn_deg: float) -> None:
        super().__init__(
            f"the probe turned {turn_deg:.1f}° in its seat between the two halves: too "
            f"little (under {MIN_TURN_DEG:g}°) to tell the seat's tilt",
            {"turn_deg": turn_deg},
        )
        self.turn_deg = turn_deg
_STEP_RAD = 1e-7  # numerical derivatives of smooth functions of rotations


# ---------------------------------------------------------------- geometry


def swing(tilt_rad: ArrayLike) -> NDArray[np.float64]:
    """The seat's tilt as a rotation (3×3): about the axis (0, ty, tz) across the tool
    axis by |(ty, tz)| radians."""
    ty, tz = np.asarray(tilt_rad, float)
    return rotvec_matrix([0.0, ty, tz])


def tilt_of_axis(u: ArrayLike) -> NDArray[np.float64]:
    """The tilt (ty, tz) of the swing that takes x̂ to the unit vector ``u``."""
    u = np.asarray(u, float)
    u = u / np.linalg.norm(u)
    across = np.hypot(u[1], u[2])
    if across < 1e-300:
        return np.zeros(2)
    angle = np.arctan2(across, u[0])
    return np.array([-u[2], u[1]]) * (angle / across)


def swing_twist(matrix: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """``M = swing(tilt) · Rx(twist)``: the tilt (ty, tz) and the twist (radians)."""
    m = np.asarray(matrix, float)
    tilt = tilt_of_axis(m @ X_AXIS)
    rest = swing(tilt).T @ m  # a rotation about x
    return tilt, float(np.arctan2(rest[2, 1], rest[1, 1]))


def turn_axis(rotvec: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """A turn's rotation vector as (unit axis u with u_x ≥ 0, angle about u in radians,
    0 … 2π): the same rotation, told about the axis that points along the tool."""
    rho = np.asarray(rotvec, float)
    angle = float(np.linalg.norm(rho))
    if angle < 1e-15:  # no turn: any axis will do
        return X_AXIS.copy(), 0.0
    u = rho / angle
    if u[0] < 0:
        u, angle = -u, 2.0 * np.pi - angle
    return u, angle


def as_seat(matrix: ArrayLike, what: str = "seat") -> NDArray[np.float64]:
    """A seat's rotation (3×3), checked: orthonormal and right-handed."""
    m = np.asarray(matrix, dtype=float)
    if (
        m.shape != (3, 3)
        or not np.all(np.isfinite(m))
        or not np.allclose(m @ m.T, np.eye(3), atol=1e-9)
        or np.linalg.det(m) <= 0
    ):
        raise InputDataError(f"{what}: expected a rotation matrix (3×3, orthonormal, det +1)")
    return m


def housing_parameters(seat: ArrayLike) -> NDArray[np.float64]:
    """The linear map (27×27) of the joint model's θ (calib.refine) from coefficients
    against the seat to coefficients against the housing: each sensor's S (row-major) to
    ``seatᵀ·S``; the biases, the dip and the stand's offsets unchanged."""
    m = as_seat(seat)
    t = np.eye(N_PARAMS)
    block = np.kron(m.T, np.eye(3))  # (seatᵀ·S)[i, j] = Σ_k seat[k, i]·S[k, j]
    t[0:9, 0:9] = block
    t[12:21, 12:21] = block
    return t


def nearest_rotation(matrix: ArrayLike) -> NDArray[np.float64]:
    """The rotation closest to a 3×3 matrix (Frobenius norm)."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, float))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _jacobian(f: Callable[[NDArray], NDArray], x: NDArray) -> NDArray[np.float64]:
    """Central differences of a smooth vector function."""
    x = np.asarray(x, float)
    cols = []
    for k in range(len(x)):
        dx = np.zeros_like(x)
        dx[k] = _STEP_RAD
        cols.append((np.atleast_1d(f(x + dx)) - np.atleast_1d(f(x - dx))) / (2 * _STEP_RAD))
    return np.stack(cols, axis=-1)


def propagate(
    f: Callable[[NDArray], NDArray], x: NDArray, cov: NDArray
) -> tuple[NDArray, NDArray]:
    """f(x) and its covariance, linearised."""
    j = _jacobian(f, x)
    return np.atleast_1d(f(x)), j @ cov @ j.T


# ---------------------------------------------------------------- the reversal


@dataclass(frozen=True, eq=False)
class SeatTilt:
    """The seat's tilt: the swing rotation (about an axis across the tool axis) from the
    stand's toolface axis to the seated probe's axis; components about y and z, radians,
    with their covariance."""

    tilt_rad: NDArray[np.float64]  # (2,)
    covariance: NDArray[np.float64]  # (2, 2)

    @property
    def tilt_deg(self) -> NDArray[np.float64]:
        return np.degrees(self.tilt_rad)

    @property
    def se_deg(self) -> NDArray[np.float64]:
        return np.degrees(np.sqrt(np.diag(self.covariance)))

    @property
    def correlation(self) -> float:
        c = self.covariance
        denom = np.sqrt(c[0, 0] * c[1, 1])
        return float(c[0, 1] / denom) if denom > 0 else 0.0

    @property
    def magnitude_deg(self) -> float:
        return float(np.degrees(np.linalg.norm(self.tilt_rad)))

    @property
    def magnitude_se_deg(self) -> float:
        """The standard error of the magnitude (linearised; at zero, the largest)."""
        norm = np.linalg.norm(self.tilt_rad)
        if norm == 0:
            return float(np.degrees(np.sqrt(np.linalg.eigvalsh(self.covariance)[-1])))
        d = self.tilt_rad / norm
        return float(np.degrees(np.sqrt(d @ self.covariance @ d)))

    def matrix(self) -> NDArray[np.float64]:
        return swing(self.tilt_rad)


@dataclass(frozen=True, eq=False)
class Reversal:
    """The joint fit of both halves and what it says about the seat and the stand."""

    refinement: Refinement  # θ: the first half's coefficients (against the seat) + the turn
    tilt: SeatTilt
    turn_deg: float  # the angle the probe was turned, about its own axis
    turn_se_deg: float
    axis: NDArray[np.float64]  # u: the seated probe's axis in the stand's frame
    model: RawModel | None = None  # the joint model of both halves (geometry, seat field)

    @property
    def geometry(self) -> NDArray[np.float64] | None:
        """The stand's geometry (calib.stand's five numbers), when it was estimated."""
        if self.model is None or not self.model.fit_geometry:
            return None
        return self.theta[self.model.geometry_params]

    @property
    def geometry_covariance(self) -> NDArray[np.float64] | None:
        if self.model is None or not self.model.fit_geometry:
            return None
        g = self.model.geometry_params
        return self.refinement.covariance[g, g]

    @property
    def seat_field(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The field fixed to the seat across the probe's axis, as the turn shows it (the
        frame of the stand's last axis, the unit of the field; the part along the axis
        ``axis`` stays with the probe's own bias: no turn about it can show it, only the
        certificate), and its covariance."""
        if self.model is None or not self.model.seat_field:
            return None
        h = self.model.seat_field_params
        across = np.eye(3) - np.outer(self.axis, self.axis)
        return across @ self.theta[h], across @ self.refinement.covariance[h, h] @ across.T

    @property
    def theta(self) -> NDArray[np.float64]:
        return self.refinement.theta

    def stand_offsets_deg(self) -> tuple[float, float, float, float]:
        """(azimuth zero, its se, inclination zero, its se), degrees."""
        se = self.refinement.standard_errors()
        a, i = AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM
        return (
            float(np.degrees(self.theta[a])), float(np.degrees(se[a])),
            float(np.degrees(self.theta[i])), float(np.degrees(se[i])),
        )

    @property
    def dip_deg(self) -> float:
        return float(np.degrees(self.theta[DIP_PARAM]))

    def chi2_limit(self, false_alarm: float) -> float:
        """The χ² of the fit that clean captures exceed with probability ``false_alarm``
        (a probe that moved in its seat during a half, a disturbed pose: more)."""
        return float(chi2.isf(false_alarm, self.refinement.dof))

    def housing_coefficients(self) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """The master probe's coefficients against its housing (rolled by the seat's
        toolface zero): ``swingᵀ · S_fit`` and the biases, S_acc, b_acc, S_mag, b_mag."""
        return housing_coefficients(self.theta)


def _tilt_of_turn(rotvec: NDArray) -> NDArray:
    return tilt_of_axis(turn_axis(rotvec)[0])


def housing_coefficients(theta: ArrayLike) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """From a reversal's θ (the seat-referenced coefficients and the turn): S_acc, b_acc,
    S_mag, b_mag against the housing (up to the seat's twist)."""
    th = np.asarray(theta, float)
    m = swing(_tilt_of_turn(th[SLIP_PARAMS])).T
    return m @ th[0:9].reshape(3, 3), th[9:12], m @ th[12:21].reshape(3, 3), th[21:24]


def roll_reversal(
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    turned: ArrayLike,
    total_field: float,
    noise: PoseNoise,
    fit_geometry: bool = True,
    seat_field: bool = True,
) -> Reversal:
    """The seat's tilt from captures before and after the probe was turned in its seat.

    ``poses_deg`` (n, 3): the stand's read-back; ``acc_raw``, ``mag_raw`` (n, 3): mean raw
    counts; ``turned`` (n,): the poses captured after the turn; ``total_field``: µT, or 1
    when normalised; ``noise``: each pose's (calib.refine). Each half must determine the
    coefficients on its own (the start), both halves together determine the turn; a turn
    under ``MIN_TURN_DEG`` is refused (``NotTurnedError``). With ``fit_geometry`` the
    stand's geometry (calib.stand) is estimated too; with ``seat_field`` the field fixed to
    the seat across the tool axis (the turn shows it: it stays with the seat while the
    probe's own bias turns with the probe).
    """
    poses = np.asarray(poses_deg, float)
    acc, mag = np.asarray(acc_raw, float), np.asarray(mag_raw, float)
    after = np.asarray(turned, bool)
    n = len(poses)
    if poses.shape != (n, 3) or acc.shape != (n, 3) or mag.shape != (n, 3) or after.shape != (n,):
        raise InputDataError("roll reversal: poses, readings and 'turned' must have n rows")
    halves = []
    for rows, name in ((~after, "before"), (after, "after")):
        try:
            halves.append(direct_start(poses[rows], acc[rows], mag[rows], total_field))
        except np.linalg.LinAlgError:
            raise DegenerateGeometryError(
                f"the poses {name} the turn do not determine the coefficients on their own"
            ) from None
    before, later = halves
    # each half's S maps its raw readings to the stand's frame: S_after = P · S_before
    p = nearest_rotation(
        later[0:9].reshape(3, 3) @ np.linalg.inv(before[0:9].reshape(3, 3))
        + later[12:21].reshape(3, 3) @ np.linalg.inv(before[12:21].reshape(3, 3))
    )
    u, angle = turn_axis(matrix_rotvec(p))
    if min(angle, 2 * np.pi - angle) < np.radians(MIN_TURN_DEG):
        raise NotTurnedError(float(np.degrees(angle if angle < np.pi else angle - 2 * np.pi)))
    model = replace(RawModel.for_poses(poses, total_field).with_slip(after),
                    fit_geometry=fit_geometry, seat_field=seat_field)
    theta0 = np.concatenate([before, angle * u, np.zeros(model.n_params - N_PARAMS - 3)])
    free = np.ones(model.n_params, bool)
    if seat_field:  # along the tool axis the seat's field is the probe's bias, in both halves
        free[model.seat_field_params.start] = False
    r = refine(model, theta0, np.hstack([acc, mag]), noise, free)
    rho = r.theta[SLIP_PARAMS]
    cov_rho = r.covariance[SLIP_PARAMS, SLIP_PARAMS]
    tilt, cov_tilt = propagate(_tilt_of_turn, rho, cov_rho)
    axis, turn = turn_axis(rho)
    turn_se = float(np.sqrt(axis @ cov_rho @ axis))  # d|ρ|/dρ = ρ/|ρ|
    return Reversal(r, SeatTilt(tilt, cov_tilt), float(np.degrees(turn)),
                    float(np.degrees(turn_se)), axis, model)


# ---------------------------------------------------------------- the certificate

# Where the certificate is compared with the probe now: every 30° of azimuth and toolface,
# inclination −80° … 80° by 20° (AZ and TF are meaningless near vertical).
_A, _I, _T = np.meshgrid(
    np.arange(0.0, 360.0, 30.0), np.arange(-80.0, 81.0, 20.0), np.arange(0.0, 360.0, 30.0),
    indexing="ij",
)
DRIFT_POSES_DEG = np.stack([_A.ravel(), _I.ravel(), _T.ravel()], axis=1)


@dataclass(frozen=True)
class Certificate:
    """The master probe's coefficients on file (against its housing), S and b per sensor,
    and the field its magnetometer's output is scaled to."""

    s_acc: NDArray[np.float64]
    b_acc: NDArray[np.float64]
    s_mag: NDArray[np.float64]
    b_mag: NDArray[np.float64]


@dataclass(frozen=True)
class Drift:
    """The master probe now against its certificate, in what it changes of its output."""

    toolface_zero_deg: float  # the seat's twist (and the probe's roll since certified)
    toolface_zero_se_deg: float
    max_inc_err_deg: float  # the certificate's errors on the probe as it is now, anywhere
    max_tf_err_deg: float
    max_az_err_deg: float
    acc_bias_drift_g: NDArray[np.float64]  # (3,) the bias now − the certificate's, in g
    mag_bias_drift: NDArray[np.float64]  # (3,) in the certificate's unit of the field
    acc_matrix_drift: float  # ‖S_now·W_cert − I‖₂ after the twist: scale, angles, together
    mag_matrix_drift: float


def _twist(s_acc_now: NDArray, s_acc_cert: NDArray) -> float:
    """The roll about the tool axis that best turns the certificate's accelerometer into
    the one now (least squares over the y-z block of S_now · S_cert⁻¹)."""
    d = s_acc_now @ np.linalg.inv(s_acc_cert)
    return float(np.arctan2(d[2, 1] - d[1, 2], d[1, 1] + d[2, 2]))


def certificate_drift(
    theta: ArrayLike,
    covariance: ArrayLike,
    certificate: Certificate,
    dip_deg: float,
    azimuth_max_inclination_deg: float = 80.0,
    poses_deg: ArrayLike = DRIFT_POSES_DEG,
    field_scale_known: bool = True,
) -> Drift:
    """How far the master probe has drifted from its certificate, from a reversal's θ
    (and its covariance, for the toolface zero's standard error).

    The probe now (its coefficients against the housing, the seat's twist removed) is
    made to read ideal gravity and field at ``poses_deg``; the certificate's coefficients
    applied to those readings give its errors today, in INC, TF and AZ (AZ and TF up to
    ``azimuth_max_inclination_deg``). The field's scale does not enter the angles; without
    ``field_scale_known`` (a fit to the normalised field) the magnetometer's matrix drift
    is told without its overall scale.
    """
    th = np.asarray(theta, float)
    cov = np.asarray(covariance, float)
    c = certificate

    def twist(x: NDArray) -> NDArray:
        return np.array([_twist(housing_coefficients(x)[0], c.s_acc)])

    roll, var = propagate(twist, th, cov)
    s_a, b_a, s_m, b_m = housing_coefficients(th)
    back = frames.rot_x(-roll[0])  # the certificate's frame: the twist taken out
    s_a, s_m = back @ s_a, back @ s_m
    w_a, w_m = np.linalg.inv(s_a), np.linalg.inv(s_m)
    poses = np.asarray(poses_deg, float)
    r = frames.rotation_matrix(*poses.T)
    g = r[:, 2, :]
    b = np.einsum("nji,j->ni", r, frames.reference_field(dip_deg))
    g_cert = (g @ w_a.T + b_a - c.b_acc) @ c.s_acc.T
    m_cert = (b @ w_m.T + b_m - c.b_mag) @ c.s_mag.T
    now = frames.attitude(g_cert, m_cert)
    steep = np.abs(poses[:, 1]) > azimuth_max_inclination_deg
    az = np.where(steep, np.nan, frames.wrap_deg(now.azimuth_deg - poses[:, 0] % 360.0))
    tf = np.where(steep, np.nan, frames.wrap_deg(now.toolface_deg - poses[:, 2]))
    inc = now.inclination_deg - poses[:, 1]
    eye = np.eye(3)
    mag_ratio = s_m @ np.linalg.inv(c.s_mag)
    mag_scale = 1.0 if field_scale_known else float(np.cbrt(np.linalg.det(mag_ratio)))
    return Drift(
        toolface_zero_deg=float(np.degrees(roll[0])),
        toolface_zero_se_deg=float(np.degrees(np.sqrt(var[0, 0]))),
        max_inc_err_deg=float(np.nanmax(np.abs(inc))),
        max_tf_err_deg=float(np.nanmax(np.abs(tf))),
        max_az_err_deg=float(np.nanmax(np.abs(az))),
        acc_bias_drift_g=c.s_acc @ (b_a - c.b_acc),
        mag_bias_drift=c.s_mag @ (b_m - c.b_mag),
        acc_matrix_drift=float(np.linalg.norm(s_a @ np.linalg.inv(c.s_acc) - eye, 2)),
        mag_matrix_drift=float(np.linalg.norm(mag_ratio / mag_scale - eye, 2)),
    )
