"""The simulated ASCII-9, served on a real serial line: a pty pair (``rig.sim.ptypair``), the
simulator's end opened with pyserial exactly as the station opens its own.

The physics is the bench's: every sample is taken at its own clock time from the shared
``World`` (``probe_vectors(t)``: what the probe's axes feel as the simulated stand holds
it), through the probe's truth drawn from its serial (``calib.synthetic``), plus noise.
Its non-volatile memory (active and backup calibration) is a JSON file per serial in the
state directory, written atomically; the staging area is RAM.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np
import serial

from calib.model import ProbeCoefficients
from calib.synthetic import ProbeTruth, draw_sensor_errors
from rig.config import ProbeConfig, SimProbeConfig
from rig.devices import validate_serial
from rig.sim.ptypair import PtyPair
from rig.sim.world import World
from rig_probe_ascii import protocol as pr
from rig_probe_ascii.driver import MODEL

ACC_COUNTS_PER_G = 4000
MAG_COUNTS_PER_UT = 50
FULL_SCALE_G, FULL_SCALE_UT = 3.2, 160.0  # what the sensors span: their bias is ±5 % of it
RATES_HZ = (10, 200)
FIRMWARE = "1.3.0"
# wall time the host may leave the line unread before lines are lost: far above the pauses of
# a loaded host (a real UART loses them sooner; the simulated line must not fail a test)
WRITE_STALL_S = 5.0
FAULT_OFFSET_G = 0.05  # fail_writes: the calibrated output misapplies the calibration
BURST = 500  # samples taken in one go at most (a long gap is taken in bursts)


def truth(serial_number: str, acc_counts_per_g: int = ACC_COUNTS_PER_G,
          mag_counts_per_ut: int = MAG_COUNTS_PER_UT) -> ProbeTruth:
    """The sensor errors of the simulated ASCII-9 with this serial (drawn from it)."""
    rng = np.random.default_rng([int(validate_serial(serial_number)[3:]), 9])
    return ProbeTruth(
        draw_sensor_errors(rng, full_scale_counts=FULL_SCALE_G * acc_counts_per_g),
        draw_sensor_errors(rng, full_scale_counts=FULL_SCALE_UT * mag_counts_per_ut),
        acc_counts_per_g, mag_counts_per_ut,
    )


def certificate(serial_number: str, dip_deg: float, total_field_ut: float) -> ProbeCoefficients:
    """A simulated ASCII-9's certificate: the exact coefficients of its truth, as a
    calibration lab would issue them for a master probe (``rig qualify --sim``)."""
    exact = truth(serial_number).coefficients(dip_deg, total_field_ut, serial_number)
    return ProbeCoefficients(
        exact.accelerometer, exact.magnetometer, exact.reference, "certificate",
        serial_number, {"issued_by": "the simulated calibration lab (rig --sim)"},
    )


class SimAsciiProbe:
    """A ``rig.drivers.SimProbeDevice``: ``start()``/``stop()`` with the bench."""

    interface = "serial"
    driver = "ascii"  # the driver the station config is pointed at it with
    acc_counts_per_g, mag_counts_per_ut = ACC_COUNTS_PER_G, MAG_COUNTS_PER_UT
    counter_modulo = pr.COUNTER_MODULO

    def __init__(self, world: World, settings: SimProbeConfig, state_dir: Path) -> None:
        self.world, self.settings = world, settings
        self._state_dir = Path(state_dir)
        self._use(settings.serial)
        self.endpoint = ""
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._wake = threading.Event()  # the stream started, or the probe stops
        self._threads: list[threading.Thread] = []
        self._pair: PtyPair | None = None
        self._write_lock = threading.Lock()
        self.lines_lost = 0
        self._port: serial.Serial | None = None
        self.present = True
        self.failing_writes = False
        self._boot()

    # ------------------------------------------------------------------ state

    def _use(self, serial_number: str) -> None:
        """Become the probe with this serial: its truth and its memory file."""
        self.serial = validate_serial(serial_number, "[sim.probe] serial")
        number = int(self.serial[3:])
        self.truth = truth(self.serial, self.acc_counts_per_g, self.mag_counts_per_ut)
        self._noise = np.random.default_rng([number, 10])
        self.memory_path = self._state_dir / f"{self.serial}.ascii9.json"

    def _boot(self) -> None:
        """Power-up: RAM is lost (rate, streaming, staging), the counter restarts."""
        self.rate_hz = 100
        self.streaming = False
        self.staged: pr.Calibration | None = None
        self.counter = 0
        self._t0 = self.world.clock.now()
        self._k = 1
        self._unread = (0, self._t0)  # the boot sample (k = 0), taken when read

    def _load(self) -> dict[str, pr.Calibration | None]:
        try:
            doc = json.loads(self.memory_path.read_text())
        except FileNotFoundError:
            return {"active": None, "backup": None}
        return {k: pr.Calibration.parse(v) if v else None for k, v in doc.items()}

    def _save(self, memory: dict[str, pr.Calibration | None]) -> None:
        doc = {k: v.fields() if v else None for k, v in memory.items()}
        self.memory_path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.memory_path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f)
        os.replace(tmp, self.memory_path)

    @property
    def latest(self) -> tuple[int, np.ndarray, np.ndarray, int]:
        """The latest sample (what OUT reads); one taken with the stream off is taken when
        read, from a generator of its own time: the same whenever that is."""
        if self._unread is not None:
            counter, t = self._unread
            self._unread = None
            noise = np.random.default_rng([int(self.serial[3:]), 11, round(t * 1e6)])
            self._latest = self._take([t], [counter], noise)[0][0]
        return self._latest

    def _take(self, ts: list[float], counters: list[int], noise: np.random.Generator
              ) -> tuple[list[tuple[int, np.ndarray, np.ndarray, int]], list[list[int]]]:
        """The samples at clock times ``ts`` in one go (a burst the station waited for),
        the same as taken one by one (each sample's draws in the same order: the
        accelerometer's three, then the magnetometer's); and their counts as ints."""
        gravity_g, field_ut = self.world.probe_vectors_many(ts)
        acc, mag = self.truth.raw(gravity_g, field_ut)
        s = self.settings
        sigma = np.repeat([s.acc_noise_mg * 1e-3 * self.acc_counts_per_g,
                           s.mag_noise_ut * self.mag_counts_per_ut], 3)
        raw = np.rint(np.hstack([acc, mag]) + noise.standard_normal((len(ts), 6)) * sigma)
        temperature = round(s.ambient_c * 100)
        samples = [(c, r[:3], r[3:], temperature) for c, r in zip(counters, raw, strict=True)]
        return samples, raw.astype(int).tolist()

    def _catch_up(self) -> list[bytes]:
        """Take every sample due by now, each at its own time; the lines of those taken
        while streaming, to send (outside the lock: the line may be slow)."""
        now = self.world.clock.now()
        lines = []
        if not self.streaming:
            # only the latest sample is ever read (OUT, LAST): skip to the last one due, its
            # counter as if each had been taken, and take it only when it is read (how many
            # were skipped depends on how late this ran, what is read does not)
            due = int(np.floor((now - self._t0) * self.rate_hz)) - self._k + 1
            if due > 0:
                self.counter = (self.counter + due) % self.counter_modulo
                self._k += due
                self._unread = (self.counter, self._t0 + (self._k - 1) / self.rate_hz)
            return lines
        while (t := self._t0 + self._k / self.rate_hz) <= now:
            ts = [t]
            while len(ts) < BURST and (
                    u := self._t0 + (self._k + len(ts)) / self.rate_hz) <= now:
                ts.append(u)
            counters = [(self.counter + 1 + i) % self.counter_modulo for i in range(len(ts))]
            samples, counts = self._take(ts, counters, self._noise)
            self.counter, self._unread, self._latest = counters[-1], None, samples[-1]
            self._k += len(ts)
            if self.present:
                temperature = samples[0][3]
                lines += [pr.encode("S", c, *x, temperature)
                          for c, x in zip(counters, counts, strict=True)]
        return lines

    # ------------------------------------------------------------------ the line

    def _send(self, *lines: bytes) -> None:
        """Put lines on the line; a host that does not read for WRITE_STALL_S loses them
        (as a real UART's buffer overflows), it never stalls the probe's answers for long."""
        if self._port is None or not lines:
            return
        with self._write_lock:
            for line in lines:
                try:
                    self._port.write(line)
                except serial.SerialTimeoutException:
                    self.lines_lost += 1
                except (serial.SerialException, OSError):
                    return

    def _sampling(self) -> None:
        clock = self.world.clock
        while not self._stop.is_set():
            with self._lock:
                lines = self._catch_up()
                due = self._t0 + self._k / self.rate_hz
                idle = not self.streaming
                if idle:
                    self._wake.clear()
            self._send(*lines)
            if idle:
                # with the stream off nothing is sent: each command catches up what it reads
                self._wake.wait()
            elif clock.virtual:
                clock.wait_until(self._stop, due)
            else:
                clock.wait(self._stop, max(due - clock.now(), 0.002 * clock.scale))

    def _serve(self) -> None:
        reader = pr.LineReader()
        port = self._port
        assert port is not None
        while not self._stop.is_set():
            try:
                data = port.read(max(1, port.in_waiting))
            except (serial.SerialException, OSError, TypeError):
                return
            for fields in reader.feed(data) if data else ():
                if not self.present:
                    continue  # off the line: silence
                if self.world.clock.virtual and self.settings.reply_latency_s:
                    self.world.clock.sleep(self.settings.reply_latency_s)
                with self._lock:
                    lines = self._catch_up()  # what was due came before this command
                    reply = self._answer(fields)
                self._send(*lines, pr.encode(*reply))

    def _answer(self, fields: list[str]) -> list[Any]:
        word, args = fields[0], fields[1:]
        try:
            return [word, *self._command(word, args)]
        except _Refused as exc:
            return ["ERR", word, str(exc)]

    def _command(self, word: str, args: list[str]) -> list[Any]:
        if word == "ID" and not args:
            return [self.serial, MODEL, FIRMWARE, self.acc_counts_per_g, self.mag_counts_per_ut]
        if word == "RATE":
            if args:
                rate = _integer(args)
                if not RATES_HZ[0] <= rate <= RATES_HZ[1]:
                    raise _Refused("RANGE")
                # from the latest sample on, one every 1 / rate
                self._t0 = self._t0 + (self._k - 1) / self.rate_hz
                self._k, self.rate_hz = 1, rate
            return [self.rate_hz]
        if word == "STREAM" and args in (["0"], ["1"]):
            self.streaming = args == ["1"]
            if self.streaming:
                self._wake.set()
            return args
        if word == "LAST" and not args:
            return [self.counter]
        if word == "OUT" and not args:
            active = self._load()["active"]
            if active is None:
                raise _Refused("NOCAL")
            c, acc, mag, _ = self.latest
            g, b = active.apply(acc, mag)
            if self.failing_writes:
                g = g + np.array([FAULT_OFFSET_G, 0.0, 0.0])
            return [c, *(int(x) for x in acc), *(int(x) for x in mag),
                    *(pr.number(float(x)) for x in (*g, *b))]
        if word in ("CAL", "STAGED") and not args:
            cal = self._load()["active"] if word == "CAL" else self.staged
            return cal.fields() if cal else [0]
        if word == "STAGE":
            try:
                cal = pr.Calibration.parse(args)
            except pr.LineError:
                raise _Refused("CRC") from None
            self.staged = cal
            return [cal.sequence, cal.crc]
        if word == "COMMIT" and len(args) == 1:
            memory = self._load()
            if memory["active"] is not None and memory["active"].crc == args[0]:
                return [memory["active"].sequence, args[0]]  # again: already done
            if self.staged is None or self.staged.crc != args[0]:
                raise _Refused("NOSTAGE")
            self._save({"active": self.staged, "backup": memory["active"]})
            return [self.staged.sequence, self.staged.crc]
        if word == "RESET" and not args:
            self._boot()  # answered, then up again at once: RAM lost, memory kept
            return []
        if word == "REVERT" and len(args) == 1:
            memory = self._load()
            active = memory["active"]
            if active is not None and active.crc == args[0]:
                memory = {"active": memory["backup"], "backup": None}
                self._save(memory)
            now = memory["active"]
            return [now.sequence, now.crc] if now else [0]
        raise _Refused("BADCMD")

    # ------------------------------------------------------------------ the bench's

    def start(self) -> SimAsciiProbe:
        self._pair = PtyPair("sim ascii probe line")
        self.endpoint = self._pair.client_path
        self._port = serial.Serial(self._pair.device_path, baudrate=115200, timeout=0.05,
                                   write_timeout=WRITE_STALL_S)
        for target, name in ((self._serve, "serve"), (self._sampling, "sampling")):
            thread = threading.Thread(target=target, name=f"sim ascii probe {name}",
                                      daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        if self._port is not None:
            self._port.close()
        if self._pair is not None:
            self._pair.close()

    def probe_config(self, base: ProbeConfig) -> ProbeConfig:
        import dataclasses

        from rig_probe_ascii.driver import AsciiSettings

        settings = base.settings if isinstance(base.settings, AsciiSettings) else AsciiSettings()
        return dataclasses.replace(
            base, driver=self.driver, settings=dataclasses.replace(settings, port=self.endpoint)
        )

    def remove(self) -> None:
        with self._lock:
            self.present = False

    def insert(self, serial_number: str | None = None) -> None:
        """Put the probe (or the one with ``serial_number``) on the line: it boots."""
        with self._lock:
            if serial_number is not None and serial_number != self.serial:
                self._use(serial_number)
            self.present = True
            self._boot()

    def fail_writes(self, on: bool) -> None:
        self.failing_writes = on

    def set_counter(self, value: int) -> None:
        """The next sample's counter is ``value`` (the kit's windows past a wrap, P8)."""
        with self._lock:
            lines = self._catch_up()  # what was due came first
            self.counter = (value - 1) % self.counter_modulo
            # what LAST answers (the latest's counter) and OUT, when it reads the latest
            if self._unread is not None:
                self._unread = (self.counter, self._unread[1])
            else:
                self._latest = (self.counter, *self._latest[1:])
        self._send(*lines)

class _Refused(Exception):
    """A command the probe answers with $ERR,<word>,<code>."""


def _integer(args: list[str]) -> int:
    try:
        (value,) = (int(a) for a in args)
    except ValueError:
        raise _Refused("BADARG") from None
    return value
