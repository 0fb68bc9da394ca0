"""Helpers the tests of several packages share."""

import time


def poll_until(read, what, *, accept=bool, timeout_s=60.0, every_s=0.05):
    """Call ``read()`` until ``accept`` takes its value, and return that value; after
    ``timeout_s`` fail naming ``what`` and the last value seen. For waits on another
    process or thread, which no virtual clock drives."""
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = read()
        if accept(value):
            return value
        time.sleep(every_s)
    raise AssertionError(f"timed out waiting for {what}; last seen: {value!r}")


def assert_window_accounted(block, n, probe, sim):
    """``block`` is the samples of the ``n`` sample periods a probe stream took last:
    those that did not arrive are exactly the ones the simulated probe lost, the window's
    first and last included, and ``dropped`` counts them."""
    top = probe.transport.samples.taken_until
    window = set(range(top - n + 1, top + 1))
    received = {int(c) for c in block.counter}
    assert received <= window and len(received) == len(block)
    lost_16bit = set(sim.lost_counters)
    lost = {c for c in window if c % 65536 in lost_16bit}
    assert window - received == lost
    assert block.dropped == len(lost)
    assert len(block) + block.dropped == n  # the samples of n sample periods
