"""What the procedures need from the hardware, as small typed protocols: the contract a
driver implements (the driver author's reference).

A real device driver and a simulated one are interchangeable behind these (as ophyd's
Movable/Readable): the procedures and the runner only ever see ``Stand`` and ``Probe``.
The records they return are plain frozen dataclasses. A driver is a plugin (``rig.drivers``:
entry points ``rig.probes`` / ``rig.stands``); ``rig devices conform`` checks a driver
against the clauses below, each by its number (P1 …, S1 …).

General rules, for every method of both protocols:

- **Errors.** A device that does not answer, answers nonsense or fails what was asked
  raises a ``DeviceError`` (exit 3; ``ProbeError`` / ``ProbeTimeout`` / ``WriteBackError``
  for probes, ``rig.stand.errors.StandError`` for stands) whose message says what failed
  and where (the endpoint). Untrusted input — a pose outside travel, an identity that is not
  valid, coefficients for another probe — raises ``BadInput`` (exit 2) before anything is
  sent. ``Aborted`` (exit 4) only on cancel. Nothing else escapes (no ``OSError``,
  ``TimeoutError``, ``KeyError``, library exceptions), and no method answers ``None`` for
  a record: the station maps these three kinds to exit codes and records. The station
  holds every driver behind ``rig.boundary``, which turns anything else a driver raises or
  returns into a ``DeviceError`` naming the driver and the method (exit 3, a record, never
  a traceback); the kit (P4) fails such a driver.
- **Time.** Every wait is bounded. Waits on the device (polling, sample windows, settle
  timeouts) are measured on the station's ``Clock`` given to the driver (virtual on the
  simulated bench: use ``clock.sleep``/``clock.wait_for``, never ``time.sleep``); request
  timeouts on the wire may be wall time.
- **Threads.** The station calls a device from one thread at a time (the daemon holds a
  lock), except ``Stand.stop``/``emergency_stop`` which may come from any thread at any
  time, and ``Probe.close`` while ``present`` waits (the daemon stopping): ``present``
  then answers False, at once where it can. A driver's own receiving threads are its
  business, and ``close`` ends them.
- **close.** Always safe: idempotent, after any error, while streaming or moving, with the
  device gone. Afterwards the driver holds nothing: its port, socket or bus is closed and
  its threads have ended (the kit checks the process's file descriptors and threads).

What the station does with each answer:

- ``Probe.identify``: the serial names the run's records and is checked against the run's
  expected serial; it is read twice at identify and again right before the write, and
  must be the same each time (P12). The nominal sensitivities are what the fit checks the
  sensors against (and what the conformance kit reads counts through); the rest is
  recorded.
- ``Probe.stream`` / ``SampleStream.read``: each window's samples are averaged into one
  capture row (counts); ``dropped`` against ``capture.max_drop_fraction`` and the
  stillness of the window's two halves decide whether the pose is captured again; the
  temperature goes into the row (a temperature calibration fits against it). The
  boundary refuses (a ``ProbeError``) a window with counts outside
  ``capabilities.counts_range``, a temperature outside ``TEMPERATURE_RANGE_C``, counters
  that do not increase, or a sample received before its stream was started (stale).
- ``Probe.read_active_calibration``: recorded in the identify step, and read again when an
  interrupted run's probe comes back, to say what it holds.
- ``Probe.write_calibration``: its ``WriteReport`` is the write step's record (slot named
  by ``capabilities.slot_name``); a ``WriteBackError``'s ``Rollback`` is recorded too, and
  the run ends as a device error — what the probe holds afterwards is what the station
  reads itself over a fresh connection, not the driver's account.
- The as-left check after every write (``procedures.write``) never takes the driver's
  word: with ``capabilities.calibrated_output`` the probe's own calibrated output at poses
  of the tour is judged against gravity, the reference field and the stand's pose (the
  verification limits) and against this run's coefficients applied to the same samples'
  raw counts; without it the active block is read again over a fresh connection, after a
  ``reset`` where ``capabilities.reset``. A mismatch is ``undo_write`` and a FAIL: the
  unit does not apply what was written.
- ``Stand.move_to``: the returned read-back is the pose of the capture row (the window's
  ``read_pose`` after it checks that nothing moved); ``last_move`` is the cycle-time
  account; ``kinematics`` plans the tour; ``check_travel`` vets a pose set before the first
  move; ``status`` is what ``rig devices check`` and the daemon's health check show;
  ``stop`` ends every teardown.
- Any ``DeviceError`` ends the run with exit 3 and the error's text as its reason;
  ``BadInput`` with exit 2, nothing changed; ``Aborted`` with exit 4.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from calib.serial import SERIAL_PATTERN
from rig.errors import BadInput, DeviceError, quoted

if TYPE_CHECKING:  # only named here: importing the contract loads no numerics
    import numpy as np
    from numpy.typing import NDArray

    from calib.frames import Pose
    from calib.model import ProbeCoefficients
    from calib.thermal import ThermalCoefficients
    from calib.tour import StandKinematics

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
    """The calibration stand. Angles are degrees, in the stand's axes as ``calib.frames``
    defines them (azimuth and toolface wrap at 360°, inclination 0° vertical, +90°
    horizontal). The station moves it pose by pose and captures at rest."""

    last_move: MoveReport | None  # the last move_to that reached its pose (None: none yet)

    def check_travel(self, pose: Pose) -> None:
        """Raise ``PoseOutsideTravel`` (a BadInput) if the stand cannot reach ``pose``;
        nothing moves. (S3) The station checks a whole pose set before the first move."""

    def home(self, cancel: threading.Event | None = None) -> None:
        """Home all axes and wait until they are homed (bounded: a homing that does not end
        raises). ``cancel`` as for ``move_to``."""

    def move_to(self, pose: Pose, cancel: threading.Event | None = None) -> Pose:
        """Start all axes together, wait until every axis is in position and at rest;
        return the read-back pose (degrees, within the in-position window of ``pose``: S1).

        (S2) If ``cancel`` is set while moving, the stand is stopped and ``Aborted`` raised
        within one poll interval plus the stop's deceleration (clock time). An alarm,
        e-stop or a move that overruns its time raises a ``StandError`` after stopping.
        The station captures right after it returns: the probe must be where it says.
        """

    def read_pose(self) -> Pose:
        """Where the encoders are now, degrees (S1)."""

    def status(self) -> StandStatus: ...

    def kinematics(self) -> StandKinematics:
        """The axes' speed, acceleration and in-position settings and travel, for tours."""

    def stop(self) -> None:
        """Decelerate all axes to a stop (safe to call at any time, also when idle, from
        any thread). The station calls it on every teardown before ``close``."""

    def emergency_stop(self) -> None: ...

    def reset_alarms(self) -> None: ...

    def close(self) -> None:
        """Release the connection (S5; see the module's rules for ``close``)."""


