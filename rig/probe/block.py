"""The calibration blocks of the INC-3AM EEPROM slots (little-endian): layout 1 (120 bytes,
constant coefficients) and layout 2 (polynomials in temperature, firmware 2.5).

| offset | size | field |
|---|---|---|
| 0 | 4 | magic "ICAL" |
| 4 | 2 | layout version, 1 |
| 6 | 2 | payload length, 96 |
| 8 | 4 | sequence number (one more than the block it replaces) |
| 12 | 4 | probe serial number (must equal 0x1018:04) |
| 16 | 4 | time written, Unix seconds |
| 20 | 96 | 24 × REAL32: acc matrix (row-major), acc bias, mag matrix, mag bias |
| 116 | 4 | CRC32 (zlib / IEEE 802.3) of bytes 0 … 115 |

Layout 2 (``probe-interface.md``): the same header with version 2 and payload length
16 + 96·(K+1), then T0, Tmin, Tmax (REAL32 °C), K (u8), 3 reserved bytes, the 24
coefficients' k-th terms for k = 0 … K (REAL32, in layout 1's order), the CRC32 of every
byte before it: ``c(T) = c0 + c1·(T − T0) + …``, T clamped to [Tmin, Tmax]. An order-3
block is 424 bytes (``MAX_BLOCK_SIZE``).

The numbers are the ``matrix`` and ``bias`` of ``coefficients.json``
(``calibrated = matrix · (raw − bias)``; ``rig-coefficients/2`` for layout 2). Pure
functions; the probe driver and the simulated probe's firmware share them.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.model import ProbeCoefficients, ReferenceField, SensorCalibration
from calib.thermal import MAX_ORDER, TEMPERATURE_RANGE_C, ThermalCoefficients

BLOCK_SIZE = 120
MAGIC = b"ICAL"
LAYOUT_VERSION = 1
LAYOUT_TEMPERATURE = 2
PAYLOAD_SIZE = 96
_HEADER = struct.Struct("<4sHHIII")  # magic, version, payload length, sequence, serial, time
_PAYLOAD = struct.Struct("<24f")
_TEMPERATURE = struct.Struct("<fffB3x")  # T0, Tmin, Tmax, K, reserved


def layout2_size(order: int) -> int:
    """Bytes of a layout-2 block of order K."""
    return _HEADER.size + _TEMPERATURE.size + _PAYLOAD.size * (order + 1) + 4


MAX_BLOCK_SIZE = layout2_size(MAX_ORDER)  # 424: what firmware 2.5 accepts in a slot
_CRC = struct.Struct("<I")
_U32_MAX = 0xFFFF_FFFF
_F32_MAX = float(np.finfo(np.float32).max)


class BlockError(ValueError):
    """Bytes that are not a valid calibration block, or numbers that cannot become one."""


def crc32(data: bytes) -> int:
    """CRC-32 (zlib / IEEE 802.3): ``crc32(b"123456789") == 0xCBF43926``."""
    return zlib.crc32(data) & _U32_MAX


@dataclass(frozen=True, eq=False)
class CalibrationBlock:
    """A decoded, validated block. Matrices and biases as stored (float32 values)."""

    sequence: int
    serial_number: int
    written_unix_s: int
    acc_matrix: NDArray[np.float64]
    acc_bias: NDArray[np.float64]
    mag_matrix: NDArray[np.float64]
    mag_bias: NDArray[np.float64]
    crc: int
    layout: int = LAYOUT_VERSION
    # layout 2: T0, Tmin, Tmax (°C) and the terms (K+1, 24); layout 1: one row, no range
    temperature_c: tuple[float, float, float] | None = None
    terms: NDArray[np.float64] | None = None

    @property
    def order(self) -> int:
        return 0 if self.terms is None else len(self.terms) - 1

    def numbers_at(self, temperature_c: float) -> NDArray[np.float64]:
        """The 24 coefficients at a temperature, as the firmware evaluates them (T clamped)."""
        if self.terms is None or self.temperature_c is None:
            return np.concatenate([self.acc_matrix.ravel(), self.acc_bias,
                                   self.mag_matrix.ravel(), self.mag_bias])
        t0, lo, hi = self.temperature_c
        dt = min(max(float(temperature_c), lo), hi) - t0
        return (dt ** np.arange(self.order + 1)) @ self.terms

    def thermal_coefficients(self, serial: str | None) -> ThermalCoefficients | None:
        """A layout-2 block as ``rig-coefficients/2`` (None for layout 1)."""
        if self.terms is None or self.temperature_c is None:
            return None
        t0, lo, hi = self.temperature_c
        return ThermalCoefficients(
            self.terms, t0, lo, hi, ReferenceField(math.nan, None), "eeprom", serial,
            fit={"sequence": self.sequence, "crc": f"0x{self.crc:08X}"},
        )

    def coefficients(self, serial: str | None, source: str = "probe EEPROM") -> ProbeCoefficients:
        """As coefficients (layout 2: those at T0). The block stores no reference field: its
        dip is NaN (unknown)."""
        return ProbeCoefficients(
            accelerometer=SensorCalibration(self.acc_matrix, self.acc_bias, "g"),
            magnetometer=SensorCalibration(self.mag_matrix, self.mag_bias, "uT"),
            reference=ReferenceField(math.nan, None),
            method="eeprom",
            serial=serial,
            fit={
                "source": source,
                "sequence": self.sequence,
                "written_unix_s": self.written_unix_s,
                "crc": f"0x{self.crc:08X}",
                "layout": self.layout,
                **({} if self.temperature_c is None else {
                    "temperature": dict(zip(("reference_c", "min_c", "max_c"),
                                            self.temperature_c, strict=True))
                    | {"order": self.order}
                }),
            },
        )


def _u32(value: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _U32_MAX:
        raise BlockError(f"{what}: {value!r} does not fit in an unsigned 32-bit field")
    return value


def encode_block(
    coefficients: ProbeCoefficients | ThermalCoefficients,
    sequence: int,
    serial_number: int,
    written_unix_s: int,
) -> bytes:
    """The block for ``coefficients`` (``ThermalCoefficients``: layout 2); refuses numbers
    that REAL32 cannot hold."""
    if isinstance(coefficients, ThermalCoefficients):
        numbers = np.asarray(coefficients.terms, float).ravel()
        t = (coefficients.reference_c, coefficients.min_c, coefficients.max_c)
        version, extra = LAYOUT_TEMPERATURE, _TEMPERATURE.pack(*t, coefficients.order)
    else:
        numbers = np.concatenate(
            [
                coefficients.accelerometer.matrix.ravel(),
                coefficients.accelerometer.bias,
                coefficients.magnetometer.matrix.ravel(),
                coefficients.magnetometer.bias,
            ]
        )
        version, extra = LAYOUT_VERSION, b""
    if not np.all(np.isfinite(numbers)) or np.any(np.abs(numbers) > _F32_MAX):
        raise BlockError("coefficients contain values that are not finite REAL32 numbers")
    body = _HEADER.pack(
        MAGIC,
        version,
        len(extra) + 4 * len(numbers),
        _u32(sequence, "sequence number"),
        _u32(serial_number, "serial number"),
        _u32(written_unix_s, "time written"),
    ) + extra + struct.pack(f"<{len(numbers)}f", *numbers.tolist())
    return body + _CRC.pack(crc32(body))


def nominal_block(
    serial_number: int, acc_counts_per_g: float, mag_counts_per_ut: float, written_unix_s: int
) -> bytes:
    """The block of an uncalibrated probe: its nominal sensitivities (0x2100), no bias,
    sequence 0 (any real calibration supersedes it). What a rejected first calibration is
    replaced with, since the INC-3AM cannot erase a slot or deactivate a calibration."""
    if not (acc_counts_per_g > 0 and mag_counts_per_ut > 0):
        raise BlockError("nominal sensitivities must be positive")
    nominal = ProbeCoefficients(
        accelerometer=SensorCalibration(np.eye(3) / acc_counts_per_g, np.zeros(3), "g"),
        magnetometer=SensorCalibration(np.eye(3) / mag_counts_per_ut, np.zeros(3), "uT"),
        reference=ReferenceField(math.nan, None),
        method="nominal",
    )
    return encode_block(nominal, 0, serial_number, written_unix_s)


def with_sequence(data: bytes, sequence: int) -> bytes:
    """A valid block with another sequence number (its CRC recomputed)."""
    decode_block(data)
    body = data[:8] + struct.pack("<I", _u32(sequence, "sequence number")) + data[12:-4]
    return body + _CRC.pack(crc32(body))


def power_up_slot(slots: dict[int, bytes]) -> int | None:
    """The slot the INC-3AM activates at power-up, by the datasheet: the valid block with
    the highest sequence number; 0 if none is valid; None if two different valid blocks
    share the highest sequence (the datasheet does not say which wins)."""
    valid = {}
    for slot, data in slots.items():
        try:
            valid[slot] = decode_block(data).sequence
        except BlockError:
            continue
    if not valid:
        return 0
    best = max(valid.values())
    winners = [s for s, seq in valid.items() if seq == best]
    if len({bytes(slots[s]) for s in winners}) > 1:
        return None
    return min(winners)


def block_crc_field(data: bytes) -> int:
    """The CRC stored in a block's last four bytes (not checked)."""
    return _CRC.unpack_from(data, len(data) - 4)[0]


