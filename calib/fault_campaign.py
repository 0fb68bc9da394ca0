"""The fault campaign: how the calibrator handles the faults a line meets, on simulated
probes whose truth it never sees (``rig calib bench --faults``; the faults are
calib.faults).

For each simulated probe (``calib.synthetic``) a case captures the calibration poses with
its fault (noise on each mean, or each pose's samples with the std columns a station
writes, and the stand's repeatability), fits them as ``rig calib fit --json`` does
(calib.fit with the captures' standard errors, sample std, temperatures and capture
order), and when the fit names inconsistent poses recaptures them (fresh noise, a one-off
fault gone, a lasting one still there) and fits again, up to ``recaptures`` times — the
EOL's rule. Every refusal is checked as the CLI prints it: a JSON object naming a cause
and poses; anything else the fit raises is counted as an exception.

Each accepted fit is scored against the probe's truth (azimuth against magnetic north):
on the bench's dense validation grid (the largest INC and AZ errors, and how often the
true error is within 2σ of the fit's own covariance there) and, with ``validate``, on
validation captures of the pose set's validation poses as verification takes them (the
verdict by the limits' decision rule and ``max_u_fraction``, and how often the stated U
covers the true error at those poses).

Per case: the detection rate (the fit refused the faulty captures), how often the
refusal named the right pose or change point and the right cause (``EXPECTED_CAUSE``:
the cause the station names last, after its recaptures, or the one whose recapture
healed the probe), the rate of silently bad coefficients (accepted, and outside the
accuracy targets ``BAD_INC_DEG`` / ``BAD_AZ_DEG``), the false refusal rate of good
probes and the accuracy of what was accepted, after healing.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib import qc, uncertainty
from calib.bench import BenchSettings, cramer_rao, fit_options, truth_errors, validation_grid
from calib.errors import (
    CalibrationError,
    FieldMismatchError,
    InconsistentPoseError,
    ProbeMovedError,
    StandGeometryError,
)
from calib.faults import SAMPLED, Fault, FaultyCapture, faulty_capture, recapture
from calib.faults import validation_capture as capture_validation
from calib.fit import KnownGeometry, fit
from calib.quantities import AZ, INC
from calib.stand import StandGeometry
from calib.synthetic import draw_probe_truth

BAD_INC_DEG = 0.03  # the clean-data accuracy targets: beyond them, coefficients are bad
BAD_AZ_DEG = 0.15
AXES = ("azimuth", "inclination", "toolface")
# the cause a refusal of each fault should name (calib.errors.CAUSES)
EXPECTED_CAUSE = {
    "misread": "stand read-back", "slip": "seat turn", "disturbance": "magnetic disturbance",
    "stand": "stand geometry", "vibration": "vibration", "stuck": "stuck axis",
    "clipped": "clipped axis", "noisy": "noisy axis", "temperature": "temperature",
    "dip": "reference field", "field": "reference field", "seat": "magnetic seat",
    "tool": "magnetic object", "fixture": "magnetic fixture", "jump": "magnetisation jump",
    "nonlinear": "accelerometer nonlinearity", "slow": "vibration",
}
# 1σ of a qualification's geometry (`rig qualify` on the default pose set, 200 samples per
# pose, both halves): the inclination and toolface axis tilts (degrees), the encoder scales
QUALIFICATION_SE = (0.001, 0.001, (20.0, 10.0, 10.0))


def default_faults() -> tuple[Fault, ...]:
    """The campaign of ``rig calib bench --faults``: every kind at sizes around the
    thresholds that matter (a misread or a slip of 0.1° must never pass silently)."""
    offsets = (0.5, 0.1)
    return (
        Fault("clean"),
        Fault("clean", offsets_deg=offsets),
        *(Fault("misread", s, "inclination") for s in (0.05, 0.1, 0.3, 1.0)),
        *(Fault("misread", s, "azimuth") for s in (0.1, 0.3, 1.0)),
        *(Fault("misread", s, "toolface") for s in (0.1, 0.3)),
        *(Fault("slip", s) for s in (0.05, 0.1, 0.2, 0.5)),
        Fault("slip", 0.2, offsets_deg=offsets),
        *(Fault("disturbance", s) for s in (0.2, 0.5, 2.0)),
        Fault("dip", 0.3),
        Fault("field", -0.35),
        *stand_faults(),
        *(Fault("seat", s) for s in (0.3, 1.0)),
        *noise_faults(),
        *issue_faults(),
    )


def noise_faults() -> tuple[Fault, ...]:
    """The probe's own noise: vibration, a stuck, clipped or noisy axis, warming."""
    return (
        Fault("vibration", 3.0),
        Fault("stuck", axis="mag_y"),
        Fault("stuck", axis="acc_z"),
        Fault("clipped", axis="mag_x"),
        Fault("noisy", 10.0, axis="mag_z"),
        Fault("noisy", 10.0, axis="acc_x"),
        Fault("temperature", 5.0),
    )


