"""Temperature calibration in the thermal sleeve: identify → firmware (layout 2?) → the
temperatures → fit → verify at every validation temperature → write the layout-2 block →
sleeve safe and off. The temperatures: by default (``[thermal] method = "sweep"``) one
continuous sweep, the poses toured again and again while the sleeve ramps
(``procedures.thermal_sweep``); with ``"plateaus"``, for each temperature: set the sleeve,
wait for the probe, tour the poses (below). The rest is alike.

- **Identify** refuses a probe whose firmware cannot take a layout-2 block (0x2304),
  before the sleeve is switched on.
- **Temperatures**: the plateaus of ``[thermal] points_c`` (the calibration poses of
  ``[thermal] calibration_poses``) and the ``validation_points_c`` (the validation poses of
  ``[calibration] validation_poses``), visited in one sweep — ascending or
  descending, whichever the sleeve's heating and cooling limits make shorter from where
  its air is, the way back to ``safe_c`` included (cold first, then up, from a room).
- **Soak**: the sleeve's "at setpoint" speaks of its air; the run waits for the probe's own
  temperature (0x2000:07): within ``soak_tolerance_c`` of the plateau and changing by less
  than ``soak_rate_c_per_min`` over the last minute, for at most ``soak_max_min``. The
  sleeve is asked for its status at every poll (and between poses, at least every
  ``[sleeve] keepalive_s``): an alarm stops the run at once, and the sleeve's own 30 s
  watchdog never trips while the station lives.
- **Captures**: every row carries the probe's mean temperature over its window
  (``temperature_c``); pose ids are ``C01@60`` (the pose at its plateau), calibration rows
  in ``captures.csv``, validation rows in ``validation.csv``.
- **Fit** (calib.thermal, ``[thermal] order``), **verify** (every validation row at its own
  temperature, against ``[limits]``, a verdict per validation temperature), **write** (the
  layout-2 block, read back, activated, 0x2001 checked against the polynomials at the
  probe's present temperature: the driver's write-back).
- **Whatever happens** (a fault, a refusal, Ctrl-C) the sleeve is brought towards
  ``safe_c`` when it can be and switched off (COMMAND 0), and the record says how it was
  left; nothing reaches the probe that did not pass verification, so its previous
  calibration stays active.

Time: the chamber time of each temperature (ramp and soak) is recorded against a bound
from the sleeve's ramp limits and the probe's time constant (``[thermal] probe_tau_s``):
the air at the sleeve's rate, then the probe's first-order approach to within the
tolerance.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from calib import qc
from calib.frames import Pose
from calib.quantities import ANGLES, AZ, INC
from calib.thermal import ThermalCoefficients, check_thermal
from procedures.capture import (
    FILES,
    capture_pose,
    confirm_seated,
    ensure_homed,
    noisier_than_the_tour,
    note_stand,
    plan,
    pose_set_digest,
    pose_set_names,
    pose_sets,
    samples_for,
)
from procedures.fit import fit_thermal_captures, probe_counts_limit, probe_nominal, row_times
from procedures.identify import identify
from procedures.posesets import PoseSet
from procedures.qualify import reference_equipment
from procedures.thermal_sweep import run_sweep
from procedures.tour import CALIBRATION, VALIDATION
from procedures.write import as_left, same_probe, write_coefficients
from rig.captures import CaptureLog, CaptureRow, Captures, overlay, read_captures
from rig.devices import LAYOUT_TEMPERATURE_POLYNOMIAL
from rig.errors import BadInput, DeviceError
from rig.interrupts import critical
from rig.runner import Context, Limit, Step
from rig.sleeve import ModbusSleeve, SleeveError, open_sleeve

PROBE_TEMPERATURE_SAMPLES = 10  # averaged for each reading of the probe's temperature
RATE_WINDOW_S = 60.0  # the probe's rate of change is judged over this much clock time
# the validation windows a plateau's tour took again (every temperature's, in order)
VALIDATION_RECAPTURES = "validation-recaptures.csv"


class ProbeNotStable(DeviceError):
    """The probe did not soak at a temperature within ``soak_max_min``."""


@dataclass(frozen=True)
class Point:
    temperature_c: float
    role: str  # CALIBRATION or VALIDATION


def ramp_s(from_c: float, to_c: float, heat_c_per_min: float, cool_c_per_min: float) -> float:
    """Clock seconds the air needs at the sleeve's rate limit."""
    rate = heat_c_per_min if to_c > from_c else cool_c_per_min
    return abs(to_c - from_c) / rate * 60.0


