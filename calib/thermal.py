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

Pure: no I/O; ``to_json``/``from_json`` work on strings.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats as scipy_stats

from calib import frames, qc
from calib.errors import (
    DegenerateGeometryError,
    FieldMismatchError,
    FitFailedError,
    InputDataError,
)
from calib.fit import MAX_CONDITION_NUMBER, Nominal, StandOffsets, Tolerances
from calib.inputs import INTEGER16_LIMIT, observations
from calib.model import (
    FORMAT as FORMAT_1,
)
from calib.model import (
    MAX_JSON_CHARS,
    CoefficientsFormatError,
    ProbeCoefficients,
    ReferenceField,
    SensorCalibration,
    _clip,
    _number,
    _numbers,
    coefficients_json,
    json_safe,
)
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

FORMAT = "rig-coefficients/2"
MAX_ORDER = 3
TEMPERATURE_RANGE_C = (-40.0, 175.0)  # what a layout-2 block may name
PLATEAU_GAP_C = 5.0  # rows further apart than this in temperature are different plateaus
ORDER_SIGNIFICANCE = 0.01  # a higher order is kept when the F-test's p is below this
N_COEFFICIENTS = 24
# an estimated noise is never taken below this (a mean of INTEGER16 samples): below it the
# residuals are rounding, and the order test would read rounding as signal
NOISE_FLOOR_COUNTS = 1e-3
_ANGLES = (DIP_PARAM, AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM)
SENSORS = ("accelerometer", "magnetometer")
_NOMINAL, _TOLERANCES, _LIMITS = Nominal(), Tolerances(), qc.Limits()


# ---------------------------------------------------------------- the coefficients


