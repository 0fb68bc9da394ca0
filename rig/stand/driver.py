"""The stand driver: a Modbus client implementing ``rig.devices.Stand``.

One transport abstraction, three links (``stand.transport``): Modbus TCP, Modbus RTU on a
serial port, or RTU framing over TCP (a serial-to-Ethernet gateway), on a bus shared with
the devices beside it (``rig.bus``: the thermal sleeve as device 2), one request at a time.
Everything about the registers comes from the ``StandMap``.

Timing: request timeouts and retry back-off are wall time (``stand.timeout_s``,
``stand.retry_backoff_s``); polling and move timeouts are clock time, so a dry run on a
time-scaled simulated bench takes the time it would take on hardware, only faster.

On the wire, a move is one FC04 read per axis block (ACTUAL … VELOCITY) to know where it
starts, the TARGET writes and GLOBAL_COMMAND start. The driver knows from the stand's
settings (``calib.tour``) when the move should end and when every axis should be in
position: it looks at STAND_STATUS (one FC04 read) when the travel should be over — and
every ``SUPERVISE_S`` of a longer move, for alarms — then reads the axis blocks when they
should be in position; whatever is not done yet is polled every ``stand.poll_interval_s``.
A homing, whose length is unknown, is polled throughout. Each of these waits first gives
the other devices' keepalives their turn (``rig.bus.give_turn``).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.pdu import ModbusPDU

from calib import tour
from calib.frames import Pose
from calib.tour import trapezoid_time_s
from rig import bus
from rig.bus import endpoint
from rig.clock import Clock
from rig.config import StandConfig, StationConfig
from rig.devices import AxisStatus, MoveReport, StandStatus
from rig.errors import Aborted
from rig.library_log import speaking_for
from rig.stand.errors import (
    AxisAlarm,
    BadReply,
    ConnectionLost,
    ExceptionReply,
    MoveTimeout,
    NoAnswer,
    NotHomed,
    PoseOutsideTravel,
    StandAlarm,
    StandError,
    StandLimping,
)
from rig.stand.map import RS3, AxisMap, AxisSettings, StandMap, kinematics, parse_map

# pymodbus logs every failed request (with a frame dump) at ERROR; this driver turns each
# failure into a typed error instead. Its records still reach any handler the application
# configures (rig serve folds them: rig.library_log); without one they are not printed.
logging.getLogger("pymodbus").addHandler(logging.NullHandler())

BUSY = 6
TRANSIENT_EXCEPTIONS = frozenset({5, 6, 11})  # acknowledge, busy, gateway target no answer
MOVE_TIME_MARGIN = 1.1  # the move timeout allows 10 % more than the trapezoid takes
SUPERVISE_S = 0.5  # clock s: a long move is looked at (STAND_STATUS) at least this often
# stand.max_error_rate is judged over the last ERROR_WINDOW requests, once there are
# ERROR_MIN_REQUESTS of them
ERROR_WINDOW, ERROR_MIN_REQUESTS = 50, 20
# clock s after the predicted end of a move's travel or in-position wait before looking:
# the encoder's ringing and rounding move the predicted instants by a few ms
EXPECT_MARGIN_S = 0.005


@dataclass(frozen=True)
class AxisMotion:
    """An axis's motion settings as the stand holds them, in counts."""

    speed: int  # counts/s
    accel: int  # counts/s²
    inpos_window: int  # counts
    inpos_time_s: float


