"""Captures in, coefficients out: the calibrator's entry point.

``fit(poses_deg, acc_raw, mag_raw, method=...)`` validates the data and then, whatever
the method:

1. starts the joint model (calib.refine): from stage 1 (the ellipsoid of each sensor,
   calib.ellipsoid) and stage 2 (the exact rotation of each sensor against the poses,
   calib.align) when the readings determine the ellipsoids, else directly from the poses
   (``direct_start``: e.g. toolfaces only at multiples of 90°, which no ellipsoid fit
   can resolve but the stand's poses do);
2. refuses a pose set only when the joint problem itself is singular (its whitened,
   column-equilibrated Jacobian), naming what it cannot determine;
3. fits all 24 coefficients, the field's direction in the stand's frame (dip and the
   stand's azimuth zero against magnetic north) and the stand's inclination zero by
   maximum likelihood, and screens the captures in units of their noise
   (calib.consistency): every inconsistent pose named with its cause, a probe that
   turned in its seat part-way, the χ² of the whole fit against its noise;
4. checks the sensors against their nominal sensitivities (the probe's identity) and the site's
   reference field: the dip is always estimated, and a given dip or total field is a
   check with a tolerance, never a constraint;

and returns ``ProbeCoefficients`` from the method asked for:

- ``"two-stage"`` (default): the joint fit's coefficients (``refine=False``: stage 2's,
  against the poses corrected by the joint fit's stand offsets);
- ``"paper"``: the seed's small-angle decomposition and minimax angles (calib.paper),
  against the same corrected poses, refused when its optimiser did not converge or its
  own residuals at the calibration poses are beyond ``paper_max_error_deg`` (it cannot
  represent a large misalignment, e.g. a sensor mounted 180° round).

The ``fit`` mapping holds the statistics: the dip and the stand's offsets with standard
errors and correlations, the screening, residuals and per-pose errors at the (corrected)
calibration poses, condition numbers, iterations, the coefficients' standard errors and
covariance (which calib.uncertainty propagates into the verdict).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import align, causes, consistency, ellipsoid, excess, frames, noise, paper, qc
from calib.diagnosis import sigmas
from calib.errors import (
    CAUSES,
    CalibrationError,
    DegenerateGeometryError,
    FieldMismatchError,
    FitFailedError,
    InputDataError,
    LeftHandedSensorError,
    NotAnEllipsoidError,
    named,
)
from calib.identifiability import MAX_CONDITION_NUMBER as MAX_CONDITION_NUMBER
from calib.identifiability import check_identifiable, degenerate
from calib.inputs import INTEGER16_LIMIT, Observations, observations
from calib.model import (
    ProbeCoefficients,
    ReferenceField,
    SensorCalibration,
    decomposition_errors,
)
from calib.quantities import ANGLES, FIELD, GRAVITY
from calib.refine import (
    ACC_PARAMS,
    AZIMUTH_ZERO_PARAM,
    DIP_PARAM,
    INCLINATION_ZERO_PARAM,
    MAG_PARAMS,
    N_PARAMS,
    PARAMETER_NAMES,
    PoseNoise,
    RawModel,
    direct_start,
    whitening,
)
from calib.seat import as_seat, housing_parameters
from calib.stand import StandGeometry
from calib.stand import rotation as stand_rotation

METHODS = ("two-stage", "paper")
SENSORS = ("accelerometer", "magnetometer")
Method = Literal["two-stage", "paper"]


@dataclass(frozen=True)
class Tolerances:
    """When the calibrator refuses data rather than fit it."""

    saturation_counts: float = INTEGER16_LIMIT  # |raw| at or above: saturated
    false_alarm_probability: float = consistency.DEFAULT_FALSE_ALARM  # of each test
    stand_repeatability_deg: float = 0.003  # 1σ of each axis' true angle per move
    dip_tolerance_deg: float = 0.25  # the estimated dip against a given reference dip
    # the total field the magnetometer shows through its nominal sensitivity, against a
    # given reference total field (fraction): the probe type's sensitivity spread
    total_field_tolerance_fraction: float = 0.10
    sensitivity_tolerance: float = 0.10  # the accelerometer against its nominal (fraction)
    azimuth_max_inclination_deg: float = 80.0  # for reporting and the paper's objective
    paper_max_error_deg: float = 1.0  # the paper's own INC and AZ error at its poses


@dataclass(frozen=True)
class Nominal:
    """The probe's nominal sensitivities (from its identity), to check the fit against."""

    acc_counts_per_g: float | None = None
    mag_counts_per_ut: float | None = None


