"""Counter unwrapping, gap counting and TPDO pairing (pure, no bus)."""

import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rig.clock import ScaledClock, VirtualClock
from rig.probe.can_transport import ACC, MAG, TEMPERATURE, PdoPairer
from rig.probe.errors import ProbeError, ProbeRebooted, ProbeTimeout
from rig.probe.transport import RawSample, SampleQueue

pytestmark = pytest.mark.device_timing  # .ci/run runs these again under load

CLOCK = ScaledClock(1000.0)
RATE_HZ = 100


def sample(counter: int) -> RawSample:
    return RawSample(counter % 65536, (counter, 0, 0), (0, 0, 0), 2500, 0.0)


def started(base: int, clock=CLOCK) -> SampleQueue:
    """A queue whose stream began after the sample with counter ``base``."""
    queue = SampleQueue()
    queue.start(base, clock.now(), RATE_HZ)
    return queue


def counters(window) -> list[int]:
    items, _ = window
    return [c for c, _ in items]


@given(st.integers(0, 65535), st.lists(st.integers(1, 300), min_size=1, max_size=400))
def test_unwrapping_across_the_16_bit_wrap(start, steps):
    queue = started(start - 1)
    sent = [start]
    for step in steps:
        sent.append(sent[-1] + step)
    for c in sent:
        queue.put(sample(c))
    got = counters(queue.take(sent[-1] - start + 1, 1.0, CLOCK))
    assert [c - got[0] for c in got] == [c - start for c in sent]  # the true gaps kept


def test_a_window_is_periods_and_a_dropped_sample_leaves_its_slot_empty():
    queue = started(99)
    for c in (100, 101, 103, 104, 105):  # 102 was lost
        queue.put(sample(c))
    items, first = queue.take(4, 1.0, CLOCK)
    assert first == 100 and [c for c, _ in items] == [100, 101, 103]
    assert counters(queue.take(2, 1.0, CLOCK)) == [104, 105]


def test_a_lost_last_sample_is_seen_from_the_next_one():
    queue = started(9)
    for c in (10, 11, 13):  # 12, the window's last, was lost
        queue.put(sample(c))
    assert counters(queue.take(3, 1.0, CLOCK)) == [10, 11]


def test_a_partial_frame_shows_the_samples_before_it_are_over():
    queue = started(9)
    queue.put(sample(10))
    queue.saw(12)  # a frame of sample 12 (whose other frames may still come)
    assert counters(queue.take(2, 1.0, CLOCK)) == [10]


def test_a_sample_whose_first_frame_arrived_is_waited_for():
    # TPDO1 of the window's last sample shows the samples before it are over, not that
    # one: its TPDO2 is still on its way (a reader woken in between must wait for it)
    clock = VirtualClock()
    queue = started(9, clock)
    queue.put(sample(10))
    queue.saw(11)
    with pytest.raises(ProbeTimeout, match="1 of 2 samples"):
        queue.take(2, 0.001, clock)
    queue.put(sample(11))
    assert counters(queue.take(2, 0.001, clock)) == [10, 11]


def test_samples_from_before_the_stream_are_never_delivered():
    # Buffered in the OS or the bus, or in flight from the previous pose's stream: the
    # probe's latest sample when the stream was on was 500, so these are all older.
    queue = SampleQueue()
    for c in (496, 497, 498):
        queue.put(sample(c))  # arrived before the stream's start was confirmed
    queue.start(500, CLOCK.now(), RATE_HZ)
    for c in (499, 500, 501, 502):  # the last two are the stream's own
        queue.put(sample(c))
    assert counters(queue.take(2, 1.0, CLOCK)) == [501, 502]
    assert queue.stale == 5


def test_stale_samples_across_the_wrap():
    queue = started(3)
    for c in (65534, 65535, 0, 3, 4, 5):
        queue.put(sample(c))
    assert counters(queue.take(2, 1.0, CLOCK)) == [4, 5]


def test_duplicates_are_ignored_and_a_backward_jump_is_an_error():
    queue = started(9)
    for c in (10, 11, 11, 12):
        queue.put(sample(c))
    assert queue.duplicates == 1
    assert counters(queue.take(3, 1.0, CLOCK)) == [10, 11, 12]
    queue.put(sample(3))  # the counter restarted
    with pytest.raises(ProbeError, match="went back from 12 to 3"):
        queue.take(1, 1.0, CLOCK)


def test_take_times_out_and_keeps_what_arrived():
    queue = started(0)
    queue.put(sample(1))
    with pytest.raises(ProbeTimeout, match="1 of 2 samples"):
        queue.take(2, 0.5, CLOCK)
    assert counters(queue.take(1, 0.5, CLOCK)) == [1]


def test_samples_before_a_failure_are_delivered_then_the_failure():
    queue = started(0)
    queue.put(sample(1))
    queue.fail(ProbeRebooted("rebooted"))
    assert len(queue.take(1, 0.5, CLOCK)[0]) == 1
    with pytest.raises(ProbeRebooted):
        queue.take(1, 0.5, CLOCK)


def test_overflow_drops_the_oldest_which_then_shows_as_a_gap():
    queue = SampleQueue(maxlen=4)
    queue.start(65535, CLOCK.now(), RATE_HZ)
    for c in range(10):
        queue.put(sample(c))
    assert queue.overflowed == 6
    assert counters(queue.take(10, 0.5, CLOCK)) == [65536 + c for c in (6, 7, 8, 9)]


def test_on_a_virtual_clock_a_window_takes_its_own_time_however_late_the_samples():
    clock = VirtualClock()
    queue = started(0, clock)
    t0 = clock.now()

    def deliver_late():
        time.sleep(0.2)  # the bus thread is slow (a loaded host)
        for c in range(1, 51):
            queue.put(sample(c))

    thread = threading.Thread(target=deliver_late)
    thread.start()
    assert len(queue.take(50, 5.0, clock)[0]) == 50
    thread.join()
    assert clock.now() - t0 == pytest.approx(50 / RATE_HZ, abs=1e-5)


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


def test_a_counter_that_wraps_sooner_than_claimed_is_an_error_not_a_stale_stream():
    # an 8-bit counter whose stream starts at 255: every sample after it reads as older
    # than the start; stale samples come with the first frames, these keep coming
    clock = VirtualClock()
    queue = SampleQueue()
    queue.start(255, clock.now(), RATE_HZ)
    for k in range(150):
        queue.put(RawSample(k % 256, (k, 0, 0), (0, 0, 0), 2500, k / RATE_HZ))
    with pytest.raises(ProbeError, match="sample counter went back from 255 to 101 and does "
                                         "not count on"):
        queue.take(20, 5.0, clock)


def test_samples_older_than_the_start_that_come_with_its_first_frames_are_stale():
    clock = VirtualClock()
    queue = SampleQueue()
    queue.start(1000, clock.now(), RATE_HZ)
    for c in (996, 997, 998, 999, 1000):  # in flight when the stream began
        queue.put(RawSample(c, (c, 0, 0), (0, 0, 0), 2500, 0.01))
    for c in range(1001, 1021):
        queue.put(RawSample(c, (c, 0, 0), (0, 0, 0), 2500, (c - 1000) / RATE_HZ))
    assert counters(queue.take(20, 5.0, clock)) == list(range(1001, 1021))
    assert queue.stale == 5
