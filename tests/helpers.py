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
