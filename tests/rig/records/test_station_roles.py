"""Issue 20.6: stations are authenticated to the central store. Each pushes as its own
database role (``rig_add_station``), and the server refuses a push of runs or of a
``stations`` row for another station: a second station configured with the same name can
no longer overwrite the first one's runs. Against the real PostgreSQL."""

import itertools

import psycopg
import pytest

from rig.config import RecordsConfig, StationConfig
from rig.records import RecordStore, central
from rig.records.central import Settings
from rig.records.pgcluster import SUPERUSER
from rig.records.sync import sync
from rig.records.synthetic import make_runs

_roles = itertools.count()


def as_role(url: str, role: str) -> str:
    return url.replace(f"postgresql://{SUPERUSER}@", f"postgresql://{role}@", 1)


def station(tmp_path, name, url, folder=None):
    return StationConfig(name=name, records_dir=tmp_path / (folder or name),
                         records=RecordsConfig(central=url))


def add_station(url: str, station_name: str) -> str:
    role = f"eol_{next(_roles)}_{station_name.lower().replace('-', '_')}"
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute(f'CREATE ROLE "{role}" LOGIN')
        conn.execute("SELECT rig_add_station(%s, %s)", (role, station_name))
    return role


@pytest.fixture
def store_url(pg_url, tmp_path):
    owner = station(tmp_path, "owner", pg_url)
    settings = Settings.of(owner)
    with central.connect(settings) as conn:
        result = central.migrate(conn, settings.shown, "test")
    assert "0002_station_roles" in result.applied
    return pg_url


def test_each_station_pushes_its_own_runs_and_none_of_anothers(tmp_path, store_url):
    one_role, two_role = add_station(store_url, "EOL-1"), add_station(store_url, "EOL-2")
    one = station(tmp_path, "EOL-1", as_role(store_url, one_role))
    ids = make_runs(RecordStore.of(one), 3, station="EOL-1")
    assert sync(one).inserted == 3

    # a second station configured with the first one's name, logging in as its own role
    impostor = station(tmp_path, "EOL-1", as_role(store_url, two_role), folder="impostor")
    store = RecordStore.of(impostor)
    make_runs(store, 2, station="EOL-1")
    result = sync(impostor)
    assert result.inserted == 0 and result.backlog == 2
    assert "pushes for station EOL-2, not for station EOL-1" in (result.error or "") + "".join(
        why for _, why in store.outbox.status().errors)
    with psycopg.connect(store_url) as conn:
        rows = conn.execute("SELECT run_id, station FROM runs ORDER BY run_id").fetchall()
        stations = [r[0] for r in conn.execute("SELECT name FROM stations")]
    assert rows == [(i, "EOL-1") for i in sorted(ids)] and stations == ["EOL-1"]

    # its own runs, under its own name, go in
    two = station(tmp_path, "EOL-2", as_role(store_url, two_role))
    make_runs(RecordStore.of(two), 2, station="EOL-2", seed=2)
    assert sync(two).inserted == 2


def test_a_station_role_cannot_write_the_tables_or_call_the_unchecked_push(tmp_path, store_url):
    role = add_station(store_url, "EOL-1")
    with psycopg.connect(as_role(store_url, role)) as conn:
        assert conn.execute("SELECT count(*) FROM runs").fetchone() == (0,)  # it reads
        for statement in (
            "INSERT INTO stations (name) VALUES ('EOL-9')",
            "UPDATE runs SET status = 'pass'",
            "SELECT rig_push_run_unchecked('{}'::jsonb)",
            "SELECT rig_add_station('x', 'EOL-9')",
        ):
            with pytest.raises(psycopg.errors.InsufficientPrivilege):
                conn.execute(statement)
            conn.rollback()


def test_a_role_that_is_no_station_is_refused_naming_how_to_add_it(tmp_path, store_url):
    role = f"stray_{next(_roles)}"
    with psycopg.connect(store_url, autocommit=True) as conn:
        conn.execute(f'CREATE ROLE "{role}" LOGIN')
        conn.execute(f'GRANT rig_station TO "{role}"')  # granted, but not mapped to a station
    config = station(tmp_path, "EOL-3", as_role(store_url, role))
    store = RecordStore.of(config)
    make_runs(store, 1, station="EOL-3")
    result = sync(config)
    assert result.inserted == 0
    said = (result.error or "") + "".join(why for _, why in store.outbox.status().errors)
    assert f"database role {role} is not a station" in said and "rig_add_station" in said