@dataclass(frozen=True, eq=False)
class ThermalCoefficients:
    """``terms[k]`` (K+1, 24): the k-th polynomial terms (per °C^k) of the 24 coefficients
    in the order of layout 1 (acc matrix row-major, acc bias, mag matrix, mag bias);
    ``terms[0]`` are the coefficients at ``reference_c``."""

    terms: NDArray[np.float64]
    reference_c: float
    min_c: float
    max_c: float
    reference: ReferenceField
    method: str = "thermal"
    serial: str | None = None
    magnetometer_unit: str = "uT"
    fit: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.array(self.terms, dtype=float)
        if t.ndim != 2 or t.shape[1] != N_COEFFICIENTS or not 1 <= len(t) <= MAX_ORDER + 1:
            raise CoefficientsFormatError(
                f"temperature terms: expected shape (K+1, 24) with K 0 … {MAX_ORDER}, got {t.shape}"
            )
        if not np.all(np.isfinite(t)):
            raise CoefficientsFormatError("temperature terms: contain NaN or infinity")
        lo, hi = TEMPERATURE_RANGE_C
        if not (lo <= self.min_c < self.max_c <= hi):
            raise CoefficientsFormatError(
                f"temperature range {self.min_c:g} … {self.max_c:g} °C: expected "
                f"min < max, both within {lo:g} … {hi:g} °C"
            )
        if not lo <= self.reference_c <= hi:
            raise CoefficientsFormatError(
                f"reference temperature {self.reference_c:g} °C: outside {lo:g} … {hi:g} °C"
            )
        t.setflags(write=False)
        object.__setattr__(self, "terms", t)
        self.at(self.reference_c)  # every matrix valid (not singular) at T0

    @property
    def order(self) -> int:
        return len(self.terms) - 1

    def numbers_at(self, temperature_c: ArrayLike) -> NDArray[np.float64]:
        """The 24 coefficients at each temperature (..., 24), T clamped to the range."""
        t = np.clip(np.asarray(temperature_c, float), self.min_c, self.max_c) - self.reference_c
        powers = t[..., None] ** np.arange(self.order + 1)
        return powers @ self.terms

    def at(self, temperature_c: float) -> ProbeCoefficients:
        """The layout-1 coefficients at one temperature (clamped); the fit's stand offsets
        go with them, so calib.qc corrects the poses as for this fit."""
        c = self.numbers_at(float(temperature_c))
        return ProbeCoefficients(
            accelerometer=SensorCalibration(c[0:9].reshape(3, 3), c[9:12], "g"),
            magnetometer=SensorCalibration(
                c[12:21].reshape(3, 3), c[21:24], self.magnetometer_unit
            ),
            reference=self.reference,
            method=self.method,
            serial=self.serial,
            fit={"stand": dict(self.fit.get("stand") or {}), "temperature_c": float(temperature_c)},
        )

    def apply(
        self, acc_raw: ArrayLike, mag_raw: ArrayLike, temperature_c: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Calibrated gravity and field (n, 3) of raw readings, each at its temperature."""
        c = self.numbers_at(temperature_c)
        s_a, b_a = c[:, 0:9].reshape(-1, 3, 3), c[:, 9:12]
        s_m, b_m = c[:, 12:21].reshape(-1, 3, 3), c[:, 21:24]
        g = np.einsum("nij,nj->ni", s_a, np.asarray(acc_raw, float) - b_a)
        b = np.einsum("nij,nj->ni", s_m, np.asarray(mag_raw, float) - b_m)
        return g, b

    def equivalent_raw(
        self, acc_raw: ArrayLike, mag_raw: ArrayLike, temperature_c: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The raw readings that ``at(reference_c)`` calibrates to what these readings give
        at their own temperatures: ``S0⁻¹·S(T)·(raw − b(T)) + b0``. So every check of
        layout-1 coefficients (calib.qc) judges /2 coefficients row by row."""
        g, b = self.apply(acc_raw, mag_raw, temperature_c)
        c0 = self.terms[0]
        acc = g @ np.linalg.inv(c0[0:9].reshape(3, 3)).T + c0[9:12]
        mag = b @ np.linalg.inv(c0[12:21].reshape(3, 3)).T + c0[21:24]
        return acc, mag

    # ---------------------------------------------------------------- rig-coefficients/2

    def to_dict(self) -> dict[str, Any]:
        k = self.order
        sensors = {}
        for name, unit, start in (
            ("accelerometer", "g", 0),
            ("magnetometer", self.magnetometer_unit, 12),
        ):
            block = self.terms[:, start : start + 12]
            sensors[name] = {
                "matrix": block[0, :9].reshape(3, 3).tolist(),
                "bias": block[0, 9:].tolist(),
                "unit": unit,
                "matrix_tc": [block[j, :9].reshape(3, 3).tolist() for j in range(1, k + 1)],
                "bias_tc": [block[j, 9:].tolist() for j in range(1, k + 1)],
            }
        return {
            "format": FORMAT,
            "probe": {"serial": self.serial},
            **sensors,
            "temperature": {
                "reference_c": self.reference_c,
                "min_c": self.min_c,
                "max_c": self.max_c,
                "order": k,
            },
            "reference": self.reference.to_dict(),
            "method": self.method,
            "fit": json_safe(self.fit),
        }

    def to_json(self) -> str:
        return coefficients_json(self.to_dict())

    @classmethod
    def from_dict(cls, doc: Any) -> ThermalCoefficients:
        """Validate a ``rig-coefficients/2`` document: everything ``rig-coefficients/1``
        checks, plus the temperature block and K terms of each matrix and bias."""
        if not isinstance(doc, Mapping):
            raise CoefficientsFormatError("expected a JSON object at the top level")
        if doc.get("format") != FORMAT:
            raise CoefficientsFormatError(
                f"format: expected {FORMAT!r}, got {_clip(doc.get('format'))}"
            )
        temp = doc.get("temperature")
        if not isinstance(temp, Mapping):
            raise CoefficientsFormatError("temperature: expected an object")
        order = temp.get("order")
        if isinstance(order, bool) or not isinstance(order, int) or not 0 <= order <= MAX_ORDER:
            raise CoefficientsFormatError(
                f"temperature.order: expected an integer 0 … {MAX_ORDER}, got {_clip(order)}"
            )
        lo, hi = TEMPERATURE_RANGE_C
        t0, t_min, t_max = (
            _number(temp.get(key), f"temperature.{key}", lo, hi)
            for key in ("reference_c", "min_c", "max_c")
        )
        plain = {k: v for k, v in doc.items() if k != "temperature"}
        plain["format"] = FORMAT_1
        terms = np.zeros((order + 1, N_COEFFICIENTS))
        for name, start in (("accelerometer", 0), ("magnetometer", 12)):
            sensor = doc.get(name)
            if not isinstance(sensor, Mapping):
                raise CoefficientsFormatError(f"{name}: missing")
            tc = {}
            for key, shape in (("matrix_tc", (3, 3)), ("bias_tc", (3,))):
                values = sensor.get(key)
                if not isinstance(values, list):
                    raise CoefficientsFormatError(f"{name}.{key}: expected a list of {order}")
                tc[key] = np.array(
                    _numbers(values, (order, *shape), f"{name}.{key}"), float
                ).reshape(order, int(np.prod(shape)))
            terms[1:, start : start + 9] = tc["matrix_tc"]
            terms[1:, start + 9 : start + 12] = tc["bias_tc"]
            plain[name] = {k: v for k, v in sensor.items() if k not in ("matrix_tc", "bias_tc")}
        base = ProbeCoefficients.from_dict(plain)
        a, m = base.accelerometer, base.magnetometer
        terms[0] = np.concatenate([a.matrix.ravel(), a.bias, m.matrix.ravel(), m.bias])
        return cls(
            terms, t0, t_min, t_max, base.reference, base.method, base.serial, m.unit,
            dict(base.fit),
        )

    @classmethod
    def from_json(cls, text: str) -> ThermalCoefficients:
        return cls.from_dict(_load_json(text))

    @classmethod
    def constant(cls, coefficients: ProbeCoefficients, min_c: float, max_c: float,
                 reference_c: float = 25.0) -> ThermalCoefficients:
        """Layout-1 coefficients as an order-0 polynomial (the same at every temperature)."""
        a, m = coefficients.accelerometer, coefficients.magnetometer
        terms = np.concatenate([a.matrix.ravel(), a.bias, m.matrix.ravel(), m.bias])[None]
        return cls(
            terms, reference_c, min_c, max_c, coefficients.reference, coefficients.method,
            coefficients.serial, m.unit, dict(coefficients.fit),
        )


def _load_json(text: str) -> Any:
    if len(text) > MAX_JSON_CHARS:
        raise CoefficientsFormatError(
            f"{len(text)} characters: larger than any coefficients document"
        )
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CoefficientsFormatError(
            f"not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from exc
    except (RecursionError, ValueError) as exc:
        raise CoefficientsFormatError(
            f"not a coefficients document ({type(exc).__name__})"
        ) from None


def load_coefficients(text: str) -> ProbeCoefficients | ThermalCoefficients:
    """A coefficients document of either format (by its ``format``)."""
    doc = _load_json(text)
    if isinstance(doc, Mapping) and doc.get("format") == FORMAT:
        return ThermalCoefficients.from_dict(doc)
    return ProbeCoefficients.from_dict(doc)


# ---------------------------------------------------------------- the model


def plateau_labels(temperature_c: ArrayLike, plateau: Sequence[str] | None = None) -> NDArray:
    """Each row's plateau index (0, 1, … in order of temperature): from the ``plateau``
    column when given, else rows sorted by temperature split where they jump by more than
    ``PLATEAU_GAP_C``."""
    t = np.asarray(temperature_c, float)
    if plateau is not None:
        names = list(plateau)
        if len(names) != len(t):
            raise InputDataError(f"{len(t)} rows but {len(names)} plateau labels")
        uniq = sorted(set(names), key=lambda p: float(np.mean(t[[n == p for n in names]])))
        return np.array([uniq.index(n) for n in names], int)
    order = np.argsort(t, kind="stable")
    jumps = np.concatenate([[0], np.cumsum(np.diff(t[order]) > PLATEAU_GAP_C)])
    labels = np.empty(len(t), int)
    labels[order] = jumps
    return labels


@dataclass(frozen=True, eq=False)
class ThermalModel:
    """Predicted raw readings of poses at temperatures, as a function of the parameters:
    ``[terms (K+1)×24, k-major, per (τ)^k, τ = (T − T0)/scale_c; dip, azimuth_zero,
    inclination_zero]`` (angles in radians)."""

    base: RawModel
    tau: NDArray[np.float64]  # (n,)
    order: int

    @classmethod
    def build(cls, poses_deg: ArrayLike, temperature_c: ArrayLike, reference_c: float,
              scale_c: float, order: int, total_field: float) -> ThermalModel:
        tau = (np.asarray(temperature_c, float) - reference_c) / scale_c
        return cls(RawModel.for_poses(poses_deg, total_field), tau, order)

    @property
    def n_params(self) -> int:
        return N_COEFFICIENTS * (self.order + 1) + 3

    @property
    def powers(self) -> NDArray[np.float64]:
        return self.tau[:, None] ** np.arange(self.order + 1)

    def per_row(self, theta: NDArray) -> NDArray[np.float64]:
        """The 24 coefficients of each row (n, 24)."""
        return self.powers @ theta[:-3].reshape(self.order + 1, N_COEFFICIENTS)

    def _geometry(self, theta: NDArray) -> NDArray:
        return RawModel.pack(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), 0.0) + np.concatenate(
            [np.zeros(N_COEFFICIENTS), theta[-3:]]
        )

    def base_theta(self, theta: NDArray, row_coefficients: NDArray) -> NDArray:
        return np.concatenate([row_coefficients, theta[-3:]])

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
        jac = np.einsum("nrc,nk->nrkc", d_c, self.powers).reshape(n, 6, -1)
        # the pose's vectors' derivatives before W: the base model's with W = I
        dv = self.base.jacobian(self._geometry(theta))[:, :, list(_ANGLES)]  # (n, 6, 3)
        d_angles = np.concatenate(
            [np.einsum("nij,njc->nic", wa, dv[:, :3]), np.einsum("nij,njc->nic", wm, dv[:, 3:])],
            axis=1,
        )
        return np.concatenate([jac, d_angles], axis=2)


@dataclass(frozen=True, eq=False)
class _Solution:
    order: int
    theta: NDArray
    covariance: NDArray  # of theta, τ units
    chi2: float
    dof: int
    residuals: NDArray  # (n, 6) whitened
    iterations: int


def _solve(model: ThermalModel, theta0: NDArray, observed: NDArray, white: NDArray,
           noise_known: bool, offsets_free: bool) -> _Solution:
    free = np.ones(model.n_params, bool)
    free[-2:] = offsets_free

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
        model.order, full(result.x), inv * factor, chi2, dof, result.fun.reshape(-1, 6),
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
    return float(scipy_stats.f.sf(f, extra, high.dof))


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
) -> ThermalCoefficients:
    """Fit the temperature-compensated coefficients of a probe from captures at several
    temperatures (every row's ``temperature_c``, the probe's own). ``order``: 0 … 3 or
    "auto". Each plateau is fitted alone first (calib.fit, with its screening: a plateau
    that is no calibration on its own is refused, naming it); the rest as calib.fit."""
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
        model = ThermalModel.build(obs.poses_deg, temps, t0, scale_c, k, total)
        tau_p = (plateau_t - t0) / scale_c
        vander = tau_p[:, None] ** np.arange(k + 1)
        terms, *_ = np.linalg.lstsq(vander, plateau_theta, rcond=None)
        theta0 = np.concatenate([terms.ravel(), angles])
        if stand_offsets is not None:
            theta0[-2:] = np.radians(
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
    return _coefficients(
        sol, obs, temps, labels, t0, scale_c, t_min, t_max, total, total_field_ut, serial,
        selection, singles, stand_offsets is None, noise_known, tolerances,
    )


def _check_field(sol: _Solution, scale_c: float, dip_ref: float | None,
                 total_ref: float | None, nominal: Nominal, tol: Tolerances) -> None:
    """The dip against the site's, the sensitivities at T0 against the nominal (calib.fit's
    checks, on the thermal fit)."""
    dip = float(np.degrees(sol.theta[-3]))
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
    noise_known: bool, tol: Tolerances,
) -> ThermalCoefficients:
    k = sol.order
    per_c = scale_c ** -np.arange(k + 1)  # τ^k terms → (T − T0)^k terms
    terms = sol.theta[:-3].reshape(k + 1, N_COEFFICIENTS) * per_c[:, None]
    se_all = np.sqrt(np.clip(np.diag(sol.covariance), 0.0, None))
    se_terms = se_all[:-3].reshape(k + 1, N_COEFFICIENTS) * per_c[:, None]
    dip, az0, inc0 = np.degrees(sol.theta[-3:])
    dip_se, az0_se, inc0_se = np.degrees(se_all[-3:])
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
            **_peaks(e, rows),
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
        "residuals": _peaks(e, np.arange(len(obs))),
        "residuals_vs_temperature": per_plateau,
        "per_pose": {
            "pose": list(obs.pose_ids),
            "temperature_c": temps,
            "inc_err_deg": e.inc_err_deg,
            "tf_err_deg": e.tf_err_deg,
            "az_err_deg": e.az_err_deg,
        },
    }
    return replace(coefficients, fit=stats)


