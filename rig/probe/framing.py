"""The INC-3AM serial framing: COBS frames ending in 0x00, CRC-16/CCITT-FALSE.

A decoded frame is ``type (u8) · sequence (u8) · payload · CRC-16 (u16 LE)`` with the
CRC over type + sequence + payload. Frames with a bad CRC or bad COBS are dropped and
the receiver resynchronises at the next 0x00. Pure code, shared by the station's serial
transport and the simulated probe.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

READ = 0x01
READ_OK = 0x81
WRITE = 0x02
WRITE_OK = 0x82
STREAM = 0x03
STREAM_OK = 0x83
SAMPLE = 0x10
ERROR = 0xFF

TYPE_NAMES = {
    READ: "READ",
    READ_OK: "READ_OK",
    WRITE: "WRITE",
    WRITE_OK: "WRITE_OK",
    STREAM: "STREAM",
    STREAM_OK: "STREAM_OK",
    SAMPLE: "SAMPLE",
    ERROR: "ERROR",
}

OBJECT_REF = struct.Struct("<HB")  # index, sub: the head of READ/WRITE/…_OK/ERROR payloads
ABORT_CODE = struct.Struct("<I")
SAMPLE_PAYLOAD = struct.Struct("<H7h")  # counter, acc x y z, mag x y z, temperature
_CRC = struct.Struct("<H")
MIN_FRAME = 4  # type, sequence, CRC
MAX_ENCODED = 512  # longer than any INC-3AM frame: garbage, resynchronise


class FrameError(ValueError):
    """Bytes between two delimiters that are not a valid frame."""


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection): ``b"123456789"`` →
    0x29B1. The standard library's ``crc_hqx`` is exactly this with init 0xFFFF."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing (canonical form): the result holds no 0x00."""
    out = bytearray()
    chunks = bytes(data).split(b"\x00")
    for i, chunk in enumerate(chunks):
        while len(chunk) >= 254:  # a full block: code 0xFF, no zero implied after it
            out.append(0xFF)
            out += chunk[:254]
            chunk = chunk[254:]
            if not chunk and i == len(chunks) - 1:
                return bytes(out)  # a full block that ends the data needs no final code
        out.append(len(chunk) + 1)
        out += chunk
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError(f"COBS: zero byte at offset {i}")
        end = i + code
        if end > n:
            raise FrameError(f"COBS: block at offset {i} runs past the end of the frame")
        chunk = data[i + 1 : end]
        if 0 in chunk:
            raise FrameError("COBS: zero byte inside a block")
        out += chunk
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


@dataclass(frozen=True)
class Frame:
    type: int
    seq: int
    payload: bytes = b""

    def __str__(self) -> str:
        name = TYPE_NAMES.get(self.type, f"0x{self.type:02X}")
        return f"{name} seq {self.seq} [{self.payload.hex(' ')}]"


def encode_frame(frame: Frame) -> bytes:
    """The bytes on the line: COBS(type, seq, payload, CRC) followed by 0x00."""
    body = bytes((frame.type, frame.seq)) + frame.payload
    return cobs_encode(body + _CRC.pack(crc16_ccitt_false(body))) + b"\x00"


def decode_frame(encoded: bytes) -> Frame:
    """One frame from the bytes between two delimiters (without the 0x00)."""
    raw = cobs_decode(encoded)
    if len(raw) < MIN_FRAME:
        raise FrameError(f"frame of {len(raw)} bytes is shorter than {MIN_FRAME}")
    body, (crc,) = raw[:-2], _CRC.unpack(raw[-2:])
    if crc != crc16_ccitt_false(body):
        raise FrameError(f"CRC 0x{crc:04X} does not match the frame")
    return Frame(body[0], body[1], bytes(body[2:]))


class FrameReader:
    """Turns a byte stream into frames, dropping (and counting) anything invalid."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._overlong = False
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[Frame]:
        frames: list[Frame] = []
        start = 0
        while True:
            end = data.find(0, start)
            self._append(data[start:] if end < 0 else data[start:end])
            if end < 0:
                return frames
            frames += self._close()
            start = end + 1

    def _append(self, piece: bytes) -> None:
        if self._overlong:
            return
        self._buffer += piece
        if len(self._buffer) > MAX_ENCODED:  # no delimiter for too long: garbage
            self._overlong = True
            self._buffer.clear()

    def _close(self) -> list[Frame]:
        encoded, overlong = bytes(self._buffer), self._overlong
        self._buffer.clear()
        self._overlong = False
        if overlong:
            self.bad_frames += 1
            return []
        if not encoded:
            return []  # back-to-back delimiters: idle line or resynchronisation
        try:
            return [decode_frame(encoded)]
        except FrameError:
            self.bad_frames += 1
            return []
