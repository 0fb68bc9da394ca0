"""The sensor error model and the calibration coefficients (DESIGN.md, "Sensor error model").

Per sensor ``raw = W·v + b + noise``; the calibration is its inverse
``v̂ = S·(raw − b)`` with ``S = W⁻¹``. A probe's coefficients are S and b for the
accelerometer and the magnetometer (24 numbers), plus the reference field and the fit
statistics. ``to_json``/``from_json`` implement the ``rig-coefficients/1`` format; they
work on strings and dicts, the callers do the file I/O.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError, LeftHandedSensorError
from calib.frames import matrix_rotvec
from calib.serial import SERIAL_PATTERN as SERIAL_PATTERN  # re-exported

FORMAT = "rig-coefficients/1"
MAX_JSON_CHARS = 1024 * 1024  # a coefficients document is a few kilobytes
_F64_MAX = float(np.finfo(np.float64).max)


class CoefficientsFormatError(CalibrationError):
    """A coefficients document that is not a valid ``rig-coefficients/1`` document."""


def _frozen_array(values: ArrayLike, shape: tuple[int, ...], what: str) -> NDArray[np.float64]:
    try:
        a = np.array(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CoefficientsFormatError(f"{what}: expected numbers, got {values!r}") from exc
    if a.shape != shape:
        raise CoefficientsFormatError(f"{what}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CoefficientsFormatError(f"{what}: contains NaN or infinity")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SensorCalibration:
    """``calibrated = matrix · (raw − bias)`` for one 3-axis sensor."""

    matrix: NDArray[np.float64]
    bias: NDArray[np.float64]
    unit: str

    def __post_init__(self) -> None:
        matrix = _frozen_array(self.matrix, (3, 3), f"{self.unit} matrix")
        object.__setattr__(self, "matrix", matrix)
        object.__setattr__(self, "bias", _frozen_array(self.bias, (3,), f"{self.unit} bias"))
        if np.linalg.matrix_rank(matrix) < 3:
            raise CoefficientsFormatError(f"{self.unit} matrix is singular")

    def apply(self, raw: ArrayLike) -> NDArray[np.float64]:
        """Calibrate raw readings of shape (..., 3)."""
        return (np.asarray(raw, dtype=float) - self.bias) @ self.matrix.T

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SensorCalibration):
            return NotImplemented
        return (
            self.unit == other.unit
            and np.array_equal(self.matrix, other.matrix)
            and np.array_equal(self.bias, other.bias)
        )

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict[str, Any]:
        return {"matrix": self.matrix.tolist(), "bias": self.bias.tolist(), "unit": self.unit}

    def decompose(self) -> SensorDecomposition:
        """The matrix in terms people read: sensitivities, non-orthogonality, misalignment."""
        return decompose(self.matrix)


@dataclass(frozen=True)
class SensorDecomposition:
    """``S⁻¹ = W = diag(sensitivity) · T(α, β, γ) · Rᵀ`` exactly (calib.synthetic's model).

    ``sensitivity`` is each axis' raw counts per unit (g, µT, or per unit field when the
    field is normalised); ``nonorthogonality_deg`` is (α, β, γ): y leans towards x by α,
    z towards y by β and towards x by γ; ``misalignment_deg`` is the rotation vector of
    the sensor triad against the probe frame, in degrees.
    """

    sensitivity: tuple[float, float, float]
    nonorthogonality_deg: tuple[float, float, float]
    misalignment_deg: tuple[float, float, float]

    def scale_error(self, nominal_per_unit: float) -> tuple[float, float, float]:
        """Relative sensitivity error of each axis against the nominal (0.01 is +1 %)."""
        return tuple(s / nominal_per_unit - 1.0 for s in self.sensitivity)  # type: ignore[return-value]

    def to_dict(self) -> dict[str, list[float]]:
        return {
            "sensitivity": list(self.sensitivity),
            "nonorthogonality_deg": list(self.nonorthogonality_deg),
            "misalignment_deg": list(self.misalignment_deg),
        }


def decompose(matrix: ArrayLike) -> SensorDecomposition:
    """Split S (``v = S·(raw − b)``) into scale, non-orthogonality and misalignment.

    ``W = S⁻¹`` factors uniquely as ``L·Q`` with L lower-triangular with a positive
    diagonal and Q orthogonal (an RQ/LQ decomposition, from the QR of Wᵀ). The row norms
    of L are the sensitivities, L with unit rows is T(α, β, γ), and ``R = Qᵀ``. No angle
    is assumed small. A left-handed W (det < 0: an inverted axis) has no such form.
    """
    x = _decomposed(np.asarray(matrix, dtype=float)[None])[0]
    return SensorDecomposition(
        tuple(float(v) for v in x[0:3]),  # type: ignore[arg-type]
        tuple(float(v) for v in x[3:6]),  # type: ignore[arg-type]
        tuple(float(v) for v in x[6:9]),  # type: ignore[arg-type]
    )


def _decomposed(matrices: NDArray[np.float64]) -> NDArray[np.float64]:
    """``decompose`` of a stack of S (k, 3, 3) at once, as (k, 9): sensitivities,
    non-orthogonality (°), misalignment (°) — one batched inverse and QR for all k."""
    w = np.linalg.inv(matrices)
    if np.any(np.linalg.det(w) <= 0.0):
        raise LeftHandedSensorError(
            "the calibration matrix is left-handed (negative determinant): an axis is inverted"
        )
    q, r = np.linalg.qr(np.swapaxes(w, 1, 2))
    signs = np.sign(np.diagonal(r, axis1=1, axis2=2))
    # flip columns of L and rows of Qᵀ together: L·Qᵀ is unchanged
    lower = np.swapaxes(r, 1, 2) * signs[:, None, :]
    rotation = q * signs[:, None, :]  # = (signs·Qᵀ)ᵀ, the misalignment R
    sensitivity = np.linalg.norm(lower, axis=2)
    t = lower / sensitivity[:, :, None]
    alpha = np.arctan2(t[:, 1, 0], t[:, 1, 1])
    beta = np.arctan2(t[:, 2, 1], t[:, 2, 2])
    gamma = np.arctan2(t[:, 2, 0], np.hypot(t[:, 2, 1], t[:, 2, 2]))
    rotvec = np.array([matrix_rotvec(m) for m in rotation])
    return np.column_stack(
        [sensitivity, np.degrees(np.column_stack([alpha, beta, gamma])), np.degrees(rotvec)]
    )


def decomposition_errors(matrix: ArrayLike, covariance: ArrayLike) -> SensorDecomposition:
    """Standard errors of ``decompose(matrix)`` from the 9×9 covariance of the matrix's
    elements (row-major), by linear propagation; the Jacobian is taken by central
    differences (the decomposition is smooth away from a singular matrix)."""
    m = np.asarray(matrix, dtype=float).ravel()
    cov = np.asarray(covariance, dtype=float)
    if cov.shape != (9, 9):
        raise ValueError(f"expected a 9×9 covariance, got shape {cov.shape}")
    h = 1e-6 * float(np.max(np.abs(m)))
    steps = h * np.eye(9)
    # the 18 stepped matrices decomposed together: row j + h·e_j, then row j − h·e_j
    x = _decomposed(np.concatenate([m + steps, m - steps]).reshape(18, 3, 3))
    jac = ((x[:9] - x[9:]) / (2 * h)).T
    se = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", jac, cov, jac), 0.0, None))
    return SensorDecomposition(
        tuple(float(x) for x in se[0:3]),  # type: ignore[arg-type]
        tuple(float(x) for x in se[3:6]),  # type: ignore[arg-type]
        tuple(float(x) for x in se[6:9]),  # type: ignore[arg-type]
    )


@dataclass(frozen=True)
class ReferenceField:
    """The local Earth field the magnetometer was calibrated against."""

    dip_deg: float
    total_field_ut: float | None  # None: the field was normalised to 1 (total unknown)

    def to_dict(self) -> dict[str, Any]:
        return {"dip_deg": self.dip_deg, "total_field_ut": self.total_field_ut}


def coefficients_json(doc: Mapping[str, Any]) -> str:
    """A coefficients document as written to a file: indented, strict JSON (no NaN)."""
    return json.dumps(doc, indent=2, allow_nan=False) + "\n"


@dataclass(frozen=True)
class ProbeCoefficients:
    accelerometer: SensorCalibration
    magnetometer: SensorCalibration
    reference: ReferenceField
    method: str
    serial: str | None = None
    fit: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "probe": {"serial": self.serial},
            "accelerometer": self.accelerometer.to_dict(),
            "magnetometer": self.magnetometer.to_dict(),
            "reference": self.reference.to_dict(),
            "method": self.method,
            "fit": json_safe(self.fit),
        }

    def to_json(self) -> str:
        return coefficients_json(self.to_dict())

    @classmethod
    def from_dict(cls, doc: Any) -> ProbeCoefficients:
        """Validate a ``rig-coefficients/1`` document: every number a real JSON number
        (not a boolean, not NaN or infinite), the dip within ±90°, the field positive, the
        serial ``PR-nnnnnn`` or null; anything else is a ``CoefficientsFormatError``."""
        if not isinstance(doc, Mapping):
            raise CoefficientsFormatError("expected a JSON object at the top level")
        fmt = doc.get("format")
        if fmt != FORMAT:
            raise CoefficientsFormatError(f"format: expected {FORMAT!r}, got {_clip(fmt)}")
        sensors = {}
        for key, unit in (("accelerometer", "g"), ("magnetometer", "uT")):
            s = _require(doc, key, Mapping, key)
            unit = s.get("unit", unit)
            if not isinstance(unit, str) or not 0 < len(unit) <= 16:
                raise CoefficientsFormatError(f"{key}.unit: expected a unit, got {_clip(unit)}")
            sensors[key] = SensorCalibration(
                _numbers(_require(s, "matrix", list, f"{key}.matrix"), (3, 3), f"{key}.matrix"),
                _numbers(_require(s, "bias", list, f"{key}.bias"), (3,), f"{key}.bias"),
                unit,
            )
        ref = _require(doc, "reference", Mapping, "reference")
        dip = _number(_require(ref, "dip_deg", (int, float), "reference.dip_deg"),
                      "reference.dip_deg", -90.0, 90.0)
        total = ref.get("total_field_ut")
        if total is not None:
            total = _number(total, "reference.total_field_ut", 1e-9, 1e6)
        probe = doc.get("probe") or {}
        if not isinstance(probe, Mapping):
            raise CoefficientsFormatError("probe: expected an object")
        serial = probe.get("serial")
        if serial is not None and not (
            isinstance(serial, str) and SERIAL_PATTERN.fullmatch(serial)
        ):
            raise CoefficientsFormatError(
                f"probe.serial: expected a serial number PR-nnnnnn or null, got {_clip(serial)}"
            )
        fit = doc.get("fit", {})
        if not isinstance(fit, Mapping):
            raise CoefficientsFormatError("fit: expected an object")
        method = _require(doc, "method", str, "method")
        if not 0 < len(method) <= 64:
            raise CoefficientsFormatError(f"method: expected a method name, got {_clip(method)}")
        return cls(
            accelerometer=sensors["accelerometer"],
            magnetometer=sensors["magnetometer"],
            reference=ReferenceField(dip, total),
            method=method,
            serial=serial,
            fit=dict(fit),
        )

    @classmethod
    def from_json(cls, text: str) -> ProbeCoefficients:
        if len(text) > MAX_JSON_CHARS:
            raise CoefficientsFormatError(
                f"{len(text)} characters: larger than any coefficients document"
            )
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CoefficientsFormatError(
                f"not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
            ) from exc
        except RecursionError:
            raise CoefficientsFormatError("not a coefficients document: nested too deep") from None
        except ValueError as exc:  # an integer of thousands of digits
            raise CoefficientsFormatError(f"not JSON the station reads: {exc}") from None
        return cls.from_dict(doc)


def _clip(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def _require(doc: Mapping[str, Any], key: str, kind: Any, path: str) -> Any:
    if key not in doc:
        raise CoefficientsFormatError(f"{path}: missing")
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, kind):
        raise CoefficientsFormatError(f"{path}: unexpected value {_clip(value)}")
    return value


def _number(value: Any, path: str, lo: float, hi: float) -> float:
    """A JSON number (not a boolean) as a float within [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CoefficientsFormatError(f"{path}: expected a number, got {_clip(value)}")
    if isinstance(value, int) and abs(value) > 2**1000:
        raise CoefficientsFormatError(f"{path}: {_clip(value)} is too large")
    number = float(value)
    if not lo <= number <= hi:  # NaN and infinity ("1e999") too
        raise CoefficientsFormatError(f"{path}: {_clip(value)} is outside {lo:g} … {hi:g}")
    return number


def _numbers(values: list[Any], shape: tuple[int, ...], path: str) -> list[Any]:
    """Nested lists of JSON numbers of ``shape`` (each finite; no booleans)."""
    if len(values) != shape[0]:
        raise CoefficientsFormatError(f"{path}: expected shape {shape}, got {len(values)} entries")
    out = []
    for i, v in enumerate(values):
        where = f"{path}[{i}]"
        if len(shape) > 1:
            if not isinstance(v, list):
                raise CoefficientsFormatError(f"{where}: expected a list, got {_clip(v)}")
            out.append(_numbers(v, shape[1:], where))
        else:
            out.append(_number(v, where, -_F64_MAX, _F64_MAX))
    return out


def json_safe(value: Any) -> Any:
    """Fit statistics as plain JSON: arrays to lists, non-finite floats to null."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
