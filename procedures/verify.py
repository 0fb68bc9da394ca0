"""Verify: check the new coefficients, applied on the host, on the validation captures —
those this run took in its tour (an EOL), or saved ones of the run it came from
(``--offline``), or else captured now (a rerun on the stand) — against the stand's
read-back corrected by the coefficients' own stand offsets and against the limits, each
error with its expanded uncertainty (k = 2: the fit's covariance with what vibration and
the warm-up add to it, the validation captures' noise, the stand's repeatability) and
decided by ``[limits] decision`` (calib.qc, calib.uncertainty); a U above ``[limits]
max_u_fraction`` of its limit leaves the probe "too uncertain" to judge (the step fails
naming what inflated U, and nothing is written). The verdict decides whether anything may
be written to the probe. Also measured: the probability that the calibrated probe exceeds each limit
anywhere in orientation space."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

from calib import qc
from calib.errors import CalibrationError
from calib.model import ProbeCoefficients
from calib.quantities import ANGLES, QUANTITIES
from procedures.capture import capture_sets, noisier_than_the_tour, pose_sets, recapture
from procedures.fit import probe_counts_limit
from procedures.tour import VALIDATION
from rig.captures import Captures, overlay, read_captures
from rig.errors import BadInput
from rig.runner import Context, Limit

VALIDATION_FILE = "validation.csv"
VALIDATION_RECAPTURES = "validation-recaptures-{}.csv"


def coefficients_digest(coefficients: ProbeCoefficients) -> str:
    """What verification vouches for: the 24 numbers and the reference field."""
    doc = coefficients.to_dict()
    essence = {k: doc[k] for k in ("accelerometer", "magnetometer", "reference")}
    return hashlib.sha256(json.dumps(essence, sort_keys=True).encode()).hexdigest()


def run_coefficients(ctx: Context) -> ProbeCoefficients:
    """The coefficients this run fitted, or else those of the run it came from."""
    if "coefficients" in ctx.results:
        return ctx.results["coefficients"]
    path = ctx.artifact("coefficients.json")
    try:
        coefficients = ProbeCoefficients.from_json(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise BadInput(f"{path}: {exc}") from exc
    ctx.results["coefficients"] = coefficients
    return coefficients


def _as_found(
    ctx: Context, coefficients: ProbeCoefficients, caps: Captures, limits: qc.Limits
) -> dict[str, Any] | None:
    """The calibration the probe came with (read at identify), judged on this run's
    validation captures against the same limits and decision rule: the certificate's "as
    found". The block stores no reference field and no stand offsets: it is judged
    against this run's (the same site, the same stand), so the two results differ only by
    the coefficients. None when identify did not run in this run."""
    active = ctx.results.get("as_found")
    if active is None:
        return None
    if active.coefficients is None:
        return {"verdict": None, "slot": 0, "note": "the probe had no calibration"}
    fit = {k: coefficients.fit[k] for k in ("stand", "seat") if k in coefficients.fit}
    found = dataclasses.replace(
        active.coefficients, reference=coefficients.reference, fit=fit
    )
    where = {"slot": active.slot, "sequence": active.sequence, "crc": f"0x{active.crc:08X}"}
    if getattr(active, "thermal", None) is not None:  # a layout-2 block: judged at its T0
        where["note"] = "a temperature-compensated block, judged with its coefficients at T0"
    try:
        result = qc.check(
            found, caps.poses_deg, caps.acc, caps.mag, limits, pose_ids=caps.pose_ids,
            saturation_counts=probe_counts_limit(ctx), acc_sigma_counts=caps.acc_sigma_counts(),
            mag_sigma_counts=caps.mag_sigma_counts(),
            stand_repeatability_deg=ctx.config.calibration.stand_repeatability_deg,
            exceedance=False,
        )
    except CalibrationError as exc:
        return {"verdict": None, **where, "note": f"could not be judged: {exc}"}
    report = result.to_dict()
    keep = ("verdict", *(q.max_key for q in QUANTITIES), "decision",
            "max_u", "max_err_plus_u", "failures", "poses")
    return {**where, **{k: report[k] for k in keep}}


def verify(ctx: Context) -> None:
    coefficients = run_coefficients(ctx)
    limits = qc.Limits(**dataclasses.asdict(ctx.config.limits))
    captured = ctx.results.get("validation_captured")
    on_stand = captured is None and not ctx.options.offline
    sets = pose_sets(ctx, VALIDATION) if on_stand else {}
    with ctx.step("verify") as step:
        if captured is not None:
            source = captured
            step.record["data"].update(ctx.results["pose_sets"][VALIDATION])
        elif ctx.options.offline:
            source = ctx.artifact(VALIDATION_FILE)
        else:
            capture_sets(ctx, step, sets)
            source = ctx.files.path(VALIDATION_FILE)
        caps = read_captures(source)

        def judged(caps: Captures) -> qc.CheckResult:
            return qc.check(
                coefficients, caps.poses_deg, caps.acc, caps.mag, limits,
                pose_ids=caps.pose_ids, saturation_counts=probe_counts_limit(ctx),
                acc_sigma_counts=caps.acc_sigma_counts(),
                mag_sigma_counts=caps.mag_sigma_counts(),
                stand_repeatability_deg=ctx.config.calibration.stand_repeatability_deg,
            )

        result = judged(caps)
        can_recapture = ctx.stand is not None and ctx.probe is not None and not ctx.options.offline
        for attempt in range(ctx.config.calibration.recaptures if can_recapture else 0):
            # a window noisier than the tour's others (a stand still ringing, a knock) makes
            # U, not the probe: those poses are captured again before anything is judged (a
            # noise every window has, vibration, is no better for capturing again)
            outliers = noisier_than_the_tour(caps)
            noisy = sorted({t.pose for t in result.too_uncertain
                            if "validation" in t.causes and t.pose in outliers})
            if not noisy:
                break
            ctx.emit("message", text=f"recapturing {', '.join(noisy)}: "
                                     f"{result.too_uncertain_reasons()[0]}")
            name = VALIDATION_RECAPTURES.format(attempt + 1)
            recapture(ctx, step, pose_sets(ctx, VALIDATION)[VALIDATION], noisy, name,
                      role=VALIDATION)
            caps = overlay(caps, read_captures(ctx.files.path(name)))
            step.record["data"].setdefault("recaptured", []).append(noisy)
            result = judged(caps)
        report = result.to_dict()
        step.record["data"].update(
            report, captures=str(source), coefficients_sha256=coefficients_digest(coefficients)
        )
        guarded = limits.decision == "guarded"
        for q in QUANTITIES:
            limit = getattr(limits, q.limit_key)
            step.measure(q.max_key, report[q.max_key], q.unit, Limit(high=limit))
            # the expanded uncertainty (k = 2) of the worst pose, and |error| + U: the
            # guarded decision's measurement
            step.measure(f"max_{q.key}_u", report["max_u"][q.key], q.unit)
            step.measure(
                f"max_{q.key}_err_plus_u", report["max_err_plus_u"][q.key], q.unit,
                Limit(high=limit) if guarded else None,
            )
        for q, chance in report["exceedance"].items():
            step.measure(f"p_exceed_{q}", chance["probability"], "")
        # the 4:1 rule: a U above max_u_fraction of its limit leaves the probe unjudged
        fraction = limits.max_u_fraction
        step.measure("max_u_over_limit", report["u_over_limit"], "",
                     Limit(high=fraction) if fraction > 0 else None)
        if result.too_uncertain:  # the data's verdict says so: "too uncertain"
            for sentence in result.too_uncertain_reasons():
                step.fail(sentence)
        else:
            for failure in result.failures:
                step.fail(failure)
        as_found = _as_found(ctx, coefficients, caps, limits)
        if as_found is not None:
            step.record["data"]["as_found"] = as_found
            ctx.files.record["summary"]["as_found"] = as_found.get("verdict")
        ctx.files.record["summary"].update(
            {q.max_key: report[q.max_key] for q in ANGLES},
            verification=result.verdict,
        )
        ctx.results["verified"] = result.passed
