"""Monte Carlo benchmark of temperature calibration (``rig calib bench --thermal``).

Each simulated probe has errors drawn by ``calib.synthetic.draw_probe_truth`` and drifts by
``draw_thermal_truth`` (typical MEMS accelerometer and fluxgate figures: bias 0.05 mg/°C
and 5 nT/°C, scale 100 and 200 ppm/°C, misalignment 1 mdeg/°C, with quadratic and cubic
curvature). It is captured at every plateau (the pose set, Gaussian noise on the per-pose
means, each row at its plateau's temperature with a small spread) and calibrated three
ways: the temperature fit with its order chosen by the data (``auto``), the same with
order 0 (one set of coefficients for every temperature), and the room-temperature
calibration practice (calib.fit on the 25 °C plateau alone). Each is scored on a
noise-free grid of validation poses at temperatures across the calibrated range: the
worst INC, AZ and TF error anywhere; and the residual bias and scale of each sensor
against the truth at each temperature, in the units of the ISCWSA MWD error model's 1σ
terms (accelerometer bias 0.004 m/s², scale 0.0005; magnetometer bias 70 nT, scale
0.0016).

Each probe is also verified as the station verifies it: the validation poses captured at
the validation temperatures (soaked there, or toured as the sweep's probe passes each on
its way up, the thermometer lagging), judged by calib.thermal's check against the limits
— accepted or refused — and the verdict set against the truth (within the limits over the
whole grid and range, or not): a probe accepted outside the limits is the outcome that
must not happen.

Pure: the caller chooses poses and seed, and times what it wants.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames, qc
from calib.bench import NoiseInCounts
from calib.errors import CalibrationError, InputDataError
from calib.fit import Nominal, fit
from calib.synthetic import (
    ACC_COUNTS_PER_G,
    MAG_COUNTS_PER_UT,
    DriftBounds,
    ThermalTruth,
    draw_thermal_truth,
)
from calib.thermal import ThermalCoefficients, check_thermal, fit_thermal
from calib.thermal_sweep import Plant, Trajectory, setpoints, trajectory

G_M_PER_S2 = 9.80665
# ISCWSA MWD rev. 5 1σ terms (the error model's accelerometer and magnetometer terms)
ISCWSA_ACC_BIAS_M_PER_S2 = 0.004
ISCWSA_ACC_SCALE = 0.0005
ISCWSA_MAG_BIAS_NT = 70.0
ISCWSA_MAG_SCALE = 0.0016
METHODS = ("auto", "order-0", "room-temperature")
CAPTURE_METHODS = ("plateaus", "sweep")
SLEEVE_SETPOINT_RANGE_C = (-40.0, 175.0)


@dataclass(frozen=True)
class ThermalBenchSettings(NoiseInCounts):
    probes: int = 200
    seed: int = 0
    plateaus_c: tuple[float, ...] = (-10.0, 25.0, 60.0, 95.0, 130.0, 150.0)
    room_c: float = 25.0
    score_step_c: float = 10.0  # validation temperatures every this many °C over the range
    plateau_spread_c: float = 0.1  # 1σ of each row's temperature about its plateau
    dip_deg: float = 58.0
    total_field_ut: float = 52.0
    acc_noise_g: float = 0.2e-3  # per-pose mean, 1σ per axis
    mag_noise_fraction: float = 2e-4  # of the total field
    # the verification's limits (the station's [limits]: AZ and TF scored up to their
    # inclination bounds on the grid too) and temperatures ([thermal] validation_points_c)
    limits: qc.Limits = field(default_factory=qc.Limits)
    validation_c: tuple[float, ...] = (5.0, 80.0, 140.0)
    bounds: DriftBounds = field(default_factory=DriftBounds)
    # how the probe is taken through temperature: soaked plateaus, or a sweep (the
    # plateaus' range, from room_c: cold end first, then up, at sweep_rate_c_per_min, the
    # poses toured again and again, a row every pose_s)
    capture: str = "plateaus"
    thermometer_lag_s: float = 30.0  # the thermometer lags the sensors' dies (first order)
    sweep_rate_c_per_min: float = 5.0
    pose_s: float = 2.3
    max_heat_c_per_min: float = 5.0
    max_cool_c_per_min: float = 2.0
    probe_tau_s: float = 420.0
    safe_c: float = 40.0

    def plant(self) -> Plant:
        return Plant(self.max_heat_c_per_min, self.max_cool_c_per_min, self.probe_tau_s)

    def sweep(self) -> Trajectory:
        lo, hi = min(self.plateaus_c), max(self.plateaus_c)
        sp = setpoints(lo, hi, self.safe_c, self.sweep_rate_c_per_min, self.plant(),
                       SLEEVE_SETPOINT_RANGE_C)
        return trajectory(self.room_c, lo, hi, sp, self.plant())


def score_grid() -> NDArray[np.float64]:
    """648 validation poses: azimuth every 30° (offset 15°), inclination every 20° from
    −80° to 80°, toolface every 60° (offset 10°)."""
    return frames.orientation_grid(
        30.0, 20.0, 60.0, max_inclination_deg=80.0, az_offset_deg=15.0, tf_offset_deg=10.0
    )


@dataclass(frozen=True)
class MethodScore:
    method: str
    max_inc_err_deg: float
    max_az_err_deg: float
    max_tf_err_deg: float
    p95_inc_err_deg: float
    p95_az_err_deg: float
    # residual bias and scale after compensation, worst axis and temperature per probe:
    # their largest over the probes, and the fraction of probes within the ISCWSA 1σ
    max_acc_bias_m_per_s2: float
    max_acc_scale: float
    max_mag_bias_nt: float
    max_mag_scale: float
    within_iscwsa_fraction: dict[str, float]
    worst_temperature_c: float  # where the worst INC error was
    refused: int  # fits the calibrator refused (never verified)
    # the station's verification of the others against the limits, and the truth
    accepted: int = 0
    refused_by_verification: int = 0
    accepted_outside_limits: int = 0  # must be 0
    refused_within_limits: int = 0
    refusals: tuple[str, ...] = ()


@dataclass(frozen=True)
class ThermalBenchResult:
    settings: ThermalBenchSettings
    poses: int
    score_poses: int
    score_temperatures_c: tuple[float, ...]
    methods: tuple[MethodScore, ...]
    orders: dict[int, int]  # auto: how often each order was chosen
    chamber_s: float | None = None  # a sweep's, from its start to its last row
    lag_estimated_s: tuple[float, float] | None = None  # auto: the least and largest
    sweep_rows: int | None = None
    # per probe and method: accepted by the verification, within the limits in truth
    # (None: the fit was refused)
    outcomes: tuple[dict[str, dict[str, bool | None]], ...] = ()

    def to_dict(self) -> dict:
        return {
            "settings": asdict(self.settings),
            "calibration_poses_per_plateau": self.poses,
            "score_poses": self.score_poses,
            "score_temperatures_c": list(self.score_temperatures_c),
            "iscwsa_1sigma": {
                "acc_bias_m_per_s2": ISCWSA_ACC_BIAS_M_PER_S2, "acc_scale": ISCWSA_ACC_SCALE,
                "mag_bias_nt": ISCWSA_MAG_BIAS_NT, "mag_scale": ISCWSA_MAG_SCALE,
            },
            "orders_chosen": {str(k): v for k, v in sorted(self.orders.items())},
            "chamber_s": self.chamber_s,
            "sweep_rows": self.sweep_rows,
            "thermometer_lag_estimated_s": (
                None if self.lag_estimated_s is None else list(self.lag_estimated_s)),
            "methods": [asdict(m) | {"refusals": list(m.refusals)} for m in self.methods],
            "probes": [{"probe": k, **o} for k, o in enumerate(self.outcomes)],
        }


def _captures(truth: ThermalTruth, poses: NDArray, s: ThermalBenchSettings,
              rng: np.random.Generator, sweep: tuple[NDArray, NDArray, NDArray] | None
              ) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray | None]:
    """(poses, acc, mag, the thermometer's temperature, each row's time or None): at every
    plateau, or along the sweep (the sensors at the probe's temperature, the thermometer
    lagging it)."""
    if sweep is None:
        p = np.vstack([poses] * len(s.plateaus_c))
        temps = np.repeat(s.plateaus_c, len(poses)) + rng.normal(0.0, s.plateau_spread_c, len(p))
        die, times = temps, None
    else:
        times, die, temps = sweep
        p = poses[np.arange(len(times)) % len(poses)]
    acc, mag = truth.raw(frames.gravity_vector(*p.T),
                         frames.field_vector(*p.T, s.dip_deg, s.total_field_ut), die)
    acc = acc + rng.normal(0.0, s.acc_sigma_counts, acc.shape)
    mag = mag + rng.normal(0.0, s.mag_sigma_counts, mag.shape)
    return p, acc, mag, temps, times


@dataclass(frozen=True)
class SweepTrace:
    """A sweep per second: the probe's (its dies') temperature and its thermometer's."""

    time_s: NDArray[np.float64]
    die_c: NDArray[np.float64]
    thermometer_c: NDArray[np.float64]
    cold_turn_s: float
    end_s: float

    def at(self, times: NDArray) -> tuple[NDArray, NDArray]:
        return (np.interp(times, self.time_s, self.die_c),
                np.interp(times, self.time_s, self.thermometer_c))


