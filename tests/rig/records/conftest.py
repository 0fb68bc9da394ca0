"""A real PostgreSQL for the central-store tests: one throwaway server per test session
(Debian's binaries, a Unix socket, no TCP), a fresh database per test."""

import itertools

import pytest

from rig.records.pgcluster import Cluster

_names = itertools.count()


@pytest.fixture(scope="session")
def pg_cluster():
    with Cluster() as cluster:
        yield cluster


@pytest.fixture
def pg_url(pg_cluster):
    """A URL to an empty database of its own (no rig schema yet)."""
    return pg_cluster.create_database(f"test_{next(_names)}")
