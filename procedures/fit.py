"""Fit: the calibration of the captures of this run (or of the run it came from), screened
for consistency in units of their noise (calib.fit).

In an EOL (the stand and the probe at hand) poses the fit names inconsistent — a wrong
read-back, a magnetic disturbance, a knock — are captured again (``[calibration]
recaptures`` rounds, each into ``recaptures-N.csv``, whose rows take the place of the
first captures) and the fit repeated. A pose that stays inconsistent, a probe that
turned in its seat part-way, or data the calibrator refuses for any other reason fail
the step with the reason; nothing is fitted, so nothing can be written.

The nominal sensitivities the fit checks against are the probe's own (its identity, read
in identify, or recorded by the identify of the run it came from).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from calib.errors import CalibrationError, InconsistentPoseError
from calib.fit import KnownGeometry, Nominal, Tolerances
from calib.fit import fit as fit_coefficients
from calib.inputs import INTEGER16_LIMIT
from calib.model import ProbeCoefficients
from calib.thermal import ThermalCoefficients, fit_thermal
from procedures.capture import recapture
from procedures.posesets import load_pose_set
from rig.captures import Captures, overlay, read_captures
from rig.config import StationConfig
from rig.records.qualification import SeatCorrection
from rig.runner import Context, Limit, Step

RECAPTURES = "recaptures-{}.csv"


def tolerances(config: StationConfig, saturation_counts: float = INTEGER16_LIMIT) -> Tolerances:
    """The calibrator's tolerances from the station config; ``saturation_counts``: where
    the probe's counts saturate (``probe_counts_limit``)."""
    return Tolerances(
        saturation_counts=saturation_counts,
        false_alarm_probability=config.calibration.false_alarm_probability,
        stand_repeatability_deg=config.calibration.stand_repeatability_deg,
        dip_tolerance_deg=config.earth.dip_tolerance_deg,
        total_field_tolerance_fraction=config.earth.total_field_tolerance_fraction,
        azimuth_max_inclination_deg=config.limits.azimuth_max_inclination_deg,
    )


def fit_captures(
    caps: Captures,
    config: StationConfig,
    method: str,
    *,
    serial: str | None,
    nominal: Nominal,
    exclude: Sequence[str] = (),
    dip_deg: float | None = None,
    total_field_ut: float | None = None,
    refine: bool = True,
    seat: SeatCorrection | None = None,
    saturation_counts: float = INTEGER16_LIMIT,
) -> ProbeCoefficients:
    """calib.fit on a captures file with the station's reference field and tolerances
    (``dip_deg`` and ``total_field_ut`` override the station's ``[earth]``); with the
    station's ``seat`` correction the coefficients are against the probe's housing and
    their ``fit.seat`` names the qualification it came from; the stand's geometry that
    qualification measured is held by the fit (calib.stand), else the ideal stand's."""
    coefficients = fit_coefficients(
        caps.poses_deg,
        caps.acc,
        caps.mag,
        method=method,  # type: ignore[arg-type]
        **_shared_inputs(caps, config, serial, dip_deg, total_field_ut),
        acc_std_counts=caps.acc_std,
        mag_std_counts=caps.mag_std,
        expected_std_counts=expected_noise(config, nominal),
        temperature_c=caps.temperature_c,
        order=caps.capture_order(),
        exclude=exclude,
        refine=refine,
        nominal=nominal,
        tolerances=tolerances(config, saturation_counts),
        seat=None if seat is None else seat.matrix(),
        stand=KnownGeometry() if seat is None else seat.known_geometry(),
    )
    if seat is None:
        return coefficients
    stats = dict(coefficients.fit)
    stats["seat"] = {**stats["seat"], **seat.to_dict()}
    return dataclasses.replace(coefficients, fit=stats)


def _shared_inputs(
    caps: Captures,
    config: StationConfig,
    serial: str | None,
    dip_deg: float | None,
    total_field_ut: float | None,
) -> dict[str, Any]:
    """What calib.fit and calib.thermal both take from a captures file and the station:
    the reference field (``dip_deg`` and ``total_field_ut`` override ``[earth]``), the
    serial, the pose ids and each row's standard errors."""
    earth = config.earth
    return {
        "dip_deg": dip_deg if dip_deg is not None else earth.dip_deg,
        "total_field_ut": total_field_ut if total_field_ut is not None else earth.total_field_ut,
        "serial": serial,
        "pose_ids": caps.pose_ids,
        "acc_sigma_counts": caps.acc_sigma_counts(),
        "mag_sigma_counts": caps.mag_sigma_counts(),
    }


def expected_noise(
    config: StationConfig, nominal: Nominal
) -> tuple[float | None, float | None]:
    """Each sensor's expected per-sample noise in counts ([calibration] expected_*_noise
    through the probe's nominal sensitivities), None where unknown."""
    cal = config.calibration
    acc = (cal.expected_acc_noise_mg * 1e-3 * nominal.acc_counts_per_g
           if cal.expected_acc_noise_mg and nominal.acc_counts_per_g else None)
    mag = (cal.expected_mag_noise_ut * nominal.mag_counts_per_ut
           if cal.expected_mag_noise_ut and nominal.mag_counts_per_ut else None)
    return acc, mag