def _peaks(e: qc.PoseErrors, rows: NDArray) -> dict[str, float | None]:
    def peak(x: NDArray) -> float | None:
        x = x[rows]
        x = x[~np.isnan(x)]
        return float(np.max(np.abs(x))) if len(x) else None

    def rms(x: NDArray) -> float | None:
        x = x[rows]
        x = x[~np.isnan(x)]
        return float(np.sqrt(np.mean(x**2))) if len(x) else None

    return {
        "rms_inc_err_deg": rms(e.inc_err_deg), "max_inc_err_deg": peak(e.inc_err_deg),
        "rms_tf_err_deg": rms(e.tf_err_deg), "max_tf_err_deg": peak(e.tf_err_deg),
        "rms_az_err_deg": rms(e.az_err_deg), "max_az_err_deg": peak(e.az_err_deg),
    }


# ---------------------------------------------------------------- checks


@dataclass(frozen=True, eq=False)
class ThermalCheck:
    """calib.qc's check of every row at its own temperature, and its verdict per
    temperature (the rows grouped into plateaus)."""

    result: qc.CheckResult
    temperature_c: NDArray[np.float64]
    labels: NDArray

    @property
    def passed(self) -> bool:
        return self.result.passed

    def per_temperature(self) -> list[dict[str, Any]]:
        out = []
        for p in range(int(self.labels.max()) + 1 if len(self.labels) else 0):
            rows = np.flatnonzero(self.labels == p)
            e = self.result.errors
            out.append({
                "temperature_c": float(np.mean(self.temperature_c[rows])),
                "poses": len(rows),
                "pass": bool(np.all(self.result.pose_pass[rows])),
                **_peaks(e, rows),
            })
        return out

    def to_dict(self) -> dict[str, Any]:
        doc = self.result.to_dict()
        for row, t in zip(doc["poses"], self.temperature_c, strict=True):
            row["temperature_c"] = float(t)
        doc["per_temperature"] = self.per_temperature()
        return doc


