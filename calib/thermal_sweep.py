"""A thermal sweep's plan: the probe's temperature driven continuously over the range — cold
end first, then up to the hot end — while the stand tours the calibration poses again and
again (every row at its own temperature: calib.thermal fits them as any rows).

The plant, as the sleeve's datasheet and the probe's have it: the sleeve's ramped setpoint,
its air a first-order lag of it (``air_lag_s``) never faster than its heating and cooling
limits, the probe a first-order lag of the air (``probe_tau_s``). The probe lags the air
by ``rate·τ``, so each end is turned before the probe gets there: the sweep switches when
the probe's extreme, predicted from where the air and the probe are now, would reach the
end (``switch_now``), so the probe arrives without a soak at either end.

The heating rate is chosen from the accuracy the fit needs (``choose_rate``): every
``step_c`` of the sweep holds a full tour of the calibration poses, and the thermometer's
lag, known to ``LAG_UNCERTAINTY_FRACTION`` once the fit has estimated it, leaves at most
``error_c`` in any row's temperature; never above the sleeve's own limit. The chamber
time is judged against a bound from the sleeve's ramp limits alone (``bound_s``): the air
itself at its fastest from the start to the cold end and up to the hot end.

Pure: numbers in, numbers out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# the fit estimates the thermometer's lag to about this fraction of itself (the rate is
# chosen so that what is left of it stays within error_c)
LAG_UNCERTAINTY_FRACTION = 0.2
PREDICT_STEP_S = 5.0
PREDICT_HORIZON_S = 4 * 3600.0
COLD, HEAT, RETURN = "cold", "heat", "return"


@dataclass(frozen=True)
class Plant:
    """The sleeve and the probe as the station models them (°C/min, s)."""

    max_heat_c_per_min: float
    max_cool_c_per_min: float
    probe_tau_s: float
    air_lag_s: float = 60.0  # the datasheet's "about 60 s"


def bound_s(start_c: float, low_c: float, high_c: float, plant: Plant) -> float:
    """The least chamber time of a sweep: the air at the sleeve's limits from the start to
    the cold end and up to the hot end (the probe can go no faster than the air)."""
    down = max(start_c - low_c, 0.0) / plant.max_cool_c_per_min
    up = (high_c - min(start_c, low_c)) / plant.max_heat_c_per_min
    return 60.0 * (down + up)


def choose_rate(plant: Plant, tour_s: float, step_c: float, error_c: float,
                lag_s: float) -> float:
    """The heating rate (°C/min): a full tour every ``step_c``, the thermometer lag's
    uncertainty within ``error_c``, the sleeve's own limit."""
    rates = [plant.max_heat_c_per_min, 60.0 * step_c / max(tour_s, 1e-9)]
    if lag_s > 0:
        rates.append(60.0 * error_c / (LAG_UNCERTAINTY_FRACTION * lag_s))
    return min(rates)


def air_step(air_c: float, target_c: float, dt: float, plant: Plant) -> float:
    """The air after ``dt``: a first-order lag of the target, within the sleeve's limits."""
    want = (target_c - air_c) * (1.0 - math.exp(-dt / plant.air_lag_s))
    heat = plant.max_heat_c_per_min / 60.0 * dt
    cool = plant.max_cool_c_per_min / 60.0 * dt
    return air_c + min(max(want, -cool), heat)


def probe_step(probe_c: float, air_c: float, dt: float, plant: Plant) -> float:
    return air_c + (probe_c - air_c) * math.exp(-dt / plant.probe_tau_s)


def predicted_extreme(air_c: float, probe_c: float, setpoint_c: float,
                      ramp_c_per_min: float, plant: Plant) -> float:
    """The probe's next extreme (its peak when it rises, its low when it falls) once the
    sleeve is set to ``setpoint_c`` now, approached from the air at ``ramp_c_per_min``
    (0: at once)."""
    target, air, probe = air_c, air_c, probe_c
    rising = None
    t = 0.0
    while t < PREDICT_HORIZON_S:
        gap = setpoint_c - target
        move = gap if ramp_c_per_min <= 0 else math.copysign(
            min(abs(gap), ramp_c_per_min / 60.0 * PREDICT_STEP_S), gap)
        target += move
        air = air_step(air, target, PREDICT_STEP_S, plant)
        nxt = probe_step(probe, air, PREDICT_STEP_S, plant)
        direction = nxt > probe
        if rising is None:
            rising = direction
        elif direction != rising or nxt == probe:
            return probe
        probe, t = nxt, t + PREDICT_STEP_S
    return probe


