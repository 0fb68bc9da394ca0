"""The ASCII-9 line protocol, pure code shared by the driver and the simulator.

Every line, both ways, is ``$`` BODY ``*`` CK CR LF: BODY is comma-separated fields, the
first a word that names the line; CK is the XOR of BODY's bytes in two upper-case hex
digits (as NMEA 0183). A line with a bad checksum, without ``$`` or ``*``, or longer than
``MAX_LINE`` is dropped. See the package's README for the commands.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

MAX_LINE = 1024  # bytes, CR LF included; longer is garbage
NUMBERS = 24  # acc matrix (row-major), acc bias, mag matrix, mag bias
COUNTER_MODULO = 1 << 16


class LineError(ValueError):
    """Bytes that are not a valid line."""


def checksum(body: str) -> str:
    value = 0
    for byte in body.encode("ascii"):
        value ^= byte
    return f"{value:02X}"


def encode(*fields: object) -> bytes:
    body = ",".join(str(f) for f in fields)
    if any(c in body for c in "$*\r\n") or not body.isascii():
        raise LineError(f"a field holds a reserved character: {body!r}")
    return f"${body}*{checksum(body)}\r\n".encode("ascii")


def decode(line: bytes) -> list[str]:
    """The fields of one line (CR LF already stripped or not)."""
    try:
        text = line.decode("ascii").rstrip("\r\n")
    except UnicodeDecodeError:
        raise LineError("not ASCII") from None
    if not text.startswith("$") or len(text) < 4 or text[-3] != "*":
        raise LineError(f"not a $…*hh line: {text[:40]!r}")
    body, ck = text[1:-3], text[-2:]
    if checksum(body) != ck.upper():
        raise LineError(f"checksum {ck} does not match {checksum(body)}")
    return body.split(",")


class LineReader:
    """Splits a byte stream into lines at LF, dropping (and counting) invalid ones."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.bad_lines = 0

    def feed(self, data: bytes) -> list[list[str]]:
        out = []
        self._buffer += data
        while (end := self._buffer.find(b"\n")) >= 0:
            line, self._buffer = bytes(self._buffer[: end + 1]), self._buffer[end + 1 :]
            try:
                out.append(decode(line))
            except LineError:
                self.bad_lines += 1
        if len(self._buffer) > MAX_LINE:
            self._buffer.clear()
            self.bad_lines += 1
        return out


def number(value: float) -> str:
    """How a coefficient is written on the line and stored: 10 significant digits."""
    return f"{value:.10g}"


def calibration_fields(sequence: int, numbers: np.ndarray) -> list[str]:
    return [str(sequence), *(number(float(x)) for x in numbers)]


def calibration_crc(fields: list[str]) -> str:
    """CRC-32 (zlib) of the calibration's canonical text ``seq,n1,…,n24``, 8 hex digits."""
    return f"{zlib.crc32(','.join(fields).encode('ascii')) & 0xFFFF_FFFF:08X}"


@dataclass(frozen=True)
class Calibration:
    sequence: int
    numbers: tuple[float, ...]  # NUMBERS of them
    crc: str

    @classmethod
    def parse(cls, fields: list[str]) -> Calibration:
        """From ``seq, n1 … n24, crc`` (strings); ``LineError`` if not."""
        if len(fields) != NUMBERS + 2:
            raise LineError(f"a calibration has {NUMBERS + 2} fields, got {len(fields)}")
        try:
            sequence = int(fields[0])
            numbers = tuple(float(x) for x in fields[1:-1])
        except ValueError:
            raise LineError(f"a calibration field is not a number: {fields}") from None
        if sequence < 1 or not np.all(np.isfinite(numbers)):
            raise LineError("a calibration needs a sequence ≥ 1 and finite numbers")
        if calibration_crc(fields[:-1]) != fields[-1]:
            raise LineError(f"calibration CRC {fields[-1]} does not match its numbers")
        return cls(sequence, numbers, fields[-1])

    def fields(self) -> list[str]:
        return [*calibration_fields(self.sequence, np.array(self.numbers)), self.crc]

    def apply(self, acc: np.ndarray, mag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = np.array(self.numbers)
        g = n[0:9].reshape(3, 3) @ (acc - n[9:12])
        b = n[12:21].reshape(3, 3) @ (mag - n[21:24])
        return g, b


def make_calibration(sequence: int, numbers: np.ndarray) -> Calibration:
    fields = calibration_fields(sequence, numbers)
    return Calibration(sequence, tuple(float(x) for x in fields[1:]), calibration_crc(fields))

