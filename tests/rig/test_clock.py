"""The virtual clock: time passes only while the station waits; the simulated devices
follow it; timers come at exact times. No assertion here is on wall time."""

import threading
import time

import pytest

from rig.clock import ScaledClock, VirtualClock, WallClock

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load


@pytest.mark.parametrize("scale", [0.0, 200.0])
def test_time_passes_only_while_the_station_waits(scale):
    clock = VirtualClock(scale)
    assert clock.now() == 0.0
    clock.sleep(0.75)
    assert clock.now() == pytest.approx(0.75, abs=1e-12)
    time.sleep(0.05)  # the station computes: the clock stands still
    assert clock.now() == pytest.approx(0.75, abs=1e-12)
    assert clock.wait(threading.Event(), 0.25) is False
    assert clock.now() == pytest.approx(1.0, abs=1e-12)


def test_a_set_event_ends_a_wait_at_once():
    clock = VirtualClock()
    event = threading.Event()
    event.set()
    assert clock.wait(event, 10.0) is True
    assert clock.now() == 0.0


@pytest.mark.parametrize("scale", [0.0, 100.0])
def test_a_timer_runs_at_its_exact_time_and_can_end_a_wait(scale):
    clock = VirtualClock(scale)
    seen = []
    cancel = threading.Event()
    clock.at(2.5, lambda: seen.append(clock.now()))
    clock.at(4.0, cancel.set)
    clock.sleep(3.0)
    assert seen == [2.5]
    assert clock.wait(cancel, 10.0) is True
    assert clock.now() == 4.0  # the abort came exactly when it was set for


def test_a_device_wait_follows_the_station_and_never_advances_it():
    clock = VirtualClock()
    woke = []
    done = threading.Event()

    def device():
        clock.devices.wait_until(threading.Event(), 5.0)
        woke.append(clock.now())
        done.set()

    thread = threading.Thread(target=device)
    thread.start()
    assert not done.wait(0.1)  # it waits; nothing advances the clock for it
    assert clock.now() == 0.0
    clock.sleep(4.9)
    assert not done.wait(0.1)
    clock.sleep(0.2)
    assert done.wait(5.0)
    thread.join()
    assert woke[0] >= 5.0


def test_a_device_wait_ends_when_its_event_is_set():
    clock = VirtualClock()
    stop = threading.Event()
    result = []
    thread = threading.Thread(target=lambda: result.append(clock.devices.wait(stop, 100.0)))
    thread.start()
    stop.set()
    thread.join(timeout=5.0)
    assert result == [True] and clock.now() == 0.0


def test_a_device_delay_passes_like_a_station_sleep():
    # a probe that reboots while the station waits in wall time for its answer
    clock = VirtualClock()
    clock.devices.sleep(0.1)
    assert clock.now() == pytest.approx(0.1)


def test_wall_time_the_hardware_takes_too_is_charged_on_a_virtual_clock_only():
    clock = VirtualClock()
    clock.spent(1.5)  # a request that timed out
    assert clock.now() == pytest.approx(1.5)
    wall = WallClock()
    before = wall.now()
    wall.spent(100.0)  # it has passed already: nothing more to wait
    assert wall.now() - before < 50.0


def test_wait_for_advances_to_when_the_data_are_due_then_lets_them_arrive():
    clock = VirtualClock()
    cond = threading.Condition()
    arrived = []

    def deliver():  # a slow bus thread: the data come in wall time, after the advance
        clock.devices.wait_until(threading.Event(), 2.0)
        time.sleep(0.05)
        with cond:
            arrived.append(True)
            cond.notify_all()

    thread = threading.Thread(target=deliver)
    thread.start()
    with cond:
        assert clock.wait_for(cond, lambda: bool(arrived), 2.0)
    thread.join()
    assert clock.now() == 2.0


def test_pace_and_validation():
    assert VirtualClock().scale == float("inf")
    assert VirtualClock(20.0).scale == 20.0
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            VirtualClock(bad)
    with pytest.raises(ValueError):
        ScaledClock(0.0)
    assert VirtualClock().virtual and not WallClock().virtual and not ScaledClock(2).virtual