def soak_bound_s(step_c: float, tau_s: float, tolerance_c: float) -> float:
    """The probe's first-order approach to within ``tolerance_c`` after a step of the air."""
    return tau_s * math.log(max(abs(step_c) / tolerance_c, 1.0))


def plan_points(
    points_c: tuple[float, ...], validation_c: tuple[float, ...], start_c: float, safe_c: float,
    heat_c_per_min: float, cool_c_per_min: float,
) -> tuple[Point, ...]:
    """Every temperature once, in the sweep direction that ramps least (start → … → safe)."""
    roles = {t: VALIDATION for t in validation_c} | {t: CALIBRATION for t in points_c}
    ascending = sorted(roles)

    def cost(order: list[float]) -> float:
        path = [start_c, *order, safe_c]
        legs = itertools.pairwise(path)
        return sum(ramp_s(a, b, heat_c_per_min, cool_c_per_min) for a, b in legs)

    best = min((ascending, ascending[::-1]), key=cost)
    return tuple(Point(t, roles[t]) for t in best)


def thermal(ctx: Context) -> None:
    names = thermal_pose_set_names(ctx)
    sets = pose_sets(ctx, CALIBRATION, VALIDATION, names=names)  # before anything moves or heats
    summary = ctx.files.record["summary"]
    summary.update(coefficients_written=False, coefficients_crc=None)
    reference_equipment(ctx, sleeve=True)  # a due date that has passed: warned, or refused
    identify(ctx)
    if ctx.failed:
        return
    probe = ctx.need_probe()
    with ctx.step("firmware") as step:
        accepts = probe.accepts_layout(LAYOUT_TEMPERATURE_POLYNOMIAL)
        step.record["data"].update(firmware=ctx.identity.firmware if ctx.identity else None)
        if not accepts:
            raise BadInput(
                f"firmware {ctx.identity.firmware if ctx.identity else '?'} of this probe "
                "cannot hold a layout-2 (temperature) block (0x2304 says its slots take 120 "
                "bytes; firmware 2.5 or later is needed): nothing was done, its calibration "
                "is as it was"
            )
    with contextlib.ExitStack() as stack:
        sleeve = stack.enter_context(open_sleeve(ctx.config, ctx.clock))
        stack.callback(_leave_sleeve, ctx, sleeve)  # whatever happens: safe and off
        _run(ctx, sleeve, sets, names)


def thermal_pose_set_names(ctx: Context) -> dict[str, str]:
    """The pose sets of a temperature calibration: its own calibration poses (with the EOL's
    10 per plateau the polynomials' azimuth misses its limit at the range's ends), the
    station's validation poses."""
    return {**pose_set_names(ctx), CALIBRATION: ctx.config.thermal.calibration_poses}


