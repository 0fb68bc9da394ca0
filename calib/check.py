"""The intermediate check: the station seen by its check standard between qualifications.

A check standard is a probe whose coefficients are known — its certificate's S and b per
sensor, against its housing, the magnetometer in µT (``calib.seat.Certificate``). Seated,
its raw readings through them are the gravity and the field in its housing's frame, and
what is left to explain them is the station's own state. The model is calib.refine's joint
model with the coefficients held and every pose "turned in the seat":

- the seat: how the probe sits against the stand's last axis, ``M`` (a rotation vector:
  its tilt across the tool axis — the qualification's correction — and its twist about
  it, the toolface zero), and the field fixed to the seat (hard iron, all three
  components: the standard's own bias is known);
- the stand: its azimuth zero against magnetic north, its inclination zero and its
  geometry (calib.stand's five numbers);
- the site: the dip and the total field (the Earth's field varies by tens of nT in a day:
  it is estimated, never taken for the seat's).

Fifteen parameters (``PARAMETER_NAMES``) from one short tour: ``fit_check`` estimates them by
maximum likelihood with their covariance, and ``estimate`` turns them into the station's
terms (``QUANTITY_NAMES``, with their covariance). ``judge`` compares those with the same
terms at the qualification (``GROUPS``): a group fails when its change is beyond its limit
*and* significant in units of both standard errors (a χ² at the check's false-alarm
probability, split over the judged groups), so a clean station fails a check at most that
often and a change within its limit never does. ``detectable`` is the smallest change of a
group a check of this noise detects with 99 %: its sensitivity, from its own covariance.
``information`` and ``criterion_matrix`` are the model's Fisher information at a nominal
standard and the criterion weighing it, for the check's pose-set design (``design_check``).

Everything here is a pure function of numbers.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from calib import design, frames, tour
from calib.distributions import chi2, norm
from calib.errors import InputDataError
from calib.information import Noise, covariance
from calib.quantities import CHECK_TERMS
from calib.refine import PoseNoise, RawModel, solve_lm, whitening
from calib.seat import Certificate, propagate, swing_twist
from calib.stand import N_GEOMETRY
from calib.stand import NAMES as GEOMETRY_NAMES

# the check's parameters: calib.refine's θ after its 24 coefficients (dip, the zero offsets,
# the turn in the seat, the geometry, the seat's field), then the total field
DIP, AZIMUTH_ZERO, INCLINATION_ZERO = 0, 1, 2
SEAT_ROTATION = slice(3, 6)  # radians, the stand's last frame to the probe's
GEOMETRY = slice(6, 6 + N_GEOMETRY)
SEAT_FIELD = slice(GEOMETRY.stop, GEOMETRY.stop + 3)  # µT, in the stand's last frame
TOTAL_FIELD = SEAT_FIELD.stop  # µT
N_CHECK = TOTAL_FIELD + 1
PARAMETER_NAMES = (
    "dip", "azimuth_zero", "inclination_zero", "seat_rotation_x", "seat_rotation_y",
    "seat_rotation_z", *GEOMETRY_NAMES, "seat_field_x", "seat_field_y", "seat_field_z",
    "total_field",
)  # fmt: skip

# what a check reports, in the station's terms (the qualification's measurement names)
QUANTITY_NAMES = tuple(name for name, _ in CHECK_TERMS)
N_QUANTITIES = len(QUANTITY_NAMES)
POWER = 0.99  # a check's sensitivity: the change it detects this often


@dataclass(frozen=True)
class Group:
    """Quantities judged together: their change's size (a vector's magnitude, or its
    largest component) against one limit."""

    key: str  # the [checks] limit's name without its unit: "seat_field"
    rows: slice  # into QUANTITY_NAMES
    unit: str  # "nT", "deg", "ppm"
    size: Literal["magnitude", "largest"]
    cause: Literal["seat", "stand"]
    words: str

    @property
    def dims(self) -> int:
        return self.rows.stop - self.rows.start


GROUPS = (
    Group("seat_field", slice(0, 3), "nT", "magnitude", "seat",
          "the magnetic field of the seat (a magnetised seat or clamp)"),
    Group("seat_tilt", slice(3, 5), "deg", "magnitude", "seat", "the seat's tilt"),
    Group("toolface_zero", slice(5, 6), "deg", "largest", "seat",
          "the seat's toolface zero (not corrected by any EOL)"),
    Group("stand_azimuth_zero", slice(6, 7), "deg", "largest", "stand",
          "the stand's azimuth zero"),
    Group("stand_inclination_zero", slice(7, 8), "deg", "largest", "stand",
          "the stand's inclination zero"),
    Group("stand_axis_tilt", slice(8, 10), "deg", "largest", "stand",
          "the stand's axes off perpendicular"),
    Group("stand_encoder_scale", slice(10, 13), "ppm", "largest", "stand",
          "the stand's encoder scales"),
)  # fmt: skip
BY_KEY = {g.key: g for g in GROUPS}


# ---------------------------------------------------------------- the model


def _model(poses_deg: NDArray, total_field: float) -> RawModel:
    n = len(poses_deg)
    return replace(RawModel.for_poses(poses_deg, total_field).with_slip(np.ones(n, bool)),
                   fit_geometry=True, seat_field=True)


def _theta(standard: Certificate, phi: NDArray) -> NDArray[np.float64]:
    """calib.refine's θ (its 24 coefficients, then the check's parameters but the field)."""
    held = RawModel.pack(standard.s_acc, standard.b_acc, standard.s_mag, standard.b_mag, 0.0)
    return np.concatenate([held[:24], phi[:TOTAL_FIELD]])


def predict(
    poses_deg: ArrayLike, standard: Certificate, phi: ArrayLike
) -> NDArray[np.float64]:
    """The standard's mean raw readings (n, 6) at read-back poses, for parameters ``phi``."""
    p, x = np.asarray(poses_deg, float).reshape(-1, 3), np.asarray(phi, float)
    return _model(p, x[TOTAL_FIELD]).predict(_theta(standard, x))