# ---------------------------------------------------------------- the probe (Readable)

class ProbeError(DeviceError):
    """The probe did not do what was asked, or answered something that makes no sense."""


class CalibrationMisapplied(ProbeError):
    """The probe's own calibrated output contradicts the block it holds and has activated:
    its firmware misapplies the calibration — the unit's fault, not the station's."""


class ProbeTimeout(ProbeError):
    """No answer (or no samples) from the probe in time, retries included."""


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


# The coefficient layouts a probe can hold (``ProbeCapabilities.layouts``): "constant" is
# ``calibrated = matrix · (raw − bias)``; "temperature-polynomial" adds the bias's and the
# scale's dependence on temperature (rig.probe.block layout 2).
LAYOUT_CONSTANT = "constant"
LAYOUT_TEMPERATURE_POLYNOMIAL = "temperature-polynomial"
LAYOUTS = (LAYOUT_CONSTANT, LAYOUT_TEMPERATURE_POLYNOMIAL)


# What a probe's raw outputs span when its driver declares nothing else: INTEGER16 counts
# (the INC-3AM's 0x2000, the ASCII-9's lines). A reading at either end is saturated.
INTEGER16_RANGE = (-32768, 32767)
# A probe's temperature in °C, as every driver reports it (``SampleBlock.temperature_c``):
# a reading outside this range is no probe's temperature — kelvin, 0.01 °C counts, an
# unconnected sensor — and is refused at the boundary and by the kit (P9).
TEMPERATURE_RANGE_C = (-55.0, 200.0)


