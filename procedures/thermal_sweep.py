"""Temperature calibration by sweep (``[thermal] method = "sweep"``): the sleeve ramps the
probe over the range of ``[thermal] points_c`` — cold end first, then up — while the stand
tours the calibration poses again and again with short windows (``sweep_samples_per_pose``);
every row is captured at the probe's own temperature with its window's times, for the
same calib.thermal fit as the plateaus' (which estimates the thermometer's lag from the
rows taken falling and rising and undoes it).

The plan is calib.thermal_sweep's: cold at the sleeve's fastest, turned when the probe's
predicted low reaches the cold end, up at the rate chosen from the first tour's time, the
thermometer's expected lag and ``sweep_temperature_error_c``, turned when its predicted
peak reaches the hot end, over when it is ``sweep_return_c`` past the peak. The probe's
temperature the control uses is its thermometer's, the expected lag undone. When the
probe passes a validation temperature (``validation_points_c``) the validation poses are
toured once there (``validation.csv``), judged at their own temperatures.

The sleeve is read between poses (its status: an alarm or a sleeve that stopped running
ends the run) at least every ``[sleeve] keepalive_s``; the chamber time, from the first run
of the sleeve to the last row, is recorded against the sweep's bound (the air at the
sleeve's limits over the range) with the trace of the probe's and the air's temperatures
and the tours along it.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from calib import thermal_sweep as plan_math
from calib.thermal_sweep import COLD, HEAT, RETURN, Plant
from procedures.capture import capture_pose, ensure_homed, note_stand, plan
from procedures.tour import CALIBRATION, VALIDATION
from rig.captures import CaptureLog
from rig.errors import DeviceError
from rig.runner import Context, Step
from rig.sleeve import ModbusSleeve, SleeveError
from rig.sleeve.driver import SETPOINT_RANGE_C

TICK_S = 10.0  # clock s between the control's looks at the sleeve and the probe
RATE_WINDOW_S = 60.0  # the probe's rate, for undoing the thermometer's lag in the control
TRACE_POINTS = 240  # about this many points of the temperature trace are kept


class SweepStalled(DeviceError):
    """The sweep did not bring the probe through the range within its time limit."""


@dataclass
class _State:
    """What the control knows as the sweep goes."""

    phase: str = COLD
    rate_c_per_min: float | None = None
    readings: list[tuple[float, float]] = field(default_factory=list)  # (t, thermometer)
    trace: list[list[float]] = field(default_factory=list)  # t, probe, air, phase index
    tours: list[dict] = field(default_factory=list)
    turns_s: list[float] = field(default_factory=list)
    peak_c: float = -np.inf
    low_c: float = np.inf
    validated: set[float] = field(default_factory=set)
    tour_size: int = 1  # poses in a tour of the calibration set
    accounted_s: float = 0.0  # the chamber time told to the run so far

    def probe_c(self, lag_s: float) -> float | None:
        """The probe's temperature: its thermometer's last reading, the lag undone."""
        if not self.readings:
            return None
        t_now, last = self.readings[-1]
        recent = [(t, c) for t, c in self.readings if t_now - t <= RATE_WINDOW_S]
        if len(recent) < 2:
            return last
        t, c = np.array(recent).T
        rate = float(np.polyfit(t - t_now, c, 1)[0])
        return last + lag_s * rate


def run_sweep(ctx: Context, step: Step, sleeve: ModbusSleeve, sets: dict,
              names: dict[str, str], logs: dict[str, CaptureLog], start_air_c: float) -> dict:
    """The sweep, captured into ``logs``; its summary (``summary.thermal``)."""
    cfg, clock = ctx.config.thermal, ctx.clock
    lo, hi = min(cfg.points_c), max(cfg.points_c)
    plant = Plant(sleeve.max_heat_c_per_min, sleeve.max_cool_c_per_min, cfg.probe_tau_s)
    bound = plan_math.bound_s(start_air_c, lo, hi, plant)
    state = _State()
    sp = plan_math.setpoints(lo, hi, cfg.safe_c, plant.max_heat_c_per_min, plant,
                             SETPOINT_RANGE_C)
    sleeve.set_ramp(0.0)
    sleeve.set_setpoint(sp.cold_c)
    sleeve.run()
    t0 = clock.now()
    ensure_homed(ctx)  # while the sleeve cools
    note_stand(ctx)
    validation_c = sorted(t for t in cfg.validation_points_c if lo <= t <= hi)
    calibration = itertools.cycle(plan(ctx, {CALIBRATION: sets[CALIBRATION]}, names))
    limit_s = 3.0 * bound + 3600.0
    last_tick = -np.inf
    state.tour_size = len(sets[CALIBRATION])
    while True:
        now = clock.now()
        if now - last_tick >= min(TICK_S, ctx.config.sleeve.keepalive_s / 2):
            last_tick = now
            sp = _control(ctx, step, sleeve, state, sp, plant, lo, hi, t0)
            if sp is None:
                break
            crossed = _crossed(state, validation_c, cfg.thermometer_lag_s)
            if crossed is not None:
                _tour(ctx, step, sets[VALIDATION], names, VALIDATION, f"@{crossed:g}",
                      logs[VALIDATION], state, t0, sleeve)
                state.validated.add(crossed)
                continue
        if now - t0 > limit_s:
            raise SweepStalled(
                f"the sweep has run {now - t0:.0f} s (3 × its bound of {bound:.0f} s and an "
                f"hour) without bringing the probe through {lo:g} … {hi:g} °C (phase "
                f"{state.phase}, probe {state.probe_c(cfg.thermometer_lag_s)} °C)"
            )
        n_tours = sum(t["role"] == CALIBRATION for t in state.tours)
        _capture(ctx, step, next(calibration), f"@sweep{n_tours}", CALIBRATION,
                 logs[CALIBRATION], state, t0, cfg.sweep_samples_per_pose)
    chamber = clock.now() - t0
    _account(ctx, state, chamber)
    return _summary(state, chamber, bound, lo, hi, plant)


def _control(ctx: Context, step: Step, sleeve: ModbusSleeve, state: _State,
             sp: plan_math.Setpoints, plant: Plant, lo: float, hi: float,
             t0: float) -> plan_math.Setpoints | None:
    """One look at the sleeve and the probe: turn at an end, end the sweep (None)."""
    cfg, clock = ctx.config.thermal, ctx.clock
    status = sleeve.check("the temperature sweep")
    if not status.running:
        raise SleeveError(
            f"the temperature sweep: the sleeve stopped running (air {status.air_c:.2f} °C): "
            "its watchdog or its operator switched it off"
        )
    probe = state.probe_c(cfg.thermometer_lag_s)
    now = clock.now()
    _account(ctx, state, now - t0)
    state.trace.append([round(now - t0, 1), None if probe is None else round(probe, 3),
                        round(status.air_c, 3), state.phase])
    ctx.emit("progress", step=step.name, k=None, n=None, probe_c=probe, air_c=status.air_c,
             phase=state.phase, sweep_s=now - t0)
    if probe is None:
        return sp
    state.peak_c, state.low_c = max(state.peak_c, probe), min(state.low_c, probe)
    if state.phase == COLD:
        if state.rate_c_per_min is None and len(state.readings) > state.tour_size:
            tour_s = state.readings[state.tour_size][0] - state.readings[0][0]
            state.rate_c_per_min = plan_math.choose_rate(
                plant, tour_s,
                cfg.sweep_step_c, cfg.sweep_temperature_error_c, cfg.thermometer_lag_s)
            sp = plan_math.setpoints(lo, hi, cfg.safe_c, state.rate_c_per_min, plant,
                                     SETPOINT_RANGE_C)
        rate = state.rate_c_per_min or plant.max_heat_c_per_min
        if plan_math.switch_now(COLD, status.air_c, probe, lo, hi, sp.hot_c, rate, plant):
            sleeve.set_setpoint(status.air_c)  # the ramp starts from the air, not below it
            sleeve.set_ramp(rate)
            sleeve.set_setpoint(sp.hot_c)
            state.phase = HEAT
            state.turns_s.append(round(now - t0, 1))
    elif state.phase == HEAT:
        if plan_math.switch_now(HEAT, status.air_c, probe, lo, hi, sp.return_c, 0.0, plant):
            sleeve.set_ramp(0.0)
            sleeve.set_setpoint(sp.return_c)
            state.phase = RETURN
            state.turns_s.append(round(now - t0, 1))
    elif probe <= state.peak_c - cfg.sweep_return_c:
        return None
    return sp


def _account(ctx: Context, state: _State, chamber_s: float) -> None:
    """Tell the run the chamber time so far: a sweep's tours are the chamber's time, not
    the stand's (``capture.run_budget_s`` does not count them)."""
    ctx.add_time("chamber", chamber_s - state.accounted_s)
    state.accounted_s = chamber_s


