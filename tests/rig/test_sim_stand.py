"""The simulated RS-3 at register level, against the datasheet: motion, homing,
IN_POSITION, ringing, repeatability, mount tilt, alarms, e-stop and exception codes.

A hand-turned clock makes every instant exact; the wire is tested elsewhere."""

import dataclasses
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import frames, tour
from calib.tour import trapezoid_time_s
from rig.config import SimStandConfig, StandFaults
from rig.sim.stand import SimStand
from rig.sim.world import World
from rig.stand.map import RS3

AZ, INC, TF = 0x0100, 0x0200, 0x0300
TARGET, SPEED, ACCEL, COMMAND, WINDOW, INPOS_TIME = 0, 2, 4, 6, 7, 8
ACTUAL, STATUS, ALARM_CODE, VELOCITY = 0, 2, 3, 4
GLOBAL = 0x0010
READY, MOVING, IN_POSITION, HOMED, ALARM, LIMIT_POS, LIMIT_NEG, ESTOP = (1 << b for b in range(8))


class HandClock:
    """Time moves only when the test says so."""

    scale = 1.0

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds

    def wait(self, event: threading.Event, seconds: float) -> bool:
        self.t += seconds
        return event.is_set()


def make(**settings):
    clock = HandClock()
    base = {"seed": 7, "repeatability_mdeg": 0.0, "ringing_mdeg": 0.0}
    return clock, SimStand(clock, SimStandConfig(**{**base, **settings}))


def words(value):
    return RS3.words(value)


def actual(stand, base):
    return RS3.value(stand.read_input(base + ACTUAL, 2))


def status(stand, base):
    return stand.read_input(base + STATUS, 1)[0]


def velocity(stand, base):
    return RS3.value(stand.read_input(base + VELOCITY, 2))


def home_all(clock, stand):
    for base in (AZ, INC, TF):
        assert stand.write(base + COMMAND, [2]) is None
    clock.t += 20.0
    assert all(status(stand, b) & HOMED for b in (AZ, INC, TF))


def move(stand, **targets):
    """Write TARGETs (counts) and start all axes with GLOBAL_COMMAND 1."""
    for base, value in targets.items():
        assert stand.write({"az": AZ, "inc": INC, "tf": TF}[base] + TARGET, words(value)) is None
    assert stand.write(GLOBAL, [1]) is None


def test_power_up():
    _, stand = make()
    assert stand.read_input(0x0002, 1) == [2 << 8 | 3]  # FIRMWARE 2.3
    for base in (AZ, INC, TF):
        assert actual(stand, base) == 0  # the encoders know nothing yet
        assert status(stand, base) == READY  # not homed, not in position
        assert stand.read_holding(base, 9) == [
            *words(0), *words(30_000), *words(60_000), 0, 10, 200]  # the datasheet defaults
    assert stand.read_input(0x0000, 1) == [1 << 0]  # STAND_STATUS: ready only
    # yet the axes are somewhere: the true angle is not what ACTUAL says
    assert stand.true_pose().azimuth_deg != 0


def test_heartbeat_increments_every_100_ms():
    clock, stand = make()
    clock.t = 12.34
    first = stand.read_input(0x0001, 1)[0]
    clock.t += 1.0
    assert stand.read_input(0x0001, 1)[0] - first == 10


def test_a_move_before_homing_is_busy_and_homing_finds_the_reference():
    clock, stand = make()
    assert stand.write(AZ + TARGET, words(1000)) is None  # TARGET is only data
    assert stand.write(AZ + COMMAND, [1]) == 6
    assert stand.write(GLOBAL, [1]) == 6
    assert stand.write(AZ + COMMAND, [2]) is None
    assert stand.read_holding(AZ + COMMAND, 1) == [0]  # reads back 0 once accepted
    clock.t += 0.5
    assert status(stand, AZ) & MOVING and not status(stand, AZ) & HOMED
    clock.t += 20
    assert status(stand, AZ) & HOMED and not status(stand, AZ) & MOVING
    assert actual(stand, AZ) == 0
    assert stand.true_pose().azimuth_deg == pytest.approx(0, abs=1e-9)


