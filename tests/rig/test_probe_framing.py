"""The serial framing: COBS, CRC-16/CCITT-FALSE, frames and resynchronisation."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rig.probe import framing as fr


def crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE by its definition: poly 0x1021, init 0xFFFF, MSB first."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def test_crc16_check_value():
    assert fr.crc16_ccitt_false(b"123456789") == 0x29B1 == crc16_bitwise(b"123456789")


@given(st.binary(max_size=300))
def test_crc16_agrees_with_its_definition(data):
    assert fr.crc16_ccitt_false(data) == crc16_bitwise(data)


# The examples of Cheshire & Baker's COBS as usually published.
COBS_VECTORS = [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
]


@pytest.mark.parametrize(("raw", "encoded"), COBS_VECTORS)
def test_cobs_vectors(raw, encoded):
    assert fr.cobs_encode(raw) == encoded
    assert fr.cobs_decode(encoded) == raw


@given(st.binary(max_size=700))
def test_cobs_round_trip_has_no_zero(data):
    encoded = fr.cobs_encode(data)
    assert 0 not in encoded
    assert fr.cobs_decode(encoded) == data


def test_read_request_bytes():
    """READ 0x1018:04, sequence 1: body 01 01 18 10 04, CRC over it, COBS, delimiter."""
    body = bytes([0x01, 0x01, 0x18, 0x10, 0x04])
    crc = crc16_bitwise(body).to_bytes(2, "little")
    expected = bytes([len(body) + 3]) + body + crc + b"\x00"  # no zero inside: one block
    assert fr.encode_frame(fr.Frame(fr.READ, 1, bytes.fromhex("18 10 04"))) == expected


def test_frame_with_zero_bytes_is_stuffed():
    frame = fr.Frame(fr.READ_OK, 2, bytes.fromhex("00 20 00 64 00"))  # 0x2000:00 = 100
    encoded = fr.encode_frame(frame)
    assert encoded.count(0) == 1 and encoded.endswith(b"\x00")
    assert fr.decode_frame(encoded[:-1]) == frame


@given(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=130))
def test_frame_round_trip(ftype, seq, payload):
    frame = fr.Frame(ftype, seq, payload)
    reader = fr.FrameReader()
    assert reader.feed(fr.encode_frame(frame)) == [frame]
    assert reader.bad_frames == 0


def test_reader_resynchronises_after_garbage_and_split_frames():
    a = fr.Frame(fr.READ_OK, 3, b"\x01\x02")
    b = fr.Frame(fr.SAMPLE, 0, bytes(16))
    wire = b"\x13\x37garbage\x00" + fr.encode_frame(a) + fr.encode_frame(b)
    reader = fr.FrameReader()
    frames = []
    for i in range(0, len(wire), 5):  # arriving in small pieces
        frames += reader.feed(wire[i : i + 5])
    assert frames == [a, b]
    assert reader.bad_frames == 1


def test_reader_drops_bad_crc_and_keeps_the_next_frame():
    good = fr.encode_frame(fr.Frame(fr.WRITE_OK, 9, b"\x02\x23\x00"))
    bad = bytearray(good)
    bad[3] ^= 0x40
    reader = fr.FrameReader()
    assert reader.feed(bytes(bad) + good) == [fr.Frame(fr.WRITE_OK, 9, b"\x02\x23\x00")]
    assert reader.bad_frames == 1


def test_reader_drops_endless_garbage_without_growing():
    reader = fr.FrameReader()
    assert reader.feed(b"\x55" * 5000) == []
    frame = fr.Frame(fr.STREAM_OK, 4, b"\x01")
    assert reader.feed(b"\x00" + fr.encode_frame(frame)) == [frame]
    assert reader.bad_frames == 1


@pytest.mark.parametrize(
    ("encoded", "problem"),
    [
        (b"\x05\x01\x02", "runs past the end"),
        (fr.cobs_encode(b"\x01\x02\x03"), "shorter than 4"),
        (fr.cobs_encode(b"\x01\x02\x03\x04"), "CRC"),
    ],
)
def test_decode_frame_errors(encoded, problem):
    with pytest.raises(fr.FrameError, match=problem):
        fr.decode_frame(encoded)
