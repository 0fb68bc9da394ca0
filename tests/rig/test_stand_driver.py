"""The driver against the simulated RS-3 over real Modbus (TCP, and RTU on a pty pair),
including every fault the simulated stand can inject."""

import dataclasses
import math
import threading

import pytest

from calib.frames import Pose
from rig.config import StandFaults, StationConfig
from rig.errors import Aborted, BadInput, DeviceError
from rig.sim.bench import SimBench
from rig.stand.driver import ModbusStand, open_stand
from rig.stand.errors import (
    ConnectionLost,
    ExceptionReply,
    MoveTimeout,
    NoAnswer,
    NotHomed,
    PoseOutsideTravel,
    StandAlarm,
)
from rig.stand.map import RS3, RS3_SETTINGS, kinematics

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load

TIME_SCALE = 0.0  # unpaced: the clock runs only while the station waits
INC_TARGET = 0x0200


def station() -> StationConfig:
    c = StationConfig()
    return dataclasses.replace(
        c,
        stand=dataclasses.replace(c.stand, timeout_s=0.1, retry_backoff_s=0.0),
        sim=dataclasses.replace(c.sim, stand=dataclasses.replace(c.sim.stand, seed=3)),
    )


@pytest.fixture
def bench():
    with SimBench(station(), time_scale=TIME_SCALE) as b:
        yield b


def connect(bench: SimBench, transport: str = "tcp", **stand) -> ModbusStand:
    config = bench.station_config(transport)
    return open_stand(dataclasses.replace(config, stand=dataclasses.replace(config.stand,
                                                                            **stand)),
                      bench.clock)


def close_to(a: Pose, b: Pose, tol_deg: float) -> bool:
    pairs = [(a.azimuth_deg, b.azimuth_deg, True), (a.inclination_deg, b.inclination_deg, False),
             (a.toolface_deg, b.toolface_deg, True)]
    return all(abs((x - y + 180) % 360 - 180 if wrap else x - y) <= tol_deg
               for x, y, wrap in pairs)


def test_home_move_and_read_back(bench):
    with connect(bench) as stand:
        assert stand.firmware == "2.3"
        stand.home()
        target = Pose(120.0, -45.0, 200.0)
        pose = stand.move_to(target)
        # ACTUAL at IN_POSITION: within the 10 mdeg window (the ringing is in it)
        assert close_to(pose, target, 0.010)
        assert close_to(stand.read_pose(), target, 0.010)
        status = stand.status()
        assert status.ready and not status.moving and not status.alarm and not status.estop
        assert all(a.homed and a.in_position and a.alarm_code == 0 for a in status.axes)
        # the stand is not perfect: truly it is a few mdeg off, not exactly where it says
        true = bench.stand.true_pose()
        assert close_to(true, target, 0.03) and true != pose


def test_the_stand_reports_its_kinematics_for_tours(bench):
    with connect(bench) as stand:
        kin = stand.kinematics()
    assert kin == kinematics(RS3, RS3_SETTINGS)  # the simulated RS-3 powers up as its datasheet
    assert kin.inclination.travel_deg == (-95.0, 95.0) and kin.azimuth.continuous
    assert (kin.toolface.speed_deg_s, kin.toolface.accel_deg_s2) == (30.0, 60.0)
    assert (kin.toolface.inpos_window_deg, kin.toolface.inpos_time_s) == (0.01, 0.2)


def test_a_move_is_looked_at_when_it_should_be_over_not_polled_throughout(bench):
    with connect(bench) as stand:
        stand.home()
        stand.move_to(Pose(90.0, 0.0, 0.0))  # azimuth 90° at 30 °/s, 60 °/s²: 3.5 s
        move = stand.last_move
    # seen at rest just after the trapezoid ends, in position INPOS_TIME (0.2 s) after the
    # axis entered its 10 mdeg window, 18 ms before the end (clock time)
    assert 3.5 <= move.travel_s < 3.5 + 0.02
    assert 0.2 - 0.02 <= move.in_position_s < 0.2
    # where it starts (3), TARGETs and start (4), a look every 0.5 s of travel (7) and at
    # its end, then the axes in position (3)
    assert move.requests <= 3 + 4 + 8 + 3


def test_continuous_axes_take_targets_modulo_360(bench):
    with connect(bench) as stand:
        stand.home()
        pose = stand.move_to(Pose(370.0, 10.0, -90.0))
        assert close_to(pose, Pose(10.0, 10.0, 270.0), 0.010)
        assert 0 <= pose.azimuth_deg < 360 and 0 <= pose.toolface_deg < 360


@pytest.mark.parametrize("pose", [Pose(0.0, 95.5, 0.0), Pose(0.0, -100.0, 0.0),
                                  Pose(math.nan, 0.0, 0.0), Pose(0.0, 0.0, math.inf)])