def _jacobian(model: RawModel, standard: Certificate, phi: NDArray) -> NDArray[np.float64]:
    """d(raw readings)/dφ: (n, 6, N_CHECK)."""
    m = replace(model, total_field=phi[TOTAL_FIELD])
    theta = _theta(standard, phi)
    jac = np.zeros((len(model), 6, N_CHECK))
    jac[:, :, :TOTAL_FIELD] = m.jacobian(theta)[:, :, 24:]
    # the Earth's field is linear in F: its direction in the probe's frame, through W
    unit = replace(m, total_field=1.0, seat_field=False)
    _, b = unit.vectors(theta[: unit.n_params])
    jac[:, 3:, TOTAL_FIELD] = b @ np.linalg.inv(standard.s_mag).T
    return jac


# ---------------------------------------------------------------- the fit


@dataclass(frozen=True, eq=False)
class CheckFit:
    """The check's parameters from its captures, and how well they explain them."""

    phi: NDArray[np.float64]  # (N_CHECK,)
    covariance: NDArray[np.float64]  # (N_CHECK, N_CHECK)
    chi2: float  # Σ whitened residual², over all readings
    dof: int
    whitened_residuals: NDArray[np.float64]  # (n, 6)

    def chi2_limit(self, false_alarm: float) -> float:
        """The χ² clean captures of a sound standard exceed with probability ``false_alarm``
        (a standard that moved in its seat, a disturbed pose, a wrong certificate: more)."""
        return float(chi2.isf(false_alarm, self.dof))

    @property
    def dip_deg(self) -> float:
        return float(np.degrees(self.phi[DIP]))

    @property
    def total_field_ut(self) -> float:
        return float(self.phi[TOTAL_FIELD])


def _start(poses: NDArray, g: NDArray, m: NDArray) -> NDArray[np.float64]:
    """The parameters' start: the site's field from the calibrated readings, the azimuth
    zero from their azimuths against the read-back (where the azimuth is defined), the rest
    nothing."""
    phi = np.zeros(N_CHECK)
    phi[DIP] = np.radians(np.median(frames.dip_deg(g, m)))
    phi[TOTAL_FIELD] = float(np.median(np.linalg.norm(m, axis=1)))
    level = np.abs(poses[:, 1]) < 70.0
    if level.any():
        d = np.radians(frames.azimuth_deg(g[level], m[level]) - poses[level, 0])
        phi[AZIMUTH_ZERO] = float(np.arctan2(np.sin(d).mean(), np.cos(d).mean()))
    return phi