@dataclass(frozen=True)
class StandOffsets:
    """The stand's zero offsets, when known (e.g. from qualification): held, not fitted."""

    azimuth_zero_deg: float = 0.0
    inclination_zero_deg: float = 0.0


@dataclass(frozen=True, eq=False)
class KnownGeometry:
    """The stand's geometry the fit holds (calib.stand): a qualification's, with its
    covariance (5×5, of ``StandGeometry.vector``), or the ideal stand's (``qualified``
    False)."""

    geometry: StandGeometry = field(default_factory=StandGeometry)
    covariance: NDArray[np.float64] | None = None
    qualified: bool = False


def _sigma(values: ArrayLike | None, n: int, name: str) -> NDArray | None:
    if values is None:
        return None
    s = np.array(values, dtype=float)
    if s.shape != (n, 3) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise InputDataError(f"{name}: expected ({n}, 3) positive standard errors")
    return s


# numerical failures of numpy and scipy (a ValueError that is no refusal: "residuals are
# not finite", …): each becomes a refusal of the fit, never a traceback
NUMERICAL_FAILURES = (np.linalg.LinAlgError, FloatingPointError, ZeroDivisionError,
                      OverflowError, ValueError)


def _named_refusals(f: Callable[..., ProbeCoefficients]) -> Callable[..., ProbeCoefficients]:
    """Every refusal of ``f`` names a cause and the poses it means (all of them for a
    refusal of the whole set), and a numerical failure is a refusal of its own."""

    @functools.wraps(f)
    def wrapper(poses_deg: ArrayLike, *args: Any, **kwargs: Any) -> ProbeCoefficients:
        try:
            return f(poses_deg, *args, **kwargs)
        except CalibrationError as exc:
            raise named(exc, _all_ids(poses_deg, kwargs.get("pose_ids"))) from None
        except NUMERICAL_FAILURES as exc:
            refusal = FitFailedError(
                f"the captures cannot be fitted: the fit failed numerically "
                f"({type(exc).__name__}: {exc}) — " + CAUSES["fit failed"])
            raise named(refusal, _all_ids(poses_deg, kwargs.get("pose_ids"))) from exc

    return wrapper


def _all_ids(poses_deg: ArrayLike, pose_ids: Sequence[str] | None) -> list[str]:
    if pose_ids is not None:
        return [str(p) for p in pose_ids]
    return [str(i + 1) for i in range(len(np.atleast_2d(np.asarray(poses_deg, dtype=object))))]