def switch_now(phase: str, air_c: float, probe_c: float, low_c: float, high_c: float,
               next_setpoint_c: float, next_ramp_c_per_min: float, plant: Plant) -> bool:
    """Whether to turn now: cooling, when switching to the heating the probe's low would
    reach ``low_c``; heating, when switching to cooling its peak would reach ``high_c``."""
    extreme = predicted_extreme(air_c, probe_c, next_setpoint_c, next_ramp_c_per_min, plant)
    return extreme <= low_c if phase == COLD else extreme >= high_c


@dataclass(frozen=True)
class Setpoints:
    """What the sleeve is set to in each phase (°C) and the heating ramp (°C/min)."""

    cold_c: float
    hot_c: float
    return_c: float
    heat_ramp_c_per_min: float


def setpoints(low_c: float, high_c: float, safe_c: float, rate_c_per_min: float,
              plant: Plant, setpoint_range_c: tuple[float, float]) -> Setpoints:
    """The air driven past each end by the probe's lag behind it (``rate·τ``), within what
    the sleeve takes: the probe is turned (``switch_now``) before it gets there."""
    lo, hi = setpoint_range_c
    cold_lead = plant.max_cool_c_per_min / 60.0 * plant.probe_tau_s
    hot_lead = rate_c_per_min / 60.0 * plant.probe_tau_s
    return Setpoints(
        cold_c=max(lo, low_c - 2.0 * cold_lead),
        hot_c=min(hi, high_c + 2.0 * hot_lead),
        return_c=safe_c,
        heat_ramp_c_per_min=rate_c_per_min,
    )


@dataclass(frozen=True)
class Trajectory:
    """A sweep as the plant model runs it: per second, the air and the probe (°C)."""

    time_s: list[float]
    air_c: list[float]
    probe_c: list[float]
    switched_s: tuple[float, float]  # when the cold end and the hot end were turned
    end_s: float  # when the probe had come back ``return_drop_c`` from its peak


def trajectory(start_c: float, low_c: float, high_c: float, sp: Setpoints, plant: Plant,
               tick_s: float = 10.0, return_drop_c: float = 3.0) -> Trajectory:
    """The sweep the station's control makes of this plant (the bench's probes, the plan's
    chamber time): cold at the sleeve's fastest, turned at ``switch_now`` (checked every
    ``tick_s``), up at the heating ramp, turned again, over when the probe is
    ``return_drop_c`` below its peak."""
    air = target = probe = start_c
    phase, setpoint, ramp = COLD, sp.cold_c, 0.0
    switched: list[float] = []
    peak = -math.inf
    times, airs, probes = [0.0], [air], [probe]
    t, next_tick = 0.0, 0.0
    while t < PREDICT_HORIZON_S:
        if t >= next_tick:
            next_tick += tick_s
            if phase == COLD and switch_now(COLD, air, probe, low_c, high_c, sp.hot_c,
                                            sp.heat_ramp_c_per_min, plant):
                phase, setpoint, ramp, target = HEAT, sp.hot_c, sp.heat_ramp_c_per_min, air
                switched.append(t)
            elif phase == HEAT and switch_now(HEAT, air, probe, low_c, high_c,
                                              sp.return_c, 0.0, plant):
                phase, setpoint, ramp = RETURN, sp.return_c, 0.0
                switched.append(t)
        gap = setpoint - target
        target += gap if ramp <= 0 else math.copysign(min(abs(gap), ramp / 60.0), gap)
        air = air_step(air, target, 1.0, plant)
        probe = probe_step(probe, air, 1.0, plant)
        t += 1.0
        times.append(t)
        airs.append(air)
        probes.append(probe)
        if phase == RETURN:
            peak = max(peak, probe)
            if probe <= peak - return_drop_c:
                break
    return Trajectory(times, airs, probes, tuple([*switched, math.nan, math.nan][:2]), t)
