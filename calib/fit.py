"""Captures in, coefficients out: the calibrator's entry point.

``fit(poses_deg, acc_raw, mag_raw, method=...)`` validates the data, runs stage 1 (the
ellipsoid of each sensor, calib.ellipsoid), then either

- ``"two-stage"`` (default): stage 2, the exact rotation of each sensor against the
  poses (calib.align), and the joint refinement of all coefficients and the dip by
  least squares on the raw readings (calib.refine; ``refine=False`` stops after stage 2);
- ``"paper"``: the seed's small-angle decomposition and minimax angles (calib.paper),

and returns ``ProbeCoefficients`` whose ``fit`` mapping holds the statistics: the
geometry of the data, residuals, per-pose angle errors at the calibration poses,
condition numbers, iterations, the coefficients' standard errors and the dip.

The data are refused (a ``calib.errors.CalibrationError``) when they cannot support a
fit: NaN or saturated readings, too few poses, poses that do not span enough
orientations for a sensor's ellipsoid, readings that are not on an ellipsoid, a
left-handed sensor, a pose whose readings disagree with the rest, or a magnetometer that
disagrees with the reference field (the dip given against the dip the data show, or the
sensitivity against the nominal one when that is given).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import align, ellipsoid, frames, paper, qc
from calib.errors import (
    FieldMismatchError,
    FitFailedError,
    InconsistentPoseError,
    InputDataError,
)
from calib.inputs import INTEGER16_LIMIT, Observations, observations
from calib.model import (
    ProbeCoefficients,
    ReferenceField,
    SensorCalibration,
    decomposition_errors,
)
from calib.refine import ACC_PARAMS, DIP_PARAM, MAG_PARAMS, RawModel
from calib.refine import refine as refine_joint

METHODS = ("two-stage", "paper")
SENSORS = ("accelerometer", "magnetometer")
Method = Literal["two-stage", "paper"]


@dataclass(frozen=True)
class Tolerances:
    """When the calibrator refuses data rather than fit it."""

    saturation_counts: float = INTEGER16_LIMIT  # |raw| at or above: saturated
    # A pose whose calibrated vector is farther than this from its reference (arc, or the
    # same fraction of the magnitude) did not see what the others saw.
    max_pose_residual_deg: float = 0.5
    dip_tolerance_deg: float = 1.0  # given dip against the dip the data show
    sensitivity_tolerance: float = 0.10  # fitted against nominal sensitivity (fraction)
    azimuth_max_inclination_deg: float = 80.0  # for reporting and the paper's objective


@dataclass(frozen=True)
class Nominal:
    """The probe's nominal sensitivities (object 0x2100), to check the fit against."""

    acc_counts_per_g: float | None = None
    mag_counts_per_ut: float | None = None


def _sigma(values: ArrayLike | None, n: int, name: str) -> NDArray | None:
    if values is None:
        return None
    s = np.array(values, dtype=float)
    if s.shape != (n, 3) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise InputDataError(f"{name}: expected ({n}, 3) positive standard errors")
    return s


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
    refine: bool = True,
    nominal: Nominal = Nominal(),
    tolerances: Tolerances = Tolerances(),
) -> ProbeCoefficients:
    """Fit the coefficients of a probe from captures.

    ``poses_deg`` (n, 3): the stand's read-back azimuth, inclination, toolface;
    ``acc_raw``, ``mag_raw`` (n, 3): mean raw counts per pose; ``*_sigma_counts``: the
    standard error of each mean (sample std / √samples), to weight the refinement.
    ``dip_deg`` None: estimated; ``total_field_ut`` None: the field is normalised to 1.
    """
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
    total = 1.0 if total_field_ut is None else float(total_field_ut)

    s1 = _stage1(obs, total, total_field_ut is not None, nominal, tolerances)
    if method == "paper":
        r = _paper(s1, dip_deg, tolerances)
    else:
        r = _two_stage(s1, dip_deg, refine, sig_a, sig_m, tolerances)

    acc = SensorCalibration(r.s_a, r.b_a, "g")
    mag = SensorCalibration(r.s_m, r.b_m, "uT" if total_field_ut is not None else "normalised")
    errors = qc.pose_errors(
        acc.apply(obs.acc),
        mag.apply(obs.mag),
        s1.rotations,
        r.dip_deg,
        total,
        qc.Limits(azimuth_max_inclination_deg=tolerances.azimuth_max_inclination_deg),
    )
    stats: dict[str, Any] = {"method": method, "poses": n, **r.stats}
    stats["dip"] = r.dip
    stats["geometry"] = {
        "accelerometer": _geometry(s1.acc),
        "magnetometer": _geometry(s1.mag),
    }
    stats["residuals"] = _residual_summary(errors, total)
    stats["per_pose"] = {
        "pose": list(obs.pose_ids),
        "inc_err_deg": errors.inc_err_deg,
        "tf_err_deg": errors.tf_err_deg,
        "az_err_deg": errors.az_err_deg,
        "gravity_err_g": errors.gravity_err_g,
        "field_err_fraction": errors.field_err / total,
    }
    # the matrices in terms people read, with standard errors when the refinement gave them
    se = stats.pop("decomposition_standard_errors", {})
    stats["decomposition"] = {
        name: {**cal.decompose().to_dict(), "standard_errors": se.get(name)}
        for name, cal in (("accelerometer", acc), ("magnetometer", mag))
    }
    return ProbeCoefficients(
        accelerometer=acc,
        magnetometer=mag,
        reference=ReferenceField(r.dip_deg, total_field_ut),
        method=method,
        serial=serial,
        fit=stats,
    )