@dataclass(frozen=True)
class ProbeCapabilities:
    """What a probe family is and can hold, from its driver (no I/O)."""

    model: str  # "INC-3AM"
    layouts: tuple[str, ...]  # the coefficient layouts write_calibration can store (LAYOUTS)
    slots: Mapping[int, str]  # the names of ActiveCalibration.slot's values: {0: "none", …}
    # the raw counts' range (P1): what the fit and the captures take as saturation
    counts_range: tuple[int, int] = INTEGER16_RANGE
    # the sample counter counts 0 … counter_modulo − 1, then wraps (P8): the driver unwraps
    counter_modulo: int = 1 << 16
    # Probe.calibrated_output exists: the probe reports its own calibrated output (P10)
    calibrated_output: bool = False
    reset: bool = False  # Probe.reset exists: the probe can be restarted from the host

    def slot_name(self, slot: int) -> str:
        return self.slots.get(slot, str(slot))


def validate_serial(text: str, source: str = "serial number") -> str:
    """A probe serial as printed on the housing, ``PR-nnnnnn``; anything else is refused.

    Serials become part of record paths, so this is the only gate they pass through.
    """
    if not isinstance(text, str) or not SERIAL_PATTERN.fullmatch(text):
        raise BadInput(
            f"{source}: {quoted(text)} is not a probe serial number of the form PR-nnnnnn")
    return text


class SerialUnreadable(BadInput):
    """The probe answers, but its serial number is not a valid PR-nnnnnn."""


