"""The simulated thermal sleeve TS-150, as its datasheet (thermal-sleeve-modbus.md) says.

Physics, stepped lazily (at most 1 s of clock time per step) from where it was last asked:
the setpoint is approached at the RAMP limit (0: at once); the air follows the ramped
setpoint with a first-order lag (``air_lag_s``), never faster than the sleeve's heating
and cooling limits (MAX_HEAT, MAX_COOL); held off, the air drifts back to the room. The
probe's own temperature is the probe's business: it follows ``air_temperature_c`` (the
sleeve attaches itself to the ``World``) with its own time constant.

Behaviour: STATUS bit 1 "at setpoint" once the air has been within BAND of SETPOINT for
60 s; an alarm latches (heater and cooler off, STATUS bit 4, ALARM) and COMMAND 1 is
refused until COMMAND 2 clears it with its cause gone; over 180 °C is alarm 1; the sleeve
holds off when no request has reached it for ``watchdog_s`` (30 s) while it runs.
Faults (``[sim.sleeve.faults]``) strike at clock times after the first run: an alarm, a
sleeve that stops answering (its watchdog then holds it off), a weak heater or cooler.

The register interface (``read_input``, ``read_holding``, ``write``, ``reply_delay``,
``request_fate``, ``register_extents``) is what ``rig.sim.bus_server`` serves over
pymodbus, as for the simulated stand.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from rig.clock import Clock
from rig.config import SimSleeveConfig
from rig.sim.world import PastStates, World

# holding registers
SETPOINT, RAMP, COMMAND, BAND = 0, 1, 2, 3
# input registers
AIR, STATUS, ALARM, FIRMWARE, MAX_HEAT, MAX_COOL = 0, 1, 2, 3, 4, 5
HOLDING_COUNT, INPUT_COUNT = 4, 6
# STATUS bits
RUNNING, AT_SETPOINT, HEATING, COOLING, ALARMED, OPEN = (1 << i for i in range(6))
CMD_OFF, CMD_RUN, CMD_RESET = 0, 1, 2
ALARM_OVER_TEMPERATURE, ALARM_HEATER, ALARM_COOLER, ALARM_SENSOR, ALARM_OPENED = 1, 2, 3, 4, 5
ALARM_TEXT = {
    0: "none",
    ALARM_OVER_TEMPERATURE: "over-temperature cut-out (air above 180 °C)",
    ALARM_HEATER: "heater fault",
    ALARM_COOLER: "cooler fault",
    ALARM_SENSOR: "sensor fault",
    ALARM_OPENED: "sleeve opened while running",
}
SETPOINT_RANGE = (-4000, 17500)  # 0.01 °C
CUT_OUT_C = 180.0
AT_SETPOINT_HOLD_S = 60.0
ILLEGAL_ADDRESS, ILLEGAL_VALUE, DEVICE_FAILURE = 2, 3, 4
STEP_S = 1.0


def to_int16(value: int) -> int:
    return value - 0x10000 if value >= 0x8000 else value


def to_word(value: float) -> int:
    """A temperature in 0.01 °C as an INT16 register (two's complement)."""
    return round(value) & 0xFFFF


@dataclass
class SleeveStats:
    requests: int = 0
    unanswered: int = 0
    watchdog_trips: int = 0
    commands: int = 0


class SimSleeve:
    def __init__(self, clock: Clock, settings: SimSleeveConfig, room_c: float = 25.0) -> None:
        self.clock, self.settings, self.room_c = clock, settings, room_c
        self.stats = SleeveStats()
        self._lock = threading.RLock()
        self.setpoint_c = room_c
        self.ramp_c_per_min = 0.0
        self.band_c = 0.5
        self.running = False
        self.alarm = 0
        self.opened = False  # the sleeve stands open (a test's hands)
        self.air_c = room_c
        self._target_c = room_c  # the ramp-limited setpoint
        self._t = clock.now()
        self._within_since: float | None = None
        self._last_request = self._t
        self._first_run: float | None = None
        self.heating = self.cooling = False
        self.history: list[tuple[float, float, bool]] = []  # (t, air, running) per minute
        self._past = PastStates()
        self._past.add(self._t, (self.air_c,))

    # ------------------------------------------------------------------ physics

    def attach_to(self, world: World) -> None:
        world.attach_air(self)

    def air_temperature_c(self, t: float) -> float:
        with self._lock:
            past = self._past.at(t)
            if past is not None:  # asked late (a sample the probe's thread still owes)
                return past[0]
            self._advance(t)
            return self.air_c

    def _fault_at(self, after_s: float) -> bool:
        started = self._first_run
        return bool(after_s) and started is not None and self._t >= started + after_s

    def _advance(self, t: float) -> None:
        s = self.settings
        while self._t < t:
            step = min(STEP_S, t - self._t)
            if self.running and self._t - self._last_request >= s.watchdog_s:
                self.running = False  # the station is silent: its own watchdog holds off
                self.stats.watchdog_trips += 1
            f = s.faults
            if self.running and f.alarm_code and self._fault_at(f.alarm_after_s):
                self._raise(f.alarm_code)
            self._step(step)
            self._t += step
            self._past.add(self._t, (self.air_c,))
            if self.air_c > CUT_OUT_C and not self.alarm:
                self._raise(ALARM_OVER_TEMPERATURE)
            within = self.running and abs(self.air_c - self.setpoint_c) <= self.band_c
            if not within:
                self._within_since = None
            elif self._within_since is None:
                self._within_since = self._t
            if not self.history or self._t - self.history[-1][0] >= 60.0:
                self.history.append((self._t, self.air_c, self.running))

    def _step(self, dt: float) -> None:
        s = self.settings
        power = s.faults.power_fraction
        if self.running:
            ramp = self.ramp_c_per_min / 60.0
            gap = self.setpoint_c - self._target_c
            move = gap if ramp <= 0 else math.copysign(min(abs(gap), ramp * dt), gap)
            self._target_c += move
            want = (self._target_c - self.air_c) * (1.0 - math.exp(-dt / s.air_lag_s))
            heat = power * s.max_heat_c_per_min / 60.0 * dt
            cool = power * s.max_cool_c_per_min / 60.0 * dt
            change = min(max(want, -cool), heat)
            self.heating, self.cooling = change > 1e-9, change < -1e-9
        else:
            self._target_c = self.air_c
            change = (self.room_c - self.air_c) * (1.0 - math.exp(-dt / s.passive_tau_s))
            self.heating = self.cooling = False
        self.air_c += change

    def _raise(self, code: int) -> None:
        self.alarm, self.running = code, False
        self.heating = self.cooling = False

    @property
    def at_setpoint(self) -> bool:
        return self._within_since is not None and self._t - self._within_since >= AT_SETPOINT_HOLD_S

    # ------------------------------------------------------------------ hands

    def open(self) -> None:
        """Open the sleeve (a test's, an operator's hands): alarm 5 when it runs."""
        with self._lock:
            self._advance(self.clock.now())
            self.opened = True
            if self.running:
                self._raise(ALARM_OPENED)

    def close(self) -> None:
        with self._lock:
            self.opened = False

    # ------------------------------------------------------------------ registers

    def register_extents(self) -> tuple[int, int]:
        return HOLDING_COUNT, INPUT_COUNT

    def reply_delay(self) -> None:
        clock = self.clock
        if getattr(clock, "virtual", False) and self.settings.reply_latency_s:
            clock.sleep(self.settings.reply_latency_s)

    def request_fate(self) -> tuple[int, bool]:
        """(exception code, drop the reply): a silent sleeve never heard the request."""
        with self._lock:
            self._advance(self.clock.now())
            self.stats.requests += 1
            if self._fault_at(self.settings.faults.silent_after_s):
                self.stats.unanswered += 1
                return 0, True
            self._last_request = self._t
            return 0, False

    def silent(self) -> bool:
        with self._lock:
            return self._fault_at(self.settings.faults.silent_after_s)

    def read_input(self, address: int, count: int) -> list[int] | int:
        if address < 0 or address + count > INPUT_COUNT:
            return ILLEGAL_ADDRESS
        with self._lock:
            self._advance(self.clock.now())
            status = (
                (RUNNING if self.running else 0)
                | (AT_SETPOINT if self.at_setpoint else 0)
                | (HEATING if self.heating else 0)
                | (COOLING if self.cooling else 0)
                | (ALARMED if self.alarm else 0)
                | (OPEN if self.opened else 0)
            )
            major, minor = (int(x) for x in self.settings.firmware.split(".")[:2])
            words = [
                to_word(self.air_c * 100), status, self.alarm, major * 256 + minor,
                round(self.settings.max_heat_c_per_min * 100),
                round(self.settings.max_cool_c_per_min * 100),
            ]
        return words[address : address + count]

    def read_holding(self, address: int, count: int) -> list[int] | int:
        if address < 0 or address + count > HOLDING_COUNT:
            return ILLEGAL_ADDRESS
        with self._lock:
            words = [
                to_word(self.setpoint_c * 100), round(self.ramp_c_per_min * 100),
                CMD_RUN if self.running else CMD_OFF, round(self.band_c * 100),
            ]
        return words[address : address + count]

    def write(self, address: int, values: list[int]) -> int | None:
        if address < 0 or address + len(values) > HOLDING_COUNT:
            return ILLEGAL_ADDRESS
        with self._lock:
            self._advance(self.clock.now())
            if self._fault_at(self.settings.faults.silent_after_s):
                return None  # a silent sleeve never heard it (request_fate drops the reply)
            for offset, value in enumerate(values):
                code = self._write_one(address + offset, value)
                if code:
                    return code
        return None

    def _write_one(self, address: int, value: int) -> int | None:
        if address == SETPOINT:
            centi = to_int16(value)
            if not SETPOINT_RANGE[0] <= centi <= SETPOINT_RANGE[1]:
                return ILLEGAL_VALUE
            self.setpoint_c = centi / 100.0
        elif address == RAMP:
            self.ramp_c_per_min = value / 100.0
        elif address == BAND:
            self.band_c = value / 100.0
        elif address == COMMAND:
            self.stats.commands += 1
            if value == CMD_OFF:
                self.running = False
            elif value == CMD_RUN:
                if self.opened:
                    return DEVICE_FAILURE  # exception 4: the sleeve must be closed
                if self.alarm:
                    return None  # ignored until the alarm is reset
                if not self.running:
                    self._target_c = self.air_c
                self.running = True
                if self._first_run is None:
                    self._first_run = self._t
            elif value == CMD_RESET:
                cause_gone = not (self.alarm == ALARM_OPENED and self.opened) and not (
                    self.alarm == ALARM_OVER_TEMPERATURE and self.air_c > CUT_OUT_C
                )
                if cause_gone and self.alarm != self.settings.faults.alarm_code:
                    self.alarm = 0
            else:
                return ILLEGAL_VALUE
        return None

    # ------------------------------------------------------------------ a bench component

    def start(self) -> None:
        """Nothing to start: the server serves it (kept for the bench's component list)."""

    def stop(self) -> None:
        """Nothing to stop."""