def sweep_trace(s: ThermalBenchSettings) -> SweepTrace:
    tr = s.sweep()
    t, die = np.asarray(tr.time_s), np.asarray(tr.probe_c)
    thermometer = np.empty_like(die)  # the first-order lag, stepped at the trace's 1 s
    thermometer[0] = die[0]
    decay = np.exp(-np.diff(t) / s.thermometer_lag_s) if s.thermometer_lag_s else np.zeros(
        len(t) - 1)
    for i in range(1, len(t)):
        mid = 0.5 * (die[i] + die[i - 1])
        thermometer[i] = mid + (thermometer[i - 1] - mid) * decay[i - 1]
    return SweepTrace(t, die, thermometer, float(tr.switched_s[0]), tr.end_s)


def sweep_rows(s: ThermalBenchSettings) -> tuple[NDArray, NDArray, NDArray, float]:
    """A sweep's rows: (time, the probe's temperature, its thermometer's), a row every
    ``pose_s``, and the chamber time."""
    trace = sweep_trace(s)
    rows = np.arange(0.0, trace.end_s, s.pose_s)
    return rows, *trace.at(rows), trace.end_s


def _validation_rows(s: ThermalBenchSettings, n_poses: int, trace: SweepTrace | None
                     ) -> tuple[NDArray, NDArray, NDArray | None]:
    """Where the validation tours are: (the dies' temperature, the thermometer's, the
    times or None) of each row, the poses in order at each validation temperature: soaked
    there, or toured from when the sweep's probe passes it on its way up."""
    lo, hi = min(s.plateaus_c), max(s.plateaus_c)
    targets = [t for t in s.validation_c if lo <= t <= hi]
    if trace is None:
        temps = np.repeat(targets, n_poses)
        return temps, temps, None
    rising = trace.time_s >= trace.cold_turn_s
    passed = [np.flatnonzero(rising & (trace.die_c >= t)) for t in targets]
    times = np.concatenate([trace.time_s[i[0]] + s.pose_s * np.arange(n_poses)
                            for i in passed if len(i)] or [np.zeros(0)])
    return *trace.at(times), times