@dataclass(frozen=True, eq=False)
class _Stage1:
    obs: Observations
    acc: ellipsoid.Ellipsoid
    mag: ellipsoid.Ellipsoid
    s0_acc: NDArray  # |S₀·(raw − b)| = 1 g
    s0_mag: NDArray  # |S₀·(raw − b)| = total field
    total: float
    rotations: NDArray  # (n, 3, 3) of the poses


def _stage1(
    obs: Observations, total: float, field_known: bool, nominal: Nominal, tol: Tolerances
) -> _Stage1:
    acc = ellipsoid.fit_ellipsoid(obs.acc, "accelerometer")
    mag = ellipsoid.fit_ellipsoid(obs.mag, "magnetometer")
    for name, ell, raw in (("accelerometer", acc, obs.acc), ("magnetometer", mag, obs.mag)):
        _check_radial(obs, name, ell.radial_residuals(raw), tol)
    s0_acc, s0_mag = acc.sphere_map(1.0), mag.sphere_map(total)
    _check_sensitivity("accelerometer", s0_acc, nominal.acc_counts_per_g, "g", tol)
    if field_known:
        _check_sensitivity("magnetometer", s0_mag, nominal.mag_counts_per_ut, "µT", tol)
    return _Stage1(obs, acc, mag, s0_acc, s0_mag, total, obs.rotations())


@dataclass(frozen=True, eq=False)
class _Result:
    s_a: NDArray
    b_a: NDArray
    s_m: NDArray
    b_m: NDArray
    dip_deg: float
    dip: dict[str, Any]  # the fit block's "dip"
    stats: dict[str, Any]  # the method's own entries of the fit block


def _dip_block(value: float, given: float | None, from_data: float) -> dict[str, Any]:
    source = "given" if given is not None else "estimated"
    return {"value_deg": value, "source": source, "from_data_deg": from_data}


def _paper(s1: _Stage1, dip_deg: float | None, tol: Tolerances) -> _Result:
    obs, r = s1.obs, s1.rotations
    p = paper.fit_paper(
        s1.acc,
        s1.mag,
        obs.acc,
        obs.mag,
        r[:, 2, :],
        r[:, 0, :],
        s1.total,
        tol.azimuth_max_inclination_deg,
    )
    b_a, b_m = s1.acc.center, s1.mag.center
    data_dip = float(np.median(_dip(obs, p.acc_matrix, b_a, p.mag_matrix, b_m)))
    _check_dip(dip_deg, data_dip, tol)
    dip = data_dip if dip_deg is None else float(dip_deg)
    stats = {
        "paper": {
            sensor: {
                "k": list(shape.k),
                "alpha_beta_gamma_deg": list(np.degrees([shape.alpha, shape.beta, shape.gamma])),
                "phi_theta_delta_deg": list(np.degrees(mm.angles_rad)),
                "minimax_max_error_deg": mm.max_error_deg,
                "objective": objective,
                "iterations": mm.iterations,
                "converged": mm.converged,
            }
            for sensor, shape, mm, objective in (
                ("accelerometer", p.acc_shape, p.acc_minimax, "inclination"),
                ("magnetometer", p.mag_shape, p.mag_minimax, "azimuth"),
            )
        }
    }
    return _Result(
        p.acc_matrix, b_a, p.mag_matrix, b_m, dip, _dip_block(dip, dip_deg, data_dip), stats
    )


