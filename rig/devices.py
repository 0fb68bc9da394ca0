"""What the procedures need from the hardware, as small typed protocols.

A real device driver and a simulated one are interchangeable behind these (as ophyd's
Movable/Readable): the procedures and the runner only ever see ``Stand`` and ``Probe``.
The records they return are plain frozen dataclasses.
"""

from __future__ import annotations

import threading
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from calib.frames import Pose
from calib.model import SERIAL_PATTERN, ProbeCoefficients
from calib.tour import StandKinematics
from rig.errors import BadInput

# ---------------------------------------------------------------- the stand (Movable)


@dataclass(frozen=True)
class AxisStatus:
    name: str  # "azimuth", "inclination", "toolface"
    position_deg: float
    ready: bool
    moving: bool
    in_position: bool
    homed: bool
    alarm_code: int  # 0 none
    alarm: str  # the code's meaning on this stand, "" if none
    limit_pos: bool
    limit_neg: bool
    estop: bool


@dataclass(frozen=True)
class StandStatus:
    firmware: str  # "major.minor"
    ready: bool
    moving: bool
    alarm: bool
    estop: bool
    axes: tuple[AxisStatus, ...]


@dataclass(frozen=True)
class MoveReport:
    """How the last move went, in clock time."""

    travel_s: float  # from the start command until the stand was seen at rest
    in_position_s: float  # then until every axis was seen in position
    requests: int  # Modbus requests it took (before, during and after; retries included)


class Stand(Protocol):
    last_move: MoveReport | None  # the last move_to that reached its pose

    def check_travel(self, pose: Pose) -> None:
        """Raise ``PoseOutsideTravel`` (a BadInput) if the stand cannot reach ``pose``."""

    def home(self, cancel: threading.Event | None = None) -> None:
        """Home all axes and wait until they are homed."""

    def move_to(self, pose: Pose, cancel: threading.Event | None = None) -> Pose:
        """Start all axes together, wait until in position; return the read-back pose.

        If ``cancel`` is set while moving, the stand is stopped and ``Aborted`` raised.
        """

    def read_pose(self) -> Pose: ...

    def status(self) -> StandStatus: ...

    def kinematics(self) -> StandKinematics:
        """The axes' speed, acceleration and in-position settings and travel, for tours."""

    def stop(self) -> None:
        """Decelerate all axes to a stop (safe to call at any time, also when idle)."""

    def emergency_stop(self) -> None: ...

    def reset_alarms(self) -> None: ...

    def close(self) -> None: ...


# ---------------------------------------------------------------- the probe (Readable)



def validate_serial(text: str, source: str = "serial number") -> str:
    """A probe serial as printed on the housing, ``PR-nnnnnn``; anything else is refused.

    Serials become part of record paths, so this is the only gate they pass through.
    """
    if not isinstance(text, str) or not SERIAL_PATTERN.fullmatch(text):
        raise BadInput(f"{source}: {text!r} is not a probe serial number of the form PR-nnnnnn")
    return text


class SerialUnreadable(BadInput):
    """The probe answers, but its serial number is not a valid PR-nnnnnn."""


def serial_from_number(number: int, source: str = "probe 0x1018:04") -> str:
    """Format the probe's numeric serial (0x1018:04) as PR-nnnnnn, refusing out-of-range ones."""
    if not isinstance(number, int) or not 0 <= number <= 999_999:
        raise SerialUnreadable(
            f"{source}: serial number {number!r} is outside 0 … 999999 (PR-nnnnnn)"
        )
    return f"PR-{number:06d}"


@dataclass(frozen=True)
class ProbeIdentity:
    serial: str  # validated PR-nnnnnn
    device_name: str
    firmware: str
    device_type: int
    vendor_id: int
    product_code: int
    revision: int
    acc_counts_per_g: int
    mag_counts_per_ut: int


@dataclass(frozen=True, eq=False)
class SampleBlock:
    """The whole samples of consecutive sample periods, in raw counts (a period whose
    sample was lost has none: ``dropped`` counts them)."""

    counter: NDArray[np.int64]  # the probe's sample counter, unwrapped (monotonic)
    acc: NDArray[np.float64]  # (n, 3) counts
    mag: NDArray[np.float64]  # (n, 3) counts
    temperature_c: NDArray[np.float64]  # (n,)
    host_time_s: NDArray[np.float64]  # (n,) station clock at reception
    dropped: int  # sample periods of the block whose sample did not arrive

    def __len__(self) -> int:
        return len(self.counter)


@dataclass(frozen=True)
class ActiveCalibration:
    slot: int  # 0 none, 1 A, 2 B
    crc: int  # CRC32 of the active block, 0 if none
    sequence: int  # the active block's sequence number, 0 if none
    coefficients: ProbeCoefficients | None  # decoded from the active block


@dataclass(frozen=True)
class WriteReport:
    slot: int
    sequence: int
    crc: int
    previous_slot: int
    previous_crc: int
    check_gravity_g: tuple[float, float, float]  # 0x2001 afterwards, for one raw sample
    check_field_ut: tuple[float, float, float]
    check_counter: int  # that sample's counter (0x2000:08)


@dataclass(frozen=True)
class Rollback:
    """What a failed calibration write left on the probe, after putting things back.

    ``ok``: the previous calibration (or, on a probe that had none, the nominal block
    that stands for it) is active now AND is what the probe activates at its next
    power-up. ``changed``: the failed write had changed the EEPROM or the active slot.
    ``active_slot``/``active_crc``: what the probe reported afterwards (None: unreadable).
    """

    ok: bool
    changed: bool
    action: str  # what was done, in words
    active_slot: int | None = None
    active_crc: int | None = None


class SampleStream(Protocol):
    def read(self, n: int, timeout_s: float | None = None) -> SampleBlock:
        """The samples of the next ``n`` sample periods (raises ProbeError on timeout)."""


class Probe(Protocol):
    sample_rate_hz: int  # of its stream

    def identify(self, label_serial: str | None = None) -> ProbeIdentity:
        """The probe's identity; ``label_serial`` (validated) stands in for a serial number
        the probe cannot give (``SerialUnreadable`` without it)."""

    def stream(self) -> AbstractContextManager[SampleStream]:
        """Start streaming; the context's exit stops it."""

    def capture(self, n_samples: int) -> SampleBlock:
        """Start streaming, take ``n_samples`` whole samples, stop."""

    def read_active_calibration(self) -> ActiveCalibration: ...

    def write_calibration(self, coefficients: ProbeCoefficients) -> WriteReport:
        """Write to the inactive slot, read back, activate, confirm; see the probe datasheet."""

    def close(self) -> None: ...
