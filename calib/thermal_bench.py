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

Pure: the caller chooses poses and seed, and times what it wants.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames, qc
from calib.bench import NoiseInCounts
from calib.errors import CalibrationError
from calib.fit import Nominal, fit
from calib.synthetic import (
    ACC_COUNTS_PER_G,
    MAG_COUNTS_PER_UT,
    DriftBounds,
    ThermalTruth,
    draw_thermal_truth,
)
from calib.thermal import ThermalCoefficients, fit_thermal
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
    azimuth_max_inclination_deg: float = 80.0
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
    refused: int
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


def sweep_rows(s: ThermalBenchSettings) -> tuple[NDArray, NDArray, NDArray, float]:
    """A sweep's rows: (time, the probe's temperature, its thermometer's), a row every
    ``pose_s``, and the chamber time."""
    tr = s.sweep()
    t, die = np.asarray(tr.time_s), np.asarray(tr.probe_c)
    thermometer = np.empty_like(die)  # the first-order lag, stepped at the trace's 1 s
    thermometer[0] = die[0]
    decay = np.exp(-np.diff(t) / s.thermometer_lag_s) if s.thermometer_lag_s else np.zeros(
        len(t) - 1)
    for i in range(1, len(t)):
        mid = 0.5 * (die[i] + die[i - 1])
        thermometer[i] = mid + (thermometer[i - 1] - mid) * decay[i - 1]
    rows = np.arange(0.0, tr.end_s, s.pose_s)
    return rows, np.interp(rows, t, die), np.interp(rows, t, thermometer), tr.end_s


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
    settings: ThermalBenchSettings = ThermalBenchSettings(),
    progress: Callable[[int, int], None] | None = None,
) -> ThermalBenchResult:
    s = settings
    poses = np.asarray(poses_deg, float)
    grid = score_grid()
    lo, hi = min(s.plateaus_c), max(s.plateaus_c)
    score_t = np.unique(np.append(np.arange(lo, hi, s.score_step_c), hi))
    rotations = frames.rotation_matrix(*grid.T)
    limits = qc.Limits(azimuth_max_inclination_deg=s.azimuth_max_inclination_deg,
                       toolface_max_inclination_deg=s.azimuth_max_inclination_deg)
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
    sweep, chamber_s = None, None
    if s.capture == "sweep":
        *sweep, chamber_s = sweep_rows(s)
    lags: list[float] = []
    for k in range(s.probes):
        truth = draw_thermal_truth(rng, s.bounds, reference_c=s.room_c)
        p, acc, mag, temps, times = _captures(truth, poses, s, rng, sweep)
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
        for method, c in fits.items():
            g, b = c.apply(va, vm, t_grid)
            e = qc.pose_errors(g, b, r_grid, s.dip_deg, s.total_field_ut, limits)
            errors[method].append((e.inc_err_deg, e.az_err_deg, e.tf_err_deg))
            terms[method].append(_residual_terms(truth, c, score_t).max(axis=0))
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
            len(refusals[method]), tuple(refusals[method][:3]),
        ))
    return ThermalBenchResult(s, len(poses), len(grid), tuple(float(x) for x in score_t),
                              tuple(scores), orders, chamber_s,
                              (min(lags), max(lags)) if lags else None,
                              None if sweep is None else len(sweep[0]))