@_named_refusals
def fit(
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    method: Method = "two-stage",
    dip_deg: float | None = None,
    total_field_ut: float | None = None,
    serial: str | None = None,
    *,
    pose_ids: Sequence[str] | None = None,
    acc_sigma_counts: ArrayLike | None = None,
    mag_sigma_counts: ArrayLike | None = None,
    acc_std_counts: ArrayLike | None = None,
    mag_std_counts: ArrayLike | None = None,
    expected_std_counts: tuple[float | None, float | None] = (None, None),
    temperature_c: ArrayLike | None = None,
    order: Sequence[int] | None = None,
    exclude: Sequence[str] = (),
    stand_offsets: StandOffsets | None = None,
    seat: ArrayLike | None = None,
    stand: KnownGeometry = KnownGeometry(),
    refine: bool = True,
    nominal: Nominal = Nominal(),
    tolerances: Tolerances = Tolerances(),
) -> ProbeCoefficients:
    """Fit the coefficients of a probe from captures.

    ``poses_deg`` (n, 3): the stand's read-back azimuth, inclination, toolface;
    ``acc_raw``, ``mag_raw`` (n, 3): mean raw counts per pose; ``*_sigma_counts``: the
    standard error of each mean (sample std / √samples); without both, the noise is
    estimated from the residuals; ``*_std_counts`` (n, 3): the sample std of each pose's
    samples, to find stuck, clipped and noisy axes (calib.noise.axis_faults; against each
    other and ``expected_std_counts``, the per-sample noise each sensor should have);
    ``temperature_c`` (n,): the probe's temperature at each pose, to tell a misfit that
    follows it. ``dip_deg``: the site's reference dip, checked against
    the estimate; ``total_field_ut`` None: the field is normalised to 1. ``order``: the
    rows in capture order (default: as given), for the change-point test; ``exclude``:
    pose ids left out; ``stand_offsets``: held at these values instead of fitted;
    ``seat``: the known rotation of the probe's seat on the stand (calib.seat, from the
    station's qualification) — the probe sits at ``R(read-back) · seat``, and the
    coefficients come out against its housing rather than against the seat. ``stand``:
    the stand's geometry (calib.stand) the joint fit holds — with the captures' noise
    known, the fit also estimates it from the captures and refuses
    (``StandGeometryError``) when the two differ or the captures fit only with their own.
    """
    seat_matrix = None if seat is None else as_seat(seat, "seat")
    if method not in METHODS:
        raise InputDataError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if dip_deg is not None and not (np.isfinite(dip_deg) and -90.0 < dip_deg < 90.0):
        raise InputDataError(f"dip: expected a value strictly between −90° and 90°, got {dip_deg}")
    if total_field_ut is not None and not (np.isfinite(total_field_ut) and total_field_ut > 0):
        raise InputDataError(f"total field: expected a positive value in µT, got {total_field_ut}")
    obs = observations(poses_deg, acc_raw, mag_raw, pose_ids, tolerances.saturation_counts)
    n = len(obs)
    sig_a = _sigma(acc_sigma_counts, n, "accelerometer standard errors")
    sig_m = _sigma(mag_sigma_counts, n, "magnetometer standard errors")
    rank = _capture_order(order, n)
    keep = _kept_rows(obs, exclude)
    temps = None if temperature_c is None else np.asarray(temperature_c, float)[keep]
    if acc_std_counts is not None and mag_std_counts is not None:
        stds = [np.asarray(x, float)[keep] for x in (acc_std_counts, mag_std_counts)]
        means = [obs.acc[keep], obs.mag[keep]]
        found = noise.axis_faults(*stds, *means, expected_std_counts,
                                  np.argsort(rank[keep], kind="stable"))
        if found:
            raise noise.axis_refusal(found, [obs.pose_ids[i] for i in keep], means)
    if len(keep) < n:
        obs = Observations(
            tuple(obs.pose_ids[i] for i in keep), obs.poses_deg[keep], obs.acc[keep], obs.mag[keep]
        )
        sig_a = None if sig_a is None else sig_a[keep]
        sig_m = None if sig_m is None else sig_m[keep]
        rank = rank[keep]
        n = len(keep)
    capture_order = np.argsort(rank, kind="stable")
    total = 1.0 if total_field_ut is None else float(total_field_ut)

    start = _start(obs, total)
    joint = _joint(
        obs, start, total, sig_a, sig_m, capture_order, stand_offsets, stand, tolerances, temps
    )
    th = joint.theta
    s_a, b_a = th[0:9].reshape(3, 3), th[9:12]
    s_m, b_m = th[12:21].reshape(3, 3), th[21:24]
    for sensor, s in (("accelerometer", s_a), ("magnetometer", s_m)):
        if np.linalg.det(s) < 0:
            raise LeftHandedSensorError(
                f"{sensor}: the axes form a left-handed triad (a reflection fits the poses, "
                "no rotation does): an axis is wired or mounted inverted"
            )
    field_block = _check_field(s_a, s_m, joint, dip_deg, total_field_ut, nominal, tolerances)
    corrected = obs.poses_deg + np.array(
        [np.degrees(th[AZIMUTH_ZERO_PARAM]), np.degrees(th[INCLINATION_ZERO_PARAM]), 0.0]
    )
    dip = float(np.degrees(th[DIP_PARAM]))
    stats: dict[str, Any] = {"method": method, "poses": n, "excluded": list(exclude)}
    if method == "paper":
        s_a, b_a, s_m, b_m, stats["paper"] = _paper(obs, corrected, start, total, tolerances)
    elif not refine:
        s_a, b_a, s_m, b_m, stats["stage2"] = _stage2_corrected(obs, corrected, start, total)
    stats["refined"] = method == "two-stage" and refine
    if start.ellipsoids is not None:
        stats["geometry"] = {
            k: _geometry(e) for k, e in zip(SENSORS, start.ellipsoids, strict=True)
        }
    stats["start"] = start.kind
    stats.update(joint.stats)
    stats["dip"] = field_block.pop("dip")
    stats["field"] = field_block

    rotations = stand_rotation(
        obs.poses_deg, stand.geometry, *np.degrees(th[[AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM]])
    )
    covariance = joint.covariance
    if seat_matrix is not None:
        # a fixed rotation on the probe's side is part of every fitted S: the fit against
        # the seat, S_fit = seat·S, holds the coefficients against the housing exactly
        s_a, s_m = seat_matrix.T @ s_a, seat_matrix.T @ s_m
        rotations = rotations @ seat_matrix
        t = housing_parameters(seat_matrix)
        covariance = t @ covariance @ t.T
        _housing_statistics(stats, covariance, t)
        stats["seat"] = {"matrix": seat_matrix, "coefficients": "against the probe's housing"}
    acc = SensorCalibration(s_a, b_a, "g")
    mag = SensorCalibration(s_m, b_m, "uT" if total_field_ut is not None else "normalised")
    errors = qc.pose_errors(
        acc.apply(obs.acc),
        mag.apply(obs.mag),
        rotations,
        dip,
        total,
        qc.Limits(azimuth_max_inclination_deg=tolerances.azimuth_max_inclination_deg),
    )
    stats["residuals"] = qc.error_summary(errors, total_field=total)
    stats["per_pose"] = {
        "pose": list(obs.pose_ids),
        **{q.record_key: getattr(errors, q.error_field) for q in (*ANGLES, GRAVITY)},
        FIELD.record_key: errors.field_err / total,
        "consistency_sigma": joint.pose_sigma,
    }
    # the matrices in terms people read, with standard errors when the joint fit's
    # covariance is that of these numbers
    refined = stats["refined"]
    stats["decomposition"] = {
        name: {
            **cal.decompose().to_dict(),
            "standard_errors": (
                decomposition_errors(cal.matrix, covariance[i : i + 9, i : i + 9]).to_dict()
                if refined
                else None
            ),
        }
        for name, cal, i in (("accelerometer", acc, 0), ("magnetometer", mag, 12))
    }
    if not stats["refined"]:  # the joint fit's covariance is not that of these numbers
        stats.pop("covariance")
        stats.pop("standard_errors")
    return ProbeCoefficients(
        accelerometer=acc,
        magnetometer=mag,
        reference=ReferenceField(dip, total_field_ut),
        method=method,
        serial=serial,
        fit=stats,
    )