def _two_stage(
    s1: _Stage1,
    dip_deg: float | None,
    refine: bool,
    sig_a: NDArray | None,
    sig_m: NDArray | None,
    tol: Tolerances,
) -> _Result:
    obs, rotations = s1.obs, s1.rotations
    b_a, b_m = s1.acc.center, s1.mag.center
    acc_align = align.align_accelerometer((obs.acc - b_a) @ s1.s0_acc.T, rotations[:, 2, :])
    s_a = acc_align.rotation @ s1.s0_acc
    g_cal = (obs.acc - b_a) @ s_a.T
    u_m = (obs.mag - b_m) @ (s1.s0_mag / s1.total).T
    free = align.align_magnetometer(u_m, g_cal, rotations, None)  # the dip the data show
    _check_dip(dip_deg, free.dip_deg, tol)
    mag_align = (
        free if dip_deg is None else align.align_magnetometer(u_m, g_cal, rotations, dip_deg)
    )
    s_m = mag_align.rotation @ s1.s0_mag
    dip = mag_align.dip_deg
    dip_block = _dip_block(dip, dip_deg, free.dip_deg)
    stats: dict[str, Any] = {
        "stage2": {
            sensor: {"iterations": a.iterations, "rms_residual_deg": a.rms_residual_deg}
            for sensor, a in (("accelerometer", acc_align), ("magnetometer", mag_align))
        },
        "refined": refine,
    }
    if refine:
        model = RawModel.for_rotations(rotations, s1.total, dip_deg)
        ref = refine_joint(
            model, model.pack(s_a, b_a, s_m, b_m, dip), obs.acc, obs.mag, sig_a, sig_m
        )
        t = ref.theta
        s_a, b_a = t[0:9].reshape(3, 3), t[9:12]
        s_m, b_m = t[12:21].reshape(3, 3), t[21:24]
        se = ref.standard_errors()
        if dip_deg is None:
            dip = float(np.degrees(t[DIP_PARAM]))
            if not -90.0 < dip < 90.0:
                raise FitFailedError(
                    f"joint refinement: the dip went to {dip:.1f}°, outside −90° … 90°; "
                    "the magnetometer data do not fit a field of any dip"
                )
            dip_block.update(value_deg=dip, se_deg=float(np.degrees(se[DIP_PARAM])))
        stats["refinement"] = {
            "iterations": ref.iterations,
            "condition_number": ref.condition_number,
            "reduced_chi2": dict(zip(SENSORS, ref.reduced_chi2, strict=True)),
            "rms_residual_counts": dict(zip(SENSORS, ref.rms_residual_counts, strict=True)),
            "weighted": {"accelerometer": sig_a is not None, "magnetometer": sig_m is not None},
        }
        stats["standard_errors"] = {
            "accelerometer": _se_block(se[ACC_PARAMS]),
            "magnetometer": _se_block(se[MAG_PARAMS]),
        }
        stats["decomposition_standard_errors"] = {
            sensor: decomposition_errors(t[i : i + 9].reshape(3, 3),
                                         ref.covariance[i : i + 9, i : i + 9]).to_dict()
            for sensor, i in (("accelerometer", 0), ("magnetometer", 12))
        }
    _check_residuals(obs, s_a, b_a, s_m, b_m, s1.total, dip, rotations, tol)
    return _Result(s_a, b_a, s_m, b_m, dip, dip_block, stats)


def _geometry(ell: ellipsoid.Ellipsoid) -> dict[str, float]:
    return {
        "spread": ell.geometry.spread,
        "quadric_margin": ell.geometry.quadric_margin,
        "ellipsoid_axis_ratio": ell.condition(),
    }


def _se_block(se: NDArray) -> dict[str, list]:
    return {"matrix": se[:9].reshape(3, 3).tolist(), "bias": se[9:12].tolist()}


def _dip(obs: Observations, s_a: NDArray, b_a: NDArray, s_m: NDArray, b_m: NDArray) -> NDArray:
    return frames.dip_deg((obs.acc - b_a) @ s_a.T, (obs.mag - b_m) @ s_m.T)