def test_trapezoid_and_in_position_timing():
    clock, stand = make()
    home_all(clock, stand)
    t0 = clock.t
    move(stand, az=90_000)
    t_end = t0 + trapezoid_time_s(90_000, 30_000, 60_000)  # 3.5 s
    clock.t = t0 + 0.25  # accelerating at 60 °/s²
    assert velocity(stand, AZ) == 15_000
    assert actual(stand, AZ) == 1875
    clock.t = t0 + 2.0
    assert velocity(stand, AZ) == 30_000 and status(stand, AZ) & MOVING
    assert not status(stand, AZ) & IN_POSITION
    clock.t = t_end + 0.001
    assert actual(stand, AZ) == 90_000 and not status(stand, AZ) & MOVING
    # ACTUAL entered the 10 mdeg window √(2·10/60000) s before the end; then 200 ms
    entered = t_end - np.sqrt(2 * 10 / 60_000)
    clock.t = entered + 0.199
    assert not status(stand, AZ) & IN_POSITION
    clock.t = entered + 0.201
    assert status(stand, AZ) & IN_POSITION
    # the next move clears it
    move(stand, az=90_000)
    assert not status(stand, AZ) & IN_POSITION


@pytest.mark.parametrize(
    "target",
    [(90.0, 0.0, 0.0), (170.0, -30.0, 10.0), (350.0, 75.0, 200.0), (0.004, 0.015, 0.0)],
)
def test_the_kinematic_model_of_tours_is_when_the_stand_is_in_position(target):
    """calib.tour's move time (the cycle-time bound, the designed tours) is the instant the
    simulated RS-3 has every axis IN_POSITION."""
    clock, stand = make()
    home_all(clock, stand)
    t0 = clock.t
    move(stand, **{k: round(v * 1000) for k, v in zip(("az", "inc", "tf"), target, strict=True)})
    done = float(tour.move_time_s([0.0, 0.0, 0.0], target, tour_kinematics(stand)))
    clock.t = t0 + done - 0.002
    assert not all(status(stand, b) & IN_POSITION for b in (AZ, INC, TF))
    clock.t = t0 + done + 0.002
    assert all(status(stand, b) & IN_POSITION for b in (AZ, INC, TF))


def tour_kinematics(stand):
    """The sim's registers as calib.tour's plain numbers."""
    speed = RS3.value(stand.read_holding(AZ + SPEED, 2), signed=False) / 1000
    accel = RS3.value(stand.read_holding(AZ + ACCEL, 2), signed=False) / 1000
    window = stand.read_holding(AZ + WINDOW, 1)[0] / 1000
    inpos = stand.read_holding(AZ + INPOS_TIME, 1)[0] / 1000
    ax = tour.AxisKinematics(speed, accel, window, inpos, continuous=True)
    limited = tour.AxisKinematics(speed, accel, window, inpos, travel_deg=(-95.0, 95.0))
    return tour.StandKinematics(ax, limited, ax)


def test_axes_started_together_move_at_once():
    clock, stand = make()
    home_all(clock, stand)
    t0 = clock.t
    move(stand, az=170_000, inc=-30_000, tf=10_000)
    clock.t = t0 + 0.1
    assert velocity(stand, AZ) > 0 and velocity(stand, INC) < 0 and velocity(stand, TF) > 0
    for base, d in ((AZ, 170_000), (INC, 30_000), (TF, 10_000)):
        clock.t = t0 + trapezoid_time_s(d, 30_000, 60_000) - 0.01
        assert status(stand, base) & MOVING
        clock.t += 0.02
        assert not status(stand, base) & MOVING


def test_continuous_axis_wraps_and_takes_the_shorter_way():
    clock, stand = make()
    home_all(clock, stand)
    move(stand, az=-10_000)  # a continuous axis takes its target modulo 360000
    clock.t += 5
    assert actual(stand, AZ) == 350_000
    t0 = clock.t
    move(stand, az=370_000)  # 10000: 20° forward through 0, not 340° back
    clock.t = t0 + 0.1
    assert velocity(stand, AZ) > 0
    clock.t = t0 + trapezoid_time_s(20_000, 30_000, 60_000) + 0.001
    assert actual(stand, AZ) == 10_000 and not status(stand, AZ) & MOVING


def test_stop_decelerates_and_a_new_target_mid_move_is_followed():
    clock, stand = make()
    home_all(clock, stand)
    t0 = clock.t
    move(stand, az=170_000)
    clock.t = t0 + 2.0  # cruising at 30 °/s: 7.5° accelerating, then 45°
    assert stand.write(AZ + COMMAND, [3]) is None
    clock.t += 0.5 + 0.001  # v/a
    assert velocity(stand, AZ) == 0
    assert actual(stand, AZ) == 52_500 + 7_500  # v²/2a further
    assert not status(stand, AZ) & IN_POSITION  # stopped short of TARGET
    move(stand, az=0)  # and back
    clock.t += 10
    assert actual(stand, AZ) == 0 and status(stand, AZ) & IN_POSITION