def check_thermal(
    coefficients: ThermalCoefficients,
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    temperature_c: ArrayLike,
    limits: qc.Limits = _LIMITS,
    pose_ids: Sequence[str] | None = None,
    *,
    plateau: Sequence[str] | None = None,
    saturation_counts: float = INTEGER16_LIMIT,
    acc_sigma_counts: ArrayLike | None = None,
    mag_sigma_counts: ArrayLike | None = None,
    stand_repeatability_deg: float = 0.0,
) -> ThermalCheck:
    """Judge captures against /2 coefficients at each row's temperature (calib.qc.check
    of the equivalent raw readings at T0; the readings' own noise scaled with them)."""
    obs = observations(poses_deg, acc_raw, mag_raw, pose_ids, saturation_counts)
    temps = np.array(temperature_c, dtype=float)
    if temps.shape != (len(obs),) or not np.all(np.isfinite(temps)):
        raise InputDataError(
            f"temperature_c: expected a finite temperature on each of the {len(obs)} rows"
        )
    acc, mag = coefficients.equivalent_raw(obs.acc, obs.mag, temps)
    result = qc.check(
        coefficients.at(coefficients.reference_c), obs.poses_deg, acc, mag, limits,
        obs.pose_ids, saturation_counts=np.inf,
        acc_sigma_counts=acc_sigma_counts, mag_sigma_counts=mag_sigma_counts,
        stand_repeatability_deg=stand_repeatability_deg, exceedance=False,
    )
    return ThermalCheck(result, temps, plateau_labels(temps, plateau))