def serial_from_number(number: int, source: str = "probe 0x1018:04") -> str:
    """Format the probe's numeric serial (0x1018:04) as PR-nnnnnn, refusing out-of-range ones."""
    if not isinstance(number, int) or not 0 <= number <= 999_999:
        raise SerialUnreadable(
            f"{source}: serial number {quoted(number)} is outside 0 … 999999 (PR-nnnnnn)"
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


@dataclass(frozen=True, eq=False)
class CalibratedBlock:
    """Samples as the probe itself calibrates them (``Probe.calibrated_output``): each one's
    raw counts beside the probe's own output for that very sample."""

    counter: NDArray[np.int64]  # (n,) each sample's counter as the probe sent it
    acc: NDArray[np.float64]  # (n, 3) raw counts
    mag: NDArray[np.float64]  # (n, 3) raw counts
    temperature_c: NDArray[np.float64]  # (n,) °C; NaN where the probe does not say
    gravity_g: NDArray[np.float64]  # (n, 3) the probe's calibrated gravity, g
    field_ut: NDArray[np.float64]  # (n, 3) the probe's calibrated field, µT

    def __len__(self) -> int:
        return len(self.counter)


@dataclass(frozen=True)
class ActiveCalibration:
    slot: int  # 0 none, 1 A, 2 B
    crc: int  # CRC32 of the active block, 0 if none
    sequence: int  # the active block's sequence number, 0 if none
    coefficients: ProbeCoefficients | None  # decoded from the active block (layout 2: at T0)
    thermal: ThermalCoefficients | None = None  # a layout-2 block: its polynomials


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
        """The samples of the next ``n`` sample periods after the previous read (P2):
        ``counter`` consecutive but for the periods lost (``dropped``), never a sample
        taken before the stream started or before the previous window ended. Returns
        after about ``n / sample_rate_hz`` of clock time; raises ``ProbeTimeout`` when the
        samples do not come within ``timeout_s`` (default: their own time and a margin) —
        this bound is how a capture is cancelled (P3: the runner checks its cancel between
        windows, so a read must never wait unbounded). ``BadInput`` for ``n < 1``.

        Fresh after a move (P7): the stream's first window holds only samples taken after
        the stream was started — the station starts it once the stand is in position — so
        nothing of the previous pose; ``host_time_s`` is the station clock at reception
        (never before the stream started). Counters (P8) are the probe's, unwrapped across
        its ``capabilities.counter_modulo``: a window past a wrap is as consecutive as any.
        Temperature (P9) in °C, within ``TEMPERATURE_RANGE_C``."""


class Probe(Protocol):
    """The probe under calibration (or the master probe).

    Units and frames (P1): ``SampleBlock.acc`` and ``mag`` are raw counts in the PROBE's
    sensor frame (x, y along the housing, z along its axis, pointing down-hole), with
    ``identity.acc_counts_per_g`` and ``mag_counts_per_ut`` the nominal sensitivities, so
    that a level probe (stand at inclination 0) reads about +1 g on z, and the field's
    magnitude is the site's total field. The fit, the verification and the write-back all
    rest on this: counts that are not counts (mg, g), or a flipped axis, calibrate wrong.
    They are the counts the probe's own calibration applies to (P10), and the
    sensitivities the device's: a driver that rescales its counts (a magnetometer in
    0.1 µT or nT, its sensitivity reported to match) is self-consistent to every reading
    and yet makes coefficients the probe applies wrong — the kit writes a calibration and
    reads the probe's own output against gravity and the field to find it. Every count is
    within ``capabilities.counts_range`` (at its ends: saturated).
    """

    sample_rate_hz: int  # of its stream, Hz
    capabilities: ProbeCapabilities

    def identify(self, label_serial: str | None = None) -> ProbeIdentity:
        """The probe's identity, its serial validated (``validate_serial``): the serial
        names the records, so an invalid one is ``SerialUnreadable`` (a BadInput);
        ``label_serial`` (validated) then stands in for it. A device of another family is
        ``BadInput``. No probe: ``ProbeTimeout`` (P4)."""

    def stream(self) -> AbstractContextManager[SampleStream]:
        """Start streaming; the context's exit stops it (also on an exception). One stream
        at a time: a second is ``ProbeError``."""

    def capture(self, n_samples: int) -> SampleBlock:
        """Start streaming, take the samples of ``n_samples`` periods, stop."""

    def read_active_calibration(self) -> ActiveCalibration:
        """What the probe applies now, decoded (``slot`` 0 and ``coefficients`` None: no
        calibration). A stored calibration that does not decode is ``ProbeError``."""

    def accepts_layout(self, layout: str) -> bool:
        """Whether the probe at hand (its firmware, not only its family) can store
        coefficients of ``layout`` (one of ``capabilities.layouts``)."""

    def write_calibration(
        self, coefficients: ProbeCoefficients | ThermalCoefficients
    ) -> WriteReport:
        """Store ``coefficients`` and make them the active calibration, read back byte for
        byte and confirmed (P5). Refused with ``BadInput`` before anything is written when
        they are for another serial or cannot be stored (e.g. a layout not in
        ``capabilities.layouts``). A failure after the first byte is written is rolled
        back — the previous calibration active now and after a power-up — and raised as
        ``WriteBackError`` with its ``Rollback``. The station writes only coefficients
        that passed verification in the same run, inside a section Ctrl-C cannot cut.
        A layout it claims (``capabilities.layouts``, ``accepts_layout``) is stored as that
        layout: read back, the active calibration is of that layout (P11)."""

    def calibrated_output(self, n_samples: int) -> CalibratedBlock:
        """(P10) Only where ``capabilities.calibrated_output``: ``n_samples`` distinct
        samples, each as the probe itself calibrates it with its active calibration (the
        probe's arithmetic, never the driver's: the INC-3AM's 0x2001) beside the raw counts
        of that same sample. Streaming need not be on. No calibration active:
        ``ProbeError``. The station's as-left check asks it after every write."""

    def undo_write(self, report: WriteReport) -> Rollback:
        """Put back the calibration that was active before the write ``report`` describes
        — active now and after a power-up, as a failed write is rolled back — and confirm
        it, from the report alone (another connection may have made the write): the
        station calls it when its as-left check finds the probe does not apply what was
        written (P5)."""

    def reset(self) -> None:
        """Only where ``capabilities.reset``: restart the probe (its reset command or a
        power cycle) and return once it answers again; what it applies then is what its
        non-volatile memory holds. Ends any stream."""

    def present(self, timeout_s: float) -> bool:
        """Whether a probe was heard on the line within the last ``timeout_s`` or answers
        within the next (wall time); never raises for an absent probe. A driver that
        listens (heartbeats) may answer from what it heard alone once it has listened for
        ``timeout_s``. The daemon's fixture watch: a driver opened with
        ``require_present=False`` is asked this until a probe is put in, and again while
        it is there, to see it leave."""

    def close(self) -> None:
        """Stop any stream and release the line (P6; the module's rules for ``close``)."""
