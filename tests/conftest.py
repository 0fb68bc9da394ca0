"""Shared by all tests: records that a command files by default (no ``records_dir`` in the
station config) go to a per-user data directory; here it is the test's own."""

import pytest


@pytest.fixture(autouse=True)
def records_home(tmp_path, monkeypatch):
    """$XDG_DATA_HOME for this test (and the processes it starts): its default records
    directory is ``records_home / "rig" / "runs"``."""
    home = tmp_path / "xdg-data"
    monkeypatch.setenv("XDG_DATA_HOME", str(home))
    return home