def _run(ctx: Context, sleeve: ModbusSleeve, sets: dict, names: dict[str, str]) -> None:
    cfg = ctx.config.thermal
    start = sleeve.check("read the sleeve before the run")
    if start.open:
        raise SleeveError("the thermal sleeve is open: close it around the probe, then rerun")
    points = plan_points(
        cfg.points_c, cfg.validation_points_c, start.air_c, cfg.safe_c,
        sleeve.max_heat_c_per_min, sleeve.max_cool_c_per_min,
    )
    ctx.files.record["sleeve"] = {
        "endpoint": sleeve.endpoint, "firmware": sleeve.firmware,
        "max_heat_c_per_min": sleeve.max_heat_c_per_min,
        "max_cool_c_per_min": sleeve.max_cool_c_per_min,
    }
    ctx.results["pose_sets"] = ctx.files.record["pose_sets"] = {
        role: {"pose_set": s.name, "source": s.source, "poses_planned": len(s),
               "pose_set_sha256": pose_set_digest(s)}
        for role, s in sets.items()
    }
    confirm_seated(ctx)
    sleeve.set_band(cfg.band_c)
    sleeve.set_ramp(0.0)
    chamber = []
    with contextlib.ExitStack() as logs_stack:
        logs = {
            role: logs_stack.enter_context(CaptureLog(ctx.files.path(FILES[role][0])))
            for role in (CALIBRATION, VALIDATION)
        }
        opened: list[CaptureLog] = []

        def recaptures() -> CaptureLog:  # the file made only when a window is taken again
            if not opened:
                opened.append(logs_stack.enter_context(
                    CaptureLog(ctx.files.path(VALIDATION_RECAPTURES))))
            return opened[0]

        if cfg.method == "sweep":
            lo, hi = min(cfg.points_c), max(cfg.points_c)
            with ctx.step(f"sweep {lo:g} … {hi:g} °C") as step:
                done = run_sweep(ctx, step, sleeve, sets, names, logs, start.air_c)
                for key in ("chamber_s", "bound_s", "rate_c_per_min", "rows"):
                    step.measure(f"sweep_{key}", done[key], "")
            ctx.files.record["summary"]["thermal"] = done
            logs_stack.close()
            return _fit_verify_write(ctx, sets[VALIDATION])
        previous_c = start.air_c
        for k, point in enumerate(points, start=1):
            kind = "plateau" if point.role == CALIBRATION else "validate"
            with ctx.step(f"{kind} {point.temperature_c:g} °C") as step:
                step.record["data"].update(
                    temperature_c=point.temperature_c, role=point.role, k=k, n=len(points)
                )
                soaked = _soak(ctx, step, sleeve, point.temperature_c, previous_c)
                if k == 1:  # the first ramp is under way: home the stand meanwhile
                    ensure_homed(ctx)
                    note_stand(ctx)
                tour_s = _tour(
                    ctx, step, sleeve, sets[point.role], names, point, logs[point.role],
                    recaptures,
                )
                chamber.append({**soaked, "tour_s": round(tour_s, 1), "role": point.role})
                previous_c = point.temperature_c
    _chamber_summary(ctx, chamber)
    _fit_verify_write(ctx, sets[VALIDATION])


def _fit_verify_write(ctx: Context, validation: PoseSet) -> None:
    coefficients = _fit(ctx)
    if coefficients is None or not _verify(ctx, coefficients):
        ctx.emit("message", text="verification failed: nothing was written to the probe")
        return
    _write(ctx, coefficients, validation.poses)