def test_exception_codes_as_the_datasheet_says():
    _, stand = make()
    assert stand.write(AZ + 9, [1]) == 2  # not a register
    assert stand.write(0x0011, [1]) == 2
    assert stand.read_input(AZ + 6, 1) == 2
    assert stand.read_holding(0x0400, 1) == 2
    assert stand.write(INC + TARGET, words(95_001)) == 3  # outside travel
    assert stand.write(INC + TARGET, words(-95_001)) == 3
    assert stand.read_holding(INC + TARGET, 2) == words(0)  # refused: nothing changed
    assert stand.write(INC + TARGET, words(95_000)) is None
    assert stand.write(AZ + TARGET, words(720_000)) is None  # continuous: any value
    assert stand.write(AZ + COMMAND, [9]) == 3  # no such command
    assert stand.write(AZ + SPEED, words(0)) == 3


def test_stall_at_a_pose():
    clock, stand = make()
    home_all(clock, stand)
    stand.faults = StandFaults(stall_axis="azimuth", stall_at_deg=45.0)
    move(stand, az=90_000, inc=60_000)
    clock.t += 10
    assert actual(stand, AZ) == 45_000  # jammed there
    assert status(stand, AZ) & ALARM and stand.read_input(AZ + ALARM_CODE, 1) == [2]
    assert not status(stand, AZ) & READY
    assert stand.read_input(0x0000, 1)[0] & (1 << 4)  # STAND_STATUS: any alarm
    # the other axis was braked to a stop: not at its target
    assert actual(stand, INC) < 60_000 and not status(stand, INC) & MOVING
    assert stand.write(GLOBAL, [1]) == 6  # busy while in alarm
    assert stand.write(GLOBAL, [3]) == 6
    assert stand.write(GLOBAL, [4]) is None  # reset is always accepted
    assert not status(stand, AZ) & ALARM
    move(stand, az=0)  # away from the obstruction: fine
    clock.t += 10
    assert actual(stand, AZ) == 0 and status(stand, AZ) & IN_POSITION
    move(stand, az=90_000)  # through it again: stalls again
    clock.t += 10
    assert stand.read_input(AZ + ALARM_CODE, 1) == [2]


def test_alarm_mid_move_sets_the_limit_switch_of_its_direction():
    clock, stand = make()
    home_all(clock, stand)
    stand.faults = StandFaults(alarm_axis="inclination", alarm_code=1, alarm_on_move=2,
                               at_fraction=0.5)
    move(stand, inc=10_000)  # move 1: fine
    clock.t += 5
    assert status(stand, INC) & IN_POSITION
    t0 = clock.t
    move(stand, inc=60_000)  # move 2: over-travel half way
    half = trapezoid_time_s(50_000, 30_000, 60_000) / 2
    clock.t = t0 + half - 0.01
    assert not status(stand, INC) & ALARM
    clock.t = t0 + half + 0.01
    s = status(stand, INC)
    assert s & ALARM and s & LIMIT_POS and not s & LIMIT_NEG
    assert stand.read_input(INC + ALARM_CODE, 1) == [1]
    assert velocity(stand, INC) == 0
    assert stand.write(INC + COMMAND, [4]) is None  # the axis's own reset
    assert not status(stand, INC) & (ALARM | LIMIT_POS)


def test_emergency_stop():
    clock, stand = make()
    home_all(clock, stand)
    t0 = clock.t
    move(stand, az=180_000, tf=180_000)
    clock.t = t0 + 1.0
    assert stand.write(GLOBAL, [5]) is None
    stopped = actual(stand, AZ)
    clock.t += 1.0
    assert actual(stand, AZ) == stopped  # immediately, no deceleration
    for base in (AZ, INC, TF):
        assert status(stand, base) & ESTOP and stand.read_input(base + ALARM_CODE, 1) == [4]
    assert stand.read_input(0x0000, 1)[0] & (1 << 7)
    assert stand.write(AZ + COMMAND, [1]) == 6
    assert stand.write(GLOBAL, [4]) is None
    assert not stand.read_input(0x0000, 1)[0] & (1 << 7)
    assert status(stand, AZ) & HOMED  # the encoders kept counting


def test_emergency_stop_fault_during_a_given_move():
    clock, stand = make()
    home_all(clock, stand)
    stand.faults = StandFaults(estop_on_move=1, at_fraction=0.25)
    t0 = clock.t
    move(stand, az=90_000)
    clock.t = t0 + 3.5 * 0.25 + 0.01
    assert status(stand, AZ) & ESTOP and velocity(stand, AZ) == 0