def _residual_terms(truth: ThermalTruth, c: ThermalCoefficients,
                    temps: NDArray) -> NDArray[np.float64]:
    """(temperatures, 4): the worst axis' residual acc bias (m/s²), acc scale, mag bias (nT),
    mag scale: the calibrated output of the true sensor, ``S·(W·v + b − b̂) = (S·W)·v +
    S·(b − b̂)``; the diagonal of S·W − I is the scale, S·(b − b̂) the bias."""
    p = truth.probe
    dt = temps - truth.reference_c
    wa, ba = truth.accelerometer.matrices(p.accelerometer, p.acc_counts_per_g, dt)
    wm, bm = truth.magnetometer.matrices(p.magnetometer, p.mag_counts_per_ut, dt)
    n = c.numbers_at(temps)
    sa, sm = n[:, 0:9].reshape(-1, 3, 3), n[:, 12:21].reshape(-1, 3, 3)
    acc_bias = np.einsum("nij,nj->ni", sa, ba - n[:, 9:12]) * G_M_PER_S2
    mag_bias = np.einsum("nij,nj->ni", sm, bm - n[:, 21:24]) * 1e3  # µT → nT
    acc_scale = np.diagonal(sa @ wa, axis1=1, axis2=2) - 1.0
    mag_scale = np.diagonal(sm @ wm, axis1=1, axis2=2) - 1.0
    return np.column_stack([np.abs(x).max(axis=1) for x in (acc_bias, acc_scale, mag_bias,
                                                            mag_scale)])