def _crossed(state: _State, validation_c: list[float], lag_s: float) -> float | None:
    """The validation temperature the probe has just passed, if one is due."""
    if len(state.readings) < 2:
        return None
    now_c = state.probe_c(lag_s)
    before = state.trace[-2][1] if len(state.trace) >= 2 else None
    if now_c is None or before is None:
        return None
    for t in validation_c:
        if t not in state.validated and min(before, now_c) <= t <= max(before, now_c):
            return t
    return None


def _capture(ctx: Context, step: Step, stop, suffix: str, role: str, log: CaptureLog,
             state: _State, t0: float, samples: int) -> None:
    row, _ = capture_pose(ctx, step, f"{stop.pose_id}{suffix}", stop.pose, samples)
    log.append(row)
    if row.temperature_c is not None and row.t_start is not None:
        mid = 0.5 * (row.t_start + (row.t_end or row.t_start))
        state.readings.append((mid, row.temperature_c))
        if not state.tours or state.tours[-1]["role"] != role or state.tours[-1]["closed"]:
            state.tours.append({"role": role, "t_start_s": round(mid - t0, 1), "closed": False,
                                "poses": 0, "min_c": row.temperature_c,
                                "max_c": row.temperature_c})
        tour = state.tours[-1]
        tour.update(t_end_s=round(mid - t0, 1), poses=tour["poses"] + 1,
                    min_c=min(tour["min_c"], row.temperature_c),
                    max_c=max(tour["max_c"], row.temperature_c))
        tour["closed"] = role == CALIBRATION and tour["poses"] >= state.tour_size


