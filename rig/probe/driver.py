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
from numpy.typing import NDArray

from calib.model import ProbeCoefficients
from calib.thermal import ThermalCoefficients
from rig.clock import Clock
from rig.config import ProbeConfig
from rig.devices import (
    LAYOUT_CONSTANT,
    LAYOUT_TEMPERATURE_POLYNOMIAL,
    ActiveCalibration,
    CalibratedBlock,
    ProbeCapabilities,
    ProbeIdentity,
    Rollback,
    SampleBlock,
    SerialUnreadable,
    WriteReport,
    serial_from_number,
    validate_serial,
)
from rig.errors import BadInput, quoted
from rig.probe import od as odm
from rig.probe.block import (
    BLOCK_SIZE,
    BlockError,
    CalibrationBlock,
    block_crc_field,
    crc32,
    decode_block,
    encode_block,
    nominal_block,
    power_up_slot,
    with_sequence,
)
from rig.probe.can_transport import CanTransport
from rig.probe.errors import (
    CalibrationMisapplied,
    ProbeError,
    ProbeTimeout,
    SdoAbort,
    WriteBackError,
)
from rig.probe.serial_transport import SerialTransport
from rig.probe.transport import Transport

_T = TypeVar("_T")

# The sanity check after activation: the probe's calibrated output (0x2001) must be what
# the written block gives for the same sample's raw output (0x2000) — they differ by float32
# rounding only — and gravity must be about 1 g.
CHECK_GRAVITY_TOLERANCE_G = 1e-3
CHECK_FIELD_TOLERANCE_UT = 0.05
CHECK_GRAVITY_NORM_G = (0.9, 1.1)
SAME_SAMPLE_ATTEMPTS = 5
BUSY_BACKOFF_S = 0.05  # wall time, doubled on each retry

# layout 2 needs firmware 2.5 (0x2304 says 424): ``accepts_layout`` asks the probe at hand;
# 0x2001 is the probe's own calibrated output (INTEGER16 counts, a 16-bit counter)
CAPABILITIES = ProbeCapabilities(
    "INC-3AM", (LAYOUT_CONSTANT, LAYOUT_TEMPERATURE_POLYNOMIAL), odm.SLOT_NAMES,
    calibrated_output=True,
)


