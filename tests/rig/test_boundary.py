"""The driver boundary (rig.boundary): what a driver raises or answers outside the contract
becomes a device error naming the driver and the method; documented errors, Ctrl-C and
well-formed answers pass unchanged."""

import contextlib

import numpy as np
import pytest

from rig.boundary import DriverFault, GuardedProbe, GuardedStand, StandDriverFault
from rig.clock import VirtualClock
from rig.devices import ProbeCapabilities, ProbeTimeout, SampleBlock
from rig.stand.errors import StandError


def _block(n=4, *, temperature=25.0, counts=100.0, received_at=10.0):
    return SampleBlock(
        counter=np.arange(n, dtype=np.int64), acc=np.full((n, 3), counts),
        mag=np.full((n, 3), counts), temperature_c=np.full(n, temperature),
        host_time_s=np.full(n, received_at), dropped=0)


class _Driver:
    capabilities = ProbeCapabilities("X-1", ("constant",), {0: "none", 1: "active"})
    sample_rate_hz = 100

    def __init__(self, **answers):
        self.answers = answers

    def _answer(self, name):
        value = self.answers[name]
        if isinstance(value, BaseException):
            raise value
        return value

    def identify(self, label_serial=None):
        return self._answer("identify")

    def read_active_calibration(self):
        return self._answer("read_active_calibration")

    @contextlib.contextmanager
    def stream(self):
        yield self

    def read(self, n, timeout_s=None):
        return self._answer("read")

    def close(self):
        pass


class _Plugin:
    name = "x1"

    def __init__(self, driver):
        self.driver = driver

    def endpoint(self, config):
        return "x1 /dev/ttyX"

    def open(self, config, clock, *, require_present=True):
        return self.driver


def _probe(clock=None, **answers):
    return GuardedProbe(_Plugin(_Driver(**answers)), None, clock or VirtualClock(),
                        require_present=True)


def test_an_undocumented_exception_is_a_device_error_naming_the_driver_and_method():
    probe = _probe(identify=TimeoutError("no answer"))
    with pytest.raises(DriverFault) as err:
        probe.identify()
    assert str(err.value) == (
        "x1 /dev/ttyX (probe driver 'x1'): identify() raised TimeoutError: no answer (an "
        "error the rig.devices contract does not allow: a fault of the driver)")
    assert err.value.exit_code == 3


def test_documented_errors_and_ctrl_c_pass_unchanged():
    timeout = ProbeTimeout("x1: no answer")
    with pytest.raises(ProbeTimeout) as err:
        _probe(identify=timeout).identify()
    assert err.value is timeout
    with pytest.raises(KeyboardInterrupt):
        _probe(read_active_calibration=KeyboardInterrupt()).read_active_calibration()


def test_an_answer_of_the_wrong_type_is_a_device_error():
    with pytest.raises(DriverFault, match=r"read_active_calibration\(\) answered NoneType "
                                          r"None, not a ActiveCalibration"):
        _probe(read_active_calibration=None).read_active_calibration()


@pytest.mark.parametrize(("block", "words"), [
    (_block(counts=40000.0), "raw counts from 40000 to 40000, outside the driver's declared "
                             "range -32768 … 32767"),
    (_block(temperature=298.15), "temperature 298.15 °C, outside -55 … 200 °C"),
    (_block(received_at=4.0), "4 of 4 samples were received before the stream was started"),
])
def test_a_window_outside_the_contract_is_refused(block, words):
    clock = VirtualClock(start_s=5.0)
    probe = _probe(clock, read=block)
    with probe.stream() as stream, pytest.raises(DriverFault) as err:
        stream.read(4)
    assert words in str(err.value)


def test_a_good_window_passes_as_it_is():
    block = _block(received_at=6.0)
    probe = _probe(VirtualClock(start_s=5.0), read=block)
    with probe.stream() as stream:
        assert stream.read(4) is block


def test_a_stand_drivers_undocumented_exception_is_a_stand_error():
    class Stand:
        def read_pose(self):
            raise ValueError("bad register")

    class Plugin:
        name = "s1"

        def endpoint(self, config):
            return "s1 tcp"

        def open(self, config, clock):
            return Stand()

    class Config:
        stand = None

    stand = GuardedStand(Plugin(), Config(), VirtualClock())
    with pytest.raises(StandDriverFault) as err:
        stand.read_pose()
    assert isinstance(err.value, StandError)
    assert "s1 tcp (stand driver 's1'): read_pose() raised ValueError: bad register" in str(
        err.value)
