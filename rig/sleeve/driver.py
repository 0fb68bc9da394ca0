"""The thermal sleeve driver: a Modbus client (the stand driver's links: TCP, RTU on the
stand's RS-485 bus as device 2, RTU over TCP), the registers of thermal-sleeve-modbus.md.
On the stand's bus (or behind its gateway) it shares the stand's client (``rig.bus``),
one request at a time.

Every request is retried when the sleeve does not answer or is busy (``sleeve.retries``,
wall-time back-off); what stays unanswered is ``SleeveNoAnswer``. Temperatures are INT16
in 0.01 °C on the wire and °C here.

Its watchdog holds it off 30 s after the last request it heard. While it runs the driver
keeps it alive: a STATUS read whenever ``sleeve.keepalive_s`` has passed without a
request, sent at the stand driver's waits (``rig.bus.give_turn``), so a long move or a
homing never starves it. A keepalive that goes unanswered is the next request's to
report (it is tried once: the stand's wait goes on).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.pdu import ModbusPDU

from rig import bus
from rig.bus import endpoint
from rig.clock import Clock
from rig.config import SleeveConfig, StationConfig
from rig.errors import ConfigError
from rig.library_log import speaking_for
from rig.sleeve.errors import SleeveAlarm, SleeveError, SleeveNoAnswer

logging.getLogger("pymodbus").addHandler(logging.NullHandler())

SETPOINT, RAMP, COMMAND, BAND = 0, 1, 2, 3
AIR, STATUS, ALARM, FIRMWARE, MAX_HEAT, MAX_COOL = 0, 1, 2, 3, 4, 5
CMD_OFF, CMD_RUN, CMD_RESET = 0, 1, 2
SETPOINT_RANGE_C = (-40.0, 175.0)
TRANSIENT_EXCEPTIONS = frozenset({5, 6, 11})
ALARMS = {
    0: "none",
    1: "over-temperature cut-out (air above 180 °C)",
    2: "heater fault",
    3: "cooler fault",
    4: "sensor fault",
    5: "sleeve opened while running",
}
EXCEPTIONS = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value (setpoint outside −40 … 175 °C)",
    4: "device failure (the sleeve is open: close it to run)",
    6: "busy",
}


def _int16(word: int) -> int:
    return word - 0x10000 if word >= 0x8000 else word


@dataclass(frozen=True)
class SleeveStatus:
    firmware: str
    air_c: float
    setpoint_c: float
    running: bool
    at_setpoint: bool  # the AIR within BAND of SETPOINT for 60 s (never the probe)
    heating: bool
    cooling: bool
    alarm: int
    alarm_text: str
    open: bool
    max_heat_c_per_min: float
    max_cool_c_per_min: float

    def to_dict(self) -> dict:
        return asdict(self)


class ModbusSleeve:
    """The TS-150 over Modbus. Opening it connects and reads its firmware and limits."""

    def __init__(self, config: SleeveConfig, clock: Clock, *, where: str = "station config"):
        self.config, self.clock = config, clock
        self.endpoint = f"{endpoint(config)} device {config.device_id}"
        self._bus: bus.Bus | None = bus.attach(config, where, "sleeve")
        self._client = self._bus.client
        self.requests = 0
        self.keepalives = 0  # keepalive requests sent (for diagnostics)
        self._last_request_s = clock.now()  # clock time of the last request sent
        try:
            with speaking_for(f"thermal sleeve at {self.endpoint}"):
                connected = self._bus.connect()
            if not connected:
                raise SleeveNoAnswer(f"cannot connect to the thermal sleeve at {self.endpoint}")
            words = self._read_input(FIRMWARE, 3, "read the sleeve's firmware and limits")
        except BaseException:
            self.close()
            raise
        self.firmware = f"{words[0] >> 8}.{words[0] & 0xFF}"
        self.max_heat_c_per_min = words[1] / 100.0
        self.max_cool_c_per_min = words[2] / 100.0

    # ------------------------------------------------------------------ commands

    def status(self) -> SleeveStatus:
        what = "read the sleeve's status"
        air, status, alarm = self._read_input(AIR, 3, what)
        setpoint = self._read_holding(SETPOINT, 1, what)[0]
        return SleeveStatus(
            firmware=self.firmware,
            air_c=_int16(air) / 100.0,
            setpoint_c=_int16(setpoint) / 100.0,
            running=bool(status & 1),
            at_setpoint=bool(status & 2),
            heating=bool(status & 4),
            cooling=bool(status & 8),
            alarm=alarm,
            alarm_text=ALARMS.get(alarm, f"unknown alarm {alarm}"),
            open=bool(status & 32),
            max_heat_c_per_min=self.max_heat_c_per_min,
            max_cool_c_per_min=self.max_cool_c_per_min,
        )

    def air_c(self) -> float:
        return _int16(self._read_input(AIR, 1, "read the sleeve's air temperature")[0]) / 100.0

    def set_setpoint(self, celsius: float) -> None:
        lo, hi = SETPOINT_RANGE_C
        if not lo <= celsius <= hi:
            raise SleeveError(f"sleeve setpoint {celsius:g} °C: outside {lo:g} … {hi:g} °C")
        self._write(SETPOINT, round(celsius * 100) & 0xFFFF, f"set the sleeve to {celsius:g} °C")

    def set_ramp(self, c_per_min: float) -> None:
        """The ramp limit (0: as fast as the sleeve can)."""
        self._write(RAMP, round(c_per_min * 100), f"set the sleeve's ramp to {c_per_min:g} °C/min")

    def set_band(self, celsius: float) -> None:
        self._write(BAND, round(celsius * 100), f"set the sleeve's band to ±{celsius:g} °C")

    def run(self) -> None:
        """COMMAND 1: control to SETPOINT. A latched alarm or an open sleeve refuses it."""
        self._write(COMMAND, CMD_RUN, "switch the sleeve on")
        bus.keep_alive(self.keepalive)
        s = self.status()
        if s.alarm:
            raise SleeveAlarm(s.alarm, s.alarm_text, "switch the sleeve on")
        if not s.running:
            raise SleeveError(f"switch the sleeve on: it does not run (status {s})")

    def hold_off(self) -> None:
        """COMMAND 0: heater and cooler off."""
        self._write(COMMAND, CMD_OFF, "switch the sleeve off")
        bus.forget(self.keepalive)

    def reset_alarm(self) -> None:
        self._write(COMMAND, CMD_RESET, "reset the sleeve's alarm")

    def check(self, what: str) -> SleeveStatus:
        """The status, raising ``SleeveAlarm`` when an alarm has latched."""
        s = self.status()
        if s.alarm:
            raise SleeveAlarm(s.alarm, s.alarm_text, what)
        return s

    def keepalive(self) -> None:
        """One STATUS read if ``keepalive_s`` has passed since the last request (a
        ``rig.bus`` keepalive, while the sleeve runs)."""
        if self.clock.now() - self._last_request_s < self.config.keepalive_s:
            return
        self.keepalives += 1
        with contextlib.suppress(SleeveError):
            self._read_input(STATUS, 1, "keep the sleeve alive", attempts=1)

    def close(self) -> None:
        bus.forget(self.keepalive)
        if self._bus is not None:
            self._bus.release("sleeve", self.config.device_id)
            self._bus = None

    def __enter__(self) -> ModbusSleeve:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ requests

    def _write(self, address: int, value: int, what: str) -> None:
        self._execute(what, lambda: self._client.write_register(
            address, value, device_id=self.config.device_id
        ))

    def _read_input(
        self, address: int, count: int, what: str, attempts: int | None = None
    ) -> list[int]:
        reply = self._execute(what, lambda: self._client.read_input_registers(
            address, count=count, device_id=self.config.device_id
        ), attempts)
        return _registers(reply, count, what)

    def _read_holding(self, address: int, count: int, what: str) -> list[int]:
        reply = self._execute(what, lambda: self._client.read_holding_registers(
            address, count=count, device_id=self.config.device_id
        ))
        return _registers(reply, count, what)

    def _execute(
        self, what: str, send: Callable[[], ModbusPDU], attempts: int | None = None
    ) -> ModbusPDU:
        """Send one request, the bus held for it and its retries."""
        if self._bus is None:
            raise SleeveNoAnswer(f"{what}: the thermal sleeve at {self.endpoint} was closed")
        with self._bus.turn(self.config.timeout_s):
            return self._attempts(self._bus, what, send, attempts or self.config.retries + 1)

    def _attempts(
        self, line: bus.Bus, what: str, send: Callable[[], ModbusPDU], attempts: int
    ) -> ModbusPDU:
        failure: SleeveError | None = None
        for attempt in range(attempts):
            if attempt:
                time.sleep(self.config.retry_backoff_s * attempt)
                self.clock.spent(self.config.retry_backoff_s * attempt)
            self.requests += 1
            self._last_request_s = self.clock.now()
            try:
                with speaking_for(f"thermal sleeve at {self.endpoint}"):
                    reply = send()
            except ConnectionException:
                line.reset()
                failure = SleeveNoAnswer(
                    f"{what}: lost the connection to the thermal sleeve at {self.endpoint}"
                )
                continue
            except ModbusIOException:
                self.clock.spent(self.config.timeout_s)
                failure = SleeveNoAnswer(
                    f"{what}: the thermal sleeve at {self.endpoint} does not answer "
                    f"({attempts} attempts of {self.config.timeout_s:g} s); its own watchdog "
                    "holds it off 30 s after the last request it heard"
                )
                continue
            except ModbusException as exc:
                raise SleeveError(f"{what}: bad reply from the sleeve: {exc}") from exc
            if not reply.isError():
                return reply
            code = int(reply.exception_code)
            failure = SleeveError(
                f"{what}: the sleeve answered exception {code} "
                f"({EXCEPTIONS.get(code, 'unknown')})"
            )
            if code not in TRANSIENT_EXCEPTIONS:
                raise failure
        assert failure is not None
        raise failure


def _registers(reply: ModbusPDU, count: int, what: str) -> list[int]:
    regs = list(getattr(reply, "registers", []) or [])
    if len(regs) < count:
        raise SleeveError(f"{what}: the sleeve sent {len(regs)} registers, expected {count}")
    return regs[:count]


def open_sleeve(config: StationConfig, clock: Clock) -> ModbusSleeve:
    """The sleeve the station config describes; a station without one is a config error."""
    if not config.sleeve.present:
        raise ConfigError(
            config.source, "sleeve.present",
            "this station has no thermal sleeve (set [sleeve] present = true and how to "
            "reach it, or run with --sim)",
        )
    return ModbusSleeve(config.sleeve, clock, where=config.source)
