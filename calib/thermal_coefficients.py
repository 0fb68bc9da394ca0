"""Temperature-compensated coefficients: the 24 coefficients as polynomials in the probe's
temperature, ``c(T) = c0 + c1·(T − T0) + … + cK·(T − T0)^K``, T clamped to [Tmin, Tmax]
(the probe's layout-2 block), and their document ``rig-coefficients/2``.

Pure: no I/O; ``to_json``/``from_json`` work on strings.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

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

FORMAT = "rig-coefficients/2"
MAX_ORDER = 3
TEMPERATURE_RANGE_C = (-40.0, 175.0)  # what a layout-2 block may name
N_COEFFICIENTS = 24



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