def issue_faults() -> tuple[Fault, ...]:
    """Fields that are not the site's, a nonlinear or partly stuck sensor, noise slower
    than a window and a warm-up as the simulated probe drifts (issue 30's audit), every
    one captured with std columns as a station writes them."""
    return (
        Fault("tool", 0.3),
        Fault("fixture", 0.3),
        Fault("jump", 0.2),
        Fault("disturbance", 0.5, poses=2, windows=True),
        Fault("nonlinear", 0.001),
        Fault("stuck", axis="mag_y", poses=3),
        *(Fault("slow", s) for s in (1.0, 1.5, 2.0)),
        Fault("temperature", 5.0, drift_mg_per_c=0.05, drift_nt_per_c=5.0),
    )


def stand_faults() -> tuple[Fault, ...]:
    """The stand's geometry off, on a qualified station and on one without."""
    geometries = (
        *(StandGeometry(inclination_axis_tilt_deg=t) for t in (0.05, 0.2)),
        *(StandGeometry(toolface_axis_tilt_deg=t) for t in (0.05, 0.2)),
        *(StandGeometry(encoder_scale_ppm=tuple(500.0 * (a == k) for a in range(3)))
          for k in range(3)),
    )
    axes = ("", "", "", "", *AXES)
    return tuple(
        Fault("stand", axis=axis, geometry=g, qualified=q)
        for q in (True, False) for g, axis in zip(geometries, axes, strict=True)
    )


def qualified_geometry(true: StandGeometry, rng: np.random.Generator) -> KnownGeometry:
    """What a qualification measured of the stand: the truth within its standard errors."""
    tilt_inc, tilt_tf, scale = QUALIFICATION_SE
    se = StandGeometry(tilt_inc, tilt_tf, scale).vector()  # type: ignore[arg-type]
    measured = true.vector() + rng.normal(0.0, se)
    return KnownGeometry(StandGeometry.of_vector(measured), np.diag(se**2), True)


