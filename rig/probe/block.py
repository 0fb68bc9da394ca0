"""The 120-byte calibration block of the INC-3AM EEPROM slots (little-endian).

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

The numbers are the ``matrix`` and ``bias`` of ``coefficients.json``
(``calibrated = matrix · (raw − bias)``). Pure functions; the probe driver and the
simulated probe's firmware share them.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.model import ProbeCoefficients, ReferenceField, SensorCalibration

BLOCK_SIZE = 120
MAGIC = b"ICAL"
LAYOUT_VERSION = 1
PAYLOAD_SIZE = 96
_HEADER = struct.Struct("<4sHHIII")  # magic, version, payload length, sequence, serial, time
_PAYLOAD = struct.Struct("<24f")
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

    def coefficients(self, serial: str | None, source: str = "probe EEPROM") -> ProbeCoefficients:
        """As coefficients. The block stores no reference field: its dip is NaN (unknown)."""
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
            },
        )


def _u32(value: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _U32_MAX:
        raise BlockError(f"{what}: {value!r} does not fit in an unsigned 32-bit field")
    return value


def encode_block(
    coefficients: ProbeCoefficients, sequence: int, serial_number: int, written_unix_s: int
) -> bytes:
    """The block for ``coefficients``; refuses numbers that REAL32 cannot hold."""
    numbers = np.concatenate(
        [
            coefficients.accelerometer.matrix.ravel(),
            coefficients.accelerometer.bias,
            coefficients.magnetometer.matrix.ravel(),
            coefficients.magnetometer.bias,
        ]
    )
    if not np.all(np.isfinite(numbers)) or np.any(np.abs(numbers) > _F32_MAX):
        raise BlockError("coefficients contain values that are not finite REAL32 numbers")
    body = _HEADER.pack(
        MAGIC,
        LAYOUT_VERSION,
        PAYLOAD_SIZE,
        _u32(sequence, "sequence number"),
        _u32(serial_number, "serial number"),
        _u32(written_unix_s, "time written"),
    ) + _PAYLOAD.pack(*numbers.tolist())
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
    return _CRC.unpack_from(data, BLOCK_SIZE - 4)[0]


def decode_block(data: bytes) -> CalibrationBlock:
    """Decode and validate: size, magic, layout, payload length, CRC, finite numbers."""
    data = bytes(data)
    if len(data) != BLOCK_SIZE:
        raise BlockError(f"a calibration block is {BLOCK_SIZE} bytes, got {len(data)}")
    if data == b"\xff" * BLOCK_SIZE:
        raise BlockError("the slot is empty (erased)")
    magic, version, length, sequence, serial, written = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BlockError(f"magic is {magic!r}, expected {MAGIC!r}")
    if version != LAYOUT_VERSION:
        raise BlockError(f"layout version is {version}, expected {LAYOUT_VERSION}")
    if length != PAYLOAD_SIZE:
        raise BlockError(f"payload length is {length}, expected {PAYLOAD_SIZE}")
    stored, computed = block_crc_field(data), crc32(data[: BLOCK_SIZE - 4])
    if stored != computed:
        raise BlockError(f"CRC is 0x{stored:08X}, the bytes give 0x{computed:08X}")
    numbers = np.array(_PAYLOAD.unpack_from(data, _HEADER.size), dtype=float)
    if not np.all(np.isfinite(numbers)):
        raise BlockError("the coefficients contain NaN or infinity")
    numbers.setflags(write=False)
    return CalibrationBlock(
        sequence=sequence,
        serial_number=serial,
        written_unix_s=written,
        acc_matrix=numbers[0:9].reshape(3, 3),
        acc_bias=numbers[9:12],
        mag_matrix=numbers[12:21].reshape(3, 3),
        mag_bias=numbers[21:24],
        crc=stored,
    )