def fit_check(
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    noise: PoseNoise,
    standard: Certificate,
) -> CheckFit:
    """The station's state from a check standard's captures: ``poses_deg`` (n, 3) the
    stand's read-back, ``acc_raw``, ``mag_raw`` (n, 3) mean raw counts, ``noise`` each
    pose's (calib.refine), ``standard`` its certificate (µT). The covariance is scaled up
    (never down) by the reduced χ², as calib.refine's is."""
    poses = np.asarray(poses_deg, float).reshape(-1, 3)
    acc, mag = np.asarray(acc_raw, float), np.asarray(mag_raw, float)
    n = len(poses)
    if acc.shape != (n, 3) or mag.shape != (n, 3):
        raise InputDataError("the check: poses and readings must have n rows of 3")
    if 6 * n <= N_CHECK:
        raise InputDataError(f"the check needs more than {N_CHECK // 6} poses, got {n}")
    g = (acc - standard.b_acc) @ standard.s_acc.T
    m = (mag - standard.b_mag) @ standard.s_mag.T
    phi0 = _start(poses, g, m)
    model = _model(poses, phi0[TOTAL_FIELD])
    white = whitening(model.covariance(_theta(standard, phi0), noise))
    observed = np.hstack([acc, mag])

    def residuals(x: NDArray) -> NDArray:
        e = replace(model, total_field=x[TOTAL_FIELD]).predict(_theta(standard, x)) - observed
        return np.einsum("nij,nj->ni", white, e).ravel()

    def jacobian(x: NDArray) -> NDArray:
        return (white @ _jacobian(model, standard, x)).reshape(6 * n, N_CHECK)

    result = solve_lm(residuals, phi0, jacobian, "the check's fit", "its information")
    jac = jacobian(result.x)
    cov, _ = covariance(jac.T @ jac)
    r = result.fun.reshape(n, 6)
    chi2_value, dof = float(np.sum(r**2)), 6 * n - N_CHECK
    return CheckFit(result.x, cov * max(1.0, chi2_value / dof), chi2_value, dof, r)


# ---------------------------------------------------------------- the station's terms


@dataclass(frozen=True, eq=False)
class Estimate:
    """The station's terms (QUANTITY_NAMES: nT, degrees, ppm) with their covariance."""

    values: NDArray[np.float64]  # (N_QUANTITIES,)
    covariance: NDArray[np.float64]  # (N_QUANTITIES, N_QUANTITIES)

    def se(self) -> NDArray[np.float64]:
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    def to_dict(self) -> dict[str, list]:
        return {"names": list(QUANTITY_NAMES), "values": self.values.tolist(),
                "covariance": self.covariance.tolist()}

    @classmethod
    def from_dict(cls, doc: object, where: str = "estimate") -> Estimate:
        """From ``to_dict``'s form, checked (``InputDataError`` naming what is wrong)."""
        if not isinstance(doc, Mapping) or list(doc.get("names") or []) != list(QUANTITY_NAMES):
            raise InputDataError(f"{where}: expected the check's quantities {QUANTITY_NAMES}")
        try:
            values = np.array(doc["values"], dtype=float)
            cov = np.array(doc["covariance"], dtype=float)
        except (KeyError, TypeError, ValueError):
            raise InputDataError(f"{where}: values and covariance must be numbers") from None
        if values.shape != (N_QUANTITIES,) or cov.shape != (N_QUANTITIES, N_QUANTITIES):
            raise InputDataError(f"{where}: expected {N_QUANTITIES} values and their covariance")
        if not (np.all(np.isfinite(values)) and np.all(np.isfinite(cov))
                and np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov)[0] > -1e-9 * abs(
                    cov).max(initial=1.0)):
            raise InputDataError(f"{where}: not finite values with a covariance")
        return cls(values, cov)


def station_terms(phi: ArrayLike) -> NDArray[np.float64]:
    """The station's terms (QUANTITY_NAMES) of the check's parameters."""
    x = np.asarray(phi, float)
    m = Rotation.from_rotvec(x[SEAT_ROTATION]).as_matrix()
    tilt, twist = swing_twist(m)
    g = x[GEOMETRY]
    return np.concatenate([
        m.T @ x[SEAT_FIELD] * 1e3,  # the field as the probe's frame sees it, nT
        np.degrees(tilt), [np.degrees(twist)],
        np.degrees(x[[AZIMUTH_ZERO, INCLINATION_ZERO]]),
        np.degrees(g[:2]), g[2:] * 1e6,
    ])