@dataclass
class CaseResult:
    fault: Fault
    probes: int = 0
    refused_first: int = 0  # the first fit refused the captures
    named_first: int = 0  # … naming the faulty pose, the turn or the field
    refused: int = 0  # still refused after the recaptures
    healed: int = 0  # refused at first, accepted after recapturing the named poses
    accepted: int = 0
    accepted_bad: int = 0  # accepted with coefficients outside the accuracy targets
    max_inc_deg: float = 0.0  # of the accepted probes, on the validation grid
    max_az_deg: float = 0.0
    az_sum_sq: float = 0.0
    inc_sum_sq: float = 0.0
    points_az: int = 0
    points_inc: int = 0
    crb_var_az: list[float] = field(default_factory=list)
    crb_var_inc: list[float] = field(default_factory=list)
    reasons: dict[str, int] = field(default_factory=dict)
    causes: dict[str, int] = field(default_factory=dict)  # of the first refusals
    named_causes: dict[str, int] = field(default_factory=dict)  # the station's last word
    cause_right_first: int = 0  # first refusals naming the expected cause
    cause_right: int = 0  # probes refused at some point whose last refusal names it
    no_poses: int = 0  # refusals (any round) that name no pose
    no_cause: int = 0  # refusals (any round) that name no cause
    exceptions: int = 0  # anything else the fit raised (a bug: never a refusal)
    unprintable: int = 0  # refusals whose JSON object could not be written
    # the accepted fits on the dense grid: orientations within 2σ of the fit's covariance
    grid_within_2sigma: dict[str, list[int]] = field(
        default_factory=lambda: {"inc": [0, 0], "az": [0, 0]})
    # … and on validation captures: the verdicts, the stated U against the true errors
    verdicts: dict[str, int] = field(default_factory=dict)
    u_covers: dict[str, list[int]] = field(
        default_factory=lambda: {"inc": [0, 0], "tf": [0, 0], "az": [0, 0]})
    max_u_ratio: float = 0.0  # the largest U / limit of a verdict that passed
    too_uncertain_causes: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)
    bad_examples: list[dict[str, Any]] = field(default_factory=list)  # what was accepted

    def to_dict(self) -> dict[str, Any]:
        n = max(self.probes, 1)
        faulty = self.fault.faulty
        rms_az = np.sqrt(self.az_sum_sq / self.points_az) if self.points_az else None
        rms_inc = np.sqrt(self.inc_sum_sq / self.points_inc) if self.points_inc else None
        crb_az = float(np.sqrt(np.mean(self.crb_var_az))) if self.crb_var_az else None
        crb_inc = float(np.sqrt(np.mean(self.crb_var_inc))) if self.crb_var_inc else None
        refused_ever = sum(self.named_causes.values())

        def rate(pair: list[int]) -> float | None:
            return pair[0] / pair[1] if pair[1] else None

        return {
            "fault": self.fault.label,
            "kind": self.fault.kind,
            "size": self.fault.size,
            "axis": self.fault.axis,
            "poses": self.fault.poses,
            "stand_offsets_deg": list(self.fault.offsets_deg),
            "probes": self.probes,
            "faulty": faulty,
            "expected_cause": EXPECTED_CAUSE.get(self.fault.kind) if faulty else None,
            "detection_rate": self.refused_first / n if faulty else None,
            "named_rate": self.named_first / n if faulty else None,
            "false_refusal_rate_first_fit": None if faulty else self.refused_first / n,
            "refusal_rate_after_recapture": self.refused / n,
            "healed_rate": self.healed / n,
            "silently_bad_rate": self.accepted_bad / n,
            "silently_bad": self.accepted_bad,
            "accepted": self.accepted,
            "acceptance_rate": self.accepted / n,
            INC.max_key: self.max_inc_deg if self.accepted else None,
            AZ.max_key: self.max_az_deg if self.accepted else None,
            INC.rms_key: rms_inc,
            AZ.rms_key: rms_az,
            "crb_rms_inc_deg": crb_inc,
            "crb_rms_az_deg": crb_az,
            "inc_rms_over_crb": None if not (crb_inc and rms_inc) else rms_inc / crb_inc,
            "az_rms_over_crb": None if not (crb_az and rms_az) else rms_az / crb_az,
            "refusals": dict(self.reasons),
            "causes": dict(self.causes),
            "named_causes": dict(self.named_causes),
            "refused_ever": refused_ever,
            "cause_right": self.cause_right,
            "cause_right_rate": (self.cause_right / refused_ever
                                 if refused_ever and faulty else None),
            "cause_right_first": self.cause_right_first,
            "refusals_naming_no_pose": self.no_poses,
            "refusals_naming_no_cause": self.no_cause,
            "exceptions": self.exceptions,
            "unprintable_refusals": self.unprintable,
            "grid_within_2sigma": {k: rate(v) for k, v in self.grid_within_2sigma.items()},
            "verdicts": dict(self.verdicts),
            "u_covers_true_error": {k: rate(v) for k, v in self.u_covers.items()},
            "max_u_over_limit_passed": self.max_u_ratio if self.verdicts.get("pass") else None,
            "too_uncertain_causes": dict(self.too_uncertain_causes),
            "examples": list(self.examples),
            "bad_examples": list(self.bad_examples),
        }