def fit_thermal_captures(
    caps: Captures,
    config: StationConfig,
    order: int | str,
    *,
    serial: str | None,
    nominal: Nominal,
    dip_deg: float | None = None,
    total_field_ut: float | None = None,
    saturation_counts: float = INTEGER16_LIMIT,
) -> ThermalCoefficients:
    """calib.thermal on a captures file of a temperature calibration (``temperature_c`` on
    every row), with the station's reference field and tolerances: ``rig-coefficients/2``."""
    if caps.temperature_c is None:
        raise CalibrationError(
            f"{caps.source}: no temperature_c column; a temperature calibration needs the "
            "probe's temperature on every row"
        )
    return fit_thermal(
        caps.poses_deg,
        caps.acc,
        caps.mag,
        caps.temperature_c,
        order,
        **_shared_inputs(caps, config, serial, dip_deg, total_field_ut),
        nominal=nominal,
        tolerances=tolerances(config, saturation_counts),
        time_s=row_times(caps),
    )


def row_times(caps: Captures) -> Any:
    """Each row's time, the middle of its window (None without ``t_start``): a sweep's
    rows carry their thermometer's rate in them, and so its lag."""
    if caps.t_start is None:
        return None
    return caps.t_start if caps.t_end is None else 0.5 * (caps.t_start + caps.t_end)


def seat_correction(ctx: Context) -> SeatCorrection | None:
    """The seat correction of this run's captures: the one its EOL took from the station's
    qualification, or the one the run that captured them applied (a refit)."""
    if "seat" in ctx.results:
        return SeatCorrection.of(ctx.results["seat"])
    for record, _ in ctx.lineage():
        if "qualification" in record:
            return SeatCorrection.from_record(record)
    return None


def probe_nominal(ctx: Context) -> Nominal:
    """The probe's nominal sensitivities: read in identify, or by the run it came from."""
    if ctx.identity is not None:
        return Nominal(ctx.identity.acc_counts_per_g, ctx.identity.mag_counts_per_ut)
    for record, _ in ctx.lineage():
        for step in record.get("steps", []):
            data = step.get("data") or {}
            if step.get("name") == "identify" and "acc_counts_per_g" in data:
                return Nominal(data.get("acc_counts_per_g"), data.get("mag_counts_per_ut"))
    return Nominal()


def probe_counts_limit(ctx: Context) -> float:
    """|raw| at which the probe's counts saturate: the end of its driver's declared range
    (``capabilities.counts_range``, recorded at identify), INTEGER16's when not known."""
    ranges = []
    if ctx.probe is not None:
        ranges.append(ctx.probe.capabilities.counts_range)
    for record, _ in ctx.lineage():
        for step in record.get("steps", []):
            if step.get("name") == "identify":
                ranges.append((step.get("data") or {}).get("counts_range"))
    for r in ranges:
        if isinstance(r, list | tuple) and len(r) == 2 and all(isinstance(x, int) for x in r):
            return float(min(-r[0], r[1]))
    return float(INTEGER16_LIMIT)


def _captures(path: Path) -> tuple[Captures, list[str]]:
    """The captures of a run with its recaptures in place, and the recapture files used."""
    caps = read_captures(path)
    used = []
    k = 1
    while (again := path.parent / RECAPTURES.format(k)).exists():
        caps = overlay(caps, read_captures(again))
        used.append(again.name)
        k += 1
    return caps, used


def fit(ctx: Context) -> None:
    with ctx.step("fit") as step:
        captures_path = ctx.artifact("captures.csv")
        method = ctx.options.method or ctx.config.calibration.method
        can_recapture = ctx.stand is not None and ctx.probe is not None
        rounds = ctx.config.calibration.recaptures if can_recapture else 0
        data = step.record["data"]
        data.update(captures=str(captures_path), method=method, attempts=[])
        nominal = probe_nominal(ctx)
        seat = seat_correction(ctx)
        if seat is not None:
            data["seat"] = seat.to_dict()
        for attempt in range(rounds + 1):
            caps, used = _captures(captures_path)
            data.update(poses=len(caps), recaptures=used)
            try:
                coefficients = fit_captures(
                    caps, ctx.config, method, serial=ctx.serial, nominal=nominal, seat=seat,
                    saturation_counts=probe_counts_limit(ctx),
                )
            except InconsistentPoseError as exc:
                data["attempts"].append(_attempt(exc))
                ids = [f.pose for f in exc.findings]
                if attempt < rounds and ids and exc.recapturable:
                    ctx.emit("message", text=f"recapturing {', '.join(ids)}: {exc}")
                    poses = ctx.config.calibration.calibration_poses
                    pose_set = load_pose_set(poses, "calibration")
                    recapture(ctx, step, pose_set, ids, RECAPTURES.format(len(used) + 1))
                    continue
                _refuse(step, exc, attempt)
                return
            except CalibrationError as exc:
                data["attempts"].append(_attempt(exc))
                _refuse(step, exc, attempt)
                return
            break
        data["recaptured"] = sorted({p for a in data["attempts"] for p in a["poses"]})
        ctx.files.write("coefficients.json", coefficients.to_json())
        ctx.results["coefficients"] = coefficients
        _measure(step, coefficients, ctx.config, len(data["recaptured"]))
        ctx.emit("message", text=describe(coefficients, len(caps)))