def estimate(fit: CheckFit) -> Estimate:
    """The station's terms of a check's fit, with their covariance (linearised)."""
    values, cov = propagate(station_terms, fit.phi, fit.covariance)
    return Estimate(values, cov)


# ---------------------------------------------------------------- the judgement


@dataclass(frozen=True)
class GroupResult:
    """One group of the check against the qualification."""

    key: str
    change: tuple[float, ...]  # now − then, in the group's unit
    change_se: tuple[float, ...]  # both standard errors together
    size: float  # the change's magnitude (or its largest component)
    limit: float | None  # None: reported, not judged
    chi2: float  # Δᵀ·(C_now + C_then)⁻¹·Δ
    chi2_limit: float  # its threshold at the group's share of the false-alarm probability
    detectable: float  # the smallest change detected with POWER
    failed: bool  # beyond the limit and significant

    @property
    def significant(self) -> bool:
        return self.chi2 > self.chi2_limit

    @property
    def beyond_limit(self) -> bool:
        return self.limit is not None and self.size > self.limit


def _size(delta: NDArray, how: str) -> float:
    return float(np.linalg.norm(delta)) if how == "magnitude" else float(np.max(np.abs(delta)))


def detectable(cov: ArrayLike, how: str, limit: float | None, chi2_limit: float,
               power: float = POWER) -> float:
    """The smallest change (of the group's size) this covariance detects with probability
    ``power``, in its worst direction (linearised): beyond both the limit and the
    significance threshold by ``z(power)`` standard errors."""
    c = np.atleast_2d(np.asarray(cov, float))
    worst = (float(np.sqrt(max(np.linalg.eigvalsh(c)[-1], 0.0))) if how == "magnitude"
             else float(np.sqrt(max(np.diag(c).max(), 0.0))))
    floor = max(limit or 0.0, float(np.sqrt(chi2_limit)) * worst)
    return floor + float(norm.ppf(power)) * worst


def judge(
    now: Estimate,
    then: Estimate,
    limits: Mapping[str, float | None],
    false_alarm: float,
) -> tuple[GroupResult, ...]:
    """Each group's change since ``then`` (the qualification's terms by the same model),
    judged against its limit (``limits``: group key → limit, None or absent: reported
    only). The false-alarm probability is split over the judged groups (Bonferroni)."""
    if not 0.0 < false_alarm < 1.0:
        raise InputDataError(f"false-alarm probability: expected 0 … 1, got {false_alarm!r}")
    judged = [g for g in GROUPS if limits.get(g.key) is not None]
    share = false_alarm / max(len(judged), 1)
    out = []
    for g in GROUPS:
        limit = limits.get(g.key)
        delta = now.values[g.rows] - then.values[g.rows]
        c = now.covariance[g.rows, g.rows] + then.covariance[g.rows, g.rows]
        inv, _ = covariance(c)
        t = float(delta @ inv @ delta)
        threshold = float(chi2.isf(share if limit is not None else false_alarm, g.dims))
        size = _size(delta, g.size)
        failed = limit is not None and size > limit and t > threshold
        out.append(GroupResult(
            g.key, tuple(float(v) for v in delta), tuple(float(v) for v in np.sqrt(np.diag(c))),
            size, limit, t, threshold, detectable(c, g.size, limit, threshold), failed,
        ))
    return tuple(out)


# ---------------------------------------------------------------- the pose set


def _nominal(noise: Noise) -> tuple[Certificate, NDArray[np.float64]]:
    """A nominal standard (its readings in g and µT) and the check's parameters at a
    clean station of the site ``noise`` describes."""
    eye, zero = np.eye(3), np.zeros(3)
    phi = np.zeros(N_CHECK)
    phi[DIP] = np.radians(noise.dip_deg)
    phi[TOTAL_FIELD] = noise.total_field_ut
    return Certificate(eye, zero, eye, zero), phi