def _named(fault: Fault, cap: FaultyCapture, exc: CalibrationError, ids: Sequence[str]) -> bool:
    if fault.kind in ("misread", "disturbance"):
        rows = set(cap.state.rows) or {cap.where}
        return isinstance(exc, InconsistentPoseError) and any(
            f.row in rows for f in exc.findings
        )
    if fault.kind == "slip":
        change = (exc.details.get("consistency") or {}).get("change_point")
        return isinstance(exc, ProbeMovedError) and change is not None and abs(
            ids.index(change["after"]) - int(cap.where)  # type: ignore[arg-type]
        ) <= 1
    if fault.kind == "stand":
        return isinstance(exc, StandGeometryError)
    if fault.kind in ("dip", "field"):
        return isinstance(exc, FieldMismatchError)
    return exc.cause == EXPECTED_CAUSE.get(fault.kind)


def noise_options(cap: FaultyCapture) -> dict[str, Any]:
    """What the fit is told of sampled captures: their standard errors, sample std and
    temperatures, as from a captures file."""
    return {
        "acc_sigma_counts": cap.acc_se, "mag_sigma_counts": cap.mag_se,
        "acc_std_counts": cap.acc_std, "mag_std_counts": cap.mag_std,
        "temperature_c": cap.temperature_c,
    }


def _printable(exc: CalibrationError) -> bool:
    """The refusal as ``rig calib fit --json`` prints it (numpy arrays as lists)."""
    try:
        json.dumps(exc.to_dict(), default=lambda x: np.asarray(x).tolist(), allow_nan=False)
    except (TypeError, ValueError):
        return False
    return True


@dataclass(frozen=True)
class _Validation:
    poses_deg: NDArray[np.float64]
    limits: qc.Limits


def _score_grid(out: CaseResult, coefficients: Any, e: qc.PoseErrors, grid: NDArray,
                keep: NDArray, settings: BenchSettings) -> None:
    """How often the true error on the grid is within 2σ of the fit's own covariance."""
    c = coefficients
    state = uncertainty.fit_state(
        c.accelerometer.matrix, c.accelerometer.bias, c.magnetometer.matrix,
        c.magnetometer.bias, c.reference.dip_deg, settings.total_field_ut, c.fit,
    )
    if not state.has_covariance:
        return
    sigma = uncertainty.grid_sigmas(state, grid, settings.azimuth_max_inclination_deg)
    for name, err, rows in (("inc", e.inc_err_deg, slice(None)), ("az", e.az_err_deg, keep)):
        s, x = sigma[name][rows], np.abs(err[rows])
        ok = np.isfinite(s) & np.isfinite(x)
        out.grid_within_2sigma[name][0] += int(np.sum(x[ok] <= 2.0 * s[ok]))
        out.grid_within_2sigma[name][1] += int(np.sum(ok))


def _score_validation(out: CaseResult, coefficients: Any, truth: Any, cap: FaultyCapture,
                      fault: Fault, v: _Validation, settings: BenchSettings,
                      rng: np.random.Generator) -> None:
    """Verification on validation captures: its verdict, and the stated U against the
    true errors at those poses."""
    n = len(v.poses_deg)
    temps = None
    if cap.temperature_c is not None:
        temps = np.linspace(cap.temperature_c.min(), cap.temperature_c.max(), n)
    val = capture_validation(truth, v.poses_deg, fault, cap.state, settings, rng, temps)
    try:
        result = qc.check(
            coefficients, val["poses_deg"], val["acc"], val["mag"], v.limits,
            acc_sigma_counts=val["acc_se"], mag_sigma_counts=val["mag_se"],
            stand_repeatability_deg=settings.stand_repeatability_deg, exceedance=False,
        )
    except CalibrationError:
        out.verdicts["refused"] = out.verdicts.get("refused", 0) + 1
        return
    out.verdicts[result.verdict] = out.verdicts.get(result.verdict, 0) + 1
    for cause in result.too_uncertain_causes:
        out.too_uncertain_causes[cause] = out.too_uncertain_causes.get(cause, 0) + 1
    if result.verdict == "pass":
        out.max_u_ratio = max(out.max_u_ratio, result.max_u_fraction())
    e = truth_errors(coefficients, truth, v.poses_deg, settings.dip_deg,
                     settings.total_field_ut, v.limits)
    u = result.expanded_uncertainty
    for k, (name, err) in enumerate((("inc", e.inc_err_deg), ("tf", e.tf_err_deg),
                                     ("az", e.az_err_deg))):
        ok = np.isfinite(err)
        out.u_covers[name][0] += int(np.sum(np.abs(err[ok]) <= u[ok, k]))
        out.u_covers[name][1] += int(np.sum(ok))