def test_ringing_after_a_stop_dies_out_within_a_second():
    clock, stand = make(ringing_mdeg=5.0)
    home_all(clock, stand)
    t0 = clock.t
    move(stand, az=90_000)
    t_end = t0 + 3.5

    def error_mdeg(t):
        return (stand.true_angles_deg(t)["azimuth"] - 90.0) * 1000

    early = max(abs(error_mdeg(t_end + s)) for s in np.linspace(0, 0.3, 300))
    late = max(abs(error_mdeg(t_end + s)) for s in np.linspace(1.0, 1.5, 300))
    assert 3.0 < early <= 5.0
    assert late < 0.05
    # the encoder sees it too, within the window: IN_POSITION comes anyway
    clock.t = t_end + 0.3
    assert status(stand, AZ) & IN_POSITION


def test_repeatability_error_per_move():
    clock, stand = make(repeatability_mdeg=3.0)
    home_all(clock, stand)
    errors = []
    for k in range(300):
        target = 10_000 * (k % 7)
        move(stand, az=target)
        clock.t += 3.0
        assert actual(stand, AZ) == target  # ACTUAL says it is exactly there…
        errors.append((stand.true_angles_deg()["azimuth"] - target / 1000) * 1000)
    errors = np.array(errors)  # …but truly it is not
    assert np.std(errors) == pytest.approx(3.0, rel=0.15)
    assert abs(np.mean(errors)) < 0.6


def test_mount_tilt_is_felt_by_the_probe():
    clock, stand = make(mount_tilt_x_deg=1.0)
    world = World(clock)
    stand.attach_to(world)
    home_all(clock, stand)
    g, _ = world.probe_vectors()
    # level, toolface 0, but the probe sits rolled by 1° in its mount
    assert frames.toolface_deg(g) == pytest.approx(1.0, abs=1e-9)
    move(stand, inc=30_000, tf=90_000)
    clock.t += 5
    r_stand = frames.rotation_matrix(0.0, 30.0, 90.0)
    tilt = frames.rot_x(np.radians(1.0))
    np.testing.assert_allclose(world.rotation(), r_stand @ tilt, atol=1e-12)
    with pytest.raises(ValueError, match="read-only"):  # the stand's own copy: not to be altered
        world.rotation()[0, 0] = 1.0


def test_a_probe_turned_in_its_seat_turns_its_housing_not_the_seat():
    _, stand = make(mount_tilt_y_deg=0.2)
    seat = Rotation.from_rotvec(np.radians([0.0, 0.2, 0.0])).as_matrix()
    stand.turn_probe_in_seat(180.0)
    # the probe's own axes turn about its tool axis; the seat's tilt stays where it was
    np.testing.assert_allclose(stand.mount_rotation(), seat @ frames.rot_x(np.pi), atol=1e-15)
    np.testing.assert_allclose(stand.mount_rotation() @ [1, 0, 0], seat @ [1, 0, 0], atol=1e-15)
    stand.seat_probe()  # the next probe put in sits as the seat holds it
    np.testing.assert_allclose(stand.mount_rotation(), seat, atol=1e-15)


def test_the_world_sees_the_true_angles():
    clock, stand = make(repeatability_mdeg=3.0)
    world = World(clock)
    stand.attach_to(world)
    home_all(clock, stand)
    move(stand, az=45_000, inc=45_000, tf=45_000)
    clock.t += 5
    true = stand.true_pose()
    reported = [actual(stand, b) / 1000 for b in (AZ, INC, TF)]
    assert [true.azimuth_deg, true.inclination_deg, true.toolface_deg] != reported
    g, _ = world.probe_vectors()
    assert frames.inclination_deg(g) == pytest.approx(true.inclination_deg, abs=1e-9)


def _settle(clock, stand, **targets):
    move(stand, **targets)
    clock.t += 6.0


def test_zero_offsets_are_felt_by_the_probe_and_never_read_back():
    clock, stand = make(azimuth_zero_deg=0.5, inclination_zero_deg=0.1)
    world = World(clock)
    stand.attach_to(world)
    home_all(clock, stand)
    _settle(clock, stand, az=30_000, inc=20_000, tf=40_000)
    assert [actual(stand, b) for b in (AZ, INC, TF)] == [30_000, 20_000, 40_000]
    np.testing.assert_allclose(
        world.rotation(), frames.rotation_matrix(30.5, 20.1, 40.0), atol=1e-12
    )