def _housing_statistics(stats: dict[str, Any], covariance: NDArray, seat_map: NDArray) -> None:
    """The joint fit's standard errors and covariance of the coefficients against the
    housing (``covariance``, 27×27; ``seat_map`` takes the parameters there, 27×27) in
    place of those against the seat."""
    se = np.sqrt(np.diag(covariance))
    stats["standard_errors"] = {
        "accelerometer": _se_block(se[ACC_PARAMS]),
        "magnetometer": _se_block(se[MAG_PARAMS]),
    }
    block = stats["covariance"]
    idx = [PARAMETER_NAMES.index(name) for name in block["parameters"]]
    block["matrix"] = covariance[np.ix_(idx, idx)]
    full = np.zeros((N_PARAMS, N_PARAMS))
    for name, part in block["parts"].items():  # each part turned alike
        full[np.ix_(idx, idx)] = part
        block["parts"][name] = (seat_map @ full @ seat_map.T)[np.ix_(idx, idx)]


def _capture_order(order: Sequence[int] | None, n: int) -> NDArray:
    """Each row's rank in capture order."""
    if order is None:
        return np.arange(n)
    o = np.asarray(order)
    if o.shape != (n,) or sorted(o.tolist()) != list(range(n)):
        raise InputDataError(f"capture order: expected a permutation of the {n} rows")
    rank = np.empty(n, int)
    rank[o] = np.arange(n)
    return rank