def information(poses_deg: ArrayLike, samples: ArrayLike, noise: Noise) -> NDArray[np.float64]:
    """(n, N_CHECK, 6) Uᵢ with ``UᵢUᵢᵀ`` the Fisher information of pose i about the
    check's parameters, at a nominal standard (the model is invariant to its
    coefficients) with ``samples`` per pose."""
    p = np.asarray(poses_deg, float).reshape(-1, 3)
    root = np.sqrt(np.broadcast_to(np.asarray(samples, float), (len(p),)))[:, None]
    standard, phi = _nominal(noise)
    model = _model(p, noise.total_field_ut)
    pose_noise = PoseNoise.of(len(p), noise.acc_g / root, noise.mag_ut / root, noise.stand_deg)
    chol = np.linalg.cholesky(model.covariance(_theta(standard, phi), pose_noise))
    return np.swapaxes(np.linalg.solve(chol, _jacobian(model, standard, phi)), 1, 2)


# each group's parameters at a clean station (its terms there are its parameters, in
# radians, µT and fractions), and the factor from its unit to theirs
_GROUP_PARAMS = {
    "seat_field": (list(range(SEAT_FIELD.start, SEAT_FIELD.stop)), 1e-3),
    "seat_tilt": ([SEAT_ROTATION.start + 1, SEAT_ROTATION.start + 2], np.pi / 180.0),
    "stand_azimuth_zero": ([AZIMUTH_ZERO], np.pi / 180.0),
    "stand_inclination_zero": ([INCLINATION_ZERO], np.pi / 180.0),
    "stand_axis_tilt": ([GEOMETRY.start, GEOMETRY.start + 1], np.pi / 180.0),
    "stand_encoder_scale": (list(range(GEOMETRY.start + 2, GEOMETRY.stop)), 1e-6),
}


def criterion_matrix(limits: Mapping[str, float | None]) -> NDArray[np.float64]:
    """M with ``trace(M·Cov)`` the check's criterion: each judged parameter's variance in
    units of its group's limit², summed (the site's field and the twist weigh nothing)."""
    m = np.zeros((N_CHECK, N_CHECK))
    for key, (params, factor) in _GROUP_PARAMS.items():
        limit = limits.get(key)
        if limit is not None:
            m[params, params] = 1.0 / (limit * factor) ** 2
    return m


@dataclass(frozen=True)
class CheckDesign:
    """A check's pose set in visiting order and what it gives."""

    poses_deg: NDArray[np.float64]  # (n, 3)
    samples: int
    time: tour.TourTime  # from home
    bound: Estimate  # the Cramér–Rao bound of the station's terms at a clean station


def assess_check(
    poses_deg: ArrayLike, samples: int, noise: Noise, kin: tour.StandKinematics,
    rate_hz: float,
) -> CheckDesign:
    """The stand time (in the given order, from home) and the Cramér–Rao bound of a check's
    pose set."""
    p = np.asarray(poses_deg, float).reshape(-1, 3)
    u = information(p, samples, noise)
    cov, _ = covariance(np.einsum("npk,nqk->pq", u, u))
    _, phi = _nominal(noise)
    values, bound = propagate(station_terms, phi, cov)
    return CheckDesign(p, samples, tour.tour_time(p, kin, samples / rate_hz),
                       Estimate(values, bound))


def design_check(
    kin: tour.StandKinematics,
    noise: Noise,
    limits: Mapping[str, float | None],
    poses: int = 12,
    samples: int = 100,
    rate_hz: float = 100.0,
    budget_s: float | None = None,
    step_deg: float = 30.0,
    starts: int = 12,
    seed: int = 0,
) -> CheckDesign:
    """The check's poses: ``poses`` of a candidate grid within the stand's travel, chosen for
    the criterion (``criterion_matrix``) traded against tour time (calib.design.choose), or
    within ``budget_s`` of stand time the most informative that fits; in one least-time
    tour from home."""
    candidates = design.candidate_poses(kin, step_deg, 15.0, step_deg)
    u = information(candidates, samples, noise)
    chosen, _ = design.choose(u, criterion_matrix(limits), candidates, kin, poses,
                              samples / rate_hz, starts=starts, seed=seed, budget_s=budget_s)
    return assess_check(candidates[chosen], samples, noise, kin, rate_hz)
