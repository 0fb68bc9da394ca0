"""The thermal sleeve: the driver against the simulated TS-150 over real Modbus TCP, on the
virtual clock (no test waits for the air: the clock jumps)."""

import dataclasses

import pytest

from rig.clock import VirtualClock
from rig.config import SimSleeveConfig, SleeveConfig, SleeveFaults, StationConfig
from rig.errors import ConfigError
from rig.sim.bus_server import BusServer
from rig.sim.sleeve import SimSleeve
from rig.sim.world import World
from rig.sleeve import ModbusSleeve, SleeveAlarm, SleeveError, SleeveNoAnswer, open_sleeve

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load


def keep_talking(clock, sleeve, seconds, every=10.0):
    """Let clock time pass as a station does: a request every 10 s (the watchdog is 30 s)."""
    end = clock.now() + seconds
    while clock.now() < end:
        clock.sleep(min(every, end - clock.now()))
        sleeve.status()


@pytest.fixture
def rig_():
    made = []

    def make(**settings):
        clock = VirtualClock()
        world = World(clock.devices)
        sim = SimSleeve(clock.devices, SimSleeveConfig(**settings), room_c=25.0)
        sim.attach_to(world)
        server = BusServer({2: sim}, tcp_port=0)
        server.start()
        config = SleeveConfig(present=True, port=server.tcp_port, timeout_s=0.2, retries=1)
        sleeve = ModbusSleeve(config, clock)
        made.append((server, sleeve))
        return clock, world, sim, sleeve

    yield make
    for server, sleeve in made:
        sleeve.close()
        server.stop()


def test_identity_and_limits(rig_):
    _, _, _, sleeve = rig_()
    s = sleeve.status()
    assert (sleeve.firmware, s.max_heat_c_per_min, s.max_cool_c_per_min) == ("1.3", 5.0, 2.0)
    assert (s.air_c, s.running, s.alarm) == (25.0, False, 0)


def test_the_air_heats_and_cools_within_the_sleeve_limits_and_lags(rig_):
    clock, world, _, sleeve = rig_()
    sleeve.set_setpoint(125.0)
    sleeve.run()
    keep_talking(clock, sleeve, 600.0)  # 10 minutes: at most 5 °C/min
    air = sleeve.air_c()
    assert 25.0 + 0.8 * 50.0 < air <= 25.0 + 50.0 + 0.01
    assert sleeve.status().heating and not sleeve.status().at_setpoint
    keep_talking(clock, sleeve, 1800.0)
    s = sleeve.status()
    assert s.air_c == pytest.approx(125.0, abs=0.1) and s.at_setpoint
    assert world.air_temperature_c(clock.now(), 0.0) == pytest.approx(s.air_c, abs=0.05)
    sleeve.set_setpoint(25.0)
    t0 = clock.now()
    keep_talking(clock, sleeve, 600.0)  # cooling: at most 2 °C/min
    assert sleeve.air_c() >= 125.0 - 2.0 * (clock.now() - t0) / 60.0 - 0.01
    assert sleeve.status().cooling


def test_the_ramp_limit_and_the_band(rig_):
    clock, _, _, sleeve = rig_()
    sleeve.set_ramp(1.0)  # °C/min
    sleeve.set_band(0.2)
    sleeve.set_setpoint(45.0)
    sleeve.run()
    keep_talking(clock, sleeve, 600.0)
    assert sleeve.air_c() == pytest.approx(25.0 + 10.0 - 1.0, abs=0.3)  # lags the ramp ~60 s


def test_setpoint_outside_the_range_is_refused(rig_):
    _, _, sim, sleeve = rig_()
    with pytest.raises(SleeveError, match="outside"):
        sleeve.set_setpoint(180.0)
    with pytest.raises(SleeveError, match="exception 3"):
        sleeve._write(0, 18000, "raw write")  # the sleeve's own refusal
    assert sim.setpoint_c == 25.0


def test_an_alarm_latches_holds_off_and_refuses_to_run(rig_):
    clock, _, _, sleeve = rig_(faults=SleeveFaults(alarm_code=2, alarm_after_s=120.0))
    sleeve.set_setpoint(80.0)
    sleeve.run()
    keep_talking(clock, sleeve, 300.0)
    s = sleeve.status()
    assert (s.alarm, s.running, s.heating) == (2, False, False)
    with pytest.raises(SleeveAlarm, match="alarm 2 \\(heater fault\\)"):
        sleeve.check("soak")
    sleeve.reset_alarm()  # the heater is still faulty: the alarm stays
    with pytest.raises(SleeveAlarm):
        sleeve.run()


def test_an_open_sleeve_cannot_run_and_opening_it_raises_alarm_5(rig_):
    _, _, sim, sleeve = rig_()
    sim.open()
    with pytest.raises(SleeveError, match="exception 4"):
        sleeve.run()
    sim.close()
    sleeve.set_setpoint(60.0)
    sleeve.run()
    sim.open()
    assert sleeve.status().alarm == 5 and not sleeve.status().running
    sim.close()
    sleeve.reset_alarm()
    assert sleeve.status().alarm == 0
    sleeve.run()
    assert sleeve.status().running


def test_the_watchdog_holds_off_a_sleeve_nobody_talks_to(rig_):
    clock, _, sim, sleeve = rig_()
    sleeve.set_setpoint(100.0)
    sleeve.run()
    clock.sleep(25.0)
    assert sleeve.status().running  # a request within 30 s keeps it on
    clock.sleep(31.0)
    assert not sleeve.status().running and sim.stats.watchdog_trips == 1


def test_a_silent_sleeve_is_no_answer_and_holds_itself_off(rig_):
    clock, _, sim, sleeve = rig_(faults=SleeveFaults(silent_after_s=60.0))
    sleeve.set_setpoint(100.0)
    sleeve.run()
    clock.sleep(61.0)
    with pytest.raises(SleeveNoAnswer, match="does not answer"):
        sleeve.status()
    clock.sleep(31.0)
    assert not sim.running and sim.stats.watchdog_trips == 1


def test_a_station_without_a_sleeve(tmp_path):
    with pytest.raises(ConfigError, match=r"sleeve\.present"):
        open_sleeve(StationConfig(), VirtualClock())
    config = dataclasses.replace(StationConfig(), sleeve=SleeveConfig(present=True, port=1,
                                                                      timeout_s=0.1))
    with pytest.raises(SleeveNoAnswer):
        open_sleeve(config, VirtualClock())