def _kept_rows(obs: Observations, exclude: Sequence[str]) -> NDArray:
    unknown = [p for p in exclude if p not in obs.pose_ids]
    if unknown:
        raise InputDataError(
            f"exclude: no pose {', '.join(repr(p) for p in unknown)} in the captures"
        )
    return np.array([i for i, p in enumerate(obs.pose_ids) if p not in set(exclude)], int)


# ---------------------------------------------------------------- the start


@dataclass(frozen=True, eq=False)
class _Start:
    theta: NDArray  # (27) the joint model's start
    kind: str  # "stages" or "direct"
    ellipsoids: tuple[ellipsoid.Ellipsoid, ellipsoid.Ellipsoid] | None
    ellipsoid_problem: str | None  # why there are none


def _start(obs: Observations, total: float) -> _Start:
    try:
        ells = (
            ellipsoid.fit_ellipsoid(obs.acc, "accelerometer"),
            ellipsoid.fit_ellipsoid(obs.mag, "magnetometer"),
        )
    except (DegenerateGeometryError, NotAnEllipsoidError) as exc:
        try:
            theta = direct_start(obs.poses_deg, obs.acc, obs.mag, total)
        except np.linalg.LinAlgError:
            raise degenerate(obs, total, None) from None
        return _Start(theta, "direct", None, str(exc))
    s = _stage2(obs, obs.poses_deg, ells, total)
    return _Start(RawModel.pack(*s[:4], s[4]), "stages", ells, None)


def _stage2(
    obs: Observations, poses_deg: NDArray, ells: tuple, total: float
) -> tuple[NDArray, NDArray, NDArray, NDArray, float, dict]:
    """Stage 2 on stage 1: each sensor's rotation against these poses (and the dip)."""
    acc_e, mag_e = ells
    rotations = frames.rotation_matrix(*poses_deg.T)
    s0_acc, s0_mag = acc_e.sphere_map(1.0), mag_e.sphere_map(total)
    b_a, b_m = acc_e.center, mag_e.center
    acc_align = align.align_accelerometer((obs.acc - b_a) @ s0_acc.T, rotations[:, 2, :])
    s_a = acc_align.rotation @ s0_acc
    g_cal = (obs.acc - b_a) @ s_a.T
    u_m = (obs.mag - b_m) @ (s0_mag / total).T
    mag_align = align.align_magnetometer(u_m, g_cal, rotations, None)
    s_m = mag_align.rotation @ s0_mag
    stats = {
        sensor: {"iterations": a.iterations, "rms_residual_deg": a.rms_residual_deg}
        for sensor, a in (("accelerometer", acc_align), ("magnetometer", mag_align))
    }
    return s_a, b_a, s_m, b_m, float(mag_align.dip_deg), stats


def _stage2_corrected(
    obs: Observations, corrected: NDArray, start: _Start, total: float
) -> tuple[NDArray, NDArray, NDArray, NDArray, dict]:
    if start.ellipsoids is None:
        raise DegenerateGeometryError(
            f"stage 2 alone needs each sensor's ellipsoid, and {start.ellipsoid_problem}; "
            "fit with the joint refinement instead"
        )
    s_a, b_a, s_m, b_m, _, stats = _stage2(obs, corrected, start.ellipsoids, total)
    return s_a, b_a, s_m, b_m, stats


# ---------------------------------------------------------------- the joint fit


