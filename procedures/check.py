"""The intermediate check (`rig check`, procedure ``check``): the station seen by its check
standard between qualifications (ISO/IEC 17025 §6.4.10).

With the check standard in the seat (``[checks] standard_serial``, else the master probe of
``[qualification]``, with its certificate's coefficients against its housing, in µT): one
short tour of the check's pose set (``[checks] poses``, ``samples_per_pose``); then
(``check``) the station's terms by calib.check — the seat's magnetic field (all three
components) and tilt, the stand's zero offsets and geometry — each group's change since the
station's qualification judged with both standard errors against its limit
(rig.records.checks ``limits``), the check's own sensitivity against ``[checks]
detect_seat_field_nt``. The finished check is filed as the station's. When it fails for the
seat or the stand, every EOL since the last passing check or qualification that wrote a
calibration is marked suspect (rig.records.suspects).

``check_due`` is the EOL's side: refused before anything moves (or warned, ``on_due =
"warn"``) while a check is due, and refused while the last check failed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from calib import check as model
from calib.errors import CalibrationError
from calib.refine import PoseNoise
from calib.seat import Certificate
from procedures.capture import (
    capture_tour,
    check_travel,
    confirm_seated,
    ensure_homed,
    note_stand,
    pose_set_digest,
)
from procedures.identify import identify
from procedures.posesets import load_pose_set
from procedures.qualify import read_certificate, simulated_master
from procedures.tour import CALIBRATION, Stop, plan_tour
from rig.captures import read_captures
from rig.config import StationConfig
from rig.errors import BadInput
from rig.records import checks, suspects
from rig.records.stats import Signal
from rig.report import rewrite_report
from rig.runner import Context, Limit, Step

FILES = {CALIBRATION: ("captures.csv", "samples.csv")}
DOCUMENT = "check.json"


# ---------------------------------------------------------------- the check standard


def standard(config: StationConfig) -> tuple[str, Certificate, Path]:
    """The check standard: its serial, its coefficients (µT) and its certificate's file
    (refused, naming the key or the file, when a check cannot be made with it)."""
    serial = checks.standard_serial(config)
    master = config.qualification.master_serial
    path = config.checks.standard_certificate or (
        config.qualification.certificate if serial == master else None)
    if serial is None or path is None:
        key = ("[checks] standard_serial (or [qualification] master_serial)" if serial is None
               else "[checks] standard_certificate")
        raise BadInput(f"{config.source}: {key} not set: a check is made with a check "
                       "standard and its certificate (or use --sim)")
    cert = read_certificate(Path(path), serial, "check standard", "[checks] standard_serial")
    if cert.reference.total_field_ut is None or cert.magnetometer.unit != "uT":
        raise BadInput(f"{path}: the check standard's magnetometer is not calibrated in µT "
                       "(its certificate is normalised): a check measures the seat's field")
    return serial, Certificate(cert.accelerometer.matrix, cert.accelerometer.bias,
                               cert.magnetometer.matrix, cert.magnetometer.bias), Path(path)


def simulated_standard(config: StationConfig) -> StationConfig:
    """The config a simulated bench checks with: the simulated master (the qualification's),
    or a dedicated ``[checks] standard_serial`` in the fixture with, when the config names
    no certificate, the simulated probe's own."""
    config = simulated_master(config)
    c = config.checks
    if c.standard_serial is None or c.standard_serial == config.qualification.master_serial:
        return config
    from rig.files import write_atomic
    from rig.sim.probe import certificate
    from rig.sim.world import EarthField

    path = c.standard_certificate
    if path is None:
        earth = {k: v for k, v in dataclasses.asdict(config.earth).items()
                 if k in ("dip_deg", "total_field_ut") and v is not None}
        state = config.sim.probe.state_dir or Path(config.records_dir) / ".sim-probe"
        path = state / f"{c.standard_serial}.certificate.json"
        write_atomic(path, certificate(c.standard_serial, EarthField(**earth)).to_json())
    return dataclasses.replace(
        config, checks=dataclasses.replace(c, standard_certificate=path),
        sim=dataclasses.replace(config.sim, probe=dataclasses.replace(
            config.sim.probe, serial=c.standard_serial)),
    )


# ---------------------------------------------------------------- the EOL's side


def check_due(ctx: Context, seat_shift: Signal | None = None) -> None:
    """Before an EOL touches anything: the station's checks (a station with ``[checks]``).
    Refused (``NotChecked``) while the last check failed, or while one is due with ``on_due
    = "refuse"``; due with ``"warn"``, the reason is a warning. The record says what the
    checks were (``checks``)."""
    state = checks.check_state(ctx.config, ctx.files.store,
                               seat_since_run=None if seat_shift is None else seat_shift.since_run)
    if not state.enabled:
        return
    ctx.files.record["checks"] = state.to_dict()
    if state.refused:
        raise checks.NotChecked(f"{state.reason}; nothing was done to the probe")
    if state.reason:
        ctx.files.record.setdefault("warnings", []).append(f"checks: {state.reason}")
        ctx.emit("message", text=f"warning: checks: {state.reason}")


def recalibrated(ctx: Context) -> None:
    """After an EOL wrote its probe: that probe's calibrations under review are cleared."""
    if ctx.serial is None:
        return
    store = ctx.files.store
    cleared = suspects.clear_recalibrated(
        store, ctx.serial, ctx.run_id, lambda files: rewrite_report(files, ctx.config.quality.pdf))
    if cleared:
        ctx.files.record["summary"]["suspects_cleared"] = cleared
        ctx.emit("message", text=f"calibrated again: run{'s' if len(cleared) > 1 else ''} "
                                 f"{', '.join(cleared)} no longer under review")


# ---------------------------------------------------------------- the procedure


def _stops(ctx: Context, pose_set: Any) -> tuple[Stop, ...]:
    stand = ctx.need_stand()
    return plan_tour({CALIBRATION: pose_set}, stand.kinematics(), stand.read_pose())


def check(ctx: Context) -> None:
    serial, cert, cert_path = standard(ctx.config)  # refused before anything moves
    reference = checks.since(ctx.config)
    if reference is None:
        raise BadInput(f"station {ctx.config.name} has no passing qualification to check "
                       "against: qualify it first (rig qualify)")
    qualified, since = reference
    if ctx.config.checks.enabled:
        ctx.files.record["checks"] = checks.check_state(ctx.config, ctx.files.store).to_dict()
    base = checks.baseline(qualified, serial)
    c = ctx.config.checks
    pose_set = load_pose_set(c.poses)
    check_travel(ctx, pose_set)
    identify(ctx, expected_serial=serial)
    with ctx.step("capture") as step:
        confirm_seated(ctx)
        ensure_homed(ctx)
        note_stand(ctx)
        step.record["data"].update(pose_set=pose_set.name, source=pose_set.source,
                                   poses_planned=len(pose_set),
                                   pose_set_sha256=pose_set_digest(pose_set))
        capture_tour(ctx, step, _stops(ctx, pose_set), FILES, c.samples_per_pose)
    with ctx.step("check") as step:
        found = assess(ctx, step, cert, base, since)
        document = checks.document(
            ctx.run_id, ctx.config, found["verdict"], found["cause"], found["reason"],
            found["action"], {"serial": serial, "certificate": str(cert_path),
                              "certificate_sha256": hashlib.sha256(
                                  cert_path.read_bytes()).hexdigest()},
            qualification=qualified.run_id, since=since.to_dict(), baseline=base.how,
            **{k: v for k, v in found.items()
               if k not in ("verdict", "cause", "reason", "action")},
            measurements=step.record["measurements"],
        )
        ctx.files.write(DOCUMENT, json.dumps(document, indent=2, allow_nan=False) + "\n")
        step.record["data"]["filed"] = str(checks.save(ctx.config.records_dir, document))
        ctx.files.record["summary"]["check"] = {
            k: found.get(k) for k in ("verdict", "cause", "reason", "action",
                                      "seat_field_nt", "seat_field_vector_nt", "suspects")
        } | {"measurements": {m["name"]: m["value"] for m in step.record["measurements"]}}


def _now(base: checks.Baseline, est: model.Estimate) -> np.ndarray:
    """The station's terms now: the qualified ones moved by the change the check saw."""
    return base.qualified + (est.values - base.estimate.values)


def assess(
    ctx: Context, step: Step, cert: Certificate, base: checks.Baseline, since: checks.Since,
) -> dict[str, Any]:
    """The check's measurements against their limits, and what it found."""
    c, config = ctx.config.checks, ctx.config
    caps = read_captures(ctx.files.path(FILES[CALIBRATION][0]))
    noise = PoseNoise.of(len(caps), caps.acc_sigma_counts(), caps.mag_sigma_counts(),
                         config.calibration.stand_repeatability_deg)
    try:
        fit = model.fit_check(caps.poses_deg, caps.acc, caps.mag, noise, cert)
    except CalibrationError as exc:
        step.fail(f"the check standard's captures cannot be fitted: {exc}")
        return _found(step, "standard", f"the check standard's captures cannot be fitted: "
                      f"{exc}", _action("standard", []), {})
    limit = fit.chi2_limit(config.calibration.false_alarm_probability)
    fitted = step.measure("check_chi2", fit.chi2, "", Limit(high=limit))
    step.measure("dip_deg", fit.dip_deg, "deg")
    step.measure("total_field_ut", fit.total_field_ut, "uT")
    est = model.estimate(fit)
    now = _now(base, est)
    limits = checks.limits(config)
    results = model.judge(est, base.estimate, limits, c.false_alarm_probability)
    for g, r in zip(model.GROUPS, results, strict=True):
        _measure_group(step, g, r, now)
    seat = results[0]
    sees = step.measure("seat_field_detectable_nt", seat.detectable, "nT",
                        Limit(high=c.detect_seat_field_nt))
    failed = [(g, r) for g, r in zip(model.GROUPS, results, strict=True) if r.failed]
    found = {
        "estimate": est.to_dict(),
        "now": dict(zip(model.QUANTITY_NAMES, now.tolist(), strict=True)),
        "groups": [dataclasses.asdict(r) | {"significant": r.significant} for r in results],
        "fit": {"chi2": fit.chi2, "chi2_limit": limit, "dof": fit.dof, "dip_deg": fit.dip_deg,
                "total_field_ut": fit.total_field_ut},
        "seat_field_nt": float(np.linalg.norm(now[0:3])),
        "seat_field_vector_nt": now[0:3].tolist(),
    }
    if not fitted:
        reason = (f"the check standard's readings do not fit its certificate in this seat (χ² "
                  f"{fit.chi2:.0f} over {limit:.0f}): it moved, is damaged or is not the "
                  "certified probe, or a pose was disturbed")
        return _found(step, "standard", reason, _action("standard", []), found)
    if failed:
        g, r = max(failed, key=lambda gr: gr[1].size / gr[1].limit)
        reason = _sentence(g, r, now, base.qualification)
        more = len(failed) - 1
        if more:
            reason += f" (and {more} more beyond {'its' if more == 1 else 'their'} limits)"
        runs = [x for x in checks.runs_after(ctx.files.store, since) if x.procedure == "eol"]
        marked = suspects.mark(ctx.files.store, runs, ctx.run_id, since, reason,
                               lambda files: rewrite_report(files, config.quality.pdf))
        found["suspects"] = marked
        return _found(step, g.cause, reason, _action(g.cause, marked, since), found)
    if not sees:
        reason = (f"the check cannot see a seat field of {c.detect_seat_field_nt:g} nT with "
                  f"this standard's noise (it would see {seat.detectable:.0f} nT)")
        return _found(step, "check", reason, _action("check", []), found)
    return _found(step, None, None, None, found)


def _found(step: Step, cause: str | None, reason: str | None, action: str | None,
           found: dict[str, Any]) -> dict[str, Any]:
    if reason is not None:
        step.record["data"]["reason"] = reason  # the run's reason (rig.reasons)
        if not step.failed:
            step.fail(reason)
    return {"verdict": "fail" if step.failed else "pass", "cause": cause, "reason": reason,
            "action": action, "suspects": [], **found}


def _measure_group(step: Step, g: model.Group, r: model.GroupResult, now: np.ndarray) -> None:
    """A group's terms now, and its change: judged against its limit when the change is
    significant (beyond its noise), else reported."""
    for name, value in zip(model.QUANTITY_NAMES[g.rows], now[g.rows], strict=True):
        if np.isfinite(value):
            step.measure(name, float(value), g.unit)
    if g.dims > 1 and g.size == "magnitude" and np.all(np.isfinite(now[g.rows])):
        step.measure(f"{g.key}_{_suffix(g.unit)}", float(np.linalg.norm(now[g.rows])),
                     g.unit)
    judged = r.limit is not None and r.significant
    step.measure(f"{g.key}_change_{_suffix(g.unit)}", r.size, g.unit,
                 Limit(high=r.limit) if judged else None)


def _suffix(unit: str) -> str:
    return {"nT": "nt", "deg": "deg", "ppm": "ppm"}[unit]


def _sentence(g: model.Group, r: model.GroupResult, now: np.ndarray, qualification: str) -> str:
    unit = {"nT": " nT", "deg": "°", "ppm": " ppm"}[g.unit]
    values = now[g.rows]
    shown = (f"{np.linalg.norm(values):.3g}{unit}" if g.size == "magnitude" and g.dims > 1
             else ", ".join(f"{v:+.3g}{unit}" for v in values))
    return (f"{g.words} changed by {r.size:.3g}{unit} since the qualification (run "
            f"{qualification}), now {shown}: over the {r.limit:g}{unit} a check allows "
            f"({np.sqrt(r.chi2):.0f}σ of its noise)")


def _action(cause: str, marked: list[str], since: checks.Since | None = None) -> str:
    review = ("; nothing was put under review" if not marked else
              f"; the {len(marked)} calibration{'s' if len(marked) > 1 else ''} since the "
              f"last passing {since.what} (run {since.run_id}) "
              f"{'are' if len(marked) > 1 else 'is'} under review (rig runs suspects)")
    if cause == "seat":
        return ("find what magnetised or moved the seat or its clamp and correct it, then "
                "check the station again (rig check); EOLs are refused until a check passes"
                + review)
    if cause == "stand":
        return ("the stand has changed since its qualification: have it looked at, then "
                "qualify the station again (rig qualify); EOLs are refused until then" + review)
    if cause == "check":
        return ("use a quieter check standard or more samples ([checks] samples_per_pose), "
                "then check again; EOLs are refused until a check passes" + review)
    return ("check that the check standard is seated and clamped and that its certificate "
            "is its own, then check again; EOLs are refused until a check passes" + review)
