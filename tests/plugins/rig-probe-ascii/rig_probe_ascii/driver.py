"""The station's driver for the ASCII-9: implements ``rig.devices.Probe`` over pyserial.

One request at a time; its answer is the next line with the same word (or ``$ERR`` for
it); an unanswered request is sent again ``retries`` times (every command is idempotent,
so a late answer to an earlier attempt is as good). A receiving thread splits the stream
into lines, drops bad ones, and puts ``$S`` samples into the station's ``SampleQueue``
(``rig.probe.transport``: counters unwrapped, stale and lost samples sorted out), so a
window is the samples of so many sample periods, as for any probe.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import serial

from calib.model import ProbeCoefficients
from rig.clock import Clock
from rig.devices import (
    LAYOUT_CONSTANT,
    ActiveCalibration,
    CalibratedBlock,
    ProbeCapabilities,
    ProbeError,
    ProbeIdentity,
    ProbeTimeout,
    Rollback,
    SampleBlock,
    SerialUnreadable,
    WriteBackError,
    WriteReport,
    validate_serial,
)
from rig.errors import BadInput
from rig.probe.transport import RawSample, SampleQueue
from rig_probe_ascii import protocol as pr

MODEL = "ASCII-9"
# INTEGER16 counts, a 16-bit counter; $OUT is the probe's own calibrated output; $RESET
CAPABILITIES = ProbeCapabilities(MODEL, (LAYOUT_CONSTANT,), {0: "none", 1: "active"},
                                 counter_modulo=pr.COUNTER_MODULO, calibrated_output=True,
                                 reset=True)
_READ_CHUNK_S = 0.02
CHECK_GRAVITY_TOLERANCE_G = 1e-3  # the probe's calibrated output against the block's
CHECK_FIELD_TOLERANCE_UT = 0.05
CHECK_GRAVITY_NORM_G = (0.9, 1.1)


@dataclass(frozen=True)
class AsciiSettings:
    """``[probe.ascii]``: where the probe is."""

    port: str = ""  # e.g. /dev/ttyUSB2
    baudrate: int = field(default=115200, metadata={"min": 1200, "max": 4_000_000})
    timeout_s: float = field(default=0.5, metadata={"min": 0.01, "max": 30})  # wall, per try
    retries: int = field(default=3, metadata={"min": 0, "max": 20})


class AsciiLine:
    """The serial line: requests and their answers, and the samples."""

    def __init__(self, settings: AsciiSettings, clock: Clock) -> None:
        if not settings.port:
            raise BadInput("probe.ascii.port: no serial port configured (e.g. /dev/ttyUSB2)")
        self.name = f"ascii {settings.port}"
        self.samples = SampleQueue(modulo=CAPABILITIES.counter_modulo)
        self._settings, self._clock = settings, clock
        self._lock = threading.Lock()
        self._replies: queue.Queue[list[str]] = queue.Queue(64)
        self._reader = pr.LineReader()
        self._closing = threading.Event()
        self.streaming = False
        try:
            self._port = serial.Serial(settings.port, baudrate=settings.baudrate,
                                       timeout=_READ_CHUNK_S, write_timeout=settings.timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ProbeError(f"{self.name}: cannot open the port: {exc}") from exc
        self._port.reset_input_buffer()
        self._thread = threading.Thread(target=self._receive, name=f"rx {self.name}",
                                        daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._closing.is_set():
            try:
                data = self._port.read(max(1, self._port.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                if not self._closing.is_set():
                    self.samples.fail(ProbeError(f"{self.name}: the port failed: {exc}"))
                return
            for fields in self._reader.feed(data) if data else ():
                if fields[0] == "S":
                    self._sample(fields)
                else:
                    with contextlib.suppress(queue.Full):
                        self._replies.put_nowait(fields)

    def _sample(self, fields: list[str]) -> None:
        if not self.streaming or len(fields) != 9:
            return
        try:
            counter, ax, ay, az, mx, my, mz, t = (int(x) for x in fields[1:])
        except ValueError:
            return
        self.samples.put(RawSample(counter % pr.COUNTER_MODULO, (ax, ay, az), (mx, my, mz), t,
                                   self._clock.now()))

    def request(self, *fields: object, attempts: int | None = None,
                timeout_s: float | None = None) -> list[str]:
        """Send one command; its answer's fields after the word. ``ProbeError`` for a
        refusal (``$ERR``), ``ProbeTimeout`` when no answer came."""
        word = str(fields[0])
        attempts = self._settings.retries + 1 if attempts is None else attempts
        timeout_s = self._settings.timeout_s if timeout_s is None else timeout_s
        line = pr.encode(*fields)
        with self._lock:
            while not self._replies.empty():  # answers to abandoned requests
                with contextlib.suppress(queue.Empty):
                    self._replies.get_nowait()
            for _ in range(attempts):
                try:
                    self._port.write(line)
                except (serial.SerialException, OSError) as exc:
                    raise ProbeError(f"{self.name}: {word}: writing failed: {exc}") from exc
                deadline = time.monotonic() + timeout_s
                while (left := deadline - time.monotonic()) > 0:
                    try:
                        reply = self._replies.get(timeout=left)
                    except queue.Empty:
                        break
                    if reply[0] == word:
                        return reply[1:]
                    if reply[0] == "ERR" and reply[1:2] == [word]:
                        raise ProbeError(f"{self.name}: {word} refused: {','.join(reply[2:])}")
                self._clock.spent(timeout_s)
        raise ProbeTimeout(f"{self.name}: {word}: no answer in {attempts} attempt(s) of "
                           f"{timeout_s} s")

    def close(self) -> None:
        self._closing.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._port.close()


class AsciiProbe:
    """``rig.devices.Probe`` for the ASCII-9."""

    capabilities = CAPABILITIES

    def __init__(self, line: AsciiLine, clock: Clock, sample_rate_hz: int,
                 *, probe_present: bool = True) -> None:
        self.line, self._clock = line, clock
        self._wanted_rate_hz = sample_rate_hz
        self.sample_rate_hz = sample_rate_hz
        self._stream_open = False
        self._closed = False
        if probe_present:
            self.sample_rate_hz = self._apply_rate()

    def _apply_rate(self) -> int:
        rate = self._int(self.line.request("RATE"), "RATE")
        if rate != self._wanted_rate_hz:
            rate = self._int(self.line.request("RATE", self._wanted_rate_hz), "RATE")
            if rate != self._wanted_rate_hz:
                raise ProbeError(f"{self.line.name}: rate is {rate} Hz after setting "
                                 f"{self._wanted_rate_hz} Hz")
        return rate

    def _int(self, fields: list[str], word: str, i: int = 0) -> int:
        try:
            return int(fields[i])
        except (IndexError, ValueError):
            raise ProbeError(f"{self.line.name}: {word} answered {fields}") from None

    # ------------------------------------------------------------------ identity

    def identify(self, label_serial: str | None = None) -> ProbeIdentity:
        fields = self.line.request("ID")
        if len(fields) != 5:
            raise ProbeError(f"{self.line.name}: ID answered {fields}")
        serial_text, model, firmware, acc, mag = fields
        if model != MODEL:
            raise BadInput(f"{self.line.name}: the probe is a {model!r}, not an {MODEL}")
        try:
            serial_number = validate_serial(serial_text, f"{self.line.name} ID serial")
        except BadInput as exc:
            if label_serial is None:
                raise SerialUnreadable(str(exc)) from None
            serial_number = validate_serial(label_serial, "the serial on the label")
        return ProbeIdentity(
            serial=serial_number, device_name=model, firmware=firmware, device_type=0,
            vendor_id=0, product_code=0, revision=0,
            acc_counts_per_g=self._int([acc], "ID"), mag_counts_per_ut=self._int([mag], "ID"),
        )

    def present(self, timeout_s: float = 2.0) -> bool:
        attempts = 2
        try:
            self.line.request("ID", attempts=attempts, timeout_s=timeout_s / attempts)
        except ProbeTimeout:
            return False
        except ProbeError:
            return True  # a refusal is an answer
        return True

    # ------------------------------------------------------------------ samples

    @contextlib.contextmanager
    def stream(self) -> Iterator[AsciiReader]:
        if self._stream_open:
            raise ProbeError(f"{self.line.name}: already streaming")
        self.sample_rate_hz = self._apply_rate()  # a power cycle resets it
        self._stream_open = True
        line = self.line
        try:
            line.samples.reset()
            line.streaming = True
            try:
                line.request("STREAM", 1)
                # everything up to the probe's latest sample now is stale: never used
                base = self._int(line.request("LAST"), "LAST")
                line.samples.start(base, self._clock.now(), self.sample_rate_hz)
                yield AsciiReader(self)
            except BaseException:
                line.streaming = False
                with contextlib.suppress(ProbeError):
                    line.request("STREAM", 0)
                raise
            line.streaming = False
            line.request("STREAM", 0)
        finally:
            self._stream_open = False

    def capture(self, n_samples: int) -> SampleBlock:
        with self.stream() as samples:
            return samples.read(n_samples)

    # ------------------------------------------------------------------ calibration

    def _calibration(self, word: str) -> pr.Calibration | None:
        fields = self.line.request(word)
        if fields == ["0"]:
            return None
        try:
            return pr.Calibration.parse(fields)
        except pr.LineError as exc:
            raise ProbeError(f"{self.line.name}: {word} holds an invalid calibration: "
                             f"{exc}") from None

    def read_active_calibration(self) -> ActiveCalibration:
        cal = self._calibration("CAL")
        if cal is None:
            return ActiveCalibration(0, 0, 0, None)
        return ActiveCalibration(1, int(cal.crc, 16), cal.sequence,
                                 _coefficients(cal, self.identify().serial))

    def accepts_layout(self, layout: str) -> bool:
        return layout in CAPABILITIES.layouts  # every ASCII-9 firmware: constant only

    def write_calibration(self, coefficients: ProbeCoefficients) -> WriteReport:
        if not isinstance(coefficients, ProbeCoefficients):  # e.g. calib.thermal's
            raise BadInput(
                f"{self.line.name}: the {MODEL} holds constant coefficients only "
                f"(layouts {', '.join(CAPABILITIES.layouts)}): nothing was written"
            )
        return _WriteBack(self, coefficients).run()

    def calibrated_output(self, n_samples: int) -> CalibratedBlock:
        """``n_samples`` distinct samples from ``OUT`` (the latest sample, raw and as the
        probe calibrates it), one sample period apart."""
        if n_samples < 1:
            raise BadInput(f"sample count must be at least 1, got {n_samples}")
        rows: list[tuple[int, np.ndarray]] = []
        for _ in range(3 * n_samples):
            counter, values = _out(self.line.name, self.line.request("OUT"))
            if not rows or counter != rows[-1][0]:
                rows.append((counter, values))
                if len(rows) == n_samples:
                    break
            self._clock.sleep(1.0 / self.sample_rate_hz)
        else:
            raise ProbeError(f"{self.line.name}: OUT gave {len(rows)} distinct samples in "
                             f"{3 * n_samples} requests, not {n_samples}")
        v = np.array([r[1] for r in rows])
        n = len(rows)
        return CalibratedBlock(
            counter=np.array([r[0] for r in rows], dtype=np.int64), acc=v[:, 0:3],
            mag=v[:, 3:6], temperature_c=np.full(n, np.nan), gravity_g=v[:, 6:9],
            field_ut=v[:, 9:12],
        )

    def undo_write(self, report: WriteReport) -> Rollback:
        """``REVERT`` the calibration ``report`` committed: its backup (the one before it,
        or none) becomes active again; confirmed with ``CAL``."""
        crc = f"{report.crc:08X}"
        previous = f"{report.previous_crc:08X}" if report.previous_slot else "0"
        return _WriteBack.revert(self.line, self, crc, previous, bool(report.previous_slot))

    def reset(self) -> None:
        """``RESET``: the probe restarts (RAM lost, its memory kept) and answers again."""
        self.line.streaming = False
        self.line.request("RESET")
        timeout_s = detect_timeout_s(self.line._settings)
        if not self.present(timeout_s):
            raise ProbeTimeout(f"{self.line.name}: no answer within {timeout_s:g} s after RESET")
        self.sample_rate_hz = self._apply_rate()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(ProbeError):  # best effort: the probe may be gone
            if self.line.streaming:
                self.line.streaming = False
                self.line.request("STREAM", 0, attempts=1)
        self.line.close()


class AsciiReader:
    """The open stream (``rig.devices.SampleStream``)."""

    def __init__(self, probe: AsciiProbe) -> None:
        self._probe = probe

    def read(self, n: int, timeout_s: float | None = None) -> SampleBlock:
        if n < 1:
            raise BadInput(f"sample count must be at least 1, got {n}")
        p = self._probe
        clock = p._clock
        if timeout_s is None:
            margin = 2.0 if clock.virtual else 2.0 * max(1.0, clock.scale)
            timeout_s = n / p.sample_rate_hz * 1.5 + margin
        try:
            items, _ = p.line.samples.take(n, timeout_s, clock)
        except ProbeTimeout as exc:
            raise ProbeTimeout(f"{p.line.name}: {exc}") from None
        samples = [s for _, s in items]
        return SampleBlock(
            counter=np.array([c for c, _ in items], dtype=np.int64),
            acc=np.array([s.acc for s in samples], dtype=float).reshape(-1, 3),
            mag=np.array([s.mag for s in samples], dtype=float).reshape(-1, 3),
            temperature_c=np.array([s.temperature_raw / 100 for s in samples], dtype=float),
            host_time_s=np.array([s.host_time_s for s in samples], dtype=float),
            dropped=n - len(samples),
        )


def _numbers(c: ProbeCoefficients) -> np.ndarray:
    return np.concatenate([c.accelerometer.matrix.ravel(), c.accelerometer.bias,
                           c.magnetometer.matrix.ravel(), c.magnetometer.bias])


def _coefficients(cal: pr.Calibration, serial: str) -> ProbeCoefficients:
    import math

    from calib.model import ReferenceField, SensorCalibration

    n = np.array(cal.numbers)
    return ProbeCoefficients(
        accelerometer=SensorCalibration(n[0:9].reshape(3, 3), n[9:12], "g"),
        magnetometer=SensorCalibration(n[12:21].reshape(3, 3), n[21:24], "uT"),
        reference=ReferenceField(math.nan, None),
        method="eeprom",
        serial=serial,
        fit={"source": "ASCII-9 active calibration", "sequence": cal.sequence,
             "crc": f"0x{cal.crc}"},
    )


class _WriteBack:
    """Stage, read back, commit, confirm, check one sample; on any failure after the
    commit, revert to the calibration it replaced (the ASCII-9 keeps it as its backup,
    "none" included), and confirm."""

    def __init__(self, probe: AsciiProbe, coefficients: ProbeCoefficients) -> None:
        self.probe, self.coefficients = probe, coefficients
        self.name = probe.line.name

    def run(self) -> WriteReport:
        p = self.probe
        try:
            serial = p.identify().serial
            previous = p._calibration("CAL")
        except ProbeError as exc:
            raise WriteBackError("identify", str(exc)) from exc
        if self.coefficients.serial != serial:
            raise BadInput(
                f"calibration write-back refused at step 'check serial': the coefficients are "
                f"for {self.coefficients.serial or 'no probe serial'}, the probe is {serial}"
            )
        numbers = _numbers(self.coefficients)
        if not np.all(np.isfinite(numbers)):
            raise BadInput("calibration write-back refused at step 'encode': the coefficients "
                           "are not finite")
        cal = pr.make_calibration((previous.sequence if previous else 0) + 1, numbers)
        stage = "stage"
        committed = False
        try:
            got = p.line.request("STAGE", *cal.fields())
            if got != [str(cal.sequence), cal.crc]:
                raise ProbeError(f"{self.name}: STAGE answered {got}")
            stage = "read back"
            back = p._calibration("STAGED")
            if back is None or back.fields() != cal.fields():
                raise ProbeError(f"{self.name}: the staged calibration reads back different")
            stage = "commit"
            committed = True  # from the command on: a lost answer may still have committed
            p.line.request("COMMIT", cal.crc)
            stage = "confirm active CRC"
            active = p._calibration("CAL")
            if active is None or active.crc != cal.crc:
                raise ProbeError(f"{self.name}: the active calibration is "
                                 f"{active.crc if active else 'none'}, expected {cal.crc}")
            stage = "sanity check"
            gravity, field_ut, counter = self.sanity_check(cal)
        except Exception as exc:
            rollback = self.roll_back(cal, previous) if committed else Rollback(
                True, False, "nothing had changed: the staged calibration was never committed")
            raise WriteBackError(stage, str(exc), rollback) from exc
        except BaseException:
            if committed:
                self.roll_back(cal, previous)
            raise
        return WriteReport(
            slot=1, sequence=cal.sequence, crc=int(cal.crc, 16),
            previous_slot=1 if previous else 0,
            previous_crc=int(previous.crc, 16) if previous else 0,
            check_gravity_g=gravity, check_field_ut=field_ut, check_counter=counter,
        )

    def sanity_check(self, cal: pr.Calibration) -> tuple[tuple, tuple, int]:
        counter, values = _out(self.name, self.probe.line.request("OUT"))
        raw_acc, raw_mag, gravity, field_ut = values[0:3], values[3:6], values[6:9], values[9:12]
        expected_g, expected_b = cal.apply(raw_acc, raw_mag)
        problems = []
        lo, hi = CHECK_GRAVITY_NORM_G
        if not lo <= np.linalg.norm(gravity) <= hi:
            problems.append(f"|gravity| is {np.linalg.norm(gravity):.4f} g, not about 1 g")
        if np.max(np.abs(gravity - expected_g)) > CHECK_GRAVITY_TOLERANCE_G:
            problems.append(f"gravity {np.round(gravity, 5).tolist()} g differs from the "
                            f"calibration's {np.round(expected_g, 5).tolist()} g")
        if np.max(np.abs(field_ut - expected_b)) > CHECK_FIELD_TOLERANCE_UT:
            problems.append(f"field {np.round(field_ut, 3).tolist()} µT differs from the "
                            f"calibration's {np.round(expected_b, 3).tolist()} µT")
        if problems:
            raise ProbeError(f"{self.name}: calibrated output (sample {counter}): "
                             + "; ".join(problems))
        return tuple(gravity.tolist()), tuple(field_ut.tolist()), counter

    def roll_back(self, cal: pr.Calibration, previous: pr.Calibration | None) -> Rollback:
        want = previous.crc if previous else "0"
        return self.revert(self.probe.line, self.probe, cal.crc, want, previous is not None)

    @staticmethod
    def revert(line: AsciiLine, probe: AsciiProbe, crc: str, want: str, had: bool) -> Rollback:
        """``REVERT,crc`` and confirm with ``CAL`` that ``want`` (a CRC, "0": none) is active."""
        try:
            line.request("REVERT", crc)
            active = probe._calibration("CAL")
        except ProbeError as exc:
            return Rollback(False, True, f"rollback: {exc}")
        now = active.crc if active else "0"
        what = (f"reverted to the previous calibration (CRC {want})" if had
                else "reverted: the probe stays uncalibrated")
        return Rollback(now == want, True, what, 1 if active else 0,
                        int(now, 16) if active else 0)


def _out(name: str, fields: list[str]) -> tuple[int, np.ndarray]:
    """``OUT``'s counter and its 12 numbers: raw acc, raw mag (counts), gravity, field."""
    try:
        counter = int(fields[0])
        values = np.array([float(x) for x in fields[1:]])
    except (IndexError, ValueError):
        raise ProbeError(f"{name}: OUT answered {fields}") from None
    if values.shape != (12,) or not np.all(np.isfinite(values)):
        raise ProbeError(f"{name}: OUT answered {fields}")
    return counter, values


def open_probe(settings: AsciiSettings, sample_rate_hz: int, clock: Clock,
               *, require_present: bool = True) -> AsciiProbe:
    line = AsciiLine(settings, clock)
    try:
        probe = AsciiProbe(line, clock, sample_rate_hz, probe_present=False)
        if require_present:
            timeout_s = detect_timeout_s(settings)
            if not probe.present(timeout_s):
                raise ProbeTimeout(f"{line.name}: no probe found (no answer within "
                                   f"{timeout_s:g} s): is it connected and powered?")
            probe.sample_rate_hz = probe._apply_rate()
        return probe
    except BaseException:
        line.close()
        raise


def detect_timeout_s(settings: AsciiSettings) -> float:
    return settings.timeout_s * (settings.retries + 1)