def test_a_read_back_error_on_one_move_only():
    clock, stand = make(
        faults=StandFaults(
            readback_error_on_move=2, readback_error_axis="inclination", readback_error_deg=0.3
        )
    )
    home_all(clock, stand)
    truly = []
    for k in range(3):
        _settle(clock, stand, inc=10_000 * (k + 1))
        assert actual(stand, INC) == 10_000 * (k + 1)  # the encoder says: there
        assert status(stand, INC) & IN_POSITION
        truly.append(stand.true_angles_deg()["inclination"] - 10.0 * (k + 1))
    np.testing.assert_allclose(truly, [0.0, -0.3, 0.0], atol=1e-9)  # move 2: 0.3° short


def test_a_slip_in_the_seat_stays():
    turn = (0.2, -0.1, 0.05)
    clock, stand = make(
        faults=StandFaults(slip_on_move=2, slip_x_deg=turn[0], slip_y_deg=turn[1],
                           slip_z_deg=turn[2])
    )
    world = World(clock)
    stand.attach_to(world)
    home_all(clock, stand)
    for k in range(4):
        _settle(clock, stand, az=20_000 * k, inc=15_000)
        r_stand = frames.rotation_matrix(20.0 * k, 15.0, 0.0)
        if k == 0:  # move 1
            np.testing.assert_allclose(world.rotation(), r_stand, atol=1e-12)
    m = Rotation.from_rotvec(np.radians(turn)).as_matrix()
    np.testing.assert_allclose(world.rotation(), r_stand @ m, atol=1e-12)  # still, at move 4


def test_a_magnetic_disturbance_during_chosen_moves():
    clock, stand = make(
        faults=StandFaults(disturbance_on_moves=(2, 3), disturbance_east_ut=1.5)
    )
    world = World(clock)
    world.disturbance_ut = np.array([0.0, 0.0, 0.2])  # something else, left alone
    stand.attach_to(world)
    home_all(clock, stand)
    seen = []
    for k in range(4):
        _settle(clock, stand, az=10_000 * k)
        seen.append(world.disturbance_ut.copy())
    np.testing.assert_allclose(
        seen, [[0, 0, 0.2], [0, 1.5, 0.2], [0, 1.5, 0.2], [0, 0, 0.2]], atol=1e-12
    )


def test_the_stands_geometry_is_felt_by_the_probe_as_calib_stand_models_it():
    from rig.config import SimEncoderScale, SimStandGeometry

    geometry = SimStandGeometry(
        inclination_axis_tilt_deg=(0.1, 0.05), toolface_axis_tilt_deg=(-0.04, 0.2),
        encoder_scale_ppm=SimEncoderScale(azimuth=500.0, inclination=-300.0, toolface=200.0),
    )
    clock, stand = make(geometry=geometry, azimuth_zero_deg=0.5)
    world = World(clock)
    stand.attach_to(world)
    home_all(clock, stand)
    j1 = Rotation.from_rotvec(np.radians([0.1, 0.0, 0.05]))
    j2 = Rotation.from_rotvec(np.radians([0.0, -0.04, 0.2]))
    for az, inc, tf in ((300_000, 60_000, 200_000), (10_000, -80_000, 350_000)):
        _settle(clock, stand, az=az, inc=inc, tf=tf)
        read = np.array([az, inc, tf]) / 1000.0
        assert [actual(stand, b) for b in (AZ, INC, TF)] == [az, inc, tf]  # never read back
        a, i, t = np.radians(read * (1 + np.array([500.0, -300.0, 200.0]) * 1e-6))
        expected = (frames.rot_z(a + np.radians(0.5)) @ j1.as_matrix() @ frames.rot_y(i)
                    @ j2.as_matrix() @ frames.rot_x(t))
        np.testing.assert_allclose(world.rotation(), expected, atol=1e-12)


def test_a_magnetised_seat_turns_with_the_stand_and_stays_with_the_seat():
    clock, stand = make(seat_field_ut=(0.2, 0.3, -0.1))
    world = World(clock)
    world.earth = dataclasses.replace(world.earth, total_field_ut=0.0)  # the seat alone
    stand.attach_to(world)
    home_all(clock, stand)
    for tf in (0, 90_000, 200_000):
        _settle(clock, stand, inc=30_000, tf=tf)
        _, b = world.probe_vectors()
        np.testing.assert_allclose(b, [0.2, 0.3, -0.1], atol=1e-12)  # the probe's frame
    stand.turn_probe_in_seat(180.0)  # roll reversal: the seat's field does not turn along
    _, b = world.probe_vectors()
    np.testing.assert_allclose(b, [0.2, -0.3, 0.1], atol=1e-12)
