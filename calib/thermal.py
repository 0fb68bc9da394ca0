"""Temperature calibration: the 24 coefficients as polynomials in the probe's temperature.

A probe calibrated at several temperatures (plateaus of a thermal sleeve, every capture
row with its own ``temperature_c``) carries each coefficient as
``c(T) = c0 + c1·(T − T0) + … + cK·(T − T0)^K``, T clamped to [Tmin, Tmax] (the probe's
layout-2 block, ``rig-coefficients/2``). The model is calib.refine's joint model with
per-row coefficients: ``raw_i = S(T_i)⁻¹·v_i + b(T_i) + noise``, the dip and the stand's
zero offsets shared by all temperatures, fitted together by maximum likelihood on the
whitened raw readings.

The order K is fixed, or chosen by the data (``order="auto"``): every order up to
``min(3, plateaus − 1)`` (never more terms than the plateaus support) is fitted and the
lowest one that an F-test cannot tell from the highest (at ``ORDER_SIGNIFICANCE``) wins.
Each plateau is first fitted alone (calib.fit, with its screening) as the start and as a
check that every plateau is a calibration in its own right.

The coefficients and their document are ``calib.thermal_coefficients``, how rows group
into plateaus ``calib.thermal_rows``, the check ``calib.thermal_check``; their public
names are here too. Pure: no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import distributions, frames, qc
from calib.errors import (
    DegenerateGeometryError,
    FieldMismatchError,
    FitFailedError,
    InputDataError,
)
from calib.fit import MAX_CONDITION_NUMBER, Nominal, StandOffsets, Tolerances
from calib.inputs import observations
from calib.model import ReferenceField
from calib.refine import (
    AZIMUTH_ZERO_PARAM,
    DIP_PARAM,
    INCLINATION_ZERO_PARAM,
    N_PARAMS,
    PoseNoise,
    RawModel,
    Refinement,
    direct_start,
    refine,
    solve_lm,
    whitening,
)
from calib.thermal_check import ThermalCheck, check_thermal, peaks
from calib.thermal_coefficients import (
    FORMAT,
    MAX_ORDER,
    N_COEFFICIENTS,
    TEMPERATURE_RANGE_C,
    ThermalCoefficients,
    load_coefficients,
)
from calib.thermal_rows import (
    PLATEAU_GAP_C,
    RATE_NEGLIGIBLE_C_PER_MIN,
    lag_identifiable,
    plateau_labels,
    temperature_rates,
)

__all__ = [
    "FORMAT", "MAX_ORDER", "N_COEFFICIENTS", "ORDER_SIGNIFICANCE", "PLATEAU_GAP_C",
    "TEMPERATURE_RANGE_C", "ThermalCheck", "ThermalCoefficients", "ThermalModel",
    "check_thermal", "fit_thermal", "load_coefficients", "plateau_labels",
]

ORDER_SIGNIFICANCE = 0.01  # a higher order is kept when the F-test's p is below this
# an estimated noise is never taken below this (a mean of INTEGER16 samples): below it the
# residuals are rounding, and the order test would read rounding as signal
NOISE_FLOOR_COUNTS = 1e-3
_ANGLES = (DIP_PARAM, AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM)
SENSORS = ("accelerometer", "magnetometer")
_NOMINAL, _TOLERANCES = Nominal(), Tolerances()


@dataclass(frozen=True, eq=False)
class ThermalModel:
    """Predicted raw readings of poses at temperatures, as a function of the parameters:
    ``[terms (K+1)×24, k-major, per (τ)^k, τ = (T − T0)/scale_c; dip, azimuth_zero,
    inclination_zero (radians); the thermometer's lag (s), when it is fitted]``. With the
    lag λ each row's temperature is its thermometer's plus λ times the thermometer's rate
    (``rate``, τ per second): a first-order lag, undone."""

    base: RawModel
    tau: NDArray[np.float64]  # (n,)
    order: int
    rate: NDArray[np.float64] | None = None  # (n,) dτ/dt of the thermometer; None: no lag

    @classmethod
    def build(cls, poses_deg: ArrayLike, temperature_c: ArrayLike, reference_c: float,
              scale_c: float, order: int, total_field: float,
              rate_c_per_s: ArrayLike | None = None) -> ThermalModel:
        tau = (np.asarray(temperature_c, float) - reference_c) / scale_c
        rate = None if rate_c_per_s is None else np.asarray(rate_c_per_s, float) / scale_c
        return cls(RawModel.for_poses(poses_deg, total_field), tau, order, rate)

    @property
    def n_terms(self) -> int:
        return N_COEFFICIENTS * (self.order + 1)

    @property
    def n_params(self) -> int:
        return self.n_terms + 3 + (self.rate is not None)

    def angles(self, theta: NDArray) -> NDArray:
        """dip, azimuth zero, inclination zero (radians)."""
        return theta[self.n_terms : self.n_terms + 3]

    def lag_s(self, theta: NDArray) -> float:
        return 0.0 if self.rate is None else float(theta[self.n_terms + 3])

    def row_tau(self, theta: NDArray) -> NDArray[np.float64]:
        return self.tau if self.rate is None else self.tau + self.lag_s(theta) * self.rate

    def powers(self, theta: NDArray) -> NDArray[np.float64]:
        return self.row_tau(theta)[:, None] ** np.arange(self.order + 1)

    def per_row(self, theta: NDArray) -> NDArray[np.float64]:
        """The 24 coefficients of each row (n, 24)."""
        return self.powers(theta) @ self._terms(theta)

    def _terms(self, theta: NDArray) -> NDArray:
        return theta[: self.n_terms].reshape(self.order + 1, N_COEFFICIENTS)

    def _geometry(self, theta: NDArray) -> NDArray:
        return RawModel.pack(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), 0.0) + np.concatenate(
            [np.zeros(N_COEFFICIENTS), self.angles(theta)]
        )

    def _parts(self, theta: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
        c = self.per_row(theta)
        g, b = self.base.vectors(self._geometry(theta))
        wa = np.linalg.inv(c[:, 0:9].reshape(-1, 3, 3))
        wm = np.linalg.inv(c[:, 12:21].reshape(-1, 3, 3))
        return c, g, b, wa, wm

    def predict(self, theta: NDArray) -> NDArray[np.float64]:
        c, g, b, wa, wm = self._parts(theta)
        acc = np.einsum("nij,nj->ni", wa, g) + c[:, 9:12]
        return np.hstack([acc, np.einsum("nij,nj->ni", wm, b) + c[:, 21:24]])

    def jacobian(self, theta: NDArray) -> NDArray[np.float64]:
        """d(predicted raw)/dθ: (n, 6, p)."""
        _, g, b, wa, wm = self._parts(theta)
        n = len(self.tau)
        d_c = np.zeros((n, 6, N_COEFFICIENTS))
        for rows, start, w, v in ((slice(0, 3), 0, wa, g), (slice(3, 6), 12, wm, b)):
            y = np.einsum("nij,nj->ni", w, v)
            # d(S⁻¹)/dS_kl = −S⁻¹·E_kl·S⁻¹: d(pred_j)/dS_kl = −W_jk·y_l
            d_s = w[:, :, :, None] * y[:, None, None, :]
            d_c[:, rows, start : start + 9] = -d_s.reshape(n, 3, 9)
            d_c[:, rows, start + 9 : start + 12] = np.eye(3)
        jac = np.einsum("nrc,nk->nrkc", d_c, self.powers(theta)).reshape(n, 6, -1)
        # the pose's vectors' derivatives before W: the base model's with W = I
        dv = self.base.jacobian(self._geometry(theta))[:, :, list(_ANGLES)]  # (n, 6, 3)
        d_angles = np.concatenate(
            [np.einsum("nij,njc->nic", wa, dv[:, :3]), np.einsum("nij,njc->nic", wm, dv[:, 3:])],
            axis=1,
        )
        parts = [jac, d_angles]
        if self.rate is not None:  # dτ_i/dλ = rate_i; d(τ^k)/dτ = k·τ^(k−1)
            k = np.arange(self.order + 1)
            d_powers = k * self.row_tau(theta)[:, None] ** np.maximum(k - 1, 0)
            d_coefficients = (d_powers @ self._terms(theta)) * self.rate[:, None]
            parts.append(np.einsum("nrc,nc->nr", d_c, d_coefficients)[:, :, None])
        return np.concatenate(parts, axis=2)


@dataclass(frozen=True, eq=False)
class _Solution:
    model: ThermalModel
    theta: NDArray
    covariance: NDArray  # of theta, τ units
    chi2: float
    dof: int
    residuals: NDArray  # (n, 6) whitened
    iterations: int

    @property
    def order(self) -> int:
        return self.model.order


def _solve(model: ThermalModel, theta0: NDArray, observed: NDArray, white: NDArray,
           noise_known: bool, offsets_free: bool) -> _Solution:
    free = np.ones(model.n_params, bool)
    free[model.n_terms + 1 : model.n_terms + 3] = offsets_free

    def full(x: NDArray) -> NDArray:
        theta = theta0.copy()
        theta[free] = x
        return theta

    def residuals(x: NDArray) -> NDArray:
        return np.einsum("nij,nj->ni", white, model.predict(full(x)) - observed).ravel()

    def jacobian(x: NDArray) -> NDArray:
        return (white @ model.jacobian(full(x))[:, :, free]).reshape(observed.size, -1)

    result = solve_lm(
        residuals, theta0[free], jacobian, "the temperature fit", "a matrix",
        ftol=1e-12, xtol=1e-12, gtol=1e-12,
    )
    jac = jacobian(result.x)
    scale = 1.0 / np.where((nrm := np.linalg.norm(jac, axis=0)) > 0, nrm, 1.0)
    inv = np.zeros((model.n_params, model.n_params))
    inv[np.ix_(free, free)] = np.linalg.pinv((jac * scale).T @ (jac * scale)) * np.outer(
        scale, scale
    )
    chi2 = float(np.sum(result.fun**2))
    dof = max(result.fun.size - len(result.x), 1)
    factor = chi2 / dof
    factor = max(1.0, factor) if noise_known else factor
    return _Solution(
        model, full(result.x), inv * factor, chi2, dof, result.fun.reshape(-1, 6),
        int(result.nfev),
    )


def _f_test(low: _Solution, high: _Solution) -> float:
    """p of the F-test that ``high``'s extra terms explain nothing (1 when they do not
    improve the fit at all; noise-free data: any real improvement gives p = 0)."""
    extra = (high.order - low.order) * N_COEFFICIENTS
    gain = low.chi2 - high.chi2
    if gain <= 1e-6 * extra:  # less than a millionth of the noise per term: nothing
        return 1.0
    if high.chi2 <= 1e-12 * gain:  # noise-free: the higher order is exact, the lower not
        return 0.0
    f = (gain / extra) / (high.chi2 / high.dof)
    return float(distributions.f.sf(f, extra, high.dof))


def fit_thermal(
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    temperature_c: ArrayLike,
    order: int | str = "auto",
    *,
    plateau: Sequence[str] | None = None,
    dip_deg: float | None = None,
    total_field_ut: float | None = None,
    serial: str | None = None,
    pose_ids: Sequence[str] | None = None,
    acc_sigma_counts: ArrayLike | None = None,
    mag_sigma_counts: ArrayLike | None = None,
    stand_offsets: StandOffsets | None = None,
    reference_c: float | None = None,
    nominal: Nominal = _NOMINAL,
    tolerances: Tolerances = _TOLERANCES,
    time_s: ArrayLike | None = None,
    thermometer_lag_s: float | None = None,
) -> ThermalCoefficients:
    """Fit the temperature-compensated coefficients of a probe from captures at several
    temperatures (every row's ``temperature_c``, the probe's own). ``order``: 0 … 3 or
    "auto". Each plateau (or bin of a sweep) is fitted alone first (a plateau that is no
    calibration on its own is refused, naming it); the rest as calib.fit.

    ``time_s``: each row's time (its window's middle, s). Rows taken while the temperature
    changed then have the thermometer's lag λ undone (``T + λ·dT/dt``): λ is estimated
    when rows at one temperature were taken at different rates (up and down ramps, a ramp
    and a hold), else taken as ``thermometer_lag_s`` when given, else left uncorrected and
    the shift it could cause reported (``fit.thermometer_lag``)."""
    obs = observations(poses_deg, acc_raw, mag_raw, pose_ids, tolerances.saturation_counts)
    n = len(obs)
    temps = np.array(temperature_c, dtype=float)
    if temps.shape != (n,) or not np.all(np.isfinite(temps)):
        raise InputDataError(
            f"temperature_c: expected a finite temperature on each of the {n} rows"
        )
    lo, hi = TEMPERATURE_RANGE_C
    if temps.min() < lo or temps.max() > hi:
        raise InputDataError(f"temperature_c: outside {lo:g} … {hi:g} °C")
    if order != "auto" and (isinstance(order, bool) or order not in range(MAX_ORDER + 1)):
        raise InputDataError(f"temperature order: expected auto or 0 … {MAX_ORDER}, got {order!r}")
    labels = plateau_labels(temps, plateau)
    rates = None if time_s is None else temperature_rates(temps, time_s)
    lag = _lag_plan(temps, rates, thermometer_lag_s)
    n_plateaus = int(labels.max()) + 1
    supported = min(MAX_ORDER, n_plateaus - 1)
    if order != "auto" and order > supported:
        raise InputDataError(
            f"temperature order {order}: {n_plateaus} plateau(s) support an order of at most "
            f"{supported} (one more plateau per order)"
        )
    sig = {
        key: None if values is None else np.broadcast_to(np.asarray(values, float), (n, 3))
        for key, values in (("acc", acc_sigma_counts), ("mag", mag_sigma_counts))
    }
    t_min, t_max = float(temps.min()), float(temps.max())
    if t_max - t_min < 1e-6:
        t_max = t_min + 1e-3  # one temperature: a range the block can hold
    t0 = round(0.5 * (t_min + t_max), 1) if reference_c is None else float(reference_c)
    scale_c = max(0.5 * (t_max - t_min), 1.0)
    total = 1.0 if total_field_ut is None else float(total_field_ut)

    noise_known = sig["acc"] is not None and sig["mag"] is not None
    singles: list[tuple[NDArray, Refinement]] = []
    for p in range(n_plateaus):  # each from its neighbour's solution (one direct start)
        previous = singles[-1][1].theta[:N_PARAMS] if singles else None
        singles.append(_plateau_start(obs, temps, np.flatnonzero(labels == p), total, sig,
                                      tolerances, stand_offsets, previous))
    if noise_known:
        acc_sig, mag_sig = sig["acc"], sig["mag"]
    else:  # the plateaus' own residuals, pooled: each sensor's noise as the data show it
        rms = np.array([r.rms_residual_counts for _, r in singles])
        pooled = np.maximum(np.sqrt(np.mean(rms**2, axis=0)), NOISE_FLOOR_COUNTS)
        acc_sig, mag_sig = np.full((n, 3), pooled[0]), np.full((n, 3), pooled[1])
    plateau_t = np.array([np.mean(temps[rows]) for rows, _ in singles])
    plateau_theta = np.array([r.theta[:N_COEFFICIENTS] for _, r in singles])
    angles = np.mean([r.theta[list(_ANGLES)] for _, r in singles], axis=0)

    observed = np.hstack([obs.acc, obs.mag])
    orders = range(supported + 1) if order == "auto" else [int(order)]
    solutions: dict[int, _Solution] = {}
    white = None
    for k in orders:
        fitted_lag = lag["mode"] == "estimated" and k > 0  # order 0 cannot see a lag
        shifted = temps if lag["mode"] != "given" else temps + lag["lag_s"] * rates
        model = ThermalModel.build(obs.poses_deg, shifted, t0, scale_c, k, total,
                                   rates if fitted_lag else None)
        tau_p = (plateau_t - t0) / scale_c
        vander = tau_p[:, None] ** np.arange(k + 1)
        terms, *_ = np.linalg.lstsq(vander, plateau_theta, rcond=None)
        theta0 = np.concatenate([terms.ravel(), angles, [0.0] * fitted_lag])
        if stand_offsets is not None:
            theta0[model.n_terms + 1 : model.n_terms + 3] = np.radians(
                [stand_offsets.azimuth_zero_deg, stand_offsets.inclination_zero_deg]
            )
        if white is None:  # the noise model at T0 (it depends on S only through the stand)
            noise = PoseNoise.of(n, acc_sig, mag_sig, tolerances.stand_repeatability_deg)
            white = whitening(model.base.covariance(
                np.concatenate([terms[0], angles]), noise
            ))
        solutions[k] = _solve(model, theta0, observed, white, noise_known, stand_offsets is None)

    selection = []
    chosen = max(solutions)
    if order == "auto":
        top = solutions[max(solutions)]
        for k in sorted(solutions):
            p = 1.0 if k == top.order else _f_test(solutions[k], top)
            selection.append({
                "order": k, "chi2": solutions[k].chi2, "dof": solutions[k].dof,
                "p_against_highest": p, "parameters": N_COEFFICIENTS * (k + 1) + 3,
            })
        chosen = next(s["order"] for s in selection if s["p_against_highest"] > ORDER_SIGNIFICANCE)
    sol = solutions[chosen]
    _check_field(sol, scale_c, dip_deg, total_field_ut, nominal, tolerances)
    lag = _lag_result(lag, sol, rates)
    if rates is not None and lag["lag_s"]:  # the range the corrected temperatures cover
        temps = temps + lag["lag_s"] * rates
        t_min, t_max = float(temps.min()), float(temps.max())
    return _coefficients(
        sol, obs, temps, labels, t0, scale_c, t_min, t_max, total, total_field_ut, serial,
        selection, singles, stand_offsets is None, noise_known, tolerances, lag,
    )


def _lag_plan(temps: NDArray, rates: NDArray | None, given_s: float | None) -> dict[str, Any]:
    """How the thermometer's lag is treated: not needed (no times, or every row soaked),
    estimated (rows at one temperature at different rates), given, or not identifiable."""
    if rates is None:
        return {"mode": "no row times", "lag_s": 0.0}
    fastest = float(np.max(np.abs(rates))) * 60.0
    if fastest < RATE_NEGLIGIBLE_C_PER_MIN:
        return {"mode": "not needed", "lag_s": 0.0, "max_rate_c_per_min": fastest}
    if lag_identifiable(temps, rates):
        return {"mode": "estimated", "lag_s": 0.0, "max_rate_c_per_min": fastest}
    if given_s is not None:
        return {"mode": "given", "lag_s": float(given_s), "max_rate_c_per_min": fastest}
    return {"mode": "not identifiable", "lag_s": 0.0, "max_rate_c_per_min": fastest}


def _lag_result(plan: dict[str, Any], sol: _Solution, rates: NDArray | None) -> dict[str, Any]:
    """The lag block of the fit: its value and standard error when estimated, and the
    hysteresis — the apparent temperature difference between the fastest rising and
    falling rows that it makes (corrected), or, not identifiable, how far each second of
    lag would shift the rows (uncorrected)."""
    out = dict(plan)
    model = sol.model
    if model.rate is not None:
        i = model.n_terms + 3
        out["lag_s"] = float(sol.theta[i])
        out["se_s"] = float(np.sqrt(max(sol.covariance[i, i], 0.0)))
    elif plan["mode"] == "estimated":  # order 0 chosen: no temperature dependence to lag
        out["mode"] = "not needed"
    if rates is not None and out["mode"] in ("estimated", "given"):
        out["hysteresis_c"] = float(out["lag_s"] * (rates.max() - rates.min()))
    if out["mode"] == "not identifiable":
        out["shift_c_per_lag_s"] = float(np.max(np.abs(rates)))
        out["note"] = (
            "every row was taken at about one rate: a thermometer lag would shift all "
            "temperatures alike and cannot be told from the polynomials; capture up and "
            "down ramps (or a hold) to estimate it"
        )
    return out


def _check_field(sol: _Solution, scale_c: float, dip_ref: float | None,
                 total_ref: float | None, nominal: Nominal, tol: Tolerances) -> None:
    """The dip against the site's, the sensitivities at T0 against the nominal (calib.fit's
    checks, on the thermal fit)."""
    dip = float(np.degrees(sol.model.angles(sol.theta)[0]))
    if dip_ref is not None and abs(dip - dip_ref) > tol.dip_tolerance_deg:
        raise FieldMismatchError(
            f"magnetometer: the data show a dip of {dip:.2f}° but the reference dip is "
            f"{dip_ref:.2f}° (tolerance ±{tol.dip_tolerance_deg:g}°)"
        )
    c0 = sol.theta[:N_COEFFICIENTS]
    for sensor, s, per_unit, tolerance, unit in (
        ("accelerometer", c0[0:9], nominal.acc_counts_per_g, tol.sensitivity_tolerance, "g"),
        ("magnetometer", c0[12:21], nominal.mag_counts_per_ut,
         tol.total_field_tolerance_fraction, "µT"),
    ):
        if per_unit is None or (unit == "µT" and total_ref is None):
            continue
        k = float(np.cbrt(abs(np.linalg.det(np.linalg.inv(s.reshape(3, 3))))))
        if abs(k / per_unit - 1.0) > tolerance:
            raise FieldMismatchError(
                f"{sensor}: the readings give {k:.1f} counts/{unit} at the reference "
                f"temperature against the nominal {per_unit:g} (tolerance ±{100 * tolerance:g} %)"
            )


def _plateau_start(
    obs: Any, temps: NDArray, rows: NDArray, total: float, sig: dict, tol: Tolerances,
    offsets: StandOffsets | None, start: NDArray | None = None, seed: NDArray | None = None,
) -> tuple[NDArray, Refinement]:
    """One plateau fitted alone (calib.refine from ``start``, a neighbouring plateau's
    solution, or else from its direct start): the thermal fit's start, refused when the
    plateau's poses cannot determine a calibration."""
    if start is not None:
        try:
            return _plateau_start(obs, temps, rows, total, sig, tol, offsets, seed=start)
        except FitFailedError:
            pass  # too far from the neighbour: start afresh
    t = np.mean
    poses, acc, mag = obs.poses_deg[rows], obs.acc[rows], obs.mag[rows]
    where = f"the plateau at {t(temps[rows]):.1f} °C ({len(rows)} poses)"
    try:
        theta0 = direct_start(poses, acc, mag, total) if seed is None else seed.copy()
        free = np.ones(len(theta0), bool)
        if offsets is not None:
            free[[AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM]] = False
            theta0[[AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM]] = np.radians(
                [offsets.azimuth_zero_deg, offsets.inclination_zero_deg]
            )
        noise = PoseNoise.of(
            len(rows),
            1.0 if sig["acc"] is None else sig["acc"][rows],
            1.0 if sig["mag"] is None else sig["mag"][rows],
            tol.stand_repeatability_deg,
        )
        r = refine(RawModel.for_poses(poses, total), theta0, np.hstack([acc, mag]), noise,
                   free, noise_known=sig["acc"] is not None and sig["mag"] is not None)
    except np.linalg.LinAlgError:
        raise DegenerateGeometryError(
            f"{where}: its poses do not determine a calibration (they do not span three "
            "directions of gravity and of the field): tour the full calibration pose set at "
            "every plateau"
        ) from None
    except FitFailedError as exc:
        raise FitFailedError(f"{where}: {exc}") from exc
    if r.condition_number > MAX_CONDITION_NUMBER:
        raise DegenerateGeometryError(
            f"{where}: its poses do not determine a calibration (condition number "
            f"{r.condition_number:.3g}): tour the full calibration pose set at every plateau"
        )
    return rows, r


