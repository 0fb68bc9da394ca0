"""The 120-byte calibration block: hand-computed bytes, validation, round trips."""

import binascii
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib.model import ProbeCoefficients, ReferenceField, SensorCalibration
from rig.probe.block import BLOCK_SIZE, BlockError, crc32, decode_block, encode_block

F32_0 = "00 00 00 00"
F32_HALF = "00 00 00 3f"
F32_ONE = "00 00 80 3f"
F32_MINUS_TWO = "00 00 00 c0"
F32_QUARTER = "00 00 80 3e"
F32_TWO = "00 00 00 40"
F32_MINUS_ONE = "00 00 80 bf"


def coefficients(acc_matrix, acc_bias, mag_matrix, mag_bias, serial="PR-000123"):
    return ProbeCoefficients(
        SensorCalibration(acc_matrix, acc_bias, "g"),
        SensorCalibration(mag_matrix, mag_bias, "uT"),
        ReferenceField(58.0, 52.0),
        "two-stage",
        serial,
    )


SIMPLE = coefficients(np.eye(3) * 0.5, [1, -2, 0.25], np.eye(3) * 2, [0, 0, -1])


def diag(value):
    return " ".join([value, F32_0, F32_0, F32_0, value, F32_0, F32_0, F32_0, value])


HAND_COMPUTED = bytes.fromhex(
    " ".join(
        [
            "49 43 41 4c",  # "ICAL"
            "01 00",  # layout 1
            "60 00",  # payload 96
            "07 00 00 00",  # sequence 7
            "7b 00 00 00",  # serial 123
            "00 10 5e 5f",  # 1600000000 s
            diag(F32_HALF),
            F32_ONE,
            F32_MINUS_TWO,
            F32_QUARTER,
            diag(F32_TWO),
            F32_0,
            F32_0,
            F32_MINUS_ONE,
        ]
    )
)


def test_crc32_check_value():
    assert crc32(b"123456789") == 0xCBF43926


def test_encode_matches_hand_computed_bytes():
    block = encode_block(SIMPLE, sequence=7, serial_number=123, written_unix_s=1_600_000_000)
    assert len(block) == BLOCK_SIZE
    assert block[:116] == HAND_COMPUTED
    assert block[116:] == struct.pack("<I", binascii.crc32(HAND_COMPUTED))
    assert block[116:] == bytes.fromhex("66 ff 48 56")


def test_decode_hand_computed_block():
    block = decode_block(HAND_COMPUTED + struct.pack("<I", binascii.crc32(HAND_COMPUTED)))
    assert (block.sequence, block.serial_number, block.written_unix_s) == (7, 123, 1_600_000_000)
    assert np.array_equal(block.acc_matrix, np.eye(3) * 0.5)
    assert np.array_equal(block.acc_bias, [1, -2, 0.25])
    assert np.array_equal(block.mag_matrix, np.eye(3) * 2)
    assert np.array_equal(block.mag_bias, [0, 0, -1])
    assert block.crc == 0x5648FF66
    c = block.coefficients("PR-000123")
    assert c.serial == "PR-000123" and c.fit["sequence"] == 7
    assert np.isnan(c.reference.dip_deg)  # the block does not store the field


def _with(block: bytes, offset: int, new: bytes, fix_crc: bool = True) -> bytes:
    body = block[:offset] + new + block[offset + len(new) : 116]
    return body + struct.pack("<I", crc32(body)) if fix_crc else body + block[116:]


GOOD = encode_block(SIMPLE, 7, 123, 1_600_000_000)


@pytest.mark.parametrize(
    ("data", "problem"),
    [
        (GOOD[:-1], "120 bytes, got 119"),
        (GOOD + b"\x00", "120 bytes, got 121"),
        (b"\xff" * 120, "empty"),
        (_with(GOOD, 0, b"ICAX"), "magic"),
        (_with(GOOD, 4, b"\x02\x00"), "temperature range|layout-2"),
        (_with(GOOD, 6, b"\x5f\x00"), "payload length is 95"),
        (_with(GOOD, 20, b"\x00\x00\xc0\x7f"), "NaN"),
        (_with(GOOD, 30, b"\x01", fix_crc=False), "CRC"),
        (GOOD[:116] + bytes([GOOD[116] ^ 1]) + GOOD[117:], "CRC"),
    ],
)
def test_decode_refuses_invalid_blocks(data, problem):
    with pytest.raises(BlockError, match=problem):
        decode_block(data)


def test_encode_refuses_what_real32_cannot_hold():
    huge = coefficients(np.eye(3) * 1e39, [0, 0, 0], np.eye(3), [0, 0, 0])
    with pytest.raises(BlockError, match="REAL32"):
        encode_block(huge, 1, 123, 0)
    with pytest.raises(BlockError, match="sequence number"):
        encode_block(SIMPLE, 2**32, 123, 0)
    with pytest.raises(BlockError, match="serial number"):
        encode_block(SIMPLE, 1, -1, 0)


finite = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@given(
    st.lists(finite, min_size=24, max_size=24),
    st.integers(0, 2**32 - 1),
    st.integers(0, 999_999),
    st.integers(0, 2**32 - 1),
)
def test_round_trip_is_exact_for_real32_values(numbers, sequence, serial, written):
    a = np.array(numbers, dtype=float)
    # Keep the matrices invertible (SensorCalibration refuses singular ones).
    acc = a[0:9].reshape(3, 3) + np.eye(3) * 4e6
    mag = a[12:21].reshape(3, 3) + np.eye(3) * 4e6
    acc, mag = acc.astype(np.float32).astype(float), mag.astype(np.float32).astype(float)
    c = coefficients(acc, a[9:12], mag, a[21:24])
    block = decode_block(encode_block(c, sequence, serial, written))
    assert (block.sequence, block.serial_number, block.written_unix_s) == (
        sequence,
        serial,
        written,
    )
    assert np.array_equal(block.acc_matrix, acc) and np.array_equal(block.mag_matrix, mag)
    assert np.array_equal(block.acc_bias, a[9:12]) and np.array_equal(block.mag_bias, a[21:24])