def test_a_pose_outside_travel_is_refused_before_anything_moves(bench, pose):
    with connect(bench) as stand:
        stand.home()
        before = bench.stand.read_holding(INC_TARGET, 2)
        with pytest.raises(PoseOutsideTravel) as err:
            stand.move_to(pose)
        assert isinstance(err.value, BadInput) and err.value.exit_code == 2
        assert bench.stand.read_holding(INC_TARGET, 2) == before  # nothing written
        assert not stand.status().moving


def test_a_move_before_homing(bench):
    with connect(bench) as stand, pytest.raises(NotHomed) as err:
        stand.move_to(Pose(10.0, 0.0, 0.0))
    assert err.value.axes == ("azimuth", "inclination", "toolface")
    assert "home the stand first" in str(err.value)


def azimuth_beyond(bench, deg):
    return lambda: RS3.value(bench.stand.read_input(0x0100, 2)) >= deg * 1000


def test_cancel_stops_the_stand(bench):
    with connect(bench) as stand:
        stand.home()
        cancel = threading.Event()
        bench.clock.at(bench.clock.now() + 2.0, cancel.set)  # 2 s into the move: at 52.5°
        with pytest.raises(Aborted, match="stopped"):
            stand.move_to(Pose(170.0, 0.0, 0.0), cancel)
        bench.clock.sleep(1.0)  # braking at 60 °/s² from 30 °/s takes 0.5 s
        status = stand.status()
        assert not status.moving and not status.axes[0].in_position
        assert 30 < status.axes[0].position_deg < 169


def test_ctrl_c_during_a_move_stops_the_stand(bench):
    class CtrlCAt30Degrees:
        """The bench's clock, but the operator presses Ctrl-C once azimuth passes 30°."""

        armed = False

        def __getattr__(self, name):
            return getattr(bench.clock, name)

        def sleep(self, seconds: float) -> None:
            if self.armed and azimuth_beyond(bench, 30.0)():
                raise KeyboardInterrupt
            bench.clock.sleep(seconds)

    clock = CtrlCAt30Degrees()
    with ModbusStand(bench.config.stand, clock) as stand:
        stand.home()
        clock.armed = True
        with pytest.raises(KeyboardInterrupt):
            stand.move_to(Pose(170.0, 0.0, 0.0))
    bench.clock.sleep(1.0)
    with connect(bench) as stand:
        status = stand.status()
        assert not status.moving and 30 < status.axes[0].position_deg < 169


def test_cancelled_before_the_move_starts(bench):
    with connect(bench) as stand:
        stand.home()
        cancel = threading.Event()
        cancel.set()
        with pytest.raises(Aborted, match="before the stand moved"):
            stand.move_to(Pose(90.0, 0.0, 0.0), cancel)
        assert close_to(stand.read_pose(), Pose(0.0, 0.0, 0.0), 0.010)


def test_lost_replies_are_retried(bench):
    with connect(bench, retries=2, poll_interval_s=0.2, max_error_rate=1.0) as stand:
        stand.home()
        bench.stand.faults = StandFaults(no_reply_every=3)
        pose = stand.move_to(Pose(30.0, 30.0, 30.0))
        assert close_to(pose, Pose(30.0, 30.0, 30.0), 0.010)


def test_a_stand_that_never_answers(bench):
    with connect(bench, retries=2) as stand:
        bench.stand.faults = StandFaults(no_reply_every=1)
        with pytest.raises(NoAnswer) as err:
            stand.read_pose()
    assert err.value.attempts == 3 and err.value.timeout_s == 0.1
    assert isinstance(err.value, DeviceError) and err.value.exit_code == 3


def test_a_wrong_device_id_gets_no_answer(bench):
    # a device on a bus ignores requests for other ids; so do the simulated stand and
    # sleeve (devices 1 and 2 of the bench's bus)
    with pytest.raises(NoAnswer, match=r"read FIRMWARE: no answer from the stand \(device id 3\)"):
        connect(bench, device_id=3, retries=0)


def test_busy_replies_are_retried(bench):
    bench.stand.faults = StandFaults(exception_every=5, exception_code=6)
    with connect(bench, retries=2, max_error_rate=1.0) as stand:
        stand.home()
        assert close_to(stand.move_to(Pose(45.0, 5.0, 5.0)), Pose(45.0, 5.0, 5.0), 0.010)


def test_an_exception_that_is_not_transient(bench):
    with connect(bench, retries=3) as stand:
        bench.stand.faults = StandFaults(exception_every=1, exception_code=4)
        with pytest.raises(ExceptionReply) as err:
            stand.status()
    assert err.value.code == 4 and err.value.meaning == "server device failure"
    assert "read the stand status: the stand answered Modbus exception 4" in str(err.value)