def run_case(
    poses_deg: NDArray,
    fault: Fault,
    probes: int,
    settings: BenchSettings,
    rng: np.random.Generator,
    recaptures: int = 2,
    crb: bool = False,
    progress: Callable[[], None] | None = None,
    validation_deg: NDArray | None = None,
    limits: qc.Limits = qc.Limits(),
) -> CaseResult:
    """``probes`` simulated probes with one fault, fitted and healed as the EOL does;
    with ``validation_deg`` each accepted fit is verified on those poses by ``limits``."""
    poses = np.asarray(poses_deg, float)
    n = len(poses)
    ids = [f"P{i + 1:02d}" for i in range(n)]
    grid = validation_grid()
    keep = np.abs(grid[:, 1]) <= settings.azimuth_max_inclination_deg
    options = fit_options(settings, n)
    if fault.kind == "field":
        options["total_field_ut"] = settings.total_field_ut * (1.0 + fault.size)
    dip_ref = settings.dip_deg + (fault.size if fault.kind == "dip" else 0.0)
    validation = (None if validation_deg is None
                  else _Validation(np.asarray(validation_deg, float), limits))
    out = CaseResult(fault)
    base_options = dict(options)
    for _ in range(probes):
        truth = draw_probe_truth(rng)
        if fault.kind == "stand" and fault.qualified:
            options["stand"] = qualified_geometry(fault.geometry, rng)
        cap = faulty_capture(truth, poses, fault, settings, rng)
        coefficients = None
        first: CalibrationError | None = None
        last: CalibrationError | None = None
        for round_ in range(recaptures + 1):
            if cap.acc_se is not None:
                options = base_options | noise_options(cap) | (
                    {"stand": options["stand"]} if "stand" in options else {})
            try:
                coefficients = fit(
                    cap.readback_deg, cap.acc, cap.mag, dip_deg=dip_ref, pose_ids=ids, **options
                )
                break
            except CalibrationError as exc:
                first = exc if first is None else first
                last = exc
                out.no_poses += not exc.poses
                out.no_cause += exc.cause is None
                out.unprintable += not _printable(exc)
                if not isinstance(exc, InconsistentPoseError) or round_ == recaptures:
                    break
                cap = recapture(truth, cap, [f.row for f in exc.findings], settings, rng, fault)
            except Exception as exc:  # a bug: the campaign counts it, never hides it
                out.exceptions += 1
                if len(out.examples) < 3:
                    out.examples.append(f"{type(exc).__name__}: {exc}")
                break
        out.probes += 1
        if first is not None:
            out.refused_first += 1
            out.named_first += _named(fault, cap, first, ids)
            cause = first.cause or type(first).__name__
            out.causes[cause] = out.causes.get(cause, 0) + 1
            expected = EXPECTED_CAUSE.get(fault.kind)
            out.cause_right_first += first.cause == expected
            said = (last or first).cause or type(last or first).__name__
            out.named_causes[said] = out.named_causes.get(said, 0) + 1
            out.cause_right += (last or first).cause == expected
        if coefficients is None:
            out.refused += 1
            if last is not None:
                name = type(last).__name__
                out.reasons[name] = out.reasons.get(name, 0) + 1
                if len(out.examples) < 3:
                    out.examples.append(str(last))
            continue
        out.accepted += 1
        out.healed += first is not None
        e = truth_errors(coefficients, truth, grid, settings.dip_deg, settings.total_field_ut)
        inc, az = np.abs(e.inc_err_deg), np.abs(e.az_err_deg[keep])
        out.max_inc_deg = max(out.max_inc_deg, float(inc.max()))
        out.max_az_deg = max(out.max_az_deg, float(az.max()))
        out.inc_sum_sq += float(np.sum(inc**2))
        out.az_sum_sq += float(np.sum(az**2))
        out.points_inc += len(inc)
        out.points_az += len(az)
        bad = bool(inc.max() > BAD_INC_DEG or az.max() > BAD_AZ_DEG)
        out.accepted_bad += bad
        if bad and len(out.bad_examples) < 5:
            out.bad_examples.append({
                INC.max_key: float(inc.max()),
                AZ.max_key: float(az.max()),
                "faulty_row": cap.where,
                "first_refusal": None if first is None else str(first),
                "chi2": coefficients.fit["consistency"]["chi2"],
            })
        _score_grid(out, coefficients, e, grid, keep, settings)
        if validation is not None:
            _score_validation(out, coefficients, truth, cap, fault, validation, settings, rng)
        if crb:
            vi, vz = cramer_rao(truth, poses, grid, settings)
            out.crb_var_inc.append(float(np.mean(vi)))
            out.crb_var_az.append(float(np.mean(vz[keep])))
        if progress is not None:
            progress()
    return out