@dataclass(frozen=True, eq=False)
class _Joint:
    theta: NDArray
    covariance: NDArray  # (27, 27) of theta
    dip_se_deg: float
    stats: dict[str, Any]
    pose_sigma: list[float | None]
    screening: consistency.Screening


def _joint(
    obs: Observations,
    start: _Start,
    total: float,
    sig_a: NDArray | None,
    sig_m: NDArray | None,
    capture_order: NDArray,
    offsets: StandOffsets | None,
    stand: KnownGeometry,
    tol: Tolerances,
    temperature_c: NDArray | None = None,
) -> _Joint:
    n = len(obs)
    model = RawModel.for_poses(obs.poses_deg, total, stand.geometry.vector())
    observed = np.hstack([obs.acc, obs.mag])
    theta0 = start.theta.copy()
    free = np.ones(N_PARAMS, bool)
    if offsets is not None:
        free[[AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM]] = False
        theta0[AZIMUTH_ZERO_PARAM] = np.radians(offsets.azimuth_zero_deg)
        theta0[INCLINATION_ZERO_PARAM] = np.radians(offsets.inclination_zero_deg)
    noise_known = sig_a is not None and sig_m is not None
    noise = (
        PoseNoise.of(n, sig_a, sig_m, tol.stand_repeatability_deg) if noise_known else None
    )
    check_identifiable(obs, model, theta0, free, total)
    judged = causes.judge(causes.Captures(
        model, theta0, observed, obs.pose_ids, noise, free, capture_order,
        tol.false_alarm_probability, stand.covariance, stand.qualified, temperature_c,
    ))
    s, details, geometry = judged.screening, judged.details, judged.geometry
    r = s.refinement
    covariance = r.covariance[:N_PARAMS, :N_PARAMS]
    parts: dict[str, NDArray] = {}
    if judged.excess is not None and judged.excess.applied:
        # what the excess adds: against the same fit at the captures' stated noise
        stated = _stated_covariance(model.take(s.retained), r.theta, noise.take(s.retained),
                                    r.free)
        parts["vibration"] = covariance - stated[:N_PARAMS, :N_PARAMS]
    warm = None
    if temperature_c is not None and judged.noise is not None:
        warm = excess.warm_up(r, temperature_c[s.retained],
                              excess.drift_prior_counts_per_c(r.theta, total))
    if warm is not None:
        parts["warm-up"] = warm.covariance
        covariance = covariance + warm.covariance
    t = consistency.deletion_statistics(r)
    pose_sigma = [None if not np.isfinite(z) else float(z) for z in sigmas(t, 6)]
    se = np.sqrt(np.diag(covariance))
    kept = np.flatnonzero(r.free[:N_PARAMS])
    stats: dict[str, Any] = {
        "consistency": details["consistency"],
        "stand": {
            **_stand_block(r.theta, r.covariance, offsets is None),
            "geometry": {
                "held": stand.geometry.to_dict(),
                "qualified": stand.qualified,
                "test": None if geometry is None else geometry.to_dict(),
            },
        },
        "refinement": {
            "iterations": r.iterations,
            "condition_number": r.condition_number,
            "chi2": r.chi2,
            "dof": r.dof,
            "reduced_chi2": dict(zip(SENSORS, r.reduced_chi2, strict=True)),
            "rms_residual_counts": dict(zip(SENSORS, r.rms_residual_counts, strict=True)),
            "weighted": {"accelerometer": sig_a is not None, "magnetometer": sig_m is not None},
        },
        "standard_errors": {
            "accelerometer": _se_block(se[ACC_PARAMS]),
            "magnetometer": _se_block(se[MAG_PARAMS]),
        },
        "covariance": {
            "parameters": [PARAMETER_NAMES[i] for i in kept],
            "matrix": covariance[np.ix_(kept, kept)],
            "units": "counts, and radians for the angles",
            "parts": {k: v[np.ix_(kept, kept)] for k, v in parts.items()},
        },
        "excess_variance": None if judged.excess is None else judged.excess.to_dict(),
        "warm_up": None if warm is None else warm.to_dict(),
    }
    return _Joint(
        r.theta[:N_PARAMS], covariance, float(np.degrees(se[DIP_PARAM])), stats, pose_sigma, s,
    )