def describe(coefficients: ProbeCoefficients, poses: int) -> str:
    """What fit was made, in a line: method, poses, residuals, dip."""
    stats = coefficients.fit
    r = stats.get("residuals", {})

    def deg(key: str) -> str:
        value = r.get(key)
        return "—" if value is None else f"{value:.2g}°"

    dip = stats.get("dip", {})
    se = f" ± {dip['se_deg']:.2g}°" if dip.get("se_deg") is not None else ""
    where = f"; dip {dip['value_deg']:.3f}°{se} ({dip.get('source', 'given')})" if dip else ""
    return (
        f"{coefficients.method} fit of {poses} poses: residuals (rms) INC {deg('rms_inc_err_deg')},"
        f" TF {deg('rms_tf_err_deg')}, AZ {deg('rms_az_err_deg')}{where}"
    )


def _attempt(exc: CalibrationError) -> dict[str, Any]:
    return {
        "refusal": type(exc).__name__,
        "reason": str(exc),
        "cause": exc.cause,
        "poses": list(exc.poses) or [f.pose for f in getattr(exc, "findings", ())],
        "consistency": exc.details.get("consistency"),
    }


def _refuse(step: Step, exc: CalibrationError, recaptures: int) -> None:
    """Fail the fit with one sentence per reason, in the operator's words."""
    step.record["data"].update(cause=exc.cause, refused_poses=list(exc.poses))
    findings = getattr(exc, "findings", ())
    if findings and recaptures:
        for f in findings:
            step.fail(
                f"{f.observation}, still after {recaptures} recapture"
                f"{'s' if recaptures > 1 else ''}: nothing was written; check the stand and "
                "its surroundings, then calibrate the probe again"
            )
    elif findings:
        for f in findings:
            step.fail(
                f"{f.observation}: recapture it (rig eol), or fit the captures without it "
                f"(rig calib fit captures.csv --exclude {f.pose})"
            )
    else:
        step.fail(f"the captures cannot be calibrated: {exc}")


def _measure(
    step: Step, coefficients: ProbeCoefficients, config: StationConfig, recaptured: int
) -> None:
    stats = coefficients.fit
    residuals = stats.get("residuals", {})
    for name in ("rms_inc_err_deg", "rms_tf_err_deg", "rms_az_err_deg"):
        step.measure(f"fit_{name}", residuals.get(name), "deg")
    dip = stats.get("dip", {})
    ref, tol = dip.get("reference_deg"), dip.get("tolerance_deg")
    step.measure(
        "dip_deg", dip.get("value_deg"), "deg",
        None if ref is None else Limit(ref - tol, ref + tol),
    )
    step.measure("dip_se_deg", dip.get("se_deg"), "deg")
    field = stats.get("field", {})
    total, frac = field.get("total_field_ut"), field.get("tolerance_fraction")
    shown = field.get("from_nominal_sensitivity_ut")
    if shown is not None:
        step.measure(
            "total_field_from_nominal_ut", shown, "uT",
            None if total is None else Limit(total * (1 - frac), total * (1 + frac)),
        )
    stand = stats.get("stand", {})
    if stand.get("estimated"):
        limits = config.limits
        for name, limit in (
            ("azimuth_zero", limits.stand_azimuth_zero_deg),
            ("inclination_zero", limits.stand_inclination_zero_deg),
        ):
            step.measure(f"stand_{name}_deg", stand[f"{name}_deg"], "deg", Limit.within(limit))
            step.measure(f"stand_{name}_se_deg", stand[f"{name}_se_deg"], "deg")
    consistency = stats.get("consistency", {})
    gate = consistency.get("chi2_limit")
    step.measure(
        "consistency_chi2", consistency.get("chi2"), "",
        None if gate is None else Limit(high=gate),
    )
    step.measure("consistency_dof", consistency.get("dof"), "")
    sigmas = [s for s in (stats.get("per_pose") or {}).get("consistency_sigma", []) if s]
    step.measure("max_pose_sigma", max(sigmas) if sigmas else None, "")
    step.measure("poses_recaptured", recaptured, "poses")
    refinement = stats.get("refinement") or {}
    for sensor, chi2 in (refinement.get("reduced_chi2") or {}).items():
        step.measure(f"reduced_chi2_{sensor}", chi2, "")
    if "condition_number" in refinement:
        step.measure("condition_number", refinement["condition_number"], "")