def run_campaign(
    poses_deg: NDArray,
    faults: Sequence[Fault] = (),
    settings: BenchSettings | None = None,
    clean_probes: int = 1000,
    fault_probes: int = 200,
    recaptures: int = 2,
    progress: Callable[[int, int], None] | None = None,
    validation_deg: NDArray | None = None,
    limits: qc.Limits = qc.Limits(),
) -> list[CaseResult]:
    """Every case of ``faults`` (default: ``default_faults()``); clean cases with
    ``clean_probes`` probes and their Cramér–Rao bound, the others ``fault_probes``."""
    settings = settings or BenchSettings(stand_repeatability_deg=0.003)
    faults = tuple(faults) or default_faults()
    rng = np.random.default_rng(settings.seed)
    sizes = [fault_probes if f.faulty else clean_probes for f in faults]
    total, done = sum(sizes), 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    return [
        run_case(poses_deg, f, n, settings, rng, recaptures, crb=f.kind == "clean",
                 progress=tick, validation_deg=validation_deg, limits=limits)
        for f, n in zip(faults, sizes, strict=True)
    ]


def summary(cases: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The campaign's figures from its cases' ``to_dict``: the right cause over every
    faulty case, the exceptions and the refusals without a cause or a pose, the good
    probes' acceptance and the coverage of the stated U."""
    faulty = [c for c in cases if c["faulty"]]
    refused = sum(c["refused_ever"] for c in faulty)
    right = sum(c["cause_right"] for c in faulty)
    good = [c for c in cases if not c["faulty"]]
    passed_over = [c["max_u_over_limit_passed"] for c in cases
                   if c["max_u_over_limit_passed"] is not None]
    return {
        "refusals_of_faulty_captures": refused,
        "right_cause": right,
        "right_cause_rate": right / refused if refused else None,
        "exceptions": sum(c["exceptions"] for c in cases),
        "refusals_naming_no_cause": sum(c["refusals_naming_no_cause"] for c in cases),
        "refusals_naming_no_pose": sum(c["refusals_naming_no_pose"] for c in cases),
        "unprintable_refusals": sum(c["unprintable_refusals"] for c in cases),
        "good_probes": sum(c["probes"] for c in good),
        "good_accepted": sum(c["accepted"] for c in good),
        "largest_u_over_limit_of_a_pass": max(passed_over) if passed_over else None,
        "sampled_kinds": list(SAMPLED),
    }

