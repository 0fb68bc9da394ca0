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


# The accounts' argon2id hashes at OWASP's minimum ([people] argon2_* at their floor, about
# 0.05 s of CPU a hash or a check instead of 0.3 s): still real argon2id, never weaker
ARGON2_FLOOR = {"argon2_memory_kib": 19456, "argon2_time_cost": 2, "argon2_parallelism": 1}
ARGON2_FLOOR_TOML = "".join(f"{k} = {v}\n" for k, v in ARGON2_FLOOR.items())


def people_at_floor(**people):
    """A ``[people]`` section whose hashes cost the floor (and ``people`` besides)."""
    from rig.config import PeopleConfig

    return PeopleConfig(**ARGON2_FLOOR, **people)


def cli(*args):
    """`rig ARGS` run in-process (typer's CliRunner, through the same ``RigGroup.main``
    that prints a command's errors and sets its exit code), for tests of what a command
    answers, prints and records rather than of the process (signals, kills, start-up):
    no `rig` start-up (~1.7 s CPU of imports) per command. The result has ``exit_code``,
    ``stdout`` and ``stderr`` apart."""
    from typer.testing import CliRunner

    from rig.cli import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    # an exception the CLI let through would be a traceback for the user
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        result.exc_info
    return result
