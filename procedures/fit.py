"""Fit: the two-stage calibration (or the seed's method) on the captures of this run, or of
the run it came from. Data the calibrator refuses fail the step with the reason: such a
probe cannot be calibrated as it is."""

from __future__ import annotations

from calib.errors import CalibrationError
from calib.fit import fit as fit_coefficients
from calib.model import ProbeCoefficients
from rig.captures import read_captures
from rig.runner import Context


def fit(ctx: Context) -> None:
    with ctx.step("fit") as step:
        captures_path = ctx.artifact("captures.csv")
        caps = read_captures(captures_path)
        method = ctx.options.method or ctx.config.calibration.method
        earth = ctx.config.earth
        step.record["data"].update(captures=str(captures_path), method=method, poses=len(caps))
        try:
            coefficients = fit_coefficients(
                caps.poses_deg, caps.acc, caps.mag, method=method,
                dip_deg=earth.dip_deg, total_field_ut=earth.total_field_ut, serial=ctx.serial,
                pose_ids=caps.pose_ids,
                acc_sigma_counts=caps.acc_sigma_counts(), mag_sigma_counts=caps.mag_sigma_counts(),
            )
        except CalibrationError as exc:
            step.fail(f"the captures cannot be calibrated: {exc}")
            return
        ctx.files.write("coefficients.json", coefficients.to_json())
        ctx.results["coefficients"] = coefficients
        _measure(step, coefficients)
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


def _measure(step, coefficients: ProbeCoefficients) -> None:
    stats = coefficients.fit
    residuals = stats.get("residuals", {})
    for name in ("rms_inc_err_deg", "rms_tf_err_deg", "rms_az_err_deg"):
        step.measure(f"fit_{name}", residuals.get(name), "deg")
    dip = stats.get("dip", {})
    step.measure("dip_deg", dip.get("value_deg"), "deg")
    refinement = stats.get("refinement") or {}
    for sensor, chi2 in (refinement.get("reduced_chi2") or {}).items():
        step.measure(f"reduced_chi2_{sensor}", chi2, "")
    if "condition_number" in refinement:
        step.measure("condition_number", refinement["condition_number"], "")