def largest_block(firmware: str) -> int:
    """0x2304 by the datasheet: 424 bytes from firmware 2.5 (layout 2), 120 before."""
    try:
        major, minor = (int(x) for x in firmware.split(".")[:2])
    except ValueError:
        return BLOCK_SIZE
    return MAX_BLOCK_SIZE if (major, minor) >= (2, 5) else BLOCK_SIZE


def block_size(data: bytes) -> int:
    """The size the header of ``data`` announces (``BLOCK_SIZE`` when it announces none of
    a known layout: an erased or garbled slot)."""
    if len(data) >= _HEADER.size + _TEMPERATURE.size and data[:4] == MAGIC:
        version = struct.unpack_from("<H", data, 4)[0]
        if version == LAYOUT_TEMPERATURE:
            order = data[_HEADER.size + 12]
            if order <= MAX_ORDER:
                return layout2_size(order)
    return BLOCK_SIZE


def decode_block(data: bytes) -> CalibrationBlock:
    """Decode and validate: size, magic, layout, payload length, CRC, finite numbers, and
    for layout 2 its order and temperature range."""
    data = bytes(data)
    if data == b"\xff" * len(data):
        raise BlockError("the slot is empty (erased)")
    if len(data) < BLOCK_SIZE:
        raise BlockError(f"a calibration block is at least {BLOCK_SIZE} bytes, got {len(data)}")
    magic, version, length, sequence, serial, written = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BlockError(f"magic is {magic!r}, expected {MAGIC!r}")
    if version not in (LAYOUT_VERSION, LAYOUT_TEMPERATURE):
        raise BlockError(
            f"layout version is {version}, expected {LAYOUT_VERSION} or {LAYOUT_TEMPERATURE}"
        )
    temperature, order, offset = None, 0, _HEADER.size
    if version == LAYOUT_TEMPERATURE:
        t0, lo, hi, order = _TEMPERATURE.unpack_from(data, _HEADER.size)
        if order > MAX_ORDER:
            raise BlockError(f"order is {order}, expected 0 … {MAX_ORDER}")
        low, high = TEMPERATURE_RANGE_C
        if not (low <= lo < hi <= high) or not math.isfinite(t0):
            raise BlockError(
                f"temperature range {lo:g} … {hi:g} °C (T0 {t0:g}): expected Tmin < Tmax "
                f"within {low:g} … {high:g} °C"
            )
        if data[_HEADER.size + 13 : _HEADER.size + 16] != b"\0\0\0":
            raise BlockError("reserved bytes are not 0")
        temperature, offset = (float(t0), float(lo), float(hi)), _HEADER.size + _TEMPERATURE.size
    size = BLOCK_SIZE if version == LAYOUT_VERSION else layout2_size(order)
    if len(data) != size:
        raise BlockError(f"a layout-{version} block of order {order} is {size} bytes, "
                         f"got {len(data)}")
    want = size - _HEADER.size - 4
    if length != want:
        raise BlockError(f"payload length is {length}, expected {want}")
    stored, computed = block_crc_field(data), crc32(data[:-4])
    if stored != computed:
        raise BlockError(f"CRC is 0x{stored:08X}, the bytes give 0x{computed:08X}")
    count = 24 * (order + 1)
    numbers = np.array(struct.unpack_from(f"<{count}f", data, offset), dtype=float)
    if not np.all(np.isfinite(numbers)):
        raise BlockError("the coefficients contain NaN or infinity")
    numbers.setflags(write=False)
    terms = numbers.reshape(order + 1, 24) if version == LAYOUT_TEMPERATURE else None
    return CalibrationBlock(
        sequence=sequence,
        serial_number=serial,
        written_unix_s=written,
        acc_matrix=numbers[0:9].reshape(3, 3),
        acc_bias=numbers[9:12],
        mag_matrix=numbers[12:21].reshape(3, 3),
        mag_bias=numbers[21:24],
        crc=stored,
        layout=version,
        temperature_c=temperature,
        terms=terms,
    )
