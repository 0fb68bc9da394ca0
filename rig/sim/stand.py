"""The simulated calibration stand: the RS-3 of ``stand-modbus-map.md``, register for
register, with the mechanics of a real stand.

``SimStand`` is the stand itself: its registers, exactly as the datasheet describes them,
and its mechanics. It has no thread and no loop: every request is answered from the state
at the clock time of that request (motion profiles are functions of time; alarms that a
move will meet are scheduled when it starts). Imperfections, as a real stand has them:

- trapezoidal motion per axis (SPEED, ACCEL), axes started together move together;
- IN_POSITION once ACTUAL has stayed within INPOS_WINDOW of TARGET for INPOS_TIME;
- ringing after each stop: a damped oscillation (``ringing_mdeg``, ``ringing_hz``,
  ``ringing_decay_s``) seen by the encoder (ACTUAL) and felt by the probe;
- repeatability: each move ends a random error (``repeatability_mdeg``, 1 σ) away from
  ACTUAL; the true angle differs from what the stand reports;
- the probe mount's tilt: a fixed rotation between the stand's last axis and the probe;
- the stand's zero offsets (``azimuth_zero_deg``, ``inclination_zero_deg``): the stand's
  frame against magnetic north and gravity, which the probe feels and ACTUAL never shows;
- its geometry (``[sim.stand.geometry]``, calib.stand): the small rotations between
  successive axes and the encoders' scale errors (each axis truly turns its read-back ×
  (1 + ppm·10⁻⁶));
- a magnetised seat (``seat_field_ut``): a field fixed to the seat, which the probe
  feels turning with the stand's axes (and turned, once the probe is turned in the seat);
- power-up positions unknown: ACTUAL reads 0 until the axis is homed to its reference;
- faults of the measurement (``StandFaults``): one move read back wrong on one axis, the
  probe turning in its seat at a move and staying turned, a magnetic disturbance at the
  stand during chosen moves (through the World);
- over-travel, stall and drive-fault alarms, and the emergency stop. Any alarm halts its
  axis at once and brakes the others (so a stop refused with exception 6 during an alarm,
  as the datasheet has it, is never needed).

It is the World's orientation source (``true_rotation``): the simulated probe feels the
true orientation, errors included. It implements whatever ``StandMap`` it is given; the
alarm codes it raises are the RS-3's (1 over-travel, 2 stall, 3 drive fault, 4 e-stop).

``rig.sim.bus_server.BusServer`` puts it on the wire. Faults (``StandFaults``) cover
the wire too: replies that never come, exception replies instead of execution.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from calib import frames
from calib.frames import rotvec_matrix
from rig.clock import Clock
from rig.config import SimStandConfig, StandFaults
from rig.sim.world import World
from rig.stand.map import RS3, RS3_SETTINGS, AxisMap, StandMap
from rig.stand.motion import Profile, at_rest, plan_move, plan_stop

OVER_TRAVEL, STALL, DRIVE_FAULT, ESTOP = 1, 2, 3, 4  # the RS-3's alarm codes
ILLEGAL_ADDRESS, ILLEGAL_VALUE, BUSY = 2, 3, 6

FIRMWARE = (2, 3)  # reads back as 2.3
POWER_UP_INCLINATION_DEG = 10.0  # a limited axis powers up somewhere within ± this
RING_SPAN = 10.0  # decay times after which the ringing is over


class _Axis:
    """One axis: its holding registers (decoded) and where it is going, in counts.

    Positions here are true positions (where the axis really is, before repeatability
    error and ringing), unwrapped; ``offset`` is what ACTUAL lacks until homed."""

    def __init__(self, spec: AxisMap, stand_map: StandMap, power_up: float) -> None:
        unit = stand_map.unit_deg
        self.spec = spec
        self.target = 0
        self.speed = round(RS3_SETTINGS.speed_deg_s / unit)  # the datasheet's defaults
        self.accel = round(RS3_SETTINGS.accel_deg_s2 / unit)
        self.inpos_window = round(RS3_SETTINGS.inpos_window_deg / unit)
        self.inpos_time = round(RS3_SETTINGS.inpos_time_s * 1000)  # ms, as the register holds it
        self.profile: Profile = at_rest(0.0, power_up)
        self.offset = power_up  # ACTUAL = position − offset: 0 at power-up
        self.homed = False
        self.alarm = 0
        self.limit = 0  # +1 / −1: the limit switch that tripped
        self.inpos_at: float | None = None  # when IN_POSITION is (or will be) set
        self.repeat_from = self.repeat_to = 0.0  # the error blends in during each move
        self.rings: list[tuple[float, float]] = []  # (start time, signed amplitude)
        self.generation = 0  # bumps with every new motion: outdated events are dropped

    def repeat(self, t: float) -> float:
        p = self.profile
        duration = p.end_time - p.t0
        progress = 1.0 if duration <= 0 else min(1.0, max(0.0, (t - p.t0) / duration))
        return self.repeat_from + (self.repeat_to - self.repeat_from) * progress

    def ring(self, t: float, decay_s: float, omega: float) -> float:
        total = 0.0
        for start, amplitude in self.rings:
            s = t - start
            if 0 <= s < RING_SPAN * decay_s:  # beyond it, e^-10: nothing any sensor sees
                total += amplitude * math.exp(-s / decay_s) * math.sin(omega * s)
        return total


class SimStand:
    """The simulated stand's registers and mechanics, evaluated at ``clock.now()``."""

    def __init__(
        self,
        clock: Clock,
        settings: SimStandConfig | None = None,
        stand_map: StandMap = RS3,
    ) -> None:
        self.clock, self.map = clock, stand_map
        self.settings = settings = settings or SimStandConfig()
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(settings.seed)
        unit = stand_map.unit_deg
        self._sigma = settings.repeatability_mdeg * 1e-3 / unit
        self._ring_amplitude = settings.ringing_mdeg * 1e-3 / unit
        self._decay_s = settings.ringing_decay_s
        self._omega = 2.0 * math.pi * settings.ringing_hz
        self._seat = rotvec_matrix(
            np.radians(
                [settings.mount_tilt_x_deg, settings.mount_tilt_y_deg, settings.mount_tilt_z_deg]
            )
        )
        self._tilt = self._seat  # the seat, and how the probe sits in it
        self.axes = [_Axis(spec, stand_map, self._power_up(spec)) for spec in stand_map.axes]
        self._events: list[tuple[float, int, Callable[[float], None]]] = []
        self._sequence = itertools.count()
        self._holding, self._input = layout(stand_map)
        self._faults = settings.faults
        self._rotation: tuple[tuple[float, float, float], NDArray, NDArray] | None = None
        self._requests = 0  # counted for the request faults
        self._moves = 0  # counted for the move faults
        self._world: World | None = None
        self._disturbing: NDArray[np.float64] | None = None  # the field added to the World
        self._zero = (settings.azimuth_zero_deg, settings.inclination_zero_deg)
        g = settings.geometry
        tilt_1 = np.radians(g.inclination_axis_tilt_deg)
        tilt_2 = np.radians(g.toolface_axis_tilt_deg)
        self._joints = (  # between azimuth and inclination, inclination and toolface
            rotvec_matrix([tilt_1[0], 0.0, tilt_1[1]]),
            rotvec_matrix([0.0, tilt_2[0], tilt_2[1]]),
        )
        scale = g.encoder_scale_ppm
        self._scale = {"azimuth": scale.azimuth * 1e-6, "inclination": scale.inclination * 1e-6,
                       "toolface": scale.toolface * 1e-6}
        self._seat_field = np.asarray(settings.seat_field_ut, float)

    # ------------------------------------------------------------ faults

    @property
    def faults(self) -> StandFaults:
        return self._faults

    @faults.setter
    def faults(self, faults: StandFaults) -> None:
        """Change the faults (tests: home cleanly, then fail); counting starts again."""
        with self._lock:
            self._faults, self._requests, self._moves = faults, 0, 0

    def register_extents(self) -> tuple[int, int]:
        """One past the highest holding and input register address of the map."""
        holding, inputs = layout(self.map)
        return max(holding) + 1, max(inputs) + 1

    def reply_delay(self) -> None:
        """The clock time one request takes on the wire and in the stand: charged on a
        virtual clock (on a wall-time clock the host's own latency is the real one)."""
        if self.clock.virtual and self.settings.reply_latency_s:
            self.clock.sleep(self.settings.reply_latency_s)

    def request_fate(self) -> tuple[int, bool]:
        """For the next request: (exception code to answer instead, 0 if none; drop reply)."""
        with self._lock:
            self._requests += 1
            n, f = self._requests, self._faults
            code = f.exception_code if f.exception_every and n % f.exception_every == 0 else 0
            drop = bool(f.no_reply_every) and n % f.no_reply_every == 0
            return code, drop

    # ------------------------------------------------------------ the World's view

    def true_angles_deg(self, t: float | None = None) -> dict[str, float]:
        """Where each axis truly is: repeatability error and ringing included."""
        with self._lock:
            t = self.clock.now() if t is None else t
            self._advance(t)
            unit = self.map.unit_deg
            f = self._faults
            misread = f.readback_error_on_move and f.readback_error_on_move == self._moves
            return {
                ax.spec.name: (
                    ax.profile.position(t) + ax.repeat(t) + ax.ring(t, self._decay_s, self._omega)
                    # an encoder's scale error: the axis turns its read-back × (1 + k)
                    + (k * self._actual(ax, t) if (k := self._scale.get(ax.spec.name)) else 0.0)
                )
                * unit
                # the encoder that servo and read-back share is off: the axis truly is too
                - (f.readback_error_deg if misread and ax.spec.name == f.readback_error_axis else 0)
                for ax in self.axes
            }

    def true_pose(self, t: float | None = None) -> frames.Pose:
        """The true angles as a pose (continuous axes wrapped to 0 … 360), mount tilt aside."""
        angles = self.true_angles_deg(t)
        wrap = {a.name: a.continuous for a in self.map.axes}
        a = {k: v % 360.0 if wrap[k] else v for k, v in angles.items()}
        return frames.Pose(a["azimuth"], a["inclination"], a["toolface"])

    def true_rotation(self, t: float) -> NDArray[np.float64]:
        """Probe-to-world rotation: the axes' true angles through the stand's geometry,
        then the mount's tilt."""
        return self.true_rotations([t])[0]

    def true_rotations(self, ts: list[float]) -> NDArray[np.float64]:
        """``true_rotation`` at each of the clock times ``ts`` (n, 3, 3), in one go.

        The probe asks at every sample; while the stand rests the answer does not change,
        so the last one is kept (read-only: a caller cannot alter what the next one gets)."""
        angles = []
        for t in ts:
            a = self.true_angles_deg(t)
            angles.append(
                (a["azimuth"] + self._zero[0], a["inclination"] + self._zero[1], a["toolface"]))
        with self._lock:
            tilt = self._tilt
        cached = self._rotation
        if cached is not None and cached[2] is tilt and all(a == cached[0] for a in angles):
            return np.broadcast_to(cached[1], (len(ts), 3, 3))
        a, i, x = np.radians(angles).T
        j1, j2 = self._joints
        r = frames.rot_z(a) @ j1 @ frames.rot_y(i) @ j2 @ frames.rot_x(x) @ tilt
        r.setflags(write=False)
        self._rotation = (angles[-1], r[-1], tilt)
        return r

    def seat_field_ut(self) -> NDArray[np.float64]:
        """The field the seat adds, in the probe's frame as it sits now (µT): fixed to the
        seat, so a probe turned in the seat sees it turned."""
        with self._lock:
            return self._tilt.T @ self._seat @ self._seat_field

    def turn_probe_in_seat(self, degrees: float) -> None:
        """The operator turns the probe about its own axis in the mount (by hand): the seat
        stays as it is, the probe (and its own misalignment) turns with its housing."""
        with self._lock:
            turn = rotvec_matrix([math.radians(degrees), 0.0, 0.0])
            self._tilt = self._tilt @ turn
            self._rotation = None

    def mount_rotation(self) -> NDArray[np.float64]:
        """How the probe sits now: the seat, and any turn it was given in it (a copy)."""
        with self._lock:
            return self._tilt.copy()

    def seat_probe(self) -> None:
        """A probe put into the seat sits as the seat holds it (not as the last one was
        turned)."""
        with self._lock:
            self._tilt = self._seat
            self._rotation = None

    def attach_to(self, world: World) -> None:
        world.attach(self)
        self._world = world

    # ------------------------------------------------------------ registers

    def read_input(self, address: int, count: int) -> list[int] | int:
        """Input registers, or an exception code."""
        with self._lock:
            t = self.clock.now()
            self._advance(t)
            out = []
            for a in range(address, address + count):
                where = self._input.get(a)
                if where is None:
                    return ILLEGAL_ADDRESS
                out.append(self._input_word(where, t))
            return out

    def read_holding(self, address: int, count: int) -> list[int] | int:
        with self._lock:
            self._advance(self.clock.now())
            out = []
            for a in range(address, address + count):
                where = self._holding.get(a)
                if where is None:
                    return ILLEGAL_ADDRESS
                out.append(self._holding_word(where))
            return out

    def write(self, address: int, values: list[int]) -> int | None:
        """Write holding registers; None, or an exception code (then nothing changed)."""
        with self._lock:
            t = self.clock.now()
            self._advance(t)
            words: dict[tuple[int, str], list[int]] = {}  # (axis or −1, register) → words
            commands: list[tuple[int, int]] = []  # (axis or −1, code)
            for a, value in zip(range(address, address + len(values)), values, strict=True):
                where = self._holding.get(a)
                if where is None:
                    return ILLEGAL_ADDRESS
                index, register, word = where
                if register in ("command", "global_command"):
                    commands.append((index, value))
                else:
                    current = words.setdefault((index, register), self._register_words(where))
                    current[word] = value
            staged = {}
            for (index, register), regs in words.items():
                value = self._decode(register, regs)
                if not self._valid(self.axes[index], register, value):
                    return ILLEGAL_VALUE
                staged[(index, register)] = value
            for index, code in commands:
                refusal = self._refusal(index, code)
                if refusal:
                    return refusal
            for (index, register), value in staged.items():
                setattr(self.axes[index], register, value)
            for index, code in commands:
                self._execute(index, code, t)
            return None

    def _register_words(self, where: tuple[int, str, int]) -> list[int]:
        index, register, _ = where
        value = getattr(self.axes[index], register)
        if register in ("target", "speed", "accel"):
            return self.map.words(value, signed=register == "target")
        return [value]

    def _decode(self, register: str, regs: list[int]) -> int:
        if register in ("target", "speed", "accel"):
            return self.map.value(regs, signed=register == "target")
        return regs[0]

    def _valid(self, ax: _Axis, register: str, value: int) -> bool:
        if register == "target":
            travel = self.map.travel_counts(ax.spec)
            return travel is None or travel[0] <= value <= travel[1]
        if register in ("speed", "accel"):
            return value > 0
        return True

    def _holding_word(self, where: tuple[int, str, int]) -> int:
        _, register, word = where
        if register in ("command", "global_command"):
            return 0  # reads back 0 once accepted
        return self._register_words(where)[word]

    def _input_word(self, where: tuple[int, str, int], t: float) -> int:
        index, register, word = where
        if index < 0:
            return self._stand_word(register, t)
        ax = self.axes[index]
        if register == "actual":
            return self.map.words(self._actual(ax, t))[word]
        if register == "velocity":
            return self.map.words(round(ax.profile.velocity(t)))[word]
        if register == "status":
            return self._status(ax, t)
        return ax.alarm  # alarm_code

    def _stand_word(self, register: str, t: float) -> int:
        if register == "heartbeat":
            return int(t / self.map.heartbeat_period_s) & 0xFFFF
        if register == "firmware":
            return FIRMWARE[0] << 8 | FIRMWARE[1]
        b = self.map.stand_status_bits
        return (
            _flag(all(ax.alarm == 0 for ax in self.axes), b.ready)
            | _flag(any(ax.profile.moving(t) for ax in self.axes), b.moving)
            | _flag(any(ax.alarm for ax in self.axes), b.alarm)
            | _flag(any(ax.alarm == ESTOP for ax in self.axes), b.estop)
        )

    def _actual(self, ax: _Axis, t: float) -> int:
        counts = round(ax.profile.position(t) + ax.ring(t, self._decay_s, self._omega) - ax.offset)
        return counts % self.map.counts_per_turn if ax.spec.continuous else counts

    def _status(self, ax: _Axis, t: float) -> int:
        b = self.map.status_bits
        return (
            _flag(ax.alarm == 0, b.ready)
            | _flag(ax.profile.moving(t), b.moving)
            | _flag(self._in_position(ax, t), b.in_position)
            | _flag(ax.homed, b.homed)
            | _flag(ax.alarm != 0, b.alarm)
            | _flag(ax.limit > 0, b.limit_pos)
            | _flag(ax.limit < 0, b.limit_neg)
            | _flag(ax.alarm == ESTOP, b.estop)
        )

    def _in_position(self, ax: _Axis, t: float) -> bool:
        if ax.alarm or ax.inpos_at is None or t < ax.inpos_at:
            return False
        error = self._actual(ax, t) - ax.target
        if ax.spec.continuous:
            turn = self.map.counts_per_turn
            error = (error + turn // 2) % turn - turn // 2
        return abs(error) <= ax.inpos_window

    # ------------------------------------------------------------ commands

    def _refusal(self, index: int, code: int) -> int:
        """The exception a command gets, or 0 if the stand accepts it."""
        c = self.map.global_commands if index < 0 else self.map.commands
        known = (
            {c.start, c.stop, c.reset, c.estop} if index < 0 else {c.move, c.home, c.stop, c.reset}
        )
        if code == 0 or code == c.reset:
            return 0
        if code not in known:
            return ILLEGAL_VALUE
        if any(ax.alarm for ax in self.axes):
            return BUSY
        axes = self.axes if index < 0 else [self.axes[index]]
        starting = code == (c.start if index < 0 else c.move)
        if starting and not all(ax.homed for ax in axes):
            return BUSY
        return 0

    def _execute(self, index: int, code: int, t: float) -> None:
        if code == 0:
            return
        if index < 0:
            g = self.map.global_commands
            if code == g.start:
                self._start_moves(self.axes, t)
            elif code == g.stop:
                for ax in self.axes:
                    self._plan(ax, t, "stop")
            elif code == g.reset:
                for ax in self.axes:
                    ax.alarm, ax.limit = 0, 0
            elif code == g.estop:
                self._emergency_stop(t)
            return
        ax, c = self.axes[index], self.map.commands
        if code == c.move:
            self._start_moves([ax], t)
        elif code == c.home:
            self._plan(ax, t, "home")
        elif code == c.stop:
            self._plan(ax, t, "stop")
        elif code == c.reset:
            ax.alarm, ax.limit = 0, 0

    def _start_moves(self, axes: list[_Axis], t: float) -> None:
        self._moves += 1
        for ax in axes:
            self._plan(ax, t, "move")
        f, n = self._faults, self._moves
        if f.alarm_axis and f.alarm_on_move == n:
            for ax in axes:
                if ax.spec.name == f.alarm_axis:
                    self._at_fraction(ax.profile, self._alarm_event(ax, f.alarm_code))
        if f.estop_on_move == n:
            longest = max((ax.profile for ax in axes), key=lambda p: p.end_time)
            self._at_fraction(longest, self._emergency_stop)
        if f.slip_on_move == n:
            turn = np.radians([f.slip_x_deg, f.slip_y_deg, f.slip_z_deg])
            self._tilt = self._tilt @ rotvec_matrix(turn)
        self._disturb(n in f.disturbance_on_moves)

    def _disturb(self, on: bool) -> None:
        """Add the faults' field to the World's during the moves they name (and take it
        away again after), leaving whatever else disturbs the World alone."""
        world, f = self._world, self._faults
        if world is None:
            return
        field = np.array([f.disturbance_north_ut, f.disturbance_east_ut, f.disturbance_down_ut])
        with world.lock:
            if self._disturbing is not None:
                world.disturbance_ut = world.disturbance_ut - self._disturbing
                self._disturbing = None
            if on:
                world.disturbance_ut = world.disturbance_ut + field
                self._disturbing = field

    def _at_fraction(self, profile: Profile, apply: Callable[[float], None]) -> None:
        at = profile.t0 + self._faults.at_fraction * (profile.end_time - profile.t0)
        self._schedule(at, apply)

    # ------------------------------------------------------------ mechanics

    def _power_up(self, spec: AxisMap) -> float:
        unit = self.map.unit_deg
        if spec.continuous:
            return float(round(self._rng.uniform(0.0, 360.0) / unit))
        assert spec.travel_deg is not None
        lo = max(spec.travel_deg[0], -POWER_UP_INCLINATION_DEG)
        hi = min(spec.travel_deg[1], POWER_UP_INCLINATION_DEG)
        return float(round(self._rng.uniform(lo, hi) / unit))

    def _plan(self, ax: _Axis, t: float, kind: str) -> None:
        """Start a motion of ``kind`` (move, home, stop) from wherever the axis is at ``t``."""
        p, v, error = ax.profile.position(t), ax.profile.velocity(t), ax.repeat(t)
        self._supersede(ax, t)
        if kind == "stop":
            ax.profile = plan_stop(t, p, v, ax.accel)
            ax.repeat_from = ax.repeat_to = error
        else:
            goal = self._goal(ax, p, kind)
            ax.profile = plan_move(t, p, v, goal, ax.speed, ax.accel)
            ax.repeat_from, ax.repeat_to = error, float(self._rng.normal(0.0, self._sigma))
            ax.inpos_at = self._inpos_time(ax, goal)
        if ax.profile.segments:
            ax.rings.append(
                (
                    ax.profile.end_time,
                    math.copysign(self._ring_amplitude, ax.profile.segments[-1].v0),
                )
            )
        if kind == "home":
            ax.homed = False
            generation = ax.generation
            self._schedule(ax.profile.end_time, lambda te: self._homed(ax, generation, te))
        self._schedule_stall(ax)

    def _goal(self, ax: _Axis, p: float, kind: str) -> float:
        """Where a move or homing ends, in true counts: the shorter way on continuous axes."""
        target = 0.0 if kind == "home" else ax.target + ax.offset
        if not ax.spec.continuous:
            return target
        turn = self.map.counts_per_turn
        return p + ((target - p + turn / 2) % turn - turn / 2)

    def _homed(self, ax: _Axis, generation: int, t: float) -> None:
        if ax.generation != generation:
            return  # stopped or superseded before it got there
        # at the reference mark: the counter starts at 0 (on a continuous axis the mark may
        # have been reached a whole turn away from the power-up coordinates)
        ax.homed, ax.offset, ax.target = True, 0.0, 0
        ax.profile = at_rest(t, 0.0)

    def _inpos_time(self, ax: _Axis, goal: float) -> float:
        """When IN_POSITION will be set: the last time ACTUAL enters the window, + INPOS_TIME."""
        profile, window = ax.profile, ax.inpos_window
        entered = profile.t0
        for edge in (goal - window, goal + window):
            entered = max([entered, *profile.times_at(edge)])
        if profile.segments and self._ring_amplitude > window + 0.5:
            # ACTUAL rounds to counts: inside once the envelope drops below window + ½
            decay = self._decay_s * math.log(self._ring_amplitude / (window + 0.5))
            entered = max(entered, profile.end_time + decay)
        return entered + ax.inpos_time / 1000.0

    def _supersede(self, ax: _Axis, t: float) -> None:
        """A new motion replaces the current one at ``t``: its pending events and ringing go."""
        ax.generation += 1
        ax.inpos_at = None
        # keep rings that have started (they decay on); drop those never reached
        ax.rings = [(s, a) for s, a in ax.rings if s <= t and t - s < RING_SPAN * self._decay_s]

    def _halt(self, ax: _Axis, t: float) -> None:
        """Stop dead at ``t`` (a stall, a drive fault, the emergency stop)."""
        p, v, error = ax.profile.position(t), ax.profile.velocity(t), ax.repeat(t)
        self._supersede(ax, t)
        ax.profile = at_rest(t, p)
        ax.repeat_from = ax.repeat_to = error
        if v:
            ax.rings.append((t, math.copysign(self._ring_amplitude, v)))

    def _alarm(self, ax: _Axis, code: int, t: float) -> None:
        v, p = ax.profile.velocity(t), ax.profile.position(t)
        self._halt(ax, t)
        ax.alarm = code
        if code == OVER_TRAVEL:
            ax.limit = 1 if (v or p) >= 0 else -1
        for other in self.axes:
            if other is not ax and other.profile.moving(t):
                self._plan(other, t, "stop")

    def _alarm_event(self, ax: _Axis, code: int) -> Callable[[float], None]:
        generation = ax.generation

        def apply(t: float) -> None:
            if ax.generation == generation:
                self._alarm(ax, code, t)

        return apply

    def _emergency_stop(self, t: float) -> None:
        for ax in self.axes:
            self._halt(ax, t)
            ax.alarm = ESTOP

    def _schedule_stall(self, ax: _Axis) -> None:
        f = self._faults
        if f.stall_axis != ax.spec.name:
            return
        profile = ax.profile
        stall = f.stall_at_deg / self.map.unit_deg
        ends = [profile.start_position] + [s.position(s.t1) for s in profile.segments]
        lo, hi = min(ends), max(ends)
        candidates = [stall]
        if ax.spec.continuous:
            turn = self.map.counts_per_turn
            k = math.ceil((lo - stall) / turn)
            candidates = [stall + turn * i for i in range(k, k + 3) if lo <= stall + turn * i <= hi]
        times = [t for x in candidates for t in profile.times_at(x) if t > profile.t0 + 1e-9]
        if times:
            self._schedule(min(times), self._alarm_event(ax, STALL))

    def _schedule(self, at: float, apply: Callable[[float], None]) -> None:
        heapq.heappush(self._events, (at, next(self._sequence), apply))

    def _advance(self, t: float) -> None:
        """Let everything happen that was due by ``t``, each at its own time."""
        while self._events and self._events[0][0] <= t:
            at, _, apply = heapq.heappop(self._events)
            apply(at)


def _flag(condition: bool, bit: int) -> int:
    return int(bool(condition)) << bit


Layout = dict[int, tuple[int, str, int]]


def layout(m: StandMap) -> tuple[Layout, Layout]:
    """Address → (axis index or −1 for the stand, register, word) for holding and input."""
    holding = {m.registers.global_command: (-1, "global_command", 0)}
    inputs = {
        m.registers.stand_status: (-1, "stand_status", 0),
        m.registers.heartbeat: (-1, "heartbeat", 0),
        m.registers.firmware: (-1, "firmware", 0),
    }
    for index, axis in enumerate(m.axes):
        for table, offsets in ((holding, m.holding_offsets()), (inputs, m.input_offsets())):
            for name, (offset, width) in offsets.items():
                for word in range(width):
                    table[axis.base + offset + word] = (index, name, word)
    return holding, inputs
