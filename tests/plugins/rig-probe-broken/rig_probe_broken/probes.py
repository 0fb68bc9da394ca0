"""The ASCII-9 driver with one integration bug each (and two correct variants): each a
subclass of the example's driver, line or simulator with that one thing changed."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from rig_probe_ascii import driver as ascii_driver
from rig_probe_ascii import protocol as pr
from rig_probe_ascii import sim as ascii_sim
from rig_probe_ascii.plugin import AsciiPlugin

from rig.devices import (
    LAYOUT_CONSTANT,
    LAYOUT_TEMPERATURE_POLYNOMIAL,
    ActiveCalibration,
    ProbeTimeout,
    Rollback,
    SampleBlock,
    WriteReport,
)
from rig.errors import BadInput


class Variant(AsciiPlugin):
    """The ASCII-9 plugin with its own driver, line and simulator classes."""

    def __init__(self, name: str, bug: str, probe: type = ascii_driver.AsciiProbe, *,
                 line: type = ascii_driver.AsciiLine,
                 simulator: type = ascii_sim.SimAsciiProbe, check_present: bool = True) -> None:
        self.name, self.title = name, f"ASCII-9 variant: {bug}"
        self._probe, self._line, self._simulator = probe, line, simulator
        self._check_present = check_present

    def open(self, config: Any, clock: Any, *, require_present: bool = True) -> Any:
        settings = self._settings(config)
        line = self._line(settings, clock)
        try:
            probe = self._probe(line, clock, config.sample_rate_hz, probe_present=False)
            if require_present and self._check_present:
                timeout_s = ascii_driver.detect_timeout_s(settings)
                if not probe.present(timeout_s):
                    raise ProbeTimeout(f"{line.name}: no probe found within {timeout_s:g} s")
                probe.sample_rate_hz = probe._apply_rate()
            return probe
        except BaseException:
            line.close()
            raise

    def simulate(self, world: Any, config: Any, **_: Any) -> Any:
        settings = config.sim.probe
        state = settings.state_dir or Path(config.records_dir) / ".sim-probe"
        device = self._simulator(world, dataclasses.replace(settings, state_dir=state), state)
        device.driver = self.name  # the station config the bench makes names this driver
        return device


class _Reader:
    """A stream's reader whose windows pass through ``change``."""

    def __init__(self, reader: Any, change: Callable[[SampleBlock], SampleBlock]) -> None:
        self._reader, self._change = reader, change

    def read(self, n: int, timeout_s: float | None = None) -> SampleBlock:
        return self._change(self._reader.read(n, timeout_s=timeout_s))


class _Rescaled(ascii_driver.AsciiProbe):
    """Reports the magnetometer in another unit than the probe's counts, and a
    sensitivity to match: self-consistent, but not the counts the probe applies its
    calibration to."""

    mag_factor = 1.0
    mag_counts_per_ut = 50

    def identify(self, label_serial: str | None = None) -> Any:
        identity = super().identify(label_serial)
        return dataclasses.replace(identity, mag_counts_per_ut=self.mag_counts_per_ut)

    @contextlib.contextmanager
    def stream(self) -> Iterator[Any]:
        with super().stream() as reader:
            yield _Reader(reader, lambda b: dataclasses.replace(b, mag=b.mag * self.mag_factor))

    def calibrated_output(self, n_samples: int) -> Any:
        block = super().calibrated_output(n_samples)
        return dataclasses.replace(block, mag=block.mag * self.mag_factor)


class _Decitesla(_Rescaled):
    mag_factor, mag_counts_per_ut = 10 / 50, 10  # 0.1 µT "counts"


class _Nanotesla(_Rescaled):
    mag_factor, mag_counts_per_ut = 1000 / 50, 1000  # nT "counts"


class _Undone(ascii_driver.AsciiProbe):
    def write_calibration(self, coefficients: Any) -> WriteReport:
        report = super().write_calibration(coefficients)
        # the "leave the probe as we found it" cleanup meant for a failed write, run always
        self.line.request("REVERT", f"{report.crc:08X}")
        return report


class _Staged(ascii_driver.AsciiProbe):
    """Takes STAGE for the write (no COMMIT) and answers the active calibration from
    what it wrote last."""

    _written: pr.Calibration | None = None

    def write_calibration(self, coefficients: Any) -> WriteReport:
        serial = self.identify().serial
        if coefficients.serial != serial:
            raise BadInput(f"the coefficients are for {coefficients.serial}, the probe is {serial}")
        previous = self._written or self._calibration("CAL")
        cal = pr.make_calibration((previous.sequence if previous else 0) + 1,
                                  ascii_driver._numbers(coefficients))
        self.line.request("STAGE", *cal.fields())
        back = self._calibration("STAGED")
        if back is None or back.fields() != cal.fields():
            raise ascii_driver.ProbeError(f"{self.line.name}: the staged calibration differs")
        self._written = cal
        sample = self.capture(1)  # the "sanity check": the host's arithmetic, not the probe's
        gravity, field_ut = cal.apply(sample.acc[0], sample.mag[0])
        return WriteReport(1, cal.sequence, int(cal.crc, 16), 1 if previous else 0,
                           int(previous.crc, 16) if previous else 0, tuple(gravity.tolist()),
                           tuple(field_ut.tolist()), int(sample.counter[0]))

    def read_active_calibration(self) -> ActiveCalibration:
        if self._written is None:
            return super().read_active_calibration()
        cal = self._written
        return ActiveCalibration(1, int(cal.crc, 16), cal.sequence,
                                 ascii_driver._coefficients(cal, self.identify().serial))


