"""The simulated INC-3AM, independent of its transport: the hardware (sensors with a
known truth, EEPROM kept in a file, power), the firmware (the object dictionary of the
datasheet, sampling, calibration slots) and the fault-injection harness.

``SimProbe`` is the hardware; a front-end subclass (``probe_can.SimCanProbe``,
``probe_serial.SimSerialProbe``) puts each power-on session's ``ProbeFirmware`` on its
line. Physics: every sample is taken at its own clock time ``t`` from the shared
``World`` (``probe_vectors(t)``: gravity and field in the probe frame from one
orientation lookup), so the stand's ringing and
repeatability are felt; then the probe's truth ``raw = W·v + b``, temperature drift,
noise, INTEGER16 rounding and clipping.
"""

from __future__ import annotations

import collections
import dataclasses
import random
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from canopen.objectdictionary import ODVariable
from canopen.sdo.exceptions import SdoAbortedError
from numpy.polynomial import chebyshev
from numpy.typing import NDArray

from calib.synthetic import (
    DriftBounds,
    ProbeTruth,
    SensorDrift,
    ThermalTruth,
    draw_drift,
    draw_probe_truth,
)
from rig.config import ProbeFaults, SimProbeConfig
from rig.devices import validate_serial
from rig.errors import BadInput
from rig.probe import od as odm
from rig.probe.block import (
    BlockError,
    CalibrationBlock,
    block_crc_field,
    decode_block,
    largest_block,
)
from rig.sim.eeprom import Eeprom
from rig.sim.world import PastStates, World

INT16 = (-32768, 32767)
BURST = 500  # samples taken in one go at most (a long gap is taken in bursts)
BOOT_TIME_S = 0.1  # clock seconds a reboot keeps the probe silent
TRUTH_RANGE_C = (-40.0, 175.0)  # the sensors' truth is defined (and held flat beyond)
ABORT_NOT_IN_OD = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_LENGTH = 0x06070010
ABORT_RANGE = 0x06090030
ABORT_TOO_HIGH = 0x06090031
ABORT_TOO_LOW = 0x06090032
ABORT_NO_RESOURCE = 0x060A0023


class PowerLost(Exception):
    """The simulated supply failed in the middle of a request: there is no answer."""


@dataclass(frozen=True)
class SimSample:
    counter: int  # 16-bit
    acc: tuple[int, int, int]
    mag: tuple[int, int, int]
    temperature_raw: int  # 0.01 °C
    t: float  # clock time the sample was taken


@dataclass
class ProbeStats:
    """What the simulated probe did, for tests and benchmarks (plain counters)."""

    boots: int = 0
    samples_taken: int = 0
    samples_streamed: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0  # by the drop_rate fault
    frames_corrupted: int = 0  # by the corrupt_rate fault
    samples_lost: int = 0  # streamed samples that cannot arrive whole (faults, overflow)
    requests: int = 0
    line_overflows: int = 0  # serial: the host did not read, frames had to be discarded