class ModbusStand:
    """The calibration stand over Modbus. Opening it connects and reads the firmware."""

    def __init__(
        self,
        config: StandConfig,
        clock: Clock,
        stand_map: StandMap = RS3,
        *,
        where: str = "station config",
    ) -> None:
        self.config, self.map, self.clock = config, stand_map, clock
        self.endpoint = endpoint(config)
        self._bus: bus.Bus | None = bus.attach(config, where, "stand")
        self._client = self._bus.client
        self._motion: dict[str, AxisMotion] | None = None
        self.requests = 0  # requests sent, retries included (for diagnostics)
        self.last_move: MoveReport | None = None
        self._outcomes: collections.deque[bool] = collections.deque(maxlen=ERROR_WINDOW)
        try:
            with speaking_for(f"stand at {self.endpoint}"):
                connected = self._bus.connect()
            if not connected:
                raise ConnectionLost(f"cannot connect to the stand at {self.endpoint}")
            self.firmware = self._firmware()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ Stand protocol

    def check_travel(self, pose: Pose) -> None:
        for axis in self.map.axes:
            value = _angle(pose, axis)
            if not math.isfinite(value):
                raise PoseOutsideTravel(axis.name, value, None)
            if axis.travel_deg is not None and not (
                axis.travel_deg[0] <= value <= axis.travel_deg[1]
            ):
                raise PoseOutsideTravel(axis.name, value, axis.travel_deg)

    def kinematics(self) -> tour.StandKinematics:
        """The stand's axes as calib.tour models them: SPEED, ACCEL, INPOS_WINDOW and
        INPOS_TIME as the stand holds them now, the travel of its map."""
        unit = self.map.unit_deg
        settings = {
            name: AxisSettings(
                m.speed * unit, m.accel * unit, m.inpos_window * unit, m.inpos_time_s
            )
            for name, m in self._motion_settings("read the motion settings").items()
        }
        return kinematics(self.map, settings)

    def home(self, cancel: threading.Event | None = None) -> None:
        what = "home the stand"
        _check_cancel(cancel, what)
        self._raise_alarms(self._read_axes(what), what)
        motion = self._motion_settings(what)
        timeout_s = max(
            self._travel_time_s(motion[a.name], self._longest_path(a)) for a in self.map.axes
        )

        def start() -> None:
            for axis in self.map.axes:
                self._command(
                    self._axis_address(axis, "command"),
                    self.map.commands.home,
                    f"{what}: {axis.name} COMMAND home",
                    move=False,
                )

        self._motion_to(
            what, start, timeout_s, cancel, lambda axes: all(a.homed and not a.moving for a in axes)
        )

    def move_to(self, pose: Pose, cancel: threading.Event | None = None) -> Pose:
        self.check_travel(pose)
        what = f"move to {pose}"
        _check_cancel(cancel, what)
        requests = self.requests
        targets = {a.name: self._target_counts(a, _angle(pose, a)) for a in self.map.axes}
        before = self._read_axes(what)
        self._raise_alarms(before, what)
        unhomed = [a.name for a in before if not a.homed]
        if unhomed:
            raise NotHomed(unhomed, what)
        motion = self._motion_settings(what)
        timeout_s = max(
            self._travel_time_s(motion[a.name], self._path(a, now.position_deg, targets[a.name]))
            for a, now in zip(self.map.axes, before, strict=True)
        )
        expected = tour.move_times(
            [a.position_deg for a in before],
            [self.map.to_deg(targets[a.name]) for a in self.map.axes],
            self.kinematics(),
        )

        def start() -> None:
            for axis in self.map.axes:
                self._write(
                    self._axis_address(axis, "target"),
                    self.map.words(targets[axis.name]),
                    f"{what}: write {axis.name} TARGET",
                )
            self._command(
                self.map.registers.global_command,
                self.map.global_commands.start,
                f"{what}: GLOBAL_COMMAND start",
                move=True,
            )

        self.last_move = None
        final, started, stopped = self._motion_to(
            what, start, timeout_s, cancel, lambda axes: all(a.in_position for a in axes),
            expected=(float(expected.travel_s), float(expected.done_s)),
        )
        done = self.clock.now()
        self.last_move = MoveReport(stopped - started, done - stopped, self.requests - requests)
        return self._pose(final)

    def read_pose(self) -> Pose:
        return self._pose(self._read_axes("read the pose"))

    def status(self) -> StandStatus:
        what = "read the stand status"
        regs = self.map.registers
        word = self._read_input(regs.stand_status, 1, what)[0]
        axes = self._read_axes(what)
        bits = self.map.stand_status_bits
        return StandStatus(
            firmware=self.firmware,
            ready=_bit(word, bits.ready),
            moving=_bit(word, bits.moving),
            alarm=_bit(word, bits.alarm),
            estop=_bit(word, bits.estop),
            axes=axes,
        )

    def heartbeat(self) -> int:
        """The HEARTBEAT counter (it increments every ``map.heartbeat_period_s``)."""
        return self._read_input(self.map.registers.heartbeat, 1, "read HEARTBEAT")[0]

    def stop(self) -> None:
        """Decelerate all axes. An active alarm has halted them already; then this is a no-op."""
        self._global_halt(self.map.global_commands.stop, "stop the stand")

    def emergency_stop(self) -> None:
        self._global_halt(self.map.global_commands.estop, "emergency stop")

    def reset_alarms(self) -> None:
        what = "reset the alarms"
        self._command(
            self.map.registers.global_command,
            self.map.global_commands.reset,
            f"{what}: GLOBAL_COMMAND reset",
            move=False,
        )
        self._raise_alarms(self._read_axes(what), f"{what}: still active after the reset")

    def close(self) -> None:
        if self._bus is not None:
            self._bus.release("stand", self.config.device_id)
            self._bus = None

    def __enter__(self) -> ModbusStand:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ polling

    def _motion_to(
        self,
        what: str,
        start: Callable[[], None],
        timeout_s: float,
        cancel: threading.Event | None,
        done: Callable[[tuple[AxisStatus, ...]], bool],
        expected: tuple[float, float] | None = None,
    ) -> tuple[tuple[AxisStatus, ...], float, float]:
        """Start a motion and wait for ``done``: (the axes then, when it started, when it was
        seen at rest). On any failure (Ctrl-C too) the stand is stopped before the error
        goes on."""
        try:
            start()
            return self._wait(what, timeout_s, cancel, done, expected)
        except Aborted:
            raise  # stopped already
        except (StandError, KeyboardInterrupt):
            self._stop_after_failure()
            raise

    def _wait(
        self,
        what: str,
        timeout_s: float,
        cancel: threading.Event | None,
        done: Callable[[tuple[AxisStatus, ...]], bool],
        expected: tuple[float, float] | None = None,
    ) -> tuple[tuple[AxisStatus, ...], float, float]:
        """Wait for ``done``. ``expected``: when, from now, the travel should be over and the
        axes in position (then the stand is looked at then, and every ``SUPERVISE_S`` of a
        longer travel; without it, every poll interval)."""
        bits = self.map.stand_status_bits
        started = self.clock.now()
        deadline = started + timeout_s
        travel_end, in_position = (
            (started + expected[0], started + expected[1]) if expected else (started, started)
        )
        stopped: float | None = None  # when the stand was seen at rest
        while True:
            now = self.clock.now()
            look = travel_end if stopped is None else in_position
            if now < look + EXPECT_MARGIN_S * (expected is not None):
                pause = min(look + EXPECT_MARGIN_S - now, SUPERVISE_S)
            else:
                pause = self.config.poll_interval_s
            self._pause(cancel, what, max(pause, 0.0))
            if stopped is None:
                word = self._read_input(self.map.registers.stand_status, 1, what)[0]
                if _bit(word, bits.alarm) or _bit(word, bits.estop):
                    axes = self._read_axes(what)
                    self._raise_alarms(axes, what)
                    raise StandAlarm(
                        [AxisAlarm("stand", 0, "STAND_STATUS reports an alarm, no axis does")],
                        what,
                    )
                if not _bit(word, bits.moving):
                    stopped = self.clock.now()
            if stopped is not None and self.clock.now() >= in_position:
                axes = self._read_axes(what)
                self._raise_alarms(axes, what)
                if done(axes):
                    return axes, started, stopped
                if any(a.moving for a in axes):
                    stopped = None  # it moves again (an axis was not there yet)
            if self.clock.now() >= deadline:
                self._stop_after_failure()
                axes = self._read_axes(what)
                where = ", ".join(
                    f"{a.name} at {a.position_deg:g}°"
                    + (" moving" if a.moving else "")
                    + ("" if a.in_position else " not in position")
                    for a in axes
                )
                raise MoveTimeout(
                    f"{what}: not done within {timeout_s:.1f} s (stand stopped): {where}"
                )

    def _pause(self, cancel: threading.Event | None, what: str, interval: float) -> None:
        bus.give_turn()  # the other devices' keepalives (the sleeve's watchdog), between ours
        if cancel is None:
            self.clock.sleep(interval)
        elif self.clock.wait(cancel, interval):
            try:
                self.stop()
            except StandError as exc:
                raise Aborted(f"{what}: cancelled; stopping the stand failed: {exc}") from exc
            raise Aborted(f"{what}: cancelled; the stand was stopped")

    def _stop_after_failure(self) -> None:
        with contextlib.suppress(StandError):  # the failure being reported matters more
            self.stop()

    def _travel_time_s(self, motion: AxisMotion, path_counts: float) -> float:
        """How long a move may take: the trapezoid, a margin, then settling."""
        travel = trapezoid_time_s(path_counts, motion.speed, motion.accel)
        return travel * MOVE_TIME_MARGIN + motion.inpos_time_s + self.config.settle_timeout_s

    # ------------------------------------------------------------ registers

    def _firmware(self) -> str:
        raw = self._read_input(self.map.registers.firmware, 1, "read FIRMWARE")[0]
        return f"{raw >> 8}.{raw & 0xFF}"

    def _axis_address(self, axis: AxisMap, register: str) -> int:
        return axis.base + getattr(self.map.axis_registers, register)

    def _read_axes(self, what: str) -> tuple[AxisStatus, ...]:
        first, count = self.map.input_span()
        return tuple(
            self._axis_status(axis, self._read_input(axis.base + first, count, what), first)
            for axis in self.map.axes
        )

    def _axis_status(self, axis: AxisMap, regs: list[int], first: int) -> AxisStatus:
        offsets = self.map.input_offsets()

        def at(name: str) -> int:
            return offsets[name][0] - first

        status = regs[at("status")]
        code = regs[at("alarm_code")]
        position = self.map.value(regs[at("actual") : at("actual") + 2])
        if axis.continuous:
            position %= self.map.counts_per_turn
        bits = self.map.status_bits
        alarm = self.map.alarm_meaning(code)
        if _bit(status, bits.alarm) and not code:
            alarm = "alarm without an alarm code"
        return AxisStatus(
            name=axis.name,
            position_deg=self.map.to_deg(position),
            ready=_bit(status, bits.ready),
            moving=_bit(status, bits.moving),
            in_position=_bit(status, bits.in_position),
            homed=_bit(status, bits.homed),
            alarm_code=code,
            alarm=alarm,
            limit_pos=_bit(status, bits.limit_pos),
            limit_neg=_bit(status, bits.limit_neg),
            estop=_bit(status, bits.estop),
        )

    def _motion_settings(self, what: str) -> dict[str, AxisMotion]:
        """SPEED, ACCEL, INPOS_WINDOW and INPOS_TIME of each axis (read once, one FC03 each)."""
        if self._motion is None:
            offsets = self.map.holding_offsets()
            first, count = self.map.holding_span()
            motion = {}
            for axis in self.map.axes:
                regs = self._read_holding(axis.base + first, count, what)

                def word(name: str, regs: list[int] = regs) -> int:
                    return regs[offsets[name][0] - first]

                def long(name: str, regs: list[int] = regs) -> int:
                    o = offsets[name][0] - first
                    return self.map.value(regs[o : o + 2], signed=False)

                speed, accel = long("speed"), long("accel")
                if speed <= 0 or accel <= 0:
                    raise BadReply(
                        f"{what}: {axis.name} SPEED {speed} / ACCEL {accel} read back "
                        "as zero; the stand cannot move"
                    )
                motion[axis.name] = AxisMotion(
                    speed, accel, word("inpos_window"), word("inpos_time") / 1000.0
                )
            self._motion = motion
        return self._motion

    def _target_counts(self, axis: AxisMap, value_deg: float) -> int:
        counts = self.map.to_counts(value_deg)
        return counts % self.map.counts_per_turn if axis.continuous else counts

    def _path(self, axis: AxisMap, from_deg: float, to_counts: int) -> float:
        """Counts the axis travels; a continuous axis goes the shorter way round."""
        d = to_counts - self.map.to_counts(from_deg)
        if axis.continuous:
            turn = self.map.counts_per_turn
            d = (d + turn // 2) % turn - turn // 2
        return abs(d)

    def _longest_path(self, axis: AxisMap) -> float:
        """The longest homing path: half a turn, or from the far end of the travel."""
        travel = self.map.travel_counts(axis)
        if travel is None:
            return self.map.counts_per_turn / 2
        return float(max(abs(travel[0]), abs(travel[1])))

    def _pose(self, axes: tuple[AxisStatus, ...]) -> Pose:
        by_name = {a.name: a.position_deg for a in axes}
        return Pose(by_name["azimuth"], by_name["inclination"], by_name["toolface"])

    # ------------------------------------------------------------ alarms

    def _alarms(self, axes: tuple[AxisStatus, ...]) -> list[AxisAlarm]:
        return [
            AxisAlarm(
                a.name,
                a.alarm_code,
                a.alarm or self.map.alarm_meaning(a.alarm_code) or "emergency stop",
            )
            for a in axes
            if a.alarm_code or a.alarm or a.estop
        ]

    def _raise_alarms(
        self, axes: tuple[AxisStatus, ...], what: str, cause: BaseException | None = None
    ) -> None:
        alarms = self._alarms(axes)
        if alarms:
            raise StandAlarm(alarms, what) from cause

    def _global_halt(self, code: int, what: str) -> None:
        try:
            self._command(
                self.map.registers.global_command,
                code,
                f"{what}: GLOBAL_COMMAND {code}",
                move=False,
            )
        except StandAlarm:
            return  # refused because an alarm is active: the alarm has halted every axis

    # ------------------------------------------------------------ requests

    def _command(self, address: int, code: int, what: str, *, move: bool) -> None:
        def explain(busy: ExceptionReply) -> None:
            # Busy on this stand means an alarm or an axis not homed, which retrying cannot
            # cure; only a stand that is busy for neither reason is worth asking again.
            axes = self._read_axes(what)
            self._raise_alarms(axes, what, cause=busy)
            unhomed = [a.name for a in axes if not a.homed]
            if move and unhomed:
                raise NotHomed(unhomed, what) from busy

        self._execute(
            what,
            lambda: self._client.write_register(address, code, device_id=self.config.device_id),
            on_busy=explain,
        )

    def _write(self, address: int, words: list[int], what: str) -> None:
        self._execute(
            what,
            lambda: self._client.write_registers(address, words, device_id=self.config.device_id),
        )

    def _read_input(self, address: int, count: int, what: str) -> list[int]:
        reply = self._execute(
            what,
            lambda: self._client.read_input_registers(
                address, count=count, device_id=self.config.device_id
            ),
        )
        return _registers(reply, count, what)

    def _read_holding(self, address: int, count: int, what: str) -> list[int]:
        reply = self._execute(
            what,
            lambda: self._client.read_holding_registers(
                address, count=count, device_id=self.config.device_id
            ),
        )
        return _registers(reply, count, what)

    def _execute(
        self,
        what: str,
        send: Callable[[], ModbusPDU],
        on_busy: Callable[[ExceptionReply], None] | None = None,
    ) -> ModbusPDU:
        """Send one request, the bus held for it and its retries (one request at a time on
        a line the sleeve shares); retry what is transient (no answer, busy, a lost
        connection)."""
        if self._bus is None:
            raise ConnectionLost(f"{what}: the stand at {self.endpoint} was closed")
        with self._bus.turn(self.config.timeout_s):
            return self._attempts(self._bus, what, send, on_busy)

    def _attempts(
        self,
        line: bus.Bus,
        what: str,
        send: Callable[[], ModbusPDU],
        on_busy: Callable[[ExceptionReply], None] | None,
    ) -> ModbusPDU:
        attempts = self.config.retries + 1
        failure: StandError | None = None
        for attempt in range(attempts):
            if attempt:
                time.sleep(self.config.retry_backoff_s * attempt)
                self.clock.spent(self.config.retry_backoff_s * attempt)
            self.requests += 1
            try:
                with speaking_for(f"stand at {self.endpoint}"):
                    reply = send()
            except ConnectionException:
                line.reset()  # the next attempt reconnects
                failure = ConnectionLost(
                    f"{what}: lost the connection to the stand at "
                    f"{self.endpoint} and could not reopen it"
                )
                self._failed(what, "the connection was lost")
                continue
            except ModbusIOException:
                self.clock.spent(self.config.timeout_s)  # what waiting for it takes
                failure = NoAnswer(
                    what, self.endpoint, self.config.device_id, self.config.timeout_s, attempts
                )
                self._failed(what, "no answer")
                continue
            except ModbusException as exc:
                raise BadReply(f"{what}: {exc}") from exc
            if not reply.isError():
                self._outcomes.append(True)
                return reply
            code = int(reply.exception_code)
            error = ExceptionReply(what, code, self.map.exception_meaning(code))
            if code == BUSY and on_busy is not None:
                on_busy(error)
            if code not in TRANSIENT_EXCEPTIONS:
                raise error
            failure = error
            self._failed(what, f"exception {code}")
        assert failure is not None
        raise failure

    def _failed(self, what: str, how: str) -> None:
        """Count a failed attempt; a stand that fails too often ends the run."""
        self._outcomes.append(False)
        failed, n = self._outcomes.count(False), len(self._outcomes)
        if n >= ERROR_MIN_REQUESTS and failed > self.config.max_error_rate * n:
            raise StandLimping(
                f"{what}: {how}; {failed} of the last {n} requests to the stand at "
                f"{self.endpoint} failed, more than stand.max_error_rate "
                f"({self.config.max_error_rate:.0%}): the stand or its link is unreliable"
            )


def open_stand(config: StationConfig, clock: Clock) -> ModbusStand:
    """The stand the station config describes (its map parsed, errors naming the file)."""
    stand_map = parse_map(config.stand.map, config.source, "stand.map")
    return ModbusStand(config.stand, clock, stand_map, where=config.source)


def _registers(reply: ModbusPDU, count: int, what: str) -> list[int]:
    registers = list(reply.registers)
    if len(registers) != count:
        raise BadReply(f"{what}: asked for {count} registers, the stand sent {len(registers)}")
    return registers


def _angle(pose: Pose, axis: AxisMap) -> float:
    return float(getattr(pose, f"{axis.name}_deg"))


def _bit(word: int, bit: int) -> bool:
    return bool(word >> bit & 1)


def _check_cancel(cancel: threading.Event | None, what: str) -> None:
    if cancel is not None and cancel.is_set():
        raise Aborted(f"{what}: cancelled before the stand moved")
