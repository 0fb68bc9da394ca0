"""Runs that several tests of a module check (a module-scoped fixture makes each once):
the environment they run in, and the copy a test makes of their records before it
changes any (a release, a rerun, a printed certificate)."""

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


@contextmanager
def own_environment(directory: Path) -> Iterator[None]:
    """A test's environment (``records_home`` per test; a fixture wider than one test for
    its runs): its default records directory and its device locks in ``directory``, no
    other test's — tests beside each other on one machine drive no shared bench."""
    with pytest.MonkeyPatch.context() as env:
        env.setenv("XDG_DATA_HOME", str(directory / "xdg-data"))
        env.setenv("RIG_LOCK_DIR", str(directory / "device-locks"))
        yield


def copy_records(records_dir: Path, to: Path) -> Path:
    """A copy of a shared run's records directory (its runs, index and the simulated
    probe's EEPROM) at ``to``, for a test that changes them."""
    shutil.copytree(records_dir, to)
    return to


def moved(path: Path, records_dir: Path, copy: Path) -> Path:
    """``path`` (in ``records_dir``) in its copy at ``copy``."""
    return copy / path.relative_to(records_dir)