def _coefficients(
    sol: _Solution, obs: Any, temps: NDArray, labels: NDArray, t0: float, scale_c: float,
    t_min: float, t_max: float, total: float, total_field_ut: float | None,
    serial: str | None, selection: list, singles: list, offsets_estimated: bool,
    noise_known: bool, tol: Tolerances, lag: dict[str, Any],
) -> ThermalCoefficients:
    k, m = sol.order, sol.model.n_terms
    per_c = scale_c ** -np.arange(k + 1)  # τ^k terms → (T − T0)^k terms
    terms = sol.theta[:m].reshape(k + 1, N_COEFFICIENTS) * per_c[:, None]
    se_all = np.sqrt(np.clip(np.diag(sol.covariance), 0.0, None))
    se_terms = se_all[:m].reshape(k + 1, N_COEFFICIENTS) * per_c[:, None]
    dip, az0, inc0 = np.degrees(sol.theta[m : m + 3])
    dip_se, az0_se, inc0_se = np.degrees(se_all[m : m + 3])
    for sensor, start in (("accelerometer", 0), ("magnetometer", 12)):
        if np.linalg.det(terms[0, start : start + 9].reshape(3, 3)) < 0:
            raise FitFailedError(f"{sensor}: the temperature fit gives a left-handed triad")
    coefficients = ThermalCoefficients(
        terms, t0, t_min, t_max, ReferenceField(float(dip), total_field_ut), "thermal", serial,
        "uT" if total_field_ut is not None else "normalised",
        {"stand": {"azimuth_zero_deg": float(az0), "inclination_zero_deg": float(inc0)}},
    )
    corrected = obs.poses_deg + np.array([az0, inc0, 0.0])
    g, b = coefficients.apply(obs.acc, obs.mag, temps)
    limits = qc.Limits(azimuth_max_inclination_deg=tol.azimuth_max_inclination_deg)
    e = qc.pose_errors(g, b, frames.rotation_matrix(*corrected.T), dip, total, limits)
    per_plateau = []
    for p, (rows, single) in enumerate(singles):
        per_plateau.append({
            "plateau": p,
            "temperature_c": float(np.mean(temps[rows])),
            "temperature_span_c": float(np.ptp(temps[rows])),
            "poses": len(rows),
            "whitened_rms": {
                "accelerometer": float(np.sqrt(np.mean(sol.residuals[rows, :3] ** 2))),
                "magnetometer": float(np.sqrt(np.mean(sol.residuals[rows, 3:] ** 2))),
            },
            **peaks(e, rows),
            "alone_reduced_chi2": dict(zip(SENSORS, single.reduced_chi2, strict=True)),
        })

    def se_block(start: int) -> dict[str, Any]:
        s = se_terms[:, start : start + 12]
        return {
            "matrix": s[0, :9].reshape(3, 3).tolist(), "bias": s[0, 9:].tolist(),
            "matrix_tc": [s[j, :9].reshape(3, 3).tolist() for j in range(1, k + 1)],
            "bias_tc": [s[j, 9:].tolist() for j in range(1, k + 1)],
        }

    stats = {
        "method": "thermal",
        "poses": len(obs),
        "plateaus": len(singles),
        "order": k,
        "order_selection": {
            "mode": "auto" if selection else "fixed",
            "test": "F-test of each order against the highest the plateaus support",
            "significance": ORDER_SIGNIFICANCE,
            "candidates": selection,
        },
        "stand": {
            "estimated": offsets_estimated,
            "azimuth_zero_deg": float(az0),
            "azimuth_zero_se_deg": float(az0_se) if offsets_estimated else None,
            "inclination_zero_deg": float(inc0),
            "inclination_zero_se_deg": float(inc0_se) if offsets_estimated else None,
        },
        "dip": {"value_deg": float(dip), "se_deg": float(dip_se), "source": "estimated"},
        "refinement": {
            "chi2": sol.chi2, "dof": sol.dof, "reduced_chi2": sol.chi2 / sol.dof,
            "iterations": sol.iterations, "weighted": noise_known,
        },
        "standard_errors": {"accelerometer": se_block(0), "magnetometer": se_block(12)},
        "residuals": peaks(e, np.arange(len(obs))),
        "residuals_vs_temperature": per_plateau,
        "thermometer_lag": lag,
        "per_pose": {
            "pose": list(obs.pose_ids),
            "temperature_c": temps,
            "inc_err_deg": e.inc_err_deg,
            "tf_err_deg": e.tf_err_deg,
            "az_err_deg": e.az_err_deg,
        },
    }
    return replace(coefficients, fit=stats)
