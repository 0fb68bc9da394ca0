"""The probe's error types: all ``DeviceError`` (exit 3), each saying what failed and where.

An invalid identity (a serial number that is not PR-nnnnnn, a device that is not an
INC-3AM) is not here: it is ``BadInput`` (exit 2), like any other untrusted input.
"""

from __future__ import annotations

from canopen.sdo.exceptions import SdoAbortedError

from rig.devices import Rollback
from rig.errors import DeviceError


def abort_meaning(code: int) -> str:
    """The CiA 301 meaning of an SDO abort code (both transports use these codes)."""
    return SdoAbortedError.CODES.get(code, "unknown abort code")


class ProbeError(DeviceError):
    """The probe did not do what was asked, or answered something that makes no sense."""


class ProbeTimeout(ProbeError):
    """No answer (or no samples) from the probe in time, retries included."""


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


class WriteBackError(ProbeError):
    """Writing a calibration failed at ``step``; ``rollback`` says what was put back (None:
    the failure came before anything could change)."""

    def __init__(self, step: str, problem: str, rollback: Rollback | None = None) -> None:
        self.step, self.problem, self.rollback = step, problem, rollback
        note = ""
        if rollback is not None:
            note = f"; {rollback.action}"
            if not rollback.ok:
                note += " — the previous calibration could NOT be confirmed, check the probe"
        super().__init__(f"calibration write-back failed at step '{step}': {problem}{note}")
