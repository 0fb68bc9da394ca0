"""The INC-3AM probe driver, over either transport; implements ``rig.devices.Probe``.

Everything the station does with a probe is here and transport-independent: identity
(the serial number is validated before anything uses it), sample capture (counters
unwrapped, drops counted from counter gaps, host timestamps from the station clock),
the active calibration, and the calibration write-back, step by step as the datasheet
prescribes, leaving the previous calibration active whenever a step fails.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import numpy as np
from canopen.objectdictionary import ObjectDictionary

from calib.model import ProbeCoefficients
from rig.clock import Clock
from rig.config import ProbeConfig
from rig.devices import (
    ActiveCalibration,
    ProbeIdentity,
    SampleBlock,
    SerialUnreadable,
    WriteReport,
    serial_from_number,
    validate_serial,
)
from rig.errors import BadInput
from rig.probe import od as odm
from rig.probe.block import BlockError, CalibrationBlock, crc32, decode_block, encode_block
from rig.probe.can_transport import CanTransport
from rig.probe.errors import ProbeError, ProbeTimeout, SdoAbort, WriteBackError
from rig.probe.serial_transport import SerialTransport
from rig.probe.transport import Transport

_T = TypeVar("_T")

# The sanity check after activation: the probe's calibrated output (0x2001) must be what
# the written block gives for its raw output (0x2000), and gravity must be about 1 g.
CHECK_GRAVITY_TOLERANCE_G = 0.02
CHECK_FIELD_TOLERANCE_UT = 1.0
CHECK_GRAVITY_NORM_G = (0.9, 1.1)
BUSY_BACKOFF_S = 0.05  # wall time, doubled on each retry


class ProbeDriver:
    def __init__(
        self,
        transport: Transport,
        clock: Clock,
        sample_rate_hz: int | None = None,
        od: ObjectDictionary | None = None,
        unix_time: Callable[[], float] = time.time,
        *,
        probe_present: bool = True,
    ) -> None:
        """``probe_present=False``: no probe on the line yet (a daemon's empty fixture);
        the sample rate is then set when the probe first streams."""
        self.transport = transport
        self._clock = clock
        self._od = od or odm.load_od()
        self._unix_time = unix_time
        self._wanted_rate_hz = sample_rate_hz
        self._streaming = False
        if probe_present:
            self.sample_rate_hz = self._apply_sample_rate()
        elif sample_rate_hz is None:
            raise ValueError("a driver opened before the probe is there needs its sample rate")
        else:
            self.sample_rate_hz = sample_rate_hz

    def __enter__(self) -> ProbeDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ objects

    def _call(self, transfer: Callable[[], _T]) -> _T:
        """Run one transfer, retrying while the probe answers "busy" (abort 0x08000021)."""
        attempt = 0
        while True:
            try:
                return transfer()
            except SdoAbort as exc:
                if exc.code != odm.ABORT_BUSY or attempt >= self.transport.retries:
                    raise
            time.sleep(BUSY_BACKOFF_S * 2**attempt)
            self._clock.spent(BUSY_BACKOFF_S * 2**attempt)
            attempt += 1

    def read_bytes(self, index: int, subindex: int = 0) -> bytes:
        return self._call(lambda: self.transport.read_object(index, subindex))

    def read(self, index: int, subindex: int = 0) -> Any:
        """An object's value, decoded as the EDS types it (size checked)."""
        var = odm.variable(self._od, index, subindex)
        data = self.read_bytes(index, subindex)
        if var.fixed_size and len(data) != len(var) // 8:
            raise ProbeError(
                f"{self.transport.name}: {odm.where(index, subindex)} ({var.name}) answered "
                f"{len(data)} bytes, expected {len(var) // 8}"
            )
        return var.decode_raw(data)

    def write(self, index: int, subindex: int, value: Any) -> None:
        data = odm.variable(self._od, index, subindex).encode_raw(value)
        self._call(lambda: self.transport.write_object(index, subindex, data))

    def _text(self, index: int) -> str:
        text = self.read(index)
        if not text.isprintable():
            raise BadInput(f"{self.transport.name}: {odm.where(index, 0)}: {text!r} is not text")
        return text

    def _apply_sample_rate(self) -> int:
        rate = self.read(odm.SAMPLE_RATE)
        if self._wanted_rate_hz is not None and rate != self._wanted_rate_hz:
            self.write(odm.SAMPLE_RATE, 0, self._wanted_rate_hz)
            rate = self.read(odm.SAMPLE_RATE)
            if rate != self._wanted_rate_hz:
                raise ProbeError(
                    f"{self.transport.name}: sample rate is {rate} Hz after writing "
                    f"{self._wanted_rate_hz} Hz"
                )
        return rate

    # ------------------------------------------------------------------ identity

    def identify(self, label_serial: str | None = None) -> ProbeIdentity:
        """The probe's identity. Its serial number is refused (``SerialUnreadable``) unless it
        is a valid PR-nnnnnn; ``label_serial``, the one on its label, then stands in."""
        device_type = self.read(odm.DEVICE_TYPE)
        if device_type != odm.INC3AM_DEVICE_TYPE:
            raise BadInput(
                f"{self.transport.name}: device type 0x{device_type:08X} is not an INC-3AM "
                f"(0x{odm.INC3AM_DEVICE_TYPE:08X})"
            )
        try:
            serial = serial_from_number(
                self.read(odm.IDENTITY, 4), f"{self.transport.name} 0x1018:04"
            )
        except SerialUnreadable:
            if label_serial is None:
                raise
            serial = validate_serial(label_serial, "the serial on the label")
        return ProbeIdentity(
            serial=serial,
            device_name=self._text(odm.DEVICE_NAME),
            firmware=self._text(odm.SOFTWARE_VERSION),
            device_type=device_type,
            vendor_id=self.read(odm.IDENTITY, 1),
            product_code=self.read(odm.IDENTITY, 2),
            revision=self.read(odm.IDENTITY, 3),
            acc_counts_per_g=self.read(odm.SENSITIVITY, 1),
            mag_counts_per_ut=self.read(odm.SENSITIVITY, 2),
        )

    def present(self, timeout_s: float = 2.0) -> bool:
        """Whether the probe shows up (heartbeat on CAN, an answer on serial)."""
        return self.transport.detect(timeout_s)

    # ------------------------------------------------------------------ samples

    @contextlib.contextmanager
    def stream(self) -> Iterator[SampleReader]:
        if self._streaming:
            raise ProbeError(f"{self.transport.name}: already streaming")
        self.sample_rate_hz = self._apply_sample_rate()  # a reboot resets it
        self._streaming = True
        try:
            self.transport.start_stream()
            try:
                # The stream is on; every sample up to the latest one now is older than it
                # (buffered, in flight, taken before the stand got there): never used.
                base = self.read(odm.RAW, 8)
                self.transport.samples.start(base, self._clock.now(), self.sample_rate_hz)
                yield SampleReader(self)
            except BaseException:
                with contextlib.suppress(ProbeError):
                    self.transport.stop_stream()
                raise
            self.transport.stop_stream()
        finally:
            self._streaming = False

    def capture(self, n_samples: int) -> SampleBlock:
        with self.stream() as samples:
            return samples.read(n_samples)

    def capture_for(self, duration_s: float) -> SampleBlock:
        """The samples of ``duration_s`` of clock time at the probe's sample rate."""
        return self.capture(max(1, round(duration_s * self.sample_rate_hz)))

    # ------------------------------------------------------------------ calibration

    def read_active_calibration(self) -> ActiveCalibration:
        slot, crc = self.read(odm.ACTIVE_SLOT), self.read(odm.ACTIVE_CRC)
        name = self.transport.name
        if slot == 0:
            if crc != 0:
                raise ProbeError(f"{name}: no active slot but 0x2303 is 0x{crc:08X}, not 0")
            return ActiveCalibration(0, 0, 0, None)
        if slot not in odm.SLOT_INDEX:
            raise ProbeError(f"{name}: active slot 0x2302 is {slot}, expected 0, 1 or 2")
        label = f"slot {odm.SLOT_NAMES[slot]}"
        try:
            block = decode_block(self.read_bytes(odm.SLOT_INDEX[slot]))
        except BlockError as exc:
            raise ProbeError(f"{name}: the active {label} holds an invalid block: {exc}") from None
        if block.crc != crc:
            raise ProbeError(
                f"{name}: 0x2303 gives CRC 0x{crc:08X} but the active {label} holds "
                f"0x{block.crc:08X}"
            )
        serial = self.identify().serial
        if block.serial_number != int(serial[3:]):
            raise ProbeError(
                f"{name}: the active {label} was written for serial number "
                f"{block.serial_number}, this probe is {serial}"
            )
        return ActiveCalibration(
            slot, crc, block.sequence, block.coefficients(serial, f"probe EEPROM {label}")
        )

    def write_calibration(self, coefficients: ProbeCoefficients) -> WriteReport:
        return _WriteBack(self, coefficients).run()

    def close(self) -> None:
        self.transport.close()


class SampleReader:
    """The open stream of ``ProbeDriver.stream()`` (``rig.devices.SampleStream``)."""

    def __init__(self, driver: ProbeDriver) -> None:
        self._driver = driver

    def default_timeout_s(self, n: int) -> float:
        """Clock seconds: the samples' own time and a margin of 2 s (on a wall-time clock,
        at least 2 s of wall time; a virtual clock waits for late samples by itself)."""
        clock = self._driver._clock
        margin = 2.0 if clock.virtual else 2.0 * max(1.0, clock.scale)
        return n / self._driver.sample_rate_hz * 1.5 + margin

    def read(self, n: int, timeout_s: float | None = None) -> SampleBlock:
        """The samples of the next ``n`` sample periods; ``dropped`` counts the periods
        whose sample did not arrive."""
        if n < 1:
            raise BadInput(f"sample count must be at least 1, got {n}")
        driver = self._driver
        timeout_s = self.default_timeout_s(n) if timeout_s is None else timeout_s
        try:
            items, _ = driver.transport.samples.take(n, timeout_s, driver._clock)
        except ProbeTimeout as exc:
            raise ProbeTimeout(f"{driver.transport.name}: {exc}") from None
        counter = np.array([c for c, _ in items], dtype=np.int64)
        samples = [s for _, s in items]
        temperature = [
            np.nan if s.temperature_raw is None else s.temperature_raw / 100 for s in samples
        ]
        return SampleBlock(
            counter=counter,
            acc=np.array([s.acc for s in samples], dtype=float).reshape(-1, 3),
            mag=np.array([s.mag for s in samples], dtype=float).reshape(-1, 3),
            temperature_c=np.array(temperature, dtype=float),
            host_time_s=np.array([s.host_time_s for s in samples], dtype=float),
            dropped=n - len(samples),
        )


class _WriteBack:
    """One calibration write, as the datasheet prescribes, each step named in errors."""

    def __init__(self, driver: ProbeDriver, coefficients: ProbeCoefficients) -> None:
        self.driver, self.coefficients = driver, coefficients
        self.previous: ActiveCalibration | None = None

    @contextlib.contextmanager
    def step(self, name: str, roll_back: bool = False) -> Iterator[None]:
        try:
            yield
        except (WriteBackError, BadInput):
            raise
        except ProbeError as exc:
            restored, note = self.restore() if roll_back else (None, "")
            raise WriteBackError(name, f"{exc}{note}", restored) from exc

    def run(self) -> WriteReport:
        d, name = self.driver, self.driver.transport.name
        with self.step("identify"):
            serial = d.identify().serial
        if self.coefficients.serial != serial:
            raise BadInput(
                f"calibration write-back refused at step 'check serial': the coefficients are "
                f"for {self.coefficients.serial or 'no probe serial'}, the probe is {serial}"
            )
        with self.step("read active calibration"):
            self.previous = d.read_active_calibration()
        previous = self.previous
        target = 2 if previous.slot == 1 else 1
        label = f"slot {odm.SLOT_NAMES[target]}"
        try:
            block = encode_block(
                self.coefficients, previous.sequence + 1, int(serial[3:]), int(d._unix_time())
            )
        except BlockError as exc:
            raise BadInput(
                f"calibration write-back refused at step 'encode block': {exc}"
            ) from None
        crc = crc32(block[:-4])
        with self.step(f"write {label}"):
            d._call(lambda: d.transport.write_object(odm.SLOT_INDEX[target], 0, block))
        with self.step(f"read back {label}"):
            back = d.read_bytes(odm.SLOT_INDEX[target])
            if back != block:
                raise ProbeError(
                    f"{name}: {label} reads back different bytes: {_diff(block, back)}"
                )
        with self.step(f"activate {label}", roll_back=True):
            d.write(odm.ACTIVE_SLOT, 0, target)
        with self.step("confirm active CRC", roll_back=True):
            active_slot, active_crc = d.read(odm.ACTIVE_SLOT), d.read(odm.ACTIVE_CRC)
            if (active_slot, active_crc) != (target, crc):
                raise ProbeError(
                    f"{name}: active slot {active_slot} CRC 0x{active_crc:08X}, expected "
                    f"{target} CRC 0x{crc:08X}"
                )
        with self.step("sanity check", roll_back=True):
            gravity_g, field_ut = self.sanity_check(decode_block(block))
        return WriteReport(
            slot=target,
            sequence=previous.sequence + 1,
            crc=crc,
            previous_slot=previous.slot,
            previous_crc=previous.crc,
            check_gravity_g=gravity_g,
            check_field_ut=field_ut,
        )

    def sanity_check(self, block: CalibrationBlock) -> tuple[tuple[float, ...], tuple[float, ...]]:
        d, name = self.driver, self.driver.transport.name
        raw = np.array([d.read(odm.RAW, i) for i in range(1, 7)], dtype=float)
        out = np.array([d.read(odm.CALIBRATED, i) for i in range(1, 7)], dtype=float)
        gravity, field = out[:3], out[3:]
        expected_g = block.acc_matrix @ (raw[:3] - block.acc_bias)
        expected_b = block.mag_matrix @ (raw[3:] - block.mag_bias)
        problems = []
        if not np.all(np.isfinite(out)):
            problems.append(f"0x2001 is not finite: {out.tolist()}")
        else:
            lo, hi = CHECK_GRAVITY_NORM_G
            if not lo <= np.linalg.norm(gravity) <= hi:
                problems.append(f"|gravity| is {np.linalg.norm(gravity):.4f} g, not about 1 g")
            if np.max(np.abs(gravity - expected_g)) > CHECK_GRAVITY_TOLERANCE_G:
                problems.append(
                    f"gravity {np.round(gravity, 4).tolist()} g differs from the block's "
                    f"{np.round(expected_g, 4).tolist()} g for raw {raw[:3].tolist()}"
                )
            if np.max(np.abs(field - expected_b)) > CHECK_FIELD_TOLERANCE_UT:
                problems.append(
                    f"field {np.round(field, 2).tolist()} µT differs from the block's "
                    f"{np.round(expected_b, 2).tolist()} µT for raw {raw[3:].tolist()}"
                )
        if problems:
            raise ProbeError(f"{name}: calibrated output 0x2001: " + "; ".join(problems))
        return tuple(gravity.tolist()), tuple(field.tolist())

    def restore(self) -> tuple[bool | None, str]:
        """Put the previous calibration back after a failed activation step."""
        d, previous = self.driver, self.previous
        assert previous is not None
        try:
            state = (d.read(odm.ACTIVE_SLOT), d.read(odm.ACTIVE_CRC))
            if state == (previous.slot, previous.crc):
                return None, ""  # the failed step changed nothing
            if previous.slot == 0:
                return False, "; the probe had no calibration before, so none can be re-activated"
            d.write(odm.ACTIVE_SLOT, 0, previous.slot)
            restored = (d.read(odm.ACTIVE_SLOT), d.read(odm.ACTIVE_CRC)) == (
                previous.slot,
                previous.crc,
            )
        except ProbeError as exc:
            return False, f"; re-activating: {exc}"
        return restored, ""


def _diff(expected: bytes, got: bytes) -> str:
    if len(expected) != len(got):
        return f"{len(got)} bytes instead of {len(expected)}"
    first = next(i for i, (a, b) in enumerate(zip(expected, got, strict=True)) if a != b)
    return f"first difference at byte {first} (0x{got[first]:02X}, wrote 0x{expected[first]:02X})"


def endpoint(config: ProbeConfig) -> str:
    """Where the config says the probe is: "CAN socketcan:can0 node 0x21", "serial …"."""
    if config.interface == "can":
        return CanTransport.describe(config.can)
    return SerialTransport.describe(config.serial)


def detect_timeout_s(config: ProbeConfig) -> float:
    """How long to listen before a probe counts as absent (wall seconds): the heartbeat
    timeout on CAN, every attempt of one request on serial."""
    if config.interface == "can":
        return config.can.heartbeat_timeout_s
    return config.serial.timeout_s * (config.serial.retries + 1)


def open_probe(config: ProbeConfig, clock: Clock, *, require_present: bool = True) -> ProbeDriver:
    """Connect to the probe the station config describes and check that it is there.
    ``require_present=False`` opens the line even with no probe on it (``present()`` then
    tells when one arrives), as the daemon does with an empty fixture."""
    transport: Transport
    if config.interface == "can":
        transport = CanTransport(config.can, clock)
        how = "no heartbeat"
    else:
        transport = SerialTransport(config.serial, clock)
        how = "no answer"
    timeout_s = detect_timeout_s(config)
    try:
        if not require_present:
            return ProbeDriver(transport, clock, config.sample_rate_hz, probe_present=False)
        if not transport.detect(timeout_s):
            raise ProbeTimeout(
                f"{transport.name}: no probe found ({how} within {timeout_s:g} s): "
                "is it connected and powered?"
            )
        return ProbeDriver(transport, clock, config.sample_rate_hz)
    except BaseException:
        transport.close()
        raise