def _soak(
    ctx: Context, step: Step, sleeve: ModbusSleeve, target_c: float, from_c: float
) -> dict:
    """Set the sleeve and wait for the probe's own temperature to settle at ``target_c``."""
    cfg, clock = ctx.config.thermal, ctx.clock
    sleeve.set_setpoint(target_c)
    sleeve.run()
    t0 = clock.now()
    history: list[tuple[float, float]] = []
    limit_s = cfg.soak_max_min * 60.0
    poll_s = min(cfg.soak_poll_s, ctx.config.sleeve.keepalive_s)
    while True:
        ctx.check_cancel()
        status = sleeve.check(f"soak at {target_c:g} °C")
        if not status.running:
            raise SleeveError(
                f"soak at {target_c:g} °C: the sleeve stopped running (air {status.air_c:.2f} "
                "°C): its watchdog or its operator switched it off"
            )
        probe_c = _probe_temperature(ctx)
        now = clock.now()
        history.append((now, probe_c))
        rate = _rate_c_per_min(history)
        ctx.emit("progress", step=step.name, k=None, n=None, probe_c=probe_c, air_c=status.air_c,
                 target_c=target_c, rate_c_per_min=rate, soak_s=now - t0)
        if (abs(probe_c - target_c) <= cfg.soak_tolerance_c and rate is not None
                and abs(rate) <= cfg.soak_rate_c_per_min):
            break
        if now - t0 > limit_s:
            step.record["data"]["soak_trace"] = _trace(history, t0)
            raise ProbeNotStable(
                f"soak at {target_c:g} °C: the probe is at {probe_c:.2f} °C "
                f"({'changing' if rate is None else f'{rate:+.3f}'} °C/min) after "
                f"{cfg.soak_max_min:g} min (thermal.soak_max_min), not within "
                f"±{cfg.soak_tolerance_c:g} °C and {cfg.soak_rate_c_per_min:g} °C/min: the "
                f"sleeve does not bring it there (air {status.air_c:.2f} °C)"
            )
        clock.sleep(poll_s)
    spent = clock.now() - t0
    bound = ramp_s(from_c, target_c, sleeve.max_heat_c_per_min, sleeve.max_cool_c_per_min) + (
        soak_bound_s(target_c - from_c, cfg.probe_tau_s, cfg.soak_tolerance_c)
    )
    step.measure("probe_c", round(probe_c, 3), "°C")
    step.measure("soak_s", round(spent, 1), "s")
    step.measure("soak_bound_s", round(bound, 1), "s")
    step.record["data"]["soak_trace"] = _trace(history, t0)
    ctx.add_time("chamber", spent)
    return {"temperature_c": target_c, "probe_c": probe_c, "soak_s": round(spent, 1),
            "bound_s": round(bound, 1)}


def _probe_temperature(ctx: Context) -> float:
    block = ctx.need_probe().capture(PROBE_TEMPERATURE_SAMPLES)
    t = block.temperature_c[np.isfinite(block.temperature_c)]
    if not len(t):
        raise DeviceError("the probe sends no temperature (0x2000:07): it cannot be soaked")
    return float(np.mean(t))


def _rate_c_per_min(history: list[tuple[float, float]]) -> float | None:
    """The probe's rate over the last minute (None until a minute has been watched)."""
    now, last = history[-1]
    older = [(t, c) for t, c in history if now - t >= RATE_WINDOW_S]
    if not older:
        return None
    t, c = older[-1]
    return (last - c) / (now - t) * 60.0


