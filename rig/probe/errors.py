"""The probe's error types: all ``DeviceError`` (exit 3), each saying what failed and where.

An invalid identity (a serial number that is not PR-nnnnnn, a device that is not an
INC-3AM) is not here: it is ``BadInput`` (exit 2), like any other untrusted input.
"""

from __future__ import annotations

from canopen.sdo.exceptions import SdoAbortedError

from rig.devices import CalibrationMisapplied, ProbeError, ProbeTimeout, WriteBackError

__all__ = [
    "CalibrationMisapplied", "ProbeError", "ProbeRebooted", "ProbeTimeout", "SdoAbort",
    "WriteBackError", "abort_meaning",
]


def abort_meaning(code: int) -> str:
    """The CiA 301 meaning of an SDO abort code (both transports use these codes)."""
    return SdoAbortedError.CODES.get(code, "unknown abort code")


class ProbeRebooted(ProbeError):
    """The probe rebooted (boot-up message) while the station relied on its state."""


class SdoAbort(ProbeError):
    """The probe refused a request with an SDO abort code (an ERROR frame on serial)."""

    def __init__(self, index: int, subindex: int, code: int, context: str = "") -> None:
        self.index, self.subindex, self.code = index, subindex, code
        self.meaning = abort_meaning(code)
        what = f"{context}: " if context else ""
        super().__init__(
            f"{what}probe refused 0x{index:04X}:{subindex:02X} with abort code "
            f"0x{code:08X} ({self.meaning})"
        )
