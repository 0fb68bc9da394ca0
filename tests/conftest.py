"""Shared by all tests: records that a command files by default (no ``records_dir`` in the
station config) go to a per-user data directory, and the device locks to /run/lock/rig;
here both are the test's own."""

import contextlib
import importlib
import os
import sys
from pathlib import Path

import pytest

from tests.shared_runs import own_environment

# Compile each module once and keep it: with PYTHONDONTWRITEBYTECODE set (some hosts and CI
# images set it), every test worker and every `rig` a test starts would compile the whole
# station and rewrite every test's asserts from source again (about 0.5 s a process)
sys.dont_write_bytecode = False
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)

# The tests' own numpy (the workers, the scripts they start) as the `rig` command has it
# (rig/__main__.py): one BLAS thread; a thread pool per worker spinning on two cores took
# the calibrator's tests a third more CPU
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# pytest-xdist hands its workers the controller's terminal width as COLUMNS; the commands
# a test runs must see what a plain run gives them (piped output: no COLUMNS, not wrapped)
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.pop("COLUMNS", None)


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: three workers more than the cores. Much of the suite's wall time waits
    (on daemons, Chromium, devices' deadlines, the `rig` processes it starts) with a core
    idle; on 2 quiet cores, the long files handed out first, the suite took 282 s with 4
    workers (the cores 11 % idle) and 250 s with 5 (7 %), every test passing each way."""
    return len(os.sched_getaffinity(0)) + 3


def pytest_sessionstart(session):
    """On a fresh checkout no test module has been rewritten yet (pytest rewrites a test
    file's asserts once and keeps the result beside it), and every worker would rewrite all
    of them at once: about 9 s of CPU each. Each worker of a whole-suite run first imports
    the test modules from its own share of the files on, so each file is rewritten about
    once and the others find it done; collection then finds them imported (the same
    imports, earlier)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    tests = Path(__file__).parent
    here = session.config.invocation_params.dir
    whole = [(here / a).resolve() for a in session.config.args] == [tests]
    if worker is None or count < 2 or not whole:
        return
    files = sorted(p for p in tests.rglob("test_*.py")
                   if all((d / "__init__.py").is_file() for d in p.parents
                          if d.is_relative_to(tests)))
    start = len(files) * int(worker.removeprefix("gw")) // count
    for path in files[start:] + files[:start]:
        name = ".".join(path.relative_to(tests.parent).with_suffix("").parts)
        with contextlib.suppress(Exception, pytest.skip.Exception):  # collection says why
            importlib.import_module(name)


def pytest_collection_modifyitems(items):
    """The test files marked ``long(seconds)`` first, the longest first (a stable sort:
    each file's own order kept; ``--no-loadscope-reorder`` keeps xdist from ordering the
    files by their number of tests instead). Under ``--dist loadfile`` a worker that takes
    a long file last holds the whole suite up for it, the other workers idle: the longest
    jobs first leave the short ones to fill the end."""

    def seconds(item):
        marker = item.get_closest_marker("long")
        return marker.args[0] if marker else 0

    items.sort(key=lambda item: -seconds(item))


@pytest.fixture(autouse=True)
def records_home(tmp_path):
    """$XDG_DATA_HOME for this test (and the processes it starts): its default records
    directory is ``records_home / "rig" / "runs"``; its device locks are its own too."""
    with own_environment(tmp_path):
        yield tmp_path / "xdg-data"