def _trace(history: list[tuple[float, float]], t0: float) -> list[list[float]]:
    step = max(1, len(history) // 60)  # about 60 points are enough to plot
    return [[round(t - t0, 1), round(c, 3)] for t, c in history[::step]]


def _tour(ctx: Context, step: Step, sleeve: ModbusSleeve, pose_set, names: dict[str, str],
          point: Point, log: CaptureLog, recaptures: Callable[[], CaptureLog]) -> float:
    """The poses of one role at this temperature, the sleeve kept alive between them; a
    validation window noisier than the tour's others is captured again at once, while the
    probe is at this temperature (verification has to judge it hours later)."""
    stops = plan(ctx, {point.role: pose_set}, names)
    t0, last_call = ctx.clock.now(), ctx.clock.now()
    where = f"tour at {point.temperature_c:g} °C"
    rows: dict[str, CaptureRow] = {}
    poses: dict[str, Pose] = {}
    for stop in stops:
        if ctx.clock.now() - last_call >= ctx.config.sleeve.keepalive_s / 2:
            sleeve.check(where)
            last_call = ctx.clock.now()
        pid = f"{stop.pose_id}@{point.temperature_c:g}"
        row, _ = capture_pose(ctx, step, pid, stop.pose, samples_for(ctx, point.role))
        log.append(row)
        rows[pid], poses[pid] = row, stop.pose
    for _ in range(ctx.config.calibration.recaptures if point.role == VALIDATION else 0):
        # as verification does on the EOL (procedures.verify): a stand still ringing or a
        # knock makes U, not the probe; a noise every window shares stays
        noisy = sorted(noisier_than_the_tour(Captures.from_rows(list(rows.values()), where)))
        if not noisy:
            break
        ctx.emit("message", text=f"recapturing {', '.join(noisy)}: noisier than the "
                                 f"{where}'s other windows")
        step.record["data"].setdefault("recaptured", []).append(noisy)
        sleeve.check(where)
        for pid in noisy:
            row, _ = capture_pose(ctx, step, pid, poses[pid], samples_for(ctx, VALIDATION))
            recaptures().append(row)
            rows[pid] = row
    sleeve.check(where)
    temps = [row.temperature_c for row in rows.values()]
    spent = ctx.clock.now() - t0
    t = np.array([x for x in temps if x is not None], float)
    step.measure(f"{point.role}_poses_captured", len(stops), "poses")
    if len(t):
        step.measure("tour_temperature_span_c", round(float(np.ptp(t)), 3), "°C")
    step.measure("tour_s", round(spent, 1), "s")
    return spent


def _chamber_summary(ctx: Context, chamber: list[dict]) -> None:
    soak = sum(c["soak_s"] for c in chamber)
    bound = sum(c["bound_s"] for c in chamber)
    tours = sum(c["tour_s"] for c in chamber)
    ctx.files.record["summary"]["thermal"] = {
        "temperatures": chamber,
        "soak_s": round(soak, 1),
        "soak_bound_s": round(bound, 1),
        "soak_over_bound": round(soak / bound, 3) if bound else None,
        "tours_s": round(tours, 1),
        "chamber_s": round(soak + tours, 1),
    }


def _fit(ctx: Context) -> ThermalCoefficients | None:
    cfg = ctx.config.thermal
    with ctx.step("fit") as step:
        caps = read_captures(ctx.files.path(FILES[CALIBRATION][0]))
        order: int | str = cfg.order if cfg.order == "auto" else int(cfg.order)
        try:
            coefficients = fit_thermal_captures(
                caps, ctx.config, order, serial=ctx.serial, nominal=probe_nominal(ctx),
                saturation_counts=probe_counts_limit(ctx),
            )
        except ValueError as exc:  # calib's refusals: the step fails with the reason
            step.fail(str(exc))
            ctx.emit("message", text=f"the fit refused the captures: {exc}")
            return None
        ctx.files.write("coefficients.json", coefficients.to_json())
        fit = coefficients.fit
        step.measure("temperature_order", coefficients.order, "")
        step.measure("plateaus", fit["plateaus"], "")
        lag = fit.get("thermometer_lag") or {}
        step.measure("thermometer_lag_s", lag.get("lag_s"), "s")
        step.measure("thermometer_lag_se_s", lag.get("se_s"), "s")
        for q in (INC, AZ):
            step.measure(f"fit_{q.max_key}", fit["residuals"][q.max_key], q.unit)
        step.record["data"].update(
            order_selection=fit["order_selection"],
            thermometer_lag=lag,
            residuals_vs_temperature=fit["residuals_vs_temperature"],
            coefficients_vs_temperature=_coefficients_vs_temperature(coefficients),
        )
        ctx.results["coefficients"] = coefficients
        return coefficients


def _coefficients_vs_temperature(c: ThermalCoefficients) -> dict:
    """Each sensor's biases and scale (the matrix's diagonal) on a grid over the range."""
    grid = np.linspace(c.min_c, c.max_c, 9)
    numbers = c.numbers_at(grid)
    return {
        "temperature_c": grid,
        "acc_bias_counts": numbers[:, 9:12],
        "mag_bias_counts": numbers[:, 21:24],
        "acc_matrix_diagonal": numbers[:, [0, 4, 8]],
        "mag_matrix_diagonal": numbers[:, [12, 16, 20]],
    }


def _verify(ctx: Context, coefficients: ThermalCoefficients) -> bool:
    limits = qc.Limits(**dataclasses.asdict(ctx.config.limits))
    with ctx.step("verify") as step:
        caps = read_captures(ctx.files.path(FILES[VALIDATION][0]))
        again = ctx.files.path(VALIDATION_RECAPTURES)
        if again.exists():  # the windows captured again at their temperature take the place
            caps = overlay(caps, read_captures(again))
        result = check_thermal(
            coefficients, caps.poses_deg, caps.acc, caps.mag, caps.temperature_c, limits,
            caps.pose_ids, saturation_counts=probe_counts_limit(ctx),
            acc_sigma_counts=caps.acc_sigma_counts(),
            mag_sigma_counts=caps.mag_sigma_counts(),
            stand_repeatability_deg=ctx.config.calibration.stand_repeatability_deg,
            time_s=row_times(caps),
        )
        per = result.per_temperature()
        for row in per:
            t = f"{row['temperature_c']:.0f}c".replace("-", "minus")
            for q in (INC, AZ):
                step.measure(f"{q.max_key}_at_{t}", row[q.max_key], q.unit,
                             Limit.within(getattr(limits, q.limit_key)))
        # a U above max_u_fraction of its limit leaves the probe unjudged (calib.qc)
        for line in result.result.too_uncertain_reasons() or result.result.failures:
            step.fail(line)
        step.record["data"].update(per_temperature=per, verdict=result.result.verdict,
                                   limits=dataclasses.asdict(limits))
        summary = ctx.files.record["summary"]
        summary.update({q.max_key: result.result.max_abs(q.record_key) for q in ANGLES})
        ctx.results["verified"] = result.passed and not step.failed
        return bool(ctx.results["verified"])


def _write(
    ctx: Context, coefficients: ThermalCoefficients, known: Sequence[tuple[str, Pose]]
) -> None:
    probe = ctx.need_probe()
    with ctx.step("write") as step:
        same_probe(ctx)
        report = write_coefficients(ctx, step, coefficients, layout=2)
        if report is None:
            return
        ctx.emit("message", text=f"layout-2 block written, slot "
                 f"{probe.capabilities.slot_name(report.slot)}, CRC 0x{report.crc:08X}")
        as_left(ctx, step, coefficients, report, known)


def _leave_sleeve(ctx: Context, sleeve: ModbusSleeve) -> None:
    """Towards ``safe_c`` if the sleeve can be run, then off; recorded whatever happened."""
    cfg, clock = ctx.config.thermal, ctx.clock
    state: dict = {"safe_c": cfg.safe_c}
    with critical("switching the thermal sleeve off"):
        try:
            s = sleeve.status()
            state["air_at_stop_c"] = s.air_c
            if not s.alarm and s.running and abs(s.air_c - cfg.safe_c) > cfg.safe_tolerance_c:
                sleeve.set_setpoint(cfg.safe_c)
                t0 = clock.now()
                while (abs((s := sleeve.status()).air_c - cfg.safe_c) > cfg.safe_tolerance_c
                       and clock.now() - t0 < cfg.safe_max_min * 60 and s.running
                       and not ctx.cancel.is_set()):
                    clock.sleep(min(cfg.soak_poll_s, ctx.config.sleeve.keepalive_s))
                state["to_safe_s"] = round(clock.now() - t0, 1)
        except DeviceError as exc:
            state["problem"] = str(exc)
        try:
            sleeve.hold_off()
            s = sleeve.status()
            state.update(off=not s.running, air_c=s.air_c, alarm=s.alarm)
        except DeviceError as exc:
            state.update(off=None, problem_off=str(exc), note=(
                "the sleeve did not answer: its own watchdog holds it off 30 s after the "
                "last request it heard"
            ))
        ctx.files.record["sleeve_left"] = state
        ctx.files.save()