class _TrustingWriteBack(ascii_driver._WriteBack):
    def roll_back(self, cal: pr.Calibration, previous: pr.Calibration | None) -> Rollback:
        want = previous.crc if previous else "0"
        with contextlib.suppress(ascii_driver.ProbeError):
            # the previous CRC where the one to revert is meant: the probe does nothing
            self.probe.line.request("REVERT", want)
        return Rollback(True, True, f"reverted to the previous calibration (CRC {want})",
                        1 if previous else 0, int(want, 16))


class _Rollback(ascii_driver.AsciiProbe):
    def write_calibration(self, coefficients: Any) -> WriteReport:
        if not isinstance(coefficients, ascii_driver.ProbeCoefficients):
            return super().write_calibration(coefficients)
        return _TrustingWriteBack(self, coefficients).run()


class _Stale(ascii_driver.AsciiProbe):
    """Keeps the stream on between captures (to save the time of starting it): a new
    capture reads on from the last, so its first samples are from before the move."""

    _on = False

    @contextlib.contextmanager
    def stream(self) -> Iterator[Any]:
        line = self.line
        if not self._on:
            line.samples.reset()
            line.streaming = True
            line.request("STREAM", 1)
            base = self._int(line.request("LAST"), "LAST")
            line.samples.start(base, self._clock.now(), self.sample_rate_hz)
            self._on = True
        yield ascii_driver.AsciiReader(self)


class _Counter8(ascii_sim.SimAsciiProbe):
    counter_modulo = 256  # a firmware whose counter has 8 bits; the driver unwraps 16


class _Kelvin(ascii_driver.AsciiProbe):
    @contextlib.contextmanager
    def stream(self) -> Iterator[Any]:
        with super().stream() as reader:
            yield _Reader(reader, lambda b: dataclasses.replace(
                b, temperature_c=b.temperature_c + 273.15))


class _Layout2(ascii_driver.AsciiProbe):
    """Claims the temperature layout; stores its coefficients at T0 as constant ones."""

    capabilities = dataclasses.replace(
        ascii_driver.CAPABILITIES, layouts=(LAYOUT_CONSTANT, LAYOUT_TEMPERATURE_POLYNOMIAL))

    def accepts_layout(self, layout: str) -> bool:
        return layout in self.capabilities.layouts

    def write_calibration(self, coefficients: Any) -> WriteReport:
        if not isinstance(coefficients, ascii_driver.ProbeCoefficients):
            coefficients = coefficients.at(coefficients.reference_c)
        return super().write_calibration(coefficients)


class _Serial(ascii_driver.AsciiProbe):
    """Every other identify() parses an earlier probe's $ID line left in its buffer."""

    _reads = 0

    def identify(self, label_serial: str | None = None) -> Any:
        identity = super().identify(label_serial)
        self._reads += 1
        return identity if self._reads % 2 else dataclasses.replace(identity, serial="PR-000000")


class _TimeoutLine(ascii_driver.AsciiLine):
    def request(self, *fields: object, **options: Any) -> list[str]:
        try:
            return super().request(*fields, **options)
        except ProbeTimeout as exc:
            raise TimeoutError(str(exc)) from None


class _NoneProbe(ascii_driver.AsciiProbe):
    def identify(self, label_serial: str | None = None) -> Any:
        try:
            return super().identify(label_serial)
        except ProbeTimeout:
            return None  # "no probe: no identity"


class _Sim1000(ascii_sim.SimAsciiProbe):
    mag_counts_per_ut = 1000


class _Probe1000(ascii_driver.AsciiProbe):
    capabilities = dataclasses.replace(ascii_driver.CAPABILITIES,
                                       counts_range=(-(2**23), 2**23 - 1))


class _NoOutput(ascii_driver.AsciiProbe):
    capabilities = dataclasses.replace(ascii_driver.CAPABILITIES, calibrated_output=False)


DECITESLA = Variant("ascii-decitesla", "magnetometer in 0.1 µT", _Decitesla)
NANOTESLA = Variant("ascii-nanotesla", "magnetometer in nT", _Nanotesla)
UNDONE = Variant("ascii-undone", "a cleanup that undoes the write", _Undone)
STAGED = Variant("ascii-staged", "staging taken for the write", _Staged)
ROLLBACK = Variant("ascii-rollback", "a rollback that reports success unchecked", _Rollback)
STALE = Variant("ascii-stale", "the stream kept on between captures", _Stale)
COUNTER8 = Variant("ascii-counter8", "an 8-bit counter", simulator=_Counter8)
KELVIN = Variant("ascii-kelvin", "temperature in kelvin", _Kelvin)
LAYOUT2 = Variant("ascii-layout2", "claims layout 2, keeps layout 1", _Layout2)
SERIAL = Variant("ascii-serial", "a serial that changes between reads", _Serial)
TIMEOUT = Variant("ascii-timeout", "TimeoutError when nothing answers", line=_TimeoutLine)
NONE = Variant("ascii-none", "identify() answers None when nothing answers", _NoneProbe,
               check_present=False)
FINE_1000 = Variant("ascii-1000", "correct, 1,000 counts/µT", _Probe1000, simulator=_Sim1000)
NO_OUTPUT = Variant("ascii-noout", "correct, no calibrated output", _NoOutput)
