"""Qualify: the station measured with its master probe, and the station's correction.

`rig qualify` (procedure ``qualify``): with the station's master probe (``[qualification]
master_serial``) in the seat, capture the qualification pose set (``[qualification]
poses``, every pose of it, then the first ``revisits`` poses again); ask the operator to
turn the probe 180° about its own axis in the seat; capture the same again. Then, in one
joint fit of both halves (calib.seat: roll reversal on the joint model of calib.refine):

- the seat's tilt, its two components across the tool axis with standard errors — the
  station's correction, applied by every later EOL to the stand's read-back (so each
  probe's coefficients are against its housing, not against the seat);
- how far the probe was turned (180° ± ``turn_tolerance_deg``);
- the stand's azimuth and inclination zero offsets (the joint model's, against ``[limits]
  stand_azimuth_zero_deg`` / ``stand_inclination_zero_deg``, the same limits as an EOL's fit);
- the stand's repeatability per axis, from the poses visited twice, the sensors' noise
  taken out;
- the master probe against its certificate (``[qualification] certificate``): the largest
  INC, TF and AZ error its certified coefficients make today, and the seat's toolface zero
  (the twist about the tool axis: reported, not corrected).

Each against its limit; a finished qualification (pass or fail) is filed as the station's
(rig.records.qualification), and an EOL consults it before anything moves
(``station_correction``). ``gauge`` (`rig qualify --repeat N`) runs the master probe's EOL
N times without writing and judges the repeatability of every verification measurement.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from calib import qc
from calib.check import estimate, fit_check
from calib.errors import CalibrationError
from calib.frames import Pose, rotvec_matrix
from calib.model import CoefficientsFormatError, ProbeCoefficients
from calib.quantities import ANGLES
from calib.refine import SLIP_PARAMS, PoseNoise
from calib.repeatability import (
    AXES,
    StandScatter,
    attitude_noise_deg,
    revisit_repeatability,
    stand_scatter,
)
from calib.seat import (
    Certificate,
    Drift,
    NotTurnedError,
    Reversal,
    certificate_drift,
    roll_reversal,
)
from calib.stand import StandGeometry
from calib.stand import rotation as stand_rotation
from procedures.capture import (
    capture_tour,
    check_travel,
    confirm_seated,
    ensure_homed,
    note_stand,
    pose_set_digest,
)
from procedures.identify import identify
from procedures.posesets import PoseSet, load_pose_set
from procedures.tour import CALIBRATION, ROLES, Stop, file_tour, plan_tour
from rig import reasons
from rig.captures import Captures, read_captures
from rig.config import QualificationConfig, StationConfig
from rig.errors import BadInput
from rig.records import qualification as station
from rig.records import utc_now, write_atomic
from rig.runner import Context, Limit, Step

FIRST = {CALIBRATION: ("captures.csv", "samples.csv")}
TURNED = {CALIBRATION: ("captures-turned.csv", "samples-turned.csv")}
DOCUMENT = "qualification.json"
TURN_POSE = Pose(0.0, 0.0, 0.0)  # level, where a person turns the probe in its seat
REVISIT_SUFFIX = ".2"  # the second visit of pose C01 is C01.2
REVISIT_MAX_INCLINATION_DEG = 45.0


# ---------------------------------------------------------------- the master probe


def simulated_master(config: StationConfig) -> StationConfig:
    """The config a simulated bench qualifies with: the master probe of ``[qualification]``
    (or the simulator's, ``rig.sim.probe.SIM_MASTER_SERIAL``) and, when the config names no
    certificate, the simulated probe's own — from its driver's plugin (``certificate``:
    the simulator's truth) — written beside its EEPROM image."""
    from rig import drivers
    from rig.sim.probe import SIM_MASTER_SERIAL
    from rig.sim.world import EarthField

    q = config.qualification
    serial = q.master_serial or SIM_MASTER_SERIAL
    path = q.certificate
    if path is None:
        plugin = drivers.probe(config.probe.driver)
        issue = getattr(plugin, "certificate", None)
        if issue is None:
            raise BadInput(
                f"probe driver {plugin.name!r} brings no certificate for its simulated master "
                "probe (its plugin has no certificate()): give [qualification] certificate"
            )
        earth = EarthField(**{k: v for k, v in dataclasses.asdict(config.earth).items()
                              if k in ("dip_deg", "total_field_ut") and v is not None})
        state = config.sim.probe.state_dir or Path(config.records_dir) / ".sim-probe"
        path = state / f"{serial}.certificate.json"
        write_atomic(path, issue(serial, earth.dip_deg, earth.total_field_ut).to_json())
    return dataclasses.replace(
        config,
        qualification=dataclasses.replace(q, master_serial=serial, certificate=path),
        sim=dataclasses.replace(
            config.sim, probe=dataclasses.replace(config.sim.probe, serial=serial)
        ),
    )


def master(config: StationConfig) -> tuple[str, ProbeCoefficients, Path]:
    """The station's master probe: its serial, its certificate and where that is on file
    (refused, naming the key or the file, when either is missing or unreadable)."""
    q = config.qualification
    if q.master_serial is None or q.certificate is None:
        missing = " and ".join(
            k for k, v in (("master_serial", q.master_serial), ("certificate", q.certificate))
            if v is None
        )
        raise BadInput(
            f"{config.source}: [qualification] {missing} not set: the station is qualified "
            "with its master probe and that probe's certificate (or use --sim)"
        )
    path = Path(q.certificate)
    cert = read_certificate(path, q.master_serial, "master probe",
                            "[qualification] master_serial")
    return q.master_serial, cert, path


def read_certificate(path: Path, serial: str, what: str, key: str) -> ProbeCoefficients:
    """A reference probe's certificate (its coefficients against its housing), refused
    naming the file when it cannot be read or is another probe's."""
    try:
        cert = ProbeCoefficients.from_json(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise BadInput(f"{path}: cannot read the {what}'s certificate "
                       f"({exc.strerror})") from exc
    except (UnicodeDecodeError, CoefficientsFormatError, ValueError) as exc:
        raise BadInput(f"{path}: not a certificate of coefficients: {exc}") from exc
    if cert.serial is not None and cert.serial != serial:
        raise BadInput(
            f"{path}: the certificate is of probe {cert.serial}, the {what} is {serial} ({key})"
        )
    return cert


# ---------------------------------------------------------------- the EOL's side


def reference_equipment(ctx: Context, sleeve: bool = False) -> None:
    """Before an EOL touches anything: the reference equipment the certificate names
    (``[station]``, the master probe of ``[qualification]``), recorded as
    ``reference_equipment``. A calibration due date that has passed is a warning, or with
    ``[station] on_overdue = "refuse"`` the EOL is refused."""
    info, q = ctx.config.station, ctx.config.qualification
    today = datetime.datetime.now(datetime.UTC).date()
    certificate = None if q.certificate is None else Path(q.certificate)
    digest = None
    if certificate is not None:
        with contextlib.suppress(OSError):
            digest = hashlib.sha256(certificate.read_bytes()).hexdigest()
    dues = [("stand", info.stand_calibration_due), ("master probe", info.master_calibration_due)]
    if sleeve:  # a temperature calibration: the sleeve is a reference too
        dues.append(("thermal sleeve", info.sleeve_calibration_due))
    overdue = [f"the {what} was due for calibration on {due.isoformat()}"
               for what, due in dues if due is not None and today > due]
    ctx.files.record["reference_equipment"] = {
        "stand_asset": info.stand_asset or None,
        "stand_calibration_due": None if info.stand_calibration_due is None
        else info.stand_calibration_due.isoformat(),
        "master_serial": q.master_serial,
        "master_certificate": None if certificate is None else str(certificate),
        "master_certificate_sha256": digest,
        "master_calibration_due": None if info.master_calibration_due is None
        else info.master_calibration_due.isoformat(),
        # traceability: each reference's certificate number and who issued it
        "stand_certificate": info.stand_certificate or None,
        "stand_certificate_issuer": info.stand_certificate_issuer or None,
        "master_certificate_issuer": info.master_certificate_issuer or None,
        "overdue": overdue,
    }
    if sleeve:
        ctx.files.record["reference_equipment"].update({
            "sleeve_asset": info.sleeve_asset or None,
            "sleeve_certificate": info.sleeve_certificate or None,
            "sleeve_certificate_issuer": info.sleeve_certificate_issuer or None,
            "sleeve_calibration_due": None if info.sleeve_calibration_due is None
            else info.sleeve_calibration_due.isoformat(),
        })
    if overdue and info.on_overdue == "refuse":
        raise BadInput("; ".join(overdue) + " ([station] on_overdue = \"refuse\"): "
                       "nothing was done to the probe")
    for problem in overdue:
        ctx.files.record.setdefault("warnings", []).append(problem)
        ctx.emit("message", text=f"warning: {problem}")


def station_correction(ctx: Context) -> None:
    """Before an EOL touches anything: the station's qualification. Refused (``NotQualified``)
    when a required one is stale, failed or missing; otherwise the reason is a warning. The
    run's record names the qualification it used (``qualification``) and the correction
    (the seat's tilt) goes to the fit (``ctx.results["seat"]``)."""
    state = station.station_state(ctx.config)
    ctx.files.record["qualification"] = state.to_dict()
    for path, problem in state.skipped:
        ctx.emit("message", text=f"qualification record {path} skipped: {problem}")
    if state.refused:
        raise station.NotQualified(f"{state.reason}; nothing was done to the probe")
    if state.reason:
        warning = f"qualification: {state.reason}"
        ctx.files.record.setdefault("warnings", []).append(warning)
        ctx.emit("message", text=f"warning: {warning}")
    if state.applied is not None:
        ctx.results["seat"] = state.applied
        tilt = state.applied.seat_tilt_deg
        ctx.emit("message", text=f"seat tilt {tilt[0]:+.4f}° / {tilt[1]:+.4f}° corrected "
                                 f"(qualification {state.applied.run_id})")


# ---------------------------------------------------------------- the procedure


def _stops(ctx: Context, pose_set: PoseSet, revisits: int) -> tuple[Stop, ...]:
    """Every pose of the set in one tour from where the stand is (a file's own order when it
    has roles), then ``revisits`` of its poses again: the first ones of the tour within
    ±``REVISIT_MAX_INCLINATION_DEG`` (where the probe sees all three axes well), and if
    there are too few, the least steep of the others."""
    stand = ctx.need_stand()
    start = stand.read_pose()
    if pose_set.roles is not None:
        tour = file_tour(pose_set, ROLES, stand.kinematics(), start)
    else:
        tour = plan_tour({CALIBRATION: pose_set}, stand.kinematics(), start)
    stops = tuple(Stop(CALIBRATION, s.pose_id, s.pose) for s in tour)

    def preference(k: int) -> tuple[float, int]:  # level enough first, in tour order
        steep = abs(stops[k].pose.inclination_deg)
        return (0.0 if steep <= REVISIT_MAX_INCLINATION_DEG else steep, k)

    chosen = sorted(sorted(range(len(stops)), key=preference)[:revisits])
    again = tuple(Stop(CALIBRATION, stops[k].pose_id + REVISIT_SUFFIX, stops[k].pose)
                  for k in chosen)
    return stops + again


def _capture(ctx: Context, step: Step, pose_set: PoseSet, files: dict) -> None:
    q = ctx.config.qualification
    step.record["data"].update(
        pose_set=pose_set.name, source=pose_set.source, poses_planned=len(pose_set),
        pose_set_sha256=pose_set_digest(pose_set), revisits=q.revisits,
    )
    capture_tour(ctx, step, _stops(ctx, pose_set, q.revisits), files, q.samples_per_pose)


def qualify(ctx: Context) -> None:
    serial, certificate, cert_path = master(ctx.config)  # refused before anything moves
    q = ctx.config.qualification
    pose_set = load_pose_set(q.poses)
    check_travel(ctx, pose_set)
    identify(ctx, expected_serial=serial)
    with ctx.step("capture") as step:
        confirm_seated(ctx)
        ensure_homed(ctx)
        note_stand(ctx)
        _capture(ctx, step, pose_set, FIRST)
    with ctx.step("turn") as step:
        readback = ctx.need_stand().move_to(TURN_POSE, ctx.cancel)
        move = ctx.need_stand().last_move
        if move is not None:
            ctx.add_time("moves", move.travel_s)
            ctx.add_time("in_position", move.in_position_s)
        answer = ctx.ask(
            f"Turn the master probe {serial} 180° about its own axis in the seat (by hand, "
            "the clamp open), clamp it again, then confirm",
            ("turned",), key="turn-probe-180",
        )
        step.record["data"].update(pose=str(readback), answer=answer)
    with ctx.step("capture-turned") as step:
        _capture(ctx, step, pose_set, TURNED)
    with ctx.step("qualify") as step:
        document = assess(ctx, step, certificate, cert_path)
        ctx.files.write(DOCUMENT, json.dumps(document, indent=2, allow_nan=False) + "\n")
        path = station.save(ctx.config.records_dir, document)
        step.record["data"]["filed"] = str(path)
        ctx.files.record["summary"]["qualification"] = {
            k: document[k] for k in ("verdict", "reason", "qualified_at")
        } | {"seat_tilt_deg": document["seat"].get("tilt_deg")}
        ctx.emit("message", text=describe(document))


def describe(document: dict[str, Any]) -> str:
    """What the qualification found, in a line."""
    seat = document.get("seat") or {}
    tilt, se = seat.get("tilt_deg"), seat.get("tilt_se_deg")
    if tilt is None:
        return f"qualification {document['verdict']}: the seat could not be measured"
    return (
        f"seat tilt {tilt[0]:+.4f}° ± {se[0]:.4f}° / {tilt[1]:+.4f}° ± {se[1]:.4f}° (about y / "
        f"z), turned {seat['turn_deg']:.2f}°, toolface zero {seat['toolface_zero_deg']:+.3f}°"
    )


def _halves(ctx: Context) -> tuple[Captures, Captures]:
    return (read_captures(ctx.files.path(FIRST[CALIBRATION][0])),
            read_captures(ctx.files.path(TURNED[CALIBRATION][0])))


def assess(
    ctx: Context, step: Step, certificate: ProbeCoefficients, cert_path: Path
) -> dict[str, Any]:
    """The qualification's measurements against their limits, and its document."""
    config, q = ctx.config, ctx.config.qualification
    first, turned = _halves(ctx)
    poses = np.vstack([first.poses_deg, turned.poses_deg])
    acc, mag = np.vstack([first.acc, turned.acc]), np.vstack([first.mag, turned.mag])
    sig_a = np.vstack([first.acc_sigma_counts(), turned.acc_sigma_counts()])
    sig_m = np.vstack([first.mag_sigma_counts(), turned.mag_sigma_counts()])
    after = np.repeat([False, True], [len(first), len(turned)])
    total = config.earth.total_field_ut or 1.0
    noise = PoseNoise.of(len(poses), sig_a, sig_m, config.calibration.stand_repeatability_deg)
    document: dict[str, Any] = {
        "format": station.FORMAT,
        "run_id": ctx.run_id,
        "station": config.name,
        "master": {
            "serial": ctx.serial,
            "certificate": str(cert_path),
            "certificate_sha256": hashlib.sha256(cert_path.read_bytes()).hexdigest(),
        },
        "poses": {"first": len(first), "turned": len(turned), "revisits": q.revisits},
        "limits": {k: v for k, v in dataclasses.asdict(q).items()
                   if k not in ("master_serial", "certificate")},
        "seat": {},
    }
    scatter = None
    try:
        rev = roll_reversal(poses, acc, mag, after, total, noise)
        # the stand's repeatability from the whole fit, then the fit with it: its geometry
        # and seat are as uncertain as the stand's own scatter makes them
        scatter = stand_scatter(rev.model, rev.theta, np.hstack([acc, mag]), noise,
                                rev.refinement.free)
        noise = PoseNoise.of(len(poses), sig_a, sig_m, scatter.sigma_deg)
        rev = roll_reversal(poses, acc, mag, after, total, noise)
    except NotTurnedError as exc:  # the turn is what was measured
        step.measure("turn_deg", exc.turn_deg, "deg",
                     Limit(180.0 - q.turn_tolerance_deg, 180.0 + q.turn_tolerance_deg))
        document["seat"] = {"turn_deg": exc.turn_deg}
    except CalibrationError as exc:
        step.fail(f"the qualification captures cannot be fitted: {exc}")
    else:
        document.update(_measure(ctx, step, rev, first, turned, certificate, scatter))
    document["measurements"] = step.record["measurements"]
    document["verdict"] = "fail" if step.failed else "pass"
    document["reason"] = (
        reasons.reason({"status": "fail", "steps": [step.record | {"status": "fail"}]})
        if step.failed else None
    )
    document["qualified_at"] = utc_now()
    return document


def _measure(
    ctx: Context, step: Step, rev: Reversal, first: Captures, turned: Captures,
    certificate: ProbeCoefficients, scatter: StandScatter | None,
) -> dict[str, Any]:
    config, q = ctx.config, ctx.config.qualification
    tilt, se = rev.tilt.tilt_deg, rev.tilt.se_deg
    # first what the rest needs: the probe turned half-way round in its seat
    step.measure("turn_deg", rev.turn_deg, "deg",
                 Limit(180.0 - q.turn_tolerance_deg, 180.0 + q.turn_tolerance_deg))
    step.measure("seat_tilt_y_deg", float(tilt[0]), "deg")
    step.measure("seat_tilt_z_deg", float(tilt[1]), "deg")
    step.measure("seat_tilt_deg", rev.tilt.magnitude_deg, "deg", Limit(high=q.max_tilt_deg))
    step.measure("seat_tilt_se_deg", float(se.max()), "deg", Limit(high=q.max_tilt_se_deg))
    az0, az0_se, inc0, inc0_se = rev.stand_offsets_deg()
    step.measure("stand_azimuth_zero_deg", az0, "deg",
                 Limit.within(config.limits.stand_azimuth_zero_deg))
    step.measure("stand_inclination_zero_deg", inc0, "deg",
                 Limit.within(config.limits.stand_inclination_zero_deg))
    r = rev.refinement
    limit = rev.chi2_limit(config.calibration.false_alarm_probability)
    step.measure("qualification_chi2", r.chi2, "", Limit(high=limit))
    repeat = _repeatability(rev, first, turned)
    if scatter is not None:
        for axis, sigma, its_se in zip(AXES, scatter.sigma_deg, scatter.se_deg, strict=True):
            step.measure(f"stand_repeatability_{axis}_mdeg", float(sigma) * 1000.0, "mdeg",
                         Limit(high=q.max_repeatability_mdeg))
            step.measure(f"stand_repeatability_{axis}_se_mdeg", float(its_se) * 1000.0, "mdeg")
    cert = Certificate(
        certificate.accelerometer.matrix, certificate.accelerometer.bias,
        certificate.magnetometer.matrix, certificate.magnetometer.bias,
    )
    drift = certificate_drift(r.theta, r.covariance, cert, rev.dip_deg,
                              config.limits.azimuth_max_inclination_deg,
                              field_scale_known=config.earth.total_field_ut is not None)
    stand_doc = _measure_stand(step, rev)
    certified_ut = certificate.reference.total_field_ut is not None
    seat_field = _measure_seat_field(step, rev, drift, cert, certified_ut, q)
    step.measure("toolface_zero_deg", drift.toolface_zero_deg, "deg")
    for angle in ANGLES:
        step.measure(f"drift_{angle.max_key}", getattr(drift, angle.max_key), angle.unit,
                     Limit(high=getattr(q, f"drift_{angle.name}_deg")))
    step.measure("drift_acc_bias_mg", float(np.linalg.norm(drift.acc_bias_drift_g)) * 1e3, "mg")
    step.measure("drift_acc_matrix_fraction", drift.acc_matrix_drift, "fraction")
    step.measure("drift_mag_matrix_fraction", drift.mag_matrix_drift, "fraction")
    return {
        "seat": {
            "tilt_deg": [float(tilt[0]), float(tilt[1])],
            "tilt_se_deg": [float(se[0]), float(se[1])],
            "tilt_correlation": rev.tilt.correlation,
            "magnitude_deg": rev.tilt.magnitude_deg,
            "magnitude_se_deg": rev.tilt.magnitude_se_deg,
            "turn_deg": rev.turn_deg,
            "turn_se_deg": rev.turn_se_deg,
            "toolface_zero_deg": drift.toolface_zero_deg,
            "toolface_zero_se_deg": drift.toolface_zero_se_deg,
            **seat_field,
        },
        "stand": {
            **stand_doc,
            "azimuth_zero_deg": az0, "azimuth_zero_se_deg": az0_se,
            "inclination_zero_deg": inc0, "inclination_zero_se_deg": inc0_se,
            **({} if scatter is None else {
                "repeatability_mdeg": _axes(scatter.sigma_deg * 1000.0),
                "repeatability_se_mdeg": _axes(scatter.se_deg * 1000.0),
                "repeatability_interval_mdeg": {
                    a: [float(lo), float(hi)] for a, (lo, hi) in
                    zip(AXES, scatter.interval_deg * 1000.0, strict=True)},
                "repeatability_upper_mdeg": _axes(scatter.upper_deg * 1000.0),
            }),
            "revisit_repeatability_mdeg": _axes(repeat.sigma_deg * 1000.0),
            "spread_mdeg": _axes(repeat.spread_deg * 1000.0),
            "revisit_pairs": _axes(repeat.pairs),
        },
        "drift": {
            **{angle.max_key: getattr(drift, angle.max_key) for angle in ANGLES},
            "acc_bias_drift_mg": (drift.acc_bias_drift_g * 1e3).tolist(),
            "mag_bias_drift": drift.mag_bias_drift.tolist(),
            "acc_matrix_drift": drift.acc_matrix_drift,
            "mag_matrix_drift": drift.mag_matrix_drift,
        },
        "fit": {
            "chi2": r.chi2, "chi2_limit": limit, "dof": r.dof,
            "reduced_chi2": dict(zip(("accelerometer", "magnetometer"), r.reduced_chi2,
                                     strict=True)),
            "dip_deg": rev.dip_deg, "iterations": r.iterations,
        },
        **({"check_baseline": found} if certified_ut and (
            found := _check_baseline(ctx, first, cert)) else {}),
    }


def _check_baseline(ctx: Context, first: Captures, cert: Certificate) -> dict[str, Any] | None:
    """What a check with the master is judged against (rig check, calib.check): the same
    model fitted to the master's captures before the turn, so its own drift since its
    certificate cancels out of every later check's change (None: they do not fit it, and
    checks are judged against the station's terms instead)."""
    noise = PoseNoise.of(len(first), first.acc_sigma_counts(), first.mag_sigma_counts(),
                         ctx.config.calibration.stand_repeatability_deg)
    try:
        fit = fit_check(first.poses_deg, first.acc, first.mag, noise, cert)
    except CalibrationError as exc:
        ctx.emit("message", text=f"no check baseline: {exc}")
        return None
    return {"standard": ctx.serial, "estimate": estimate(fit).to_dict(),
            "fit": {"chi2": fit.chi2, "dof": fit.dof, "dip_deg": fit.dip_deg,
                    "total_field_ut": fit.total_field_ut}}


def _measure_stand(step: Step, rev: Reversal) -> dict[str, Any]:
    """The stand's geometry (calib.stand) the reversal estimated: measured (no limits:
    every EOL corrects it), and its document (values, standard errors, covariance)."""
    g, cov = rev.geometry, rev.geometry_covariance
    if g is None or cov is None:
        return {}
    geometry, se = StandGeometry.of_vector(g), StandGeometry.of_vector(np.sqrt(np.diag(cov)))
    step.measure("stand_inclination_axis_tilt_deg", geometry.inclination_axis_tilt_deg, "deg")
    step.measure("stand_toolface_axis_tilt_deg", geometry.toolface_axis_tilt_deg, "deg")
    for axis, ppm in zip(("azimuth", "inclination", "toolface"), geometry.encoder_scale_ppm,
                         strict=True):
        step.measure(f"stand_encoder_scale_{axis}_ppm", ppm, "ppm")
    return {"geometry": geometry.to_dict(), "geometry_se": se.to_dict(),
            "geometry_covariance": cov.tolist()}


def _measure_seat_field(
    step: Step, rev: Reversal, drift: Drift, cert: Certificate, certified_ut: bool,
    q: QualificationConfig,
) -> dict[str, Any]:
    """The field the seat adds, in the probe's frame: across the probe's axis from the turn
    (it stays with the seat, the probe's own bias turns with the probe), along it from the
    master's magnetometer bias against its certificate. The turn's part is taken into the
    certificate's frame and unit through the master's magnetometer (raw counts W·h, then
    the certificate's S), so it is in µT when the certificate is (``certified_ut``), and then
    judged against ``[qualification] max_seat_field_nt`` (else told as a fraction of the
    certificate's field, unjudged)."""
    found = rev.seat_field
    if found is None:
        return {}
    across, cov = found
    to_cert = cert.s_mag @ np.linalg.inv(rev.theta[12:21].reshape(3, 3))
    field = to_cert @ across + np.array([drift.mag_bias_drift[0], 0.0, 0.0])
    cov_field = to_cert @ cov @ to_cert.T
    # along the axis: the magnetometer bias' variance, through the certificate's S
    cov_field[0, 0] += (cert.s_mag @ rev.refinement.covariance[21:24, 21:24] @ cert.s_mag.T)[0, 0]
    se = np.sqrt(np.diag(cov_field))
    if not certified_ut:
        step.measure("seat_field_fraction", float(np.linalg.norm(field)), "fraction")
        return {"field": field.tolist(), "field_se": se.tolist(),
                "field_unit": "the certificate's field"}
    nt = field * 1000.0
    step.measure("seat_field_nt", float(np.linalg.norm(nt)), "nT",
                 Limit(high=q.max_seat_field_nt))
    return {"field_nt": nt.tolist(), "field_se_nt": (se * 1e3).tolist(),
            "field_frame": "the probe's, as the seat holds it (hard iron)"}


def _axes(values: Any) -> dict[str, float | int | None]:
    out = {}
    for axis, v in zip(("azimuth", "inclination", "toolface"), values, strict=True):
        out[axis] = None if not np.isfinite(v) else (int(v) if isinstance(v, np.integer)
                                                     else float(v))
    return out


def _repeatability(rev: Reversal, first: Captures, turned: Captures):
    """The stand's repeatability from the revisited poses of both halves: the probe's
    attitude errors (its fitted coefficients, against the read-back corrected by the stand's
    offsets, and the turn for the second half) at both visits of each pose."""
    th = rev.theta
    s_a, b_a, s_m, b_m = th[0:9].reshape(3, 3), th[9:12], th[12:21].reshape(3, 3), th[21:24]
    az0, _, inc0, _ = rev.stand_offsets_deg()
    turn = rotvec_matrix(th[SLIP_PARAMS])
    pairs_1, pairs_2, noise_1, noise_2 = [], [], [], []
    for caps, slipped in ((first, False), (turned, True)):
        geometry = rev.geometry if rev.geometry is not None else np.zeros(5)
        r = stand_rotation(caps.poses_deg, geometry, az0, inc0)
        if slipped:
            r = r @ turn
        g, b = caps.acc @ s_a.T - b_a @ s_a.T, caps.mag @ s_m.T - b_m @ s_m.T
        e = qc.pose_errors(g, b, r, rev.dip_deg, 1.0)
        errors = np.stack([e.az_err_deg, e.inc_err_deg, e.tf_err_deg], axis=1)
        noise = attitude_noise_deg(s_a, b_a, s_m, b_m, caps.acc, caps.mag,
                                   caps.acc_sigma_counts(), caps.mag_sigma_counts())
        index = {pid: i for i, pid in enumerate(caps.pose_ids)}
        for pid, i in index.items():
            if pid.endswith(REVISIT_SUFFIX) and pid[: -len(REVISIT_SUFFIX)] in index:
                j = index[pid[: -len(REVISIT_SUFFIX)]]
                pairs_1.append(errors[j])
                pairs_2.append(errors[i])
                noise_1.append(noise[j])
                noise_2.append(noise[i])
    empty = np.zeros((0, 3))
    return revisit_repeatability(
        np.array(pairs_1).reshape(-1, 3) if pairs_1 else empty,
        np.array(pairs_2).reshape(-1, 3) if pairs_2 else empty,
        np.array(noise_1).reshape(-1, 3) if noise_1 else empty,
        np.array(noise_2).reshape(-1, 3) if noise_2 else empty,
    )