class ProbeDriver:
    capabilities = CAPABILITIES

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
            raise BadInput(
                f"{self.transport.name}: {odm.where(index, 0)}: {quoted(text)} is not text")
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
            slot, crc, block.sequence, block.coefficients(serial, f"probe EEPROM {label}"),
            block.thermal_coefficients(serial),
        )

    def largest_block(self) -> int:
        """0x2304: the bytes a slot of this probe's firmware accepts (120 before 2.5, 424
        from 2.5); a firmware without the object is one before 2.5."""
        try:
            return int(self.read(odm.LARGEST_BLOCK))
        except SdoAbort as exc:
            if exc.code in (0x06020000, 0x06090011):  # no such object: older firmware
                return BLOCK_SIZE
            raise

    def accepts_layout(self, layout: str) -> bool:
        """Whether the probe at hand can store coefficients of ``layout`` (LAYOUTS)."""
        if layout == LAYOUT_CONSTANT:
            return True
        return layout == LAYOUT_TEMPERATURE_POLYNOMIAL and self.largest_block() > BLOCK_SIZE

    def write_calibration(
        self, coefficients: ProbeCoefficients | ThermalCoefficients
    ) -> WriteReport:
        return _WriteBack(self, coefficients).run()

    def calibrated_output(self, n_samples: int) -> CalibratedBlock:
        """``n_samples`` distinct samples, each read as raw output (0x2000) and as the probe
        calibrates it (0x2001) — the same sample: its counter before and after the reads
        agree — at the probe's slowest rate, so that the reads fit in one sample period."""
        if n_samples < 1:
            raise BadInput(f"sample count must be at least 1, got {n_samples}")
        rate = self.read(odm.SAMPLE_RATE)
        slowest = int(odm.variable(self._od, odm.SAMPLE_RATE, 0).min)
        self.write(odm.SAMPLE_RATE, 0, slowest)
        rows: list[tuple[int, NDArray[np.float64], NDArray[np.float64], float]] = []
        try:
            for _ in range(n_samples * SAME_SAMPLE_ATTEMPTS):
                row = self._same_sample()
                if row is not None and (not rows or row[0] != rows[-1][0]):
                    rows.append(row)
                    if len(rows) == n_samples:
                        break
                self._clock.sleep(1.0 / slowest)  # the next sample
        finally:
            self.write(odm.SAMPLE_RATE, 0, rate)
        if len(rows) < n_samples:
            raise ProbeError(
                f"{self.transport.name}: {len(rows)} of {n_samples} samples of 0x2000 and "
                f"0x2001 could be read whole (the probe took a new one during the reads)"
            )
        raw = np.array([r[1] for r in rows])
        out = np.array([r[2] for r in rows])
        return CalibratedBlock(
            counter=np.array([r[0] for r in rows], dtype=np.int64), acc=raw[:, :3],
            mag=raw[:, 3:], temperature_c=np.array([r[3] for r in rows]),
            gravity_g=out[:, :3], field_ut=out[:, 3:],
        )

    def _same_sample(self) -> tuple[int, NDArray[np.float64], NDArray[np.float64], float] | None:
        """One sample's counter, raw output (6), calibrated output (6) and temperature (°C);
        None if the probe took a new sample during the reads."""
        counter = self.read(odm.RAW, 8)
        raw = [self.read(odm.RAW, i) for i in range(1, 8)]
        out = [self.read(odm.CALIBRATED, i) for i in range(1, 7)]
        if self.read(odm.RAW, 8) != counter:
            return None
        return counter, np.array(raw[:6], dtype=float), np.array(out, dtype=float), raw[6] / 100

    def undo_write(self, report: WriteReport) -> Rollback:
        """Put back what was active before the write ``report`` describes, as a failed write
        is rolled back: from the probe's slots as they are now (the written slot's earlier
        content is gone, so a copy of the previous block one sequence lower stands for it;
        a probe that had no calibration gets the nominal block)."""
        undo = _WriteBack(self, None)
        with undo.step("identify"):
            undo.identity = self.identify()
            undo.before = {s: self.read_bytes(odm.SLOT_INDEX[s]) for s in odm.SLOT_INDEX}
        previous_slot = report.previous_slot
        sequence = 0
        if previous_slot:
            try:
                kept = decode_block(undo.before[previous_slot])
            except BlockError as exc:
                raise ProbeError(f"{self.transport.name}: cannot undo the write: slot "
                                 f"{odm.SLOT_NAMES[previous_slot]} no longer holds a valid "
                                 f"block ({exc})") from None
            if kept.crc != report.previous_crc:
                raise ProbeError(
                    f"{self.transport.name}: cannot undo the write: slot "
                    f"{odm.SLOT_NAMES[previous_slot]} holds CRC 0x{kept.crc:08X}, not the "
                    f"previous calibration's 0x{report.previous_crc:08X}"
                )
            sequence = kept.sequence
        undo.previous = ActiveCalibration(previous_slot, report.previous_crc, sequence, None)
        undo.target = report.slot
        undo.before[report.slot] = b""  # what it held before the write is not known
        if not previous_slot:
            # back to no calibration, as near as the INC-3AM comes: no other valid block may
            # win at power-up over the nominal one (a copy a rollback left, say)
            for slot in odm.SLOT_INDEX:
                if slot != report.slot and power_up_slot({slot: undo.before[slot]}) == slot:
                    with undo.step("undo"):
                        data, _ = undo.replacement()
                        self._call(lambda s=slot, d=data: self.transport.write_object(
                            odm.SLOT_INDEX[s], 0, d))
                        undo.before[slot] = self.read_bytes(odm.SLOT_INDEX[slot])
        return undo.roll_back()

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
    """One calibration write, as the datasheet prescribes, each step named in errors.

    From the first byte written on, any failure is rolled back so that the previous
    calibration is active now AND after the next power-up (which activates the valid slot
    with the highest sequence): re-activating the previous slot is not enough, the
    rejected block must not stay valid with a higher sequence. The slot written is given
    back what it held, if that was a valid older block, else a copy of the previous block
    one sequence lower; a probe that had no calibration gets the nominal block (the
    INC-3AM can neither erase a slot nor deactivate one). ``Rollback`` says what was done
    and whether the result was confirmed.
    """

    def __init__(
        self, driver: ProbeDriver, coefficients: ProbeCoefficients | ThermalCoefficients | None
    ) -> None:
        self.driver, self.coefficients = driver, coefficients
        self.name = driver.transport.name
        self._replacement: tuple[bytes, str] | None = None

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        try:
            yield
        except (WriteBackError, BadInput):
            raise
        except ProbeError as exc:
            raise WriteBackError(name, str(exc)) from exc

    def run(self) -> WriteReport:
        d = self.driver
        with self.step("identify"):
            identity = d.identify()
        serial = identity.serial
        if self.coefficients.serial != serial:
            raise BadInput(
                f"calibration write-back refused at step 'check serial': the coefficients are "
                f"for {self.coefficients.serial or 'no probe serial'}, the probe is {serial}"
            )
        with self.step("read active calibration"):
            previous = d.read_active_calibration()
            target = 2 if previous.slot == 1 else 1
            slots = {s: d.read_bytes(odm.SLOT_INDEX[s]) for s in odm.SLOT_INDEX}
        self.identity, self.previous, self.target, self.before = identity, previous, target, slots
        try:
            block = encode_block(
                self.coefficients, previous.sequence + 1, int(serial[3:]), int(d._unix_time())
            )
        except BlockError as exc:
            raise BadInput(
                f"calibration write-back refused at step 'encode block': {exc}"
            ) from None
        if len(block) > BLOCK_SIZE:
            with self.step("read largest block"):
                largest = d.largest_block()
            if len(block) > largest:
                raise BadInput(
                    f"calibration write-back refused at step 'check layout': firmware "
                    f"{identity.firmware} takes blocks of up to {largest} bytes (0x2304), so "
                    f"it cannot hold this {len(block)}-byte layout-2 (temperature) block; "
                    "firmware 2.5 or later is needed"
                )
        crc, label = crc32(block[:-4]), f"slot {odm.SLOT_NAMES[target]}"
        stage = f"write {label}"
        try:
            d._call(lambda: d.transport.write_object(odm.SLOT_INDEX[target], 0, block))
            stage = f"read back {label}"
            back = d.read_bytes(odm.SLOT_INDEX[target])
            if back != block:
                raise ProbeError(
                    f"{self.name}: {label} reads back different bytes: {_diff(block, back)}"
                )
            stage = f"activate {label}"
            d.write(odm.ACTIVE_SLOT, 0, target)
            stage = "confirm active CRC"
            active_slot, active_crc = d.read(odm.ACTIVE_SLOT), d.read(odm.ACTIVE_CRC)
            if (active_slot, active_crc) != (target, crc):
                raise ProbeError(
                    f"{self.name}: active slot {active_slot} CRC 0x{active_crc:08X}, expected "
                    f"{target} CRC 0x{crc:08X}"
                )
            stage = "sanity check"
            counter, gravity_g, field_ut = self.sanity_check(decode_block(block))
        except Exception as exc:
            raise WriteBackError(stage, str(exc), self.roll_back()) from exc
        except BaseException:
            self.roll_back()  # Ctrl-C, SystemExit: the probe is put back all the same
            raise
        return WriteReport(
            slot=target,
            sequence=previous.sequence + 1,
            crc=crc,
            previous_slot=previous.slot,
            previous_crc=previous.crc,
            check_gravity_g=gravity_g,
            check_field_ut=field_ut,
            check_counter=counter,
        )

    def same_sample(self) -> tuple[int, NDArray[np.float64], NDArray[np.float64], float]:
        """Raw (0x2000) and calibrated (0x2001) output and the temperature (°C) of one
        sample, at the probe's slowest rate meanwhile."""
        return _one(self.driver.calibrated_output(1))

    def sanity_check(
        self, block: CalibrationBlock
    ) -> tuple[int, tuple[float, ...], tuple[float, ...]]:
        """The probe's calibrated output must be what the written block gives for the same
        raw sample (the firmware uses the block as the station does: layout 2 at the
        sample's temperature), and about 1 g."""
        counter, raw, out, temperature_c = self.same_sample()
        gravity, field = out[:3], out[3:]
        c = block.numbers_at(temperature_c)
        expected_g = c[0:9].reshape(3, 3) @ (raw[:3] - c[9:12])
        expected_b = c[12:21].reshape(3, 3) @ (raw[3:] - c[21:24])
        problems = []
        if not np.all(np.isfinite(out)):
            problems.append(f"0x2001 is not finite: {out.tolist()}")
        else:
            lo, hi = CHECK_GRAVITY_NORM_G
            if not lo <= np.linalg.norm(gravity) <= hi:
                problems.append(f"|gravity| is {np.linalg.norm(gravity):.4f} g, not about 1 g")
            if np.max(np.abs(gravity - expected_g)) > CHECK_GRAVITY_TOLERANCE_G:
                problems.append(
                    f"gravity {np.round(gravity, 5).tolist()} g differs from the block's "
                    f"{np.round(expected_g, 5).tolist()} g for raw {raw[:3].tolist()}"
                )
            if np.max(np.abs(field - expected_b)) > CHECK_FIELD_TOLERANCE_UT:
                problems.append(
                    f"field {np.round(field, 3).tolist()} µT differs from the block's "
                    f"{np.round(expected_b, 3).tolist()} µT for raw {raw[3:].tolist()}"
                )
        if problems:
            raise CalibrationMisapplied(
                f"{self.name}: calibrated output 0x2001 (sample {counter}): " + "; ".join(problems)
            )
        return counter, tuple(gravity.tolist()), tuple(field.tolist())

    def replacement(self) -> tuple[bytes, str]:
        """What the written slot gets back, and the words for it (the same bytes each time
        it is asked: a nominal block written into both slots must be one block)."""
        if self._replacement is None:
            self._replacement = self._replace()
        return self._replacement

    def _replace(self) -> tuple[bytes, str]:
        previous, label = self.previous, f"slot {odm.SLOT_NAMES[self.target]}"
        if previous.slot == 0:
            identity = self.identity
            return nominal_block(
                int(identity.serial[3:]), identity.acc_counts_per_g, identity.mag_counts_per_ut,
                int(self.driver._unix_time()),
            ), f"{label} rewritten with the nominal block (the probe had no calibration)"
        displaced = self.before[self.target]
        with contextlib.suppress(BlockError):
            old = decode_block(displaced)
            if old.sequence < previous.sequence and old.serial_number == int(
                self.identity.serial[3:]
            ):
                return displaced, f"{label} given back the block it held"
        kept = odm.SLOT_NAMES[previous.slot]
        if previous.sequence == 0:
            return self.before[previous.slot], f"{label} rewritten with a copy of slot {kept}"
        return with_sequence(self.before[previous.slot], previous.sequence - 1), (
            f"{label} rewritten with slot {kept}'s block, one sequence lower"
        )

    def roll_back(self) -> Rollback:
        """Make the previous calibration the active one, now and at the next power-up."""
        d, previous, target = self.driver, self.previous, self.target
        index = odm.SLOT_INDEX[target]
        actions: list[str] = []
        changed = False
        try:
            now = d.read_bytes(index)
            keep = now == self.before[target] or power_up_slot({target: now}) == 0
            if not keep:  # the rejected block (or one like it) would win at power-up
                changed = True
                data, what = self.replacement()
                d._call(lambda: d.transport.write_object(index, 0, data))
                if d.read_bytes(index) != data:
                    raise ProbeError(f"{self.name}: slot {odm.SLOT_NAMES[target]} reads back "
                                     "different bytes after the rollback")
                actions.append(what)
            want = previous.slot if previous.slot else (0 if keep else target)
            slots = {s: self.before[s] for s in odm.SLOT_INDEX} | {target: d.read_bytes(index)}
            want_crc = block_crc_field(slots[want]) if want else 0
            if (d.read(odm.ACTIVE_SLOT), d.read(odm.ACTIVE_CRC)) != (want, want_crc):
                changed = True
                d.write(odm.ACTIVE_SLOT, 0, want)
                actions.append(f"slot {odm.SLOT_NAMES[want]} re-activated")
            active = (d.read(odm.ACTIVE_SLOT), d.read(odm.ACTIVE_CRC))
            boot = power_up_slot(slots)
            boot_crc = block_crc_field(slots[boot]) if boot else 0
            ok = active == (want, want_crc) and boot is not None and boot_crc == want_crc
        except ProbeError as exc:
            return Rollback(False, True, "; ".join([*actions, f"rollback: {exc}"]))
        if not actions:
            action = "nothing had changed: the previous calibration is still active"
        else:
            action = "; ".join(actions) + (
                ": the previous calibration is active, also after a power-up"
                if previous.slot else ": the probe stays uncalibrated"
            )
        return Rollback(ok, changed, action, *active)


def _one(block: CalibratedBlock) -> tuple[int, NDArray[np.float64], NDArray[np.float64], float]:
    raw = np.concatenate([block.acc[0], block.mag[0]])
    out = np.concatenate([block.gravity_g[0], block.field_ut[0]])
    return int(block.counter[0]), raw, out, float(block.temperature_c[0])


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