def _stated_covariance(
    model: RawModel, theta: NDArray, noise: PoseNoise, free: NDArray
) -> NDArray:
    """The covariance of the parameters at ``theta`` that the captures' stated noise alone
    gives: the inverse of the whitened normal matrix."""
    jac = model.jacobian(theta)[:, :, free]
    white = (whitening(model.covariance(theta, noise)) @ jac).reshape(-1, jac.shape[2])
    out = np.zeros((len(free), len(free)))
    idx = np.flatnonzero(free)
    out[np.ix_(idx, idx)] = np.linalg.pinv(white.T @ white)
    return out


def _stand_block(theta: NDArray, cov: NDArray, estimated: bool) -> dict[str, Any]:
    se = np.sqrt(np.diag(cov))
    block: dict[str, Any] = {"estimated": estimated}
    offsets = (("azimuth_zero", AZIMUTH_ZERO_PARAM), ("inclination_zero", INCLINATION_ZERO_PARAM))
    for key, k in offsets:
        block[f"{key}_deg"] = float(np.degrees(theta[k]))
        block[f"{key}_se_deg"] = float(np.degrees(se[k])) if estimated else None
    if estimated:
        unit = np.where(se > 0, se, 1.0)
        corr = cov / np.outer(unit, unit)
        a, i, d = AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM, DIP_PARAM
        block["correlation"] = {
            "azimuth_zero_inclination_zero": float(corr[a, i]),
            "azimuth_zero_dip": float(corr[a, d]),
            "inclination_zero_dip": float(corr[i, d]),
        }
        for key, k in offsets:
            c = np.abs(corr[k, :24])
            j = int(np.argmax(c))
            block["correlation"][f"{key}_max_coefficient"] = {
                "parameter": PARAMETER_NAMES[j], "correlation": float(corr[k, j])
            }
    return block


# ---------------------------------------------------------------- checks


def _check_field(
    s_a: NDArray,
    s_m: NDArray,
    joint: _Joint,
    dip_ref: float | None,
    total_ref: float | None,
    nominal: Nominal,
    tol: Tolerances,
) -> dict[str, Any]:
    """The sensors against their nominal sensitivity and the field against the site's
    reference: the dip estimated against a given dip, the total field the magnetometer
    shows through its nominal sensitivity against a given total field."""
    k_acc = _counts_per_unit(s_a)
    if nominal.acc_counts_per_g is not None:
        ratio = k_acc / nominal.acc_counts_per_g
        if abs(ratio - 1.0) > tol.sensitivity_tolerance:
            raise FieldMismatchError(
                f"accelerometer: the readings give {k_acc:.1f} counts/g against the nominal "
                f"{nominal.acc_counts_per_g:g} ({100 * (ratio - 1):+.1f} %, tolerance "
                f"±{100 * tol.sensitivity_tolerance:g} %): the sensor is not the nominal type "
                "or is faulty", {"cause": "sensitivity"}
            )
    dip = float(np.degrees(joint.theta[DIP_PARAM]))
    if not -90.0 < dip < 90.0:
        raise FitFailedError(
            f"the dip went to {dip:.1f}°, outside −90° … 90°: the magnetometer data do not "
            "fit a field of any dip"
        )
    if dip_ref is not None and abs(dip - dip_ref) > tol.dip_tolerance_deg:
        raise FieldMismatchError(
            f"magnetometer: the data show a dip of {dip:.2f}° but the reference dip is "
            f"{dip_ref:.2f}° (tolerance ±{tol.dip_tolerance_deg:g}°): the reference field is "
            "wrong for this site, or the field at the stand is disturbed"
        )
    k_mag = _counts_per_unit(s_m)  # per µT when the total field is given, else per unit field
    shown = None
    if nominal.mag_counts_per_ut is not None:
        shown = k_mag * (total_ref or 1.0) / nominal.mag_counts_per_ut
        off = None if total_ref is None else shown / total_ref - 1.0
        if off is not None and abs(off) > tol.total_field_tolerance_fraction:
            raise FieldMismatchError(
                f"magnetometer: through its nominal sensitivity ({nominal.mag_counts_per_ut:g} "
                f"counts/µT) the probe sees a total field of {shown:.1f} µT but the reference "
                f"total field is {total_ref:g} µT ({100 * off:+.1f} %, "
                f"tolerance ±{100 * tol.total_field_tolerance_fraction:g} %): the reference "
                "field is wrong for this site, or the field at the stand is disturbed, or the "
                "magnetometer is not the nominal type"
            )
    return {
        "dip": {
            "value_deg": dip,
            "se_deg": joint.dip_se_deg,
            "source": "estimated",
            "reference_deg": dip_ref,
            "difference_deg": None if dip_ref is None else dip - dip_ref,
            "tolerance_deg": tol.dip_tolerance_deg,
        },
        "total_field_ut": total_ref,
        "from_nominal_sensitivity_ut": shown,
        "tolerance_fraction": tol.total_field_tolerance_fraction,
        "accelerometer_counts_per_g": k_acc,
        "magnetometer_counts_per_unit": k_mag,
    }