def _apply(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """W·v for each of n vectors (n, 3): W one matrix (3, 3) or one per vector (n, 3, 3)."""
    return (w @ v[..., None])[..., 0]


def _abort(code: int) -> SdoAbortedError:
    return SdoAbortedError(code)


class _Noise:
    """A generator of sensor noise and its vibration (an Ornstein–Uhlenbeck process,
    stationary from the first sample, exact over any gap between samples)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._vib, self._vib_t = np.zeros(3), None

    def vibration_g(self, t: float, sigma_mg: float, correlation_s: float,
                    z: np.ndarray) -> np.ndarray:
        """The vibration at ``t`` (g, probe frame) of 1σ ``sigma_mg`` per axis, from three
        standard normal draws ``z``."""
        sigma = sigma_mg * 1e-3
        if self._vib_t is None:
            self._vib = sigma * z
        else:
            rho = np.exp(-max(t - self._vib_t, 0.0) / correlation_s)
            self._vib = rho * self._vib + np.sqrt(1.0 - rho**2) * (sigma * z)
        self._vib_t = t
        return self._vib


class ProbeFirmware:
    """One power-on session of the INC-3AM: everything in RAM is lost at power-off.

    Object access raises ``SdoAbortedError`` with the datasheet's codes; both
    front-ends turn that into their own refusal (an SDO abort, an ERROR frame).
    """

    def __init__(self, hw: SimProbe) -> None:
        self.hw = hw
        self.od = odm.load_od(hw.node_id)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._stream_on = threading.Event()  # wakes the sampling thread (or its stop)
        self.alive = True
        self._streaming = False
        self.sample_rate_hz = int(self.od[odm.SAMPLE_RATE].default)
        self.heartbeat_ms = int(self.od[odm.HEARTBEAT_TIME].default)
        self._boot_t = hw.world.clock.now()
        # the streamed samples draw their noise from a generator of their own, so they are
        # the same samples however late the sampling thread ran while the stream was off
        # (it then takes a timing-dependent few of the samples due, only the latest seen;
        # each of those draws from a generator of its own time: _take)
        self._streamed_noise = _Noise(np.random.default_rng([hw.serial_number, hw.stats.boots,
                                                             1]))
        self._counter = hw.counter_start
        self._blocks: dict[int, CalibrationBlock | None] = {s: self._valid(s) for s in (1, 2)}
        self.active = self._power_up_slot()
        self.latest = self._take(self._boot_t)
        # sample k of the current rate is at t0 + k / rate exactly (no accumulated error);
        # the boot sample (k = 0) is ``latest`` already
        self._t0, self._k, self._rate = self._boot_t, 1, self.sample_rate_hz
        self._thread = threading.Thread(
            target=self._sampling, name=f"sim probe {hw.serial} sampling", daemon=True
        )

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self.alive = False
        self._streaming = False
        self._stop.set()
        self._stream_on.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join()

    # ------------------------------------------------------------------ EEPROM slots

    def _valid(self, slot: int) -> CalibrationBlock | None:
        try:
            return decode_block(self.hw.eeprom.slot(slot))
        except BlockError:
            return None

    def _power_up_slot(self) -> int:
        """The valid slot with the highest sequence number (A on a tie), 0 if none."""
        valid = [(b.sequence, -s, s) for s, b in self._blocks.items() if b is not None]
        return max(valid)[2] if valid else 0

    def _write_slot(self, slot: int, data: bytes) -> None:
        if len(data) > largest_block(self.hw.settings.firmware):
            raise _abort(ABORT_RANGE)  # a layout-2 block on firmware before 2.5
        try:
            block = decode_block(data)
        except BlockError:
            raise _abort(odm.ABORT_BLOCK_REFUSED) from None
        if block.serial_number != self.hw.reported_serial_number:
            raise _abort(odm.ABORT_BLOCK_REFUSED)
        torn_after = self.hw.take_torn_write()
        if torn_after is not None:
            self.hw.eeprom.write(slot, data, torn_after)
            self.alive = False
            self._streaming = False
            self.hw.power_loss()
            raise PowerLost(f"power lost after {torn_after} bytes of a slot write")
        self.hw.eeprom.write(slot, data)
        self._blocks[slot] = block

    def _activate(self, slot: int) -> None:
        if slot not in odm.SLOT_INDEX:
            raise _abort(ABORT_RANGE)
        if self._blocks[slot] is None:
            raise _abort(odm.ABORT_INVALID_SLOT)
        self.active = slot

    def _calibrated(self) -> tuple[float, ...]:
        block = self._blocks.get(self.active)
        if block is None:
            raise _abort(odm.ABORT_NO_DATA)
        f32 = np.float32
        raw = self.latest
        # layout 2: the polynomials at the sample's own temperature (clamped), in REAL32
        c = block.numbers_at(raw.temperature_raw / 100.0).astype(f32)
        g = c[0:9].reshape(3, 3) @ (np.array(raw.acc, f32) - c[9:12])
        b = c[12:21].reshape(3, 3) @ (np.array(raw.mag, f32) - c[21:24])
        g[0] += f32(self.hw.faults.calibrated_offset_g)  # a firmware that misapplies the block
        return (*g.tolist(), *b.tolist())

    # ------------------------------------------------------------------ objects

    def _find(self, index: int, subindex: int) -> ODVariable:
        if index not in self.od:
            raise _abort(ABORT_NOT_IN_OD)
        try:
            return odm.variable(self.od, index, subindex)
        except KeyError:
            raise _abort(ABORT_NO_SUBINDEX) from None

    def read_object(self, index: int, subindex: int) -> bytes:
        var = self._find(index, subindex)
        if not var.readable:
            raise _abort(ABORT_WRITE_ONLY)
        with self._lock:
            self.catch_up()  # the values of now, however late the sampling thread is
            value = self._value(index, subindex, var)
        return var.encode_raw(value)

    def _value(self, index: int, subindex: int, var: ODVariable) -> object:
        s = self.latest
        if index == odm.RAW and subindex:
            return (*s.acc, *s.mag, s.temperature_raw, s.counter)[subindex - 1]
        if index == odm.CALIBRATED and subindex:
            return self._calibrated()[subindex - 1]
        dynamic = {
            (odm.IDENTITY, 4): self.hw.reported_serial_number,
            (odm.SOFTWARE_VERSION, 0): self.hw.settings.firmware,
            (odm.HEARTBEAT_TIME, 0): self.heartbeat_ms,
            (odm.SAMPLE_RATE, 0): self.sample_rate_hz,
            (odm.ACTIVE_SLOT, 0): self.active,
            (odm.LARGEST_BLOCK, 0): largest_block(self.hw.settings.firmware),
        }
        if (index, subindex) in dynamic:
            return dynamic[(index, subindex)]
        if index in (odm.SLOT_A, odm.SLOT_B):
            return self.hw.eeprom.slot(1 if index == odm.SLOT_A else 2)
        if index == odm.ACTIVE_CRC:
            return block_crc_field(self.hw.eeprom.slot(self.active)) if self.active else 0
        if var.default is None:
            raise _abort(ABORT_NO_RESOURCE)
        return var.default

    def write_object(self, index: int, subindex: int, data: bytes) -> None:
        var = self._find(index, subindex)
        if not var.writable:
            raise _abort(ABORT_READ_ONLY)
        if var.fixed_size and len(data) != len(var) // 8:
            raise _abort(ABORT_LENGTH)
        with self._lock:
            self.catch_up()  # what was due came before this write
            if index in (odm.SLOT_A, odm.SLOT_B):
                self._write_slot(1 if index == odm.SLOT_A else 2, bytes(data))
                return
            value = var.decode_raw(bytes(data))
            if index == odm.ACTIVE_SLOT:
                self._activate(value)
            elif index == odm.SAMPLE_RATE:
                if value > var.max:
                    raise _abort(ABORT_TOO_HIGH)
                if value < var.min:
                    raise _abort(ABORT_TOO_LOW)
                self.sample_rate_hz = value
            elif index == odm.HEARTBEAT_TIME:
                self.heartbeat_ms = value

    # ------------------------------------------------------------------ sampling

    def _temperatures_c(self, t: float) -> tuple[float, float]:
        """(the sensors' dies, the thermometer): the body's temperature (following the air)
        plus the self-heating since boot; the thermometer lags both by
        ``thermometer_lag_s`` (first order: the self-heating's lag in closed form)."""
        s = self.hw.settings
        body, thermometer_body = self.hw.temperatures_c(t)
        x, tau, lag = t - self._boot_t, s.warmup_tau_s, s.thermometer_lag_s
        heating = s.warmup_c * (1.0 - np.exp(-x / tau))
        if lag <= 0:
            lagged = heating
        elif abs(tau - lag) < 1e-9:
            lagged = s.warmup_c * (1.0 - np.exp(-x / tau) * (1.0 + x / tau))
        else:
            lagged = s.warmup_c * (
                1.0 - (tau * np.exp(-x / tau) - lag * np.exp(-x / lag)) / (tau - lag)
            )
        return body + heating, thermometer_body + lagged

    def _take(self, t: float) -> SimSample:
        return self._take_many([t], [self._counter])[0]

    def _take_many(self, ts: list[float], counters: list[int]) -> list[SimSample]:
        """The samples at clock times ``ts`` in one go (a burst the station waited for),
        the same as taken one by one: each sample's draws in the same order."""
        hw, s, n = self.hw, self.hw.settings, len(ts)
        gravity_g, field_ut = hw.world.probe_vectors_many(ts)
        temperatures = [self._temperatures_c(t) for t in ts]
        sensors = [hw.sensors_at(c) for c, _ in temperatures]
        # one temperature (to 0.01 °C) through a burst, as usual: its matrices as they are
        acc_w, acc_b, mag_w, mag_b = (
            sensors[0] if all(x is sensors[0] for x in sensors)
            else (np.stack(m) for m in zip(*sensors, strict=True)))
        acc = _apply(acc_w, gravity_g) + acc_b
        mag = _apply(mag_w, field_ut) + mag_b
        width = 9 if s.vibration_mg else 6  # per sample: the vibration's 3 draws, the noise's 6
        if self._streaming:
            sources = [self._streamed_noise] * n
            draws = self._streamed_noise.rng.standard_normal((n, width))
        else:
            # with the stream off only the latest sample is ever read, and how many were
            # taken before it depends on how late the sampling thread ran: each draws from
            # a generator of its own time (its vibration from the stationary distribution:
            # such reads are far apart against the vibration's correlation), so what 0x2000
            # and 0x2001 read is the same however late the thread ran
            sources = [_Noise(np.random.default_rng(
                [hw.serial_number, hw.stats.boots, 2, round(t * 1e6)])) for t in ts]
            draws = np.array([x.rng.standard_normal(width) for x in sources])
        if s.vibration_mg:
            vibration = np.array([
                x.vibration_g(t, s.vibration_mg, s.vibration_correlation_s, z)
                for x, t, z in zip(sources, ts, draws[:, :3], strict=True)])
            acc = acc + _apply(acc_w, vibration)
        raw = np.hstack([acc, mag]) + draws[:, width - 6:] * hw.noise_counts
        if hw.stuck_channel is not None:
            raw[:, hw.stuck_channel] = s.stuck_counts
        lo, hi = INT16
        counts = np.clip(np.rint(raw), lo, hi).astype(int).tolist()
        return [
            SimSample(c, tuple(x[:3]), tuple(x[3:]), min(max(round(th * 100), lo), hi), t)
            for c, x, (_, th), t in zip(counters, counts, temperatures, ts, strict=True)
        ]

    @property
    def streaming(self) -> bool:
        return self._streaming

    def set_streaming(self, on: bool) -> None:
        """Start or stop streaming now: every sample taken before now is decided (sent or
        not) as the stream was when it was taken, however late the sampling thread is."""
        with self._lock:
            self.catch_up()
            self._streaming = on and self.alive
            if self._streaming:
                self._stream_on.set()

    def catch_up(self) -> bool:
        """Take every sample that is due by now, streaming those taken while streaming is
        on; False once a fault rebooted the probe. Called with the lock held."""
        now = self.hw.world.clock.now()
        while self.alive and self._t0 + self._k / self._rate <= now:
            if not self._streaming and self.sample_rate_hz == self._rate:
                # nobody sees the samples in between (only the latest is read): skip to the
                # last one due, its counter as if each had been taken (hours of soak are
                # cheap, also after a rate written through 0x2200)
                skip = int(np.floor((now - self._t0) * self._rate)) - self._k
                if skip > 0:
                    self._counter = (self._counter + skip) % (1 << 16)
                    self._k += skip
                    self.hw.stats.samples_taken += skip
            if (t := self._t0 + self._k / self._rate) > now:
                break  # the skip's floor met the clock's rounding
            ts = [t]  # a rate written through 0x2200 starts after one more at the old rate
            while self.sample_rate_hz == self._rate and len(ts) < BURST and (
                    u := self._t0 + (self._k + len(ts)) / self._rate) <= now:
                ts.append(u)
            counters = [(self._counter + 1 + i) % (1 << 16) for i in range(len(ts))]
            for sample in self._take_many(ts, counters):
                self._counter, self.latest = sample.counter, sample
                self._k += 1
                if self.sample_rate_hz != self._rate:
                    self._t0, self._k, self._rate = sample.t, 1, self.sample_rate_hz
                self.hw.stats.samples_taken += 1
                if self._streaming and not self.hw.stream_out(sample):
                    self.alive = self._streaming = False  # a fault rebooted the probe
                    break
        return self.alive

    def _sampling(self) -> None:
        """Stream the samples as they fall due (bursts when the thread runs late; each is
        taken at its own clock time all the same). With the stream off nobody sees a
        sample until it is read, and a read takes it then (``catch_up``): the thread sleeps
        until the stream starts."""
        clock = self.hw.world.clock
        while not self._stop.is_set():
            with self._lock:
                if not self.catch_up():
                    return
                streaming = self._streaming
                due = self._t0 + self._k / self._rate
            if not streaming:
                self._stream_on.wait()
                self._stream_on.clear()  # the loop looks at the stream again before it waits
            elif clock.virtual:
                clock.wait_until(self._stop, due)
            else:  # no more than one wake-up per 2 ms of wall time
                clock.wait(self._stop, max(due - clock.now(), 0.002 * clock.scale))


class SimProbe:
    """The simulated probe's hardware and fault harness; subclasses add the line.

    Created off; ``start()`` (or ``with``) powers it up. ``remove()`` takes it off the
    line (silent: no heartbeat, no answers), ``insert(serial)`` puts it (or another probe)
    back: it boots pre-operational with streaming off. ``inject(faults)`` arms new faults
    at any time.
    """

    interface = ""
    endpoint = ""

    def __init__(
        self,
        world: World,
        settings: SimProbeConfig,
        node_id: int = odm.DEFAULT_NODE_ID,
        counter_start: int = 0,
    ) -> None:
        self.world = world
        self.settings = settings
        self.node_id = node_id
        self.counter_start = counter_start
        self.stats = ProbeStats()
        self.lost_counters: collections.deque[int] = collections.deque(maxlen=1 << 16)
        self.history: collections.deque[SimSample] = collections.deque(maxlen=1 << 14)
        self._power = threading.RLock()
        self._fault_lock = threading.Lock()
        self.firmware: ProbeFirmware | None = None
        self._closed = False
        self._use(self.settings.serial)
        self.inject(self.settings.faults)

    def _use(self, serial: str) -> None:
        """Become the probe with this serial: its truth, its drift, its EEPROM file."""
        s = self.settings
        self.serial = validate_serial(serial, "[sim.probe] serial")
        self.serial_number = int(self.serial[3:])
        self.truth: ProbeTruth = draw_probe_truth(np.random.default_rng(self.serial_number))
        t = self.truth
        self.acc_w = t.accelerometer.matrix(t.acc_counts_per_g)
        self.mag_w = t.magnetometer.matrix(t.mag_counts_per_ut)
        self.acc_b = np.asarray(t.accelerometer.bias_counts)
        self.mag_b = np.asarray(t.magnetometer.bias_counts)
        self.acc_noise_counts = s.acc_noise_mg * 1e-3 * t.acc_counts_per_g
        self.mag_noise_counts = s.mag_noise_ut * t.mag_counts_per_ut
        channels = ("acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z")
        self.noise_counts = np.repeat([self.acc_noise_counts, self.mag_noise_counts], 3)
        if s.noisy_axis:
            self.noise_counts[channels.index(s.noisy_axis)] *= s.noisy_factor
        self.stuck_channel = channels.index(s.stuck_axis) if s.stuck_axis else None
        direction = np.random.default_rng([self.serial_number, 1]).uniform(-1.0, 1.0, (2, 3))
        self.acc_drift_counts_per_c = (
            direction[0] * s.acc_drift_mg_per_c * 1e-3 * t.acc_counts_per_g
        )
        self.mag_drift_counts_per_c = direction[1] * s.mag_drift_ut_per_c * t.mag_counts_per_ut
        self.thermal_truth = self._thermal_truth()
        self._sensors = self._sensor_polynomial()
        self._sensors_cache: tuple[int, tuple] | None = None
        self._body: tuple[float, float, float] | None = None  # (clock time, body, thermometer)
        self._past_body = PastStates()
        if s.state_dir is None:
            raise BadInput("[sim.probe] state_dir: not set (SimBench puts it in the records dir)")
        self.eeprom = Eeprom(Path(s.state_dir) / f"{self.serial}.eeprom")

    def _thermal_truth(self) -> ThermalTruth:
        """The sensors against temperature (``[sim.probe]``'s drift keys), about ambient:
        the linear bias as drawn before (so a probe's bias drift keeps its direction), the
        scale, misalignment and curvature drawn from the serial's second stream."""
        s, t = self.settings, self.truth
        rng = np.random.default_rng([self.serial_number, 2])
        bounds = DriftBounds(
            acc_scale_ppm_per_c=s.acc_scale_ppm_per_c, mag_scale_ppm_per_c=s.mag_scale_ppm_per_c,
            misalignment_mdeg_per_c=s.misalignment_mdeg_per_c, curvature=s.drift_curvature,
        )
        drifts = []
        for linear, bias_bound, scale in (
            (self.acc_drift_counts_per_c, s.acc_drift_mg_per_c * 1e-3 * t.acc_counts_per_g,
             bounds.acc_scale_ppm_per_c),
            (self.mag_drift_counts_per_c, s.mag_drift_ut_per_c * t.mag_counts_per_ut,
             bounds.mag_scale_ppm_per_c),
        ):
            d = draw_drift(rng, bias_bound, scale * 1e-6, bounds.misalignment_mdeg_per_c * 1e-3,
                           bounds.curvature, bounds.span_c)
            bias = (tuple(float(x) for x in linear), *d.bias_counts[1:])
            drifts.append(SensorDrift(bias, d.scale, d.misalignment_deg))
        return ThermalTruth(t, drifts[0], drifts[1], s.ambient_c)

    def _sensor_polynomial(self) -> NDArray[np.float64]:
        """The 24 numbers of W and b against temperature as one Chebyshev series of degree
        10 over the rated −40 … 175 °C (the truth to ~1e-12 of itself, at a fraction of
        its cost: the probe evaluates it whenever its temperature changes)."""
        p, th = self.truth, self.thermal_truth
        lo, hi = TRUTH_RANGE_C
        x = np.cos(np.pi * (np.arange(40) + 0.5) / 40)  # Chebyshev nodes on [−1, 1]
        dt = 0.5 * (lo + hi) + 0.5 * (hi - lo) * x - th.reference_c
        wa, ba = th.accelerometer.matrices(p.accelerometer, p.acc_counts_per_g, dt)
        wm, bm = th.magnetometer.matrices(p.magnetometer, p.mag_counts_per_ut, dt)
        values = np.hstack([wa.reshape(-1, 9), ba, wm.reshape(-1, 9), bm])
        return chebyshev.chebfit(x, values, 10)  # (11, 24)

    def sensors_at(self, temperature_c: float) -> tuple:
        """W and b of both sensors at a temperature, to the probe's own 0.01 °C (kept
        while it stays there: it changes slowly)."""
        key = round(temperature_c * 100)
        cached = self._sensors_cache
        if cached is None or cached[0] != key:
            lo, hi = TRUTH_RANGE_C
            x = (2.0 * min(max(key / 100, lo), hi) - lo - hi) / (hi - lo)
            v = chebyshev.chebval(x, self._sensors)
            parts = (v[0:9].reshape(3, 3), v[9:12], v[12:21].reshape(3, 3), v[21:24])
            cached = self._sensors_cache = (key, parts)
        return cached[1]

    def temperatures_c(self, t: float) -> tuple[float, float]:
        """(the probe's body, its thermometer's reading of it): the body follows the air
        around it with ``thermal_tau_s``, the thermometer the body with
        ``thermometer_lag_s`` (first order, stepped at most 1 s at a time from where it
        was last asked)."""
        s = self.settings
        with self._fault_lock:
            if self._body is None:
                air = self.world.air_temperature_c(t, s.ambient_c)
                self._body = (t, air, air)
                self._past_body.add(t, (air, air))
            past = self._past_body.at(t)
            if past is not None:  # asked late: a sample the sampling thread still owed
                return past[0], past[1]
            t_body, temp, thermometer = self._body
            while t_body < t:
                step = min(1.0, t - t_body)
                air = self.world.air_temperature_c(t_body + 0.5 * step, s.ambient_c)
                before = temp
                temp = air + (temp - air) * float(np.exp(-step / s.thermal_tau_s))
                if s.thermometer_lag_s > 0:
                    mid = 0.5 * (before + temp)
                    thermometer = mid + (thermometer - mid) * float(
                        np.exp(-step / s.thermometer_lag_s))
                else:
                    thermometer = temp
                t_body += step
                self._past_body.add(t_body, (temp, thermometer))
            self._body = (max(t_body, self._body[0]), temp, thermometer)
            return temp, thermometer

    # ------------------------------------------------------------------ faults

    def inject(self, faults: ProbeFaults) -> None:
        """Arm ``faults`` (one-shot ones afresh); forget the samples recorded so far."""
        with self._fault_lock:
            self.lost_counters.clear()
            self.history.clear()
            self.faults = faults
            self._busy_left = faults.busy_requests
            self._reboot_left = faults.reboot_after_samples
            self._torn_after = faults.torn_write_bytes
            self._fault_rng = random.Random(self.serial_number)

    def fail_writes(self, on: bool) -> None:
        """While on, a calibration write is stored and activated but 0x2001 then misapplies
        it, so the write's sanity check fails and the driver must roll it back (the
        conformance kit's rollback case, ``rig.drivers.SimProbeDevice``)."""
        self.inject(dataclasses.replace(self.faults, calibrated_offset_g=0.05 if on else 0.0))

    def set_counter(self, value: int) -> None:
        """The next sample's counter (0x2000:08) is ``value``: the conformance kit's windows
        past the counter's wrap without a whole period of samples first (P8)."""
        firmware = self.firmware
        if firmware is not None:
            with firmware._lock:
                firmware.catch_up()
                firmware._counter = (value - 1) % (1 << 16)
                # the latest sample's counter too: what 0x2000:08 reads
                firmware.latest = dataclasses.replace(firmware.latest, counter=firmware._counter)

    @property
    def reported_serial_number(self) -> int:
        """0x1018:04: the probe's own number unless a fault makes it report another."""
        override = self.faults.serial_number
        return self.serial_number if override is None else override

    def busy(self) -> bool:
        """Count a request from the host; True while the busy fault refuses requests."""
        self.stats.requests += 1
        with self._fault_lock:
            if self._busy_left > 0:
                self._busy_left -= 1
                return True
            return False

    def reply_delay(self) -> None:
        """The clock time one request takes on the line and in the probe: charged on a
        virtual clock (on a wall-time clock the host's own latency is the real one)."""
        clock = self.world.clock
        if clock.virtual and self.settings.reply_latency_s:
            clock.sleep(self.settings.reply_latency_s)

    def take_torn_write(self) -> int | None:
        with self._fault_lock:
            torn, self._torn_after = self._torn_after, None
            return torn

    def lose(self, rate: float) -> bool:
        """Whether this frame falls victim to a fault that strikes with ``rate``."""
        with self._fault_lock:
            return rate > 0 and self._fault_rng.random() < rate

    def garble(self, frame: bytes) -> bytes:
        """The frame with one byte changed (the corrupt_rate fault), or as it was."""
        if not self.lose(self.faults.corrupt_rate):
            return frame
        with self._fault_lock:
            i = self._fault_rng.randrange(len(frame))
            flip = self._fault_rng.randrange(1, 256)
        self.stats.frames_corrupted += 1
        return frame[:i] + bytes([frame[i] ^ flip]) + frame[i + 1 :]

    def sample_lost(self, sample: SimSample) -> None:
        """Record that a fault kept ``sample`` from arriving whole (for tests)."""
        self.stats.samples_lost += 1
        self.lost_counters.append(sample.counter)

    def stream_out(self, sample: SimSample) -> bool:
        """Send one streamed sample; False once the mid-capture reboot fault fires."""
        self.stats.samples_streamed += 1
        self.history.append(sample)
        self.emit(sample)
        with self._fault_lock:
            if self._reboot_left is None:
                return True
            self._reboot_left -= 1
            if self._reboot_left > 0:
                return True
            self._reboot_left = None
        threading.Thread(target=self.reboot, name="sim probe reboot", daemon=True).start()
        return False

    def power_loss(self) -> None:
        """The supply fails now (called from inside a request); it returns after
        ``power_off_s`` of clock time, or stays off until ``insert()`` if that is 0."""
        off_s = self.faults.power_off_s

        def cycle() -> None:
            self.remove()
            if off_s > 0:
                self.world.clock.sleep(off_s)
                with self._power:
                    if self.firmware is None and not self._closed:
                        self._power_on()

        threading.Thread(target=cycle, name="sim probe power loss", daemon=True).start()

    # ------------------------------------------------------------------ power

    @property
    def present(self) -> bool:
        return self.firmware is not None

    def _power_on(self) -> None:
        firmware = ProbeFirmware(self)
        self.stats.boots += 1
        self.firmware = firmware
        self._attach(firmware)
        firmware.start()

    def _power_off(self) -> None:
        firmware, self.firmware = self.firmware, None
        if firmware is not None:
            firmware.stop()
            self._detach(firmware)

    def insert(self, serial: str | None = None) -> None:
        """Connect a probe (this one, or the one with ``serial``): it boots."""
        with self._power:
            self._power_off()
            if serial is not None and serial != self.serial:
                self._use(serial)
                self.inject(self.faults)
            self._power_on()

    def remove(self) -> None:
        """Disconnect the probe: from now on it is silent."""
        with self._power:
            self._power_off()

    def reboot(self) -> None:
        with self._power:
            self._power_off()
        self.world.clock.sleep(BOOT_TIME_S)
        with self._power:
            if self.firmware is None and not self._closed:
                self._power_on()

    def start(self) -> SimProbe:
        """Open the line and power the probe up (a bench component: ``start()``/``stop()``)."""
        with self._power:
            if self._closed:
                raise RuntimeError("the simulated probe was closed")
            if self.firmware is None:
                self._open_line()
                self._power_on()
        return self

    def stop(self) -> None:
        self.close()

    def close(self) -> None:
        with self._power:
            self._closed = True
            self._power_off()
        self._close_line()

    def __enter__(self) -> SimProbe:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the line

    def emit(self, sample: SimSample) -> None:
        """Send one streamed sample (the front-end's frames)."""
        raise NotImplementedError

    def _attach(self, firmware: ProbeFirmware) -> None:
        raise NotImplementedError

    def _detach(self, firmware: ProbeFirmware) -> None:
        raise NotImplementedError

    def _open_line(self) -> None:
        """Create what outlives power cycles (the pty); nothing by default."""

    def _close_line(self) -> None:
        """Release what ``_open_line`` created."""