def _residual_summary(e: qc.PoseErrors, total: float) -> dict[str, Any]:
    def rms(x: NDArray) -> float | None:
        x = x[~np.isnan(x)]
        return float(np.sqrt(np.mean(x**2))) if len(x) else None

    def peak(x: NDArray) -> float | None:
        x = x[~np.isnan(x)]
        return float(np.max(np.abs(x))) if len(x) else None

    return {
        "rms_inc_err_deg": rms(e.inc_err_deg),
        "max_inc_err_deg": peak(e.inc_err_deg),
        "rms_tf_err_deg": rms(e.tf_err_deg),
        "max_tf_err_deg": peak(e.tf_err_deg),
        "rms_az_err_deg": rms(e.az_err_deg),
        "max_az_err_deg": peak(e.az_err_deg),
        "max_gravity_err_g": peak(e.gravity_err_g),
        "max_field_err_fraction": peak(e.field_err / total),
        "max_dip_err_deg": peak(e.dip_err_deg),
    }


def _check_radial(obs: Observations, sensor: str, residual: NDArray, tol: Tolerances) -> None:
    limit = np.radians(tol.max_pose_residual_deg)
    worst = int(np.argmax(np.abs(residual)))
    if abs(residual[worst]) > limit:
        raise InconsistentPoseError(
            f"{obs.where(worst)}: the {sensor} reading is {100 * residual[worst]:+.2f} % off "
            f"the ellipsoid of the other poses (limit ±{100 * limit:.2f} %): the probe moved "
            "or was disturbed during this pose, or the reading is wrong; recapture it"
        )


def _check_sensitivity(
    sensor: str, s0: NDArray, nominal: float | None, unit: str, tol: Tolerances
) -> None:
    if nominal is None:
        return
    k = float(np.cbrt(abs(np.linalg.det(np.linalg.inv(s0)))))  # mean counts per unit
    if abs(k / nominal - 1.0) > tol.sensitivity_tolerance:
        what = (
            "the reference total field is wrong for this site, or the field is disturbed"
            if sensor == "magnetometer"
            else "the sensor is not the nominal type or is faulty"
        )
        raise FieldMismatchError(
            f"{sensor}: the readings give {k:.1f} counts/{unit} against the nominal "
            f"{nominal:g} ({100 * (k / nominal - 1):+.1f} %, tolerance "
            f"±{100 * tol.sensitivity_tolerance:g} %): {what}"
        )


def _check_dip(given: float | None, from_data: float, tol: Tolerances) -> None:
    if given is not None and abs(from_data - given) > tol.dip_tolerance_deg:
        raise FieldMismatchError(
            f"magnetometer: the data show a dip of {from_data:.2f}° but the reference dip is "
            f"{given:.2f}° (tolerance ±{tol.dip_tolerance_deg:g}°): the reference field is "
            "wrong for this site, or the field at the stand is disturbed"
        )


def _check_residuals(
    obs: Observations,
    s_a: NDArray,
    b_a: NDArray,
    s_m: NDArray,
    b_m: NDArray,
    total: float,
    dip: float,
    rotations: NDArray,
    tol: Tolerances,
) -> None:
    limit = np.radians(tol.max_pose_residual_deg)
    g_ref = rotations[:, 2, :]
    d = np.radians(dip)
    b_ref = total * (np.cos(d) * rotations[:, 0, :] + np.sin(d) * g_ref)
    for sensor, cal, ref in (
        ("accelerometer", (obs.acc - b_a) @ s_a.T, g_ref),
        ("magnetometer", (obs.mag - b_m) @ s_m.T, b_ref),
    ):
        misfit = np.linalg.norm(cal - ref, axis=1) / np.linalg.norm(ref, axis=1)
        worst = int(np.argmax(misfit))
        if misfit[worst] > limit:
            cos = np.sum(cal[worst] * ref[worst]) / (
                np.linalg.norm(cal[worst]) * np.linalg.norm(ref[worst])
            )
            angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            raise InconsistentPoseError(
                f"{obs.where(worst)}: the {sensor} reading is {angle:.2f}° (and "
                f"{100 * (np.linalg.norm(cal[worst]) / np.linalg.norm(ref[worst]) - 1):+.2f} % "
                f"in magnitude) away from what the calibration of all poses predicts (limit "
                f"{tol.max_pose_residual_deg:g}°): the stand's read-back does not match the "
                "probe's orientation at this pose, or the field was disturbed; recapture it"
            )