def _counts_per_unit(s: NDArray) -> float:
    return float(np.cbrt(abs(np.linalg.det(np.linalg.inv(s)))))


# ---------------------------------------------------------------- the paper's method


def _paper(
    obs: Observations, corrected: NDArray, start: _Start, total: float, tol: Tolerances
) -> tuple[NDArray, NDArray, NDArray, NDArray, dict]:
    if start.ellipsoids is None:
        raise DegenerateGeometryError(
            f"the paper's method needs each sensor's ellipsoid, and {start.ellipsoid_problem}; "
            "use the two-stage method"
        )
    acc_e, mag_e = start.ellipsoids
    r = frames.rotation_matrix(*corrected.T)
    p = paper.fit_paper(
        acc_e, mag_e, obs.acc, obs.mag, r[:, 2, :], r[:, 0, :], total,
        tol.azimuth_max_inclination_deg,
    )
    for sensor, mm, what in (
        ("accelerometer", p.acc_minimax, "inclination"),
        ("magnetometer", p.mag_minimax, "azimuth"),
    ):
        if mm.failed:
            raise FitFailedError(
                f"{sensor}: the paper's minimax optimiser failed ({mm.message}); use the "
                "two-stage method"
            )
        if mm.max_error_deg > tol.paper_max_error_deg:
            raise FitFailedError(
                f"{sensor}: the paper's method leaves a {what} error of "
                f"{mm.max_error_deg:.2f}° at its own calibration poses (limit "
                f"{tol.paper_max_error_deg:g}°): its small-angle model cannot represent this "
                "sensor's misalignment (mounted rotated?); use the two-stage method"
            )
    stats = {
        sensor: {
            "k": list(shape.k),
            "alpha_beta_gamma_deg": list(np.degrees([shape.alpha, shape.beta, shape.gamma])),
            "phi_theta_delta_deg": list(np.degrees(mm.angles_rad)),
            "minimax_max_error_deg": mm.max_error_deg,
            "objective": objective,
            "iterations": mm.iterations,
            "converged": mm.converged,
            "optimiser": mm.message,
        }
        for sensor, shape, mm, objective in (
            ("accelerometer", p.acc_shape, p.acc_minimax, "inclination"),
            ("magnetometer", p.mag_shape, p.mag_minimax, "azimuth"),
        )
    }
    return p.acc_matrix, acc_e.center, p.mag_matrix, mag_e.center, stats


# ---------------------------------------------------------------- statistics


def _geometry(ell: ellipsoid.Ellipsoid) -> dict[str, float]:
    return {
        "spread": ell.geometry.spread,
        "quadric_margin": ell.geometry.quadric_margin,
        "ellipsoid_axis_ratio": ell.condition(),
    }


def _se_block(se: NDArray) -> dict[str, list]:
    return {"matrix": se[:9].reshape(3, 3).tolist(), "bias": se[9:12].tolist()}