def _tour(ctx: Context, step: Step, pose_set, names: dict[str, str], role: str, suffix: str,
          log: CaptureLog, state: _State, t0: float, sleeve: ModbusSleeve) -> None:
    """One tour of a set (the validation poses at a validation temperature)."""
    if state.tours:
        state.tours[-1]["closed"] = True
    last = ctx.clock.now()
    for stop in plan(ctx, {role: pose_set}, names):
        if ctx.clock.now() - last >= ctx.config.sleeve.keepalive_s / 2:
            sleeve.check("the temperature sweep")
            last = ctx.clock.now()
        _capture(ctx, step, stop, suffix, role, log, state, t0,
                 ctx.config.capture.validation_samples_per_pose)
    state.tours[-1]["closed"] = True


def _summary(state: _State, chamber_s: float, bound_s: float, lo: float, hi: float,
             plant: Plant) -> dict:
    trace = state.trace[:: max(1, len(state.trace) // TRACE_POINTS)]
    readings = np.array([c for _, c in state.readings]) if state.readings else np.zeros(1)
    return {
        "method": "sweep",
        "range_c": [lo, hi],
        "probe_range_c": [round(float(readings.min()), 2), round(float(readings.max()), 2)],
        "rate_c_per_min": state.rate_c_per_min,
        "max_heat_c_per_min": plant.max_heat_c_per_min,
        "max_cool_c_per_min": plant.max_cool_c_per_min,
        "turns_s": state.turns_s,
        "chamber_s": round(chamber_s, 1),
        "bound_s": round(bound_s, 1),
        "over_bound": round(chamber_s / bound_s, 3) if bound_s else None,
        "rows": len(state.readings),
        "tours": [{k: v for k, v in t.items() if k != "closed"} for t in state.tours],
        "trace": {"columns": ["t_s", "probe_c", "air_c", "phase"], "points": trace},
    }
