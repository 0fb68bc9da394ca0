"""Counter unwrapping, gap counting and TPDO pairing (pure, no bus)."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rig.clock import ScaledClock
from rig.probe.can_transport import ACC, MAG, TEMPERATURE, PdoPairer
from rig.probe.errors import ProbeError, ProbeRebooted, ProbeTimeout
from rig.probe.transport import RawSample, SampleQueue

CLOCK = ScaledClock(1000.0)


def sample(counter: int) -> RawSample:
    return RawSample(counter % 65536, (counter, 0, 0), (0, 0, 0), 2500, 0.0)


@given(st.integers(0, 65535), st.lists(st.integers(1, 300), min_size=1, max_size=400))
def test_unwrapping_across_the_16_bit_wrap(start, steps):
    queue = SampleQueue()
    counters = [start]
    for step in steps:
        counters.append(counters[-1] + step)
    for c in counters:
        queue.put(sample(c))
    got = [c for c, _ in queue.take(len(counters), 1.0, CLOCK)]
    assert got == counters  # the unwrapped counters keep the true gaps


def test_duplicates_are_ignored_and_a_backward_jump_is_an_error():
    queue = SampleQueue()
    for c in (10, 11, 11, 12):
        queue.put(sample(c))
    assert queue.duplicates == 1
    assert [c for c, _ in queue.take(3, 1.0, CLOCK)] == [10, 11, 12]
    queue.put(sample(3))  # the counter restarted
    with pytest.raises(ProbeError, match="went back from 12 to 3"):
        queue.take(1, 1.0, CLOCK)


def test_take_times_out_and_keeps_what_arrived():
    queue = SampleQueue()
    queue.put(sample(1))
    with pytest.raises(ProbeTimeout, match="1 of 2 samples"):
        queue.take(2, 0.5, CLOCK)
    assert [c for c, _ in queue.take(1, 0.5, CLOCK)] == [1]


def test_samples_before_a_failure_are_delivered_then_the_failure():
    queue = SampleQueue()
    queue.put(sample(1))
    queue.fail(ProbeRebooted("rebooted"))
    assert len(queue.take(1, 0.5, CLOCK)) == 1
    with pytest.raises(ProbeRebooted):
        queue.take(1, 0.5, CLOCK)


def test_overflow_drops_the_oldest_which_then_shows_as_a_gap():
    queue = SampleQueue(maxlen=4)
    for c in range(10):
        queue.put(sample(c))
    assert queue.overflowed == 6
    assert [c for c, _ in queue.take(4, 0.5, CLOCK)] == [6, 7, 8, 9]


def test_pairer_pairs_by_counter_with_temperature():
    p = PdoPairer()
    assert p.feed(ACC, 5, (1, 2, 3)) == []
    assert p.feed(MAG, 5, (4, 5, 6)) == []
    assert p.feed(TEMPERATURE, 5, 2512) == [(5, (1, 2, 3), (4, 5, 6), 2512)]


def test_pairer_without_temperature_uses_the_latest_once_the_next_sample_starts():
    p = PdoPairer()
    for kind, value in ((ACC, (1, 1, 1)), (MAG, (2, 2, 2)), (TEMPERATURE, 2500)):
        p.feed(kind, 1, value)
    p.feed(ACC, 2, (3, 3, 3))
    assert p.feed(MAG, 2, (4, 4, 4)) == []  # its TPDO3 may still come
    assert p.feed(ACC, 3, (5, 5, 5)) == [(2, (3, 3, 3), (4, 4, 4), 2500)]


def test_pairer_drops_a_sample_missing_acc_or_mag():
    p = PdoPairer()
    p.feed(ACC, 7, (1, 1, 1))  # TPDO2 of sample 7 is lost
    p.feed(TEMPERATURE, 7, 2500)
    out = p.feed(ACC, 8, (2, 2, 2)) + p.feed(MAG, 8, (3, 3, 3)) + p.feed(TEMPERATURE, 8, 2501)
    assert out == [(8, (2, 2, 2), (3, 3, 3), 2501)]


def test_pairer_across_the_counter_wrap():
    p = PdoPairer()
    out = []
    for c in (65534, 65535, 0, 1):
        out += p.feed(ACC, c, (c, 0, 0)) + p.feed(MAG, c, (0, c, 0))
    out += p.feed(ACC, 2, (0, 0, 0))
    assert [s[0] for s in out] == [65534, 65535, 0, 1]