def test_stall_at_a_pose(bench):
    with connect(bench) as stand:
        stand.home()
        bench.stand.faults = StandFaults(stall_axis="azimuth", stall_at_deg=60.0)
        with pytest.raises(StandAlarm) as err:
            stand.move_to(Pose(90.0, 20.0, 0.0))
        assert (err.value.axis, err.value.code) == ("azimuth", 2)
        assert err.value.meaning == "stall (following error)"
        assert "move to AZ 90.000° INC 20.000° TF 0.000°" in str(err.value)
        assert abs(stand.read_pose().azimuth_deg - 60.0) < 0.010  # jammed there
        stand.stop()  # refused (an alarm is active) but harmless: the alarm halted all
        stand.reset_alarms()
        assert close_to(stand.move_to(Pose(0.0, 0.0, 0.0)), Pose(0.0, 0.0, 0.0), 0.010)


def test_alarm_mid_move(bench):
    with connect(bench) as stand:
        stand.home()
        bench.stand.faults = StandFaults(alarm_axis="inclination", alarm_code=3, alarm_on_move=2)
        stand.move_to(Pose(10.0, 10.0, 10.0))
        with pytest.raises(StandAlarm) as err:
            stand.move_to(Pose(50.0, 50.0, 50.0))
        assert [(a.axis, a.code, a.meaning) for a in err.value.alarms] == [
            ("inclination", 3, "drive fault")]
        bench.clock.sleep(1.0)  # the others brake to a stop, short of their targets
        status = stand.status()
        assert not status.moving
        assert all(a.position_deg < 45 for a in status.axes)


def test_emergency_stop_during_a_move(bench):
    with connect(bench) as stand:
        stand.home()
        bench.stand.faults = StandFaults(estop_on_move=1, at_fraction=0.3)
        with pytest.raises(StandAlarm) as err:
            stand.move_to(Pose(90.0, 0.0, 0.0))
        assert [(a.axis, a.code) for a in err.value.alarms] == [
            ("azimuth", 4), ("inclination", 4), ("toolface", 4)]
        assert err.value.meaning == "emergency stop"
        assert stand.status().estop
        stand.reset_alarms()
        assert not stand.status().estop
        assert close_to(stand.move_to(Pose(90.0, 0.0, 0.0)), Pose(90.0, 0.0, 0.0), 0.010)


def test_emergency_stop_from_the_station(bench):
    with connect(bench) as stand:
        stand.home()

        def emergency_stop() -> None:  # another part of the station, on its own connection
            with connect(bench) as other:
                other.emergency_stop()

        bench.clock.at(bench.clock.now() + 1.5, emergency_stop)  # 1.5 s in: at 30°
        with pytest.raises(StandAlarm):
            stand.move_to(Pose(180.0, 60.0, 180.0))
        assert all(a.estop for a in stand.status().axes)
        travelled = abs((stand.read_pose().azimuth_deg + 180) % 360 - 180)
        assert 20 < travelled < 45  # stopped where it was


def test_move_timeout_stops_the_stand(bench):
    with connect(bench, settle_timeout_s=0.5) as stand:
        stand.home()
        stand.move_to(Pose(10.0, 0.0, 0.0))  # the driver now knows INPOS_TIME = 200 ms
        bench.stand.write(0x0100 + 8, [30_000])  # someone sets 30 s behind its back
        with pytest.raises(MoveTimeout, match="not done within") as err:
            stand.move_to(Pose(20.0, 0.0, 0.0))
        assert "azimuth at 20" in str(err.value) and "not in position" in str(err.value)


def test_connection_lost(bench):
    stand = connect(bench, retries=1)
    try:
        stand.home()
        bench.stop()  # the stand goes away
        with pytest.raises((ConnectionLost, NoAnswer)) as err:
            stand.read_pose()
        assert isinstance(err.value, ConnectionLost), err.value
        assert "could not reopen" in str(err.value)
    finally:
        stand.close()


def test_cannot_connect():
    config = station()
    config = dataclasses.replace(config, stand=dataclasses.replace(config.stand, port=1))
    with pytest.raises(ConnectionLost, match="cannot connect to the stand at modbus-tcp"):
        open_stand(config, SimBench().clock)


def test_driver_basics_over_rtu():
    with SimBench(station(), modbus_port=None, rtu=True, time_scale=TIME_SCALE) as bench:
        # only RTU: the stand and the sleeve on one bus
        assert [e.kind for e in bench.endpoints] == ["modbus-rtu"]
        assert bench.config.sleeve.serial_port == bench.config.stand.serial_port
        assert bench.config.stand.transport == "rtu"
        with connect(bench, "rtu", timeout_s=0.3) as stand:
            assert stand.firmware == "2.3"
            assert stand.endpoint.startswith("modbus-rtu /dev/pts/")
            stand.home()
            pose = stand.move_to(Pose(300.0, -80.0, 45.0))
            assert close_to(pose, Pose(300.0, -80.0, 45.0), 0.010)
            assert close_to(stand.read_pose(), pose, 0.010)
            status = stand.status()
            assert all(a.homed and a.in_position for a in status.axes)
            stand.stop()