def run_thermal(
    poses_deg: ArrayLike,
    validation_poses_deg: ArrayLike,
    settings: ThermalBenchSettings = ThermalBenchSettings(),
    progress: Callable[[int, int], None] | None = None,
) -> ThermalBenchResult:
    s = settings
    poses = np.asarray(poses_deg, float)
    grid = score_grid()
    lo, hi = min(s.plateaus_c), max(s.plateaus_c)
    score_t = np.unique(np.append(np.arange(lo, hi, s.score_step_c), hi))
    rotations = frames.rotation_matrix(*grid.T)
    rng = np.random.default_rng(s.seed)
    nominal = Nominal(ACC_COUNTS_PER_G, MAG_COUNTS_PER_UT)
    errors: dict[str, list] = {m: [] for m in METHODS}
    terms: dict[str, list] = {m: [] for m in METHODS}
    refusals: dict[str, list[str]] = {m: [] for m in METHODS}
    orders: dict[int, int] = {}
    g_grid = np.tile(frames.gravity_vector(*grid.T), (len(score_t), 1))
    b_grid = np.tile(frames.field_vector(*grid.T, s.dip_deg, s.total_field_ut),
                     (len(score_t), 1))
    t_grid = np.repeat(score_t, len(grid))
    r_grid = np.tile(rotations, (len(score_t), 1, 1))
    if s.capture not in CAPTURE_METHODS:
        raise ValueError(f"capture {s.capture!r}: expected one of {', '.join(CAPTURE_METHODS)}")
    sweep, chamber_s, trace = None, None, None
    if s.capture == "sweep":
        trace = sweep_trace(s)
        rows = np.arange(0.0, trace.end_s, s.pose_s)
        sweep, chamber_s = (rows, *trace.at(rows)), trace.end_s
    v_poses = np.asarray(validation_poses_deg, float)
    v_die, v_thermometer, v_times = _validation_rows(s, len(v_poses), trace)
    v_poses = np.tile(v_poses, (len(v_die) // max(len(v_poses), 1), 1))
    lags: list[float] = []
    counts = {m: dict.fromkeys(("accepted", "refused_by_verification",
                                "accepted_outside_limits", "refused_within_limits"), 0)
              for m in METHODS}
    outcomes: list[dict[str, dict[str, bool | None]]] = []
    for k in range(s.probes):
        truth = draw_thermal_truth(rng, s.bounds, reference_c=s.room_c)
        p, acc, mag, temps, times = _captures(truth, poses, s, rng, sweep)
        v_acc, v_mag = _noisy(truth, v_poses, v_die, s, rng)
        common = {"total_field_ut": s.total_field_ut, "nominal": nominal}
        sigma = {"acc_sigma_counts": np.full((len(p), 3), s.acc_sigma_counts),
                 "mag_sigma_counts": np.full((len(p), 3), s.mag_sigma_counts)}
        fits: dict[str, ThermalCoefficients] = {}
        for method in METHODS:
            try:
                if method == "room-temperature":
                    rows = np.abs(temps - s.room_c) < 5.0
                    c1 = fit(p[rows], acc[rows], mag[rows], **common,
                             **{k: v[rows] for k, v in sigma.items()})
                    fits[method] = ThermalCoefficients.constant(c1, lo, hi, s.room_c)
                else:
                    order = "auto" if method == "auto" else 0
                    fits[method] = fit_thermal(p, acc, mag, temps, order, **common, **sigma,
                                               time_s=times)
            except CalibrationError as exc:
                refusals[method].append(f"probe {k}: {exc}")
        if "auto" in fits:
            orders[fits["auto"].order] = orders.get(fits["auto"].order, 0) + 1
            lag = fits["auto"].fit["thermometer_lag"]
            if lag["mode"] == "estimated":
                lags.append(lag["lag_s"])
        va, vm = truth.raw(g_grid, b_grid, t_grid)
        outcome: dict[str, dict[str, bool | None]] = {
            m: {"accepted": False, "within_limits": None} for m in METHODS}
        for method, c in fits.items():
            g, b = c.apply(va, vm, t_grid)
            e = qc.pose_errors(g, b, r_grid, s.dip_deg, s.total_field_ut, s.limits)
            errors[method].append((e.inc_err_deg, e.az_err_deg, e.tf_err_deg))
            terms[method].append(_residual_terms(truth, c, score_t).max(axis=0))
            within = _within(e, s.limits)
            accepted = _verified(c, v_poses, v_acc, v_mag, v_thermometer, v_times, s)
            outcome[method] = {"accepted": accepted, "within_limits": within}
            tally = counts[method]
            tally["accepted" if accepted else "refused_by_verification"] += 1
            tally["accepted_outside_limits"] += accepted and not within
            tally["refused_within_limits"] += within and not accepted
        outcomes.append(outcome)
        if progress is not None:
            progress(k + 1, s.probes)
    scores = []
    for method in METHODS:
        rows = errors[method]
        if not rows:
            continue
        inc = np.abs(np.concatenate([r[0] for r in rows]))
        az = np.abs(np.concatenate([r[1] for r in rows]))
        tf = np.abs(np.concatenate([r[2] for r in rows]))
        az, tf = az[~np.isnan(az)], tf[~np.isnan(tf)]
        worst = int(np.argmax(inc))
        t = np.array(terms[method])
        iscwsa = np.array([ISCWSA_ACC_BIAS_M_PER_S2, ISCWSA_ACC_SCALE, ISCWSA_MAG_BIAS_NT,
                           ISCWSA_MAG_SCALE])
        within = t <= iscwsa
        scores.append(MethodScore(
            method, float(inc.max()), float(az.max()), float(tf.max()),
            float(np.percentile(inc, 95)), float(np.percentile(az, 95)),
            *(float(x) for x in t.max(axis=0)),
            {name: float(f) for name, f in zip(
                ("acc_bias", "acc_scale", "mag_bias", "mag_scale", "all"),
                (*within.mean(axis=0), np.all(within, axis=1).mean()), strict=True)},
            float(t_grid[worst % len(t_grid)]),
            len(refusals[method]), **counts[method], refusals=tuple(refusals[method][:3]),
        ))
    return ThermalBenchResult(s, len(poses), len(grid), tuple(float(x) for x in score_t),
                              tuple(scores), orders, chamber_s,
                              (min(lags), max(lags)) if lags else None,
                              None if sweep is None else len(sweep[0]), tuple(outcomes))


def _noisy(truth: ThermalTruth, poses: NDArray, die_c: NDArray, s: ThermalBenchSettings,
           rng: np.random.Generator) -> tuple[NDArray, NDArray]:
    acc, mag = truth.raw(frames.gravity_vector(*poses.T),
                         frames.field_vector(*poses.T, s.dip_deg, s.total_field_ut), die_c)
    return (acc + rng.normal(0.0, s.acc_sigma_counts, acc.shape),
            mag + rng.normal(0.0, s.mag_sigma_counts, mag.shape))


def _within(e: qc.PoseErrors, limits: qc.Limits) -> bool:
    """The truth: every error on the grid within its limit (AZ and TF where judged)."""
    return all(
        not np.any(np.abs(x[~np.isnan(x)]) > limit)
        for x, limit in ((e.inc_err_deg, limits.inclination_deg),
                         (e.az_err_deg, limits.azimuth_deg),
                         (e.tf_err_deg, limits.toolface_deg)))


def _verified(c: ThermalCoefficients, poses: NDArray, acc: NDArray, mag: NDArray,
              temps: NDArray, times: NDArray | None, s: ThermalBenchSettings) -> bool:
    """The station's verification: the validation rows at their own (lag-corrected)
    temperatures against the limits."""
    sigma = {"acc_sigma_counts": np.full((len(poses), 3), s.acc_sigma_counts),
             "mag_sigma_counts": np.full((len(poses), 3), s.mag_sigma_counts)}
    try:
        return check_thermal(c, poses, acc, mag, temps, s.limits, **sigma,
                             time_s=times).passed
    except (CalibrationError, InputDataError):
        return False
