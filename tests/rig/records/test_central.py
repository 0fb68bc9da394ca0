"""Store and forward to a real PostgreSQL (issue 15): runs pushed and read back, the server
killed mid-sync and restarted, two stations syncing at once, a newer schema refused, bad
URLs; never a mock."""

import json
import threading
from pathlib import Path
from types import SimpleNamespace

import psycopg
import pytest
from typer.testing import CliRunner

from rig.cli import app
from rig.config import RecordsConfig, StationConfig
from rig.records import RecordStore, central, reconcile
from rig.records.central import Settings
from rig.records.sync import sync
from rig.records.synthetic import make_runs


def station(tmp_path: Path, name: str, url: str, **records) -> StationConfig:
    root = tmp_path / name
    return StationConfig(name=name, records_dir=root, records=RecordsConfig(central=url, **records))


def station_file(config: StationConfig) -> Path:
    path = Path(config.records_dir).parent / f"{config.name}.toml"
    path.write_text(
        f'name = "{config.name}"\nrecords_dir = "{config.records_dir}"\n'
        f'[records]\ncentral = "{config.records.central}"\n'
    )
    return path


def migrated(config: StationConfig) -> None:
    settings = Settings.of(config)
    with central.connect(settings) as conn:
        central.migrate(conn, settings.shown, "test")


def counts(url: str) -> dict[str, int]:
    with psycopg.connect(url) as conn:
        return {
            t: conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
            for t in ("runs", "steps", "measurements", "coefficients", "probes", "stations")
        }


def local_counts(store: RecordStore) -> dict[str, int]:
    records = [store.load(r.run_id) for r in store.list(limit=10**6)]
    return {
        "runs": len(records),
        "steps": sum(len(r["steps"]) for r in records),
        "measurements": sum(len(s["measurements"]) for r in records for s in r["steps"]),
    }


def rig(*args, env=None):
    """A command as a user runs it, in this process (its startup is seconds on a busy CI)."""
    result = CliRunner().invoke(app, list(args), env=env)
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return SimpleNamespace(returncode=result.exit_code, stdout=result.stdout,
                           stderr=result.stderr)


# ------------------------------------------------------------------ pushed and read back


def test_runs_are_pushed_and_read_back_whole(tmp_path, pg_url):
    config = station(tmp_path, "EOL-1", pg_url)
    migrated(config)
    store = RecordStore.of(config)
    ids = make_runs(store, 12, station="EOL-1", serials=4)
    assert store.outbox.backlog() == 12  # queued as they were saved

    result = sync(config)

    assert (result.error, result.inserted, result.backlog) == (None, 12, 0)
    assert {k: v for k, v in counts(pg_url).items() if k in ("runs", "steps", "measurements")} \
        == local_counts(store)
    with psycopg.connect(pg_url) as conn:
        record, crc, written, acc, mag_bias, station_name = conn.execute(
            "SELECT r.record, r.coefficients_crc, c.eeprom_crc, c.acc_matrix, c.mag_bias,"
            " r.station FROM runs r JOIN coefficients c USING (run_id) WHERE run_id = %s",
            (ids[3],),
        ).fetchone()
    local = store.load(ids[3])
    assert record == local and station_name == "EOL-1"
    assert crc == written == local["summary"]["coefficients_crc"]
    doc = json.loads((store.find(ids[3]) / "coefficients.json").read_text())
    assert acc == [v for row in doc["accelerometer"]["matrix"] for v in row]
    assert mag_bias == doc["magnetometer"]["bias"]  # the 24 numbers, exactly

    # read back through the commands a person uses
    f = station_file(config)
    listed = rig("runs", "list", "--central", "--json", "--station", str(f))
    assert listed.returncode == 0, listed.stderr
    rows = json.loads(listed.stdout)
    assert {r["run_id"] for r in rows} == set(ids) and {r["station"] for r in rows} == {"EOL-1"}
    shown = rig("runs", "show", ids[3], "--central", "--json", "--station", str(f))
    assert shown.returncode == 0, shown.stderr
    doc = json.loads(shown.stdout)
    where = store.find(ids[3]).relative_to(store.root).as_posix()
    assert doc["run_id"] == ids[3] and doc["run_dir"] == f"EOL-1:{where}"
    serial = local["probe"]["serial"]
    history = rig("probes", "show", serial, "--json", "--station", str(f))
    assert history.returncode == 0, history.stderr
    runs_of_probe = json.loads(history.stdout)["runs"]
    assert {r["run_id"] for r in runs_of_probe} == {
        r.run_id for r in store.list(serial=serial)}
    assert all(r["station"] == "EOL-1" for r in runs_of_probe)
    # the trends of the line are the same functions over the same runs
    local_stats = rig("runs", "stats", "--json", "--station", str(f))
    line_stats = rig("runs", "stats", "--central", "--json", "--station", str(f))
    assert line_stats.returncode == 0, line_stats.stderr
    assert json.loads(line_stats.stdout) == json.loads(local_stats.stdout)
    assert json.loads(line_stats.stdout)["yields"]["runs"] == 12


def test_a_changed_run_replaces_its_rows_and_an_older_revision_never_wins(tmp_path, pg_url):
    config = station(tmp_path, "EOL-1", pg_url)
    migrated(config)
    store = RecordStore.of(config)
    (run_id,) = make_runs(store, 1)
    record = store.load(run_id)  # make it a run still in progress, killed in its capture
    record.update(status="running", ended_at=None, steps=record["steps"][:2])
    record["steps"][1]["status"] = "running"
    files = store.new_run(record)
    files.dir = store.find(run_id)
    files.save()
    assert sync(config).inserted == 1  # pushed at a step boundary, as a long run is

    assert [r.run_id for r in reconcile(store, by="test").interrupted] == [run_id]
    assert sync(config).updated == 1
    with psycopg.connect(pg_url) as conn:
        status, steps = conn.execute(
            "SELECT status, (SELECT count(*) FROM steps s WHERE s.run_id = r.run_id)"
            " FROM runs r WHERE run_id = %s", (run_id,)).fetchone()
        assert (status, steps) == ("interrupted", 2)
        now = store.load(run_id)
        at = central.station_payload("EOL-1", {})
        stale = central.run_payload({**now, "revision": now["revision"] - 1, "status": "pass"},
                                    "x", at, None)
        assert [p.outcome for p in central.push(conn, [stale])] == ["unchanged"]
        retry = central.run_payload(now, "x", at, None)
        assert [p.outcome for p in central.push(conn, [retry])] == ["unchanged"]
        assert conn.execute("SELECT status FROM runs").fetchall() == [("interrupted",)]


def test_text_and_numbers_jsonb_refuses_are_cleaned_not_fatal(tmp_path, pg_url):
    config = station(tmp_path, "EOL-1", pg_url)
    migrated(config)
    store = RecordStore.of(config)
    run_id, _ = make_runs(store, 2)
    path = store.find(run_id) / "run.json"
    text = path.read_text().replace('"line-operator"', '"op\\u0000\\ud800"')
    record = json.loads(text)
    record["steps"][3]["data"]["poses"][0]["inc_err_deg"] = float("nan")
    record["steps"][2]["measurements"][0]["name"] = "rms\x00"
    path.write_text(json.dumps(record))  # NaN, NUL and a lone surrogate, as a file may hold
    store.sync()
    result = sync(config)
    assert (result.error, result.failed, result.inserted) == (None, [], 2)
    with psycopg.connect(pg_url) as conn:
        operator, nan, name = conn.execute(
            "SELECT operator, record->'steps'->3->'data'->'poses'->0->'inc_err_deg',"
            " (SELECT name FROM measurements m WHERE m.run_id = r.run_id AND step = 'fit'"
            "  AND position = 0) FROM runs r WHERE run_id = %s", (run_id,)).fetchone()
    assert operator == "op\ufffd?" and nan is None and name == "rms\ufffd"


# ------------------------------------------------------------------ the server killed


def test_the_server_killed_mid_sync_loses_and_duplicates_nothing(tmp_path, pg_url, pg_cluster):
    config = station(tmp_path, "EOL-1", pg_url, batch_runs=5)
    migrated(config)
    store = RecordStore.of(config)
    make_runs(store, 30, serials=7)
    batches = []

    def kill_after_two(result):
        batches.append(result.pushed)
        if len(batches) == 2:
            pg_cluster.kill()  # between two batches: the next one meets a dead server

    first = sync(config, on_batch=kill_after_two)
    assert first.error and "central store" in first.error
    assert first.pushed == 10 and first.backlog == 20
    pg_cluster.start()
    pg_cluster.wait_ready()

    # and once more while a batch is in flight: killed as soon as the store has any run
    store_b = RecordStore.of(station(tmp_path, "EOL-2", pg_url, batch_runs=10))
    make_runs(store_b, 40, station="EOL-2", serials=7, seed=1)
    killer = threading.Thread(target=_kill_when_rows_appear, args=(pg_url, pg_cluster, "EOL-2"))
    killer.start()
    second = sync(station(tmp_path, "EOL-2", pg_url, batch_runs=10))
    killer.join(60)
    pg_cluster.start()
    pg_cluster.wait_ready()
    assert second.error is not None

    assert sync(config).backlog == 0
    assert sync(station(tmp_path, "EOL-2", pg_url)).backlog == 0
    got = counts(pg_url)
    want = {k: local_counts(store)[k] + local_counts(store_b)[k] for k in local_counts(store)}
    assert {k: got[k] for k in want} == want  # every run once, every step and measurement once
    assert got["coefficients"] == 70


def _kill_when_rows_appear(url, cluster, station_name):
    import time

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            with psycopg.connect(url, connect_timeout=2) as conn:
                n = conn.execute("SELECT count(*) FROM runs WHERE station = %s",
                                 (station_name,)).fetchone()[0]
        except psycopg.OperationalError:
            n = 0
        if n:
            cluster.kill()
            return
        time.sleep(0.005)


# ------------------------------------------------------------------ two stations at once


def test_two_stations_sync_concurrently_and_a_foreign_run_id_is_refused(tmp_path, pg_url):
    one, two = station(tmp_path, "EOL-1", pg_url, batch_runs=4), \
        station(tmp_path, "EOL-2", pg_url, batch_runs=4)
    migrated(one)
    stores = [RecordStore.of(one), RecordStore.of(two)]
    ids = [make_runs(stores[0], 25, station="EOL-1", serials=5, seed=1),
           make_runs(stores[1], 25, station="EOL-2", serials=5, seed=2)]
    # a run directory copied from EOL-1 into EOL-2's records: same run id, other station
    stolen = stores[0].find(ids[0][0])
    target = Path(two.records_dir) / stolen.parent.name / stolen.name
    target.mkdir(parents=True)
    for f in stolen.iterdir():
        (target / f.name).write_bytes(f.read_bytes())
    stores[1].sync()
    stores[1].catch_up()
    results = [None, None]

    def go(i, config):
        results[i] = sync(config)

    threads = [threading.Thread(target=go, args=(i, c)) for i, c in enumerate((one, two))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)

    assert results[0].error is None and results[0].inserted == 25
    assert results[1].error is None and results[1].inserted == 25
    assert [r for r, _ in results[1].failed] == [ids[0][0]]
    assert "as a run of station EOL-1, not EOL-2" in results[1].failed[0][1]
    assert stores[1].outbox.backlog() == 1  # kept, and said why
    with psycopg.connect(pg_url) as conn:
        by_station = dict(conn.execute("SELECT station, count(*) FROM runs GROUP BY station"))
        assert by_station == {"EOL-1": 25, "EOL-2": 25}
        assert conn.execute("SELECT station FROM runs WHERE run_id = %s",
                            (ids[0][0],)).fetchone() == ("EOL-1",)
        serials = {r.serial for s in stores for r in s.list(limit=1000)}
        assert {s for (s,) in conn.execute("SELECT serial FROM probes")} == serials
    status = rig("records", "status", "--json", "--station", str(station_file(two)))
    doc = json.loads(status.stdout)
    assert doc["backlog"] == 1 and doc["errors"][0]["run_id"] == ids[0][0]
    # one station of the line: its runs, its trends
    f = str(station_file(one))
    listed = rig("runs", "list", "--central", "--station-name", "EOL-2", "--limit", "100",
                 "--json", "--station", f)
    assert listed.returncode == 0, listed.stderr
    assert {r["run_id"] for r in json.loads(listed.stdout)} == set(ids[1])
    line = json.loads(rig("runs", "stats", "--central", "--json", "--station", f).stdout)
    mine = json.loads(rig("runs", "stats", "--central", "--station-name", "EOL-2", "--json",
                          "--station", f).stdout)
    eol = [r for r in stores[1].list(limit=1000) if r.procedure == "eol" and r.run_id in ids[1]]
    assert mine["yields"]["runs"] == len(eol) < line["yields"]["runs"]
    unknown = rig("runs", "list", "--central", "--station-name", "EOL-9", "--json",
                  "--station", f)
    assert unknown.returncode == 0 and json.loads(unknown.stdout) == []
    local = rig("runs", "list", "--station-name", "EOL-2", "--station", f)
    assert local.returncode == 2 and "needs --central" in local.stderr


# ------------------------------------------------------------------ schema versions


def test_a_schema_newer_than_this_rig_is_refused_and_nothing_written(tmp_path, pg_url):
    config = station(tmp_path, "EOL-1", pg_url)
    migrated(config)
    with psycopg.connect(pg_url) as conn:
        conn.execute("INSERT INTO rig_schema (version, name) VALUES (99, 'from_the_future')")
    store = RecordStore.of(config)
    make_runs(store, 3)
    result = sync(config)
    assert "schema version 99, newer than" in result.error and result.backlog == 3
    assert counts(pg_url)["runs"] == 0
    f = station_file(config)
    out = rig("records", "migrate", "--station", str(f))
    assert out.returncode == 2 and "upgrade rig" in out.stderr
    out = rig("records", "sync", "--station", str(f))
    assert out.returncode == 2 and "newer than" in out.stderr and "Traceback" not in out.stderr


def test_an_unmigrated_store_is_not_written_until_migrate(tmp_path, pg_url):
    config = station(tmp_path, "EOL-1", pg_url)
    make_runs(RecordStore.of(config), 2)
    f = station_file(config)
    out = rig("records", "sync", "--station", str(f))
    assert out.returncode == 2 and "rig records migrate" in out.stderr
    out = rig("records", "migrate", "--json", "--station", str(f))
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["after"] == central.SCHEMA_VERSION
    again = rig("records", "migrate", "--json", "--station", str(f))
    assert json.loads(again.stdout)["applied"] == []  # once only
    out = rig("records", "sync", "--json", "--station", str(f))
    assert out.returncode == 0 and json.loads(out.stdout)["inserted"] == 2


# ------------------------------------------------------------------ bad URLs and secrets


@pytest.mark.parametrize(("url", "message"), [
    ("postgresql://rig:s3cret@[bad/line", "not a valid PostgreSQL URL"),
    ("http://rig:s3cret@host/line", "expected a postgresql:// URL"),
    ("postgresql://rig:s3cret@host/line?nonsense=1", 'invalid URI query parameter: "nonsense"'),
    ("host=a password=s3cret dbname", "not a valid PostgreSQL URL"),
])
def test_a_bad_url_is_a_clear_error_that_never_shows_the_password(tmp_path, url, message):
    f = tmp_path / "station.toml"
    f.write_text(f'[records]\ncentral = "{url}"\n')
    out = rig("config", "show", "--station", str(f))
    assert out.returncode == 2
    assert "records.central" in out.stderr and message in out.stderr
    assert "s3cret" not in out.stderr + out.stdout and "Traceback" not in out.stderr
    out = rig("records", "status", env={"RIG_DATABASE_URL": url})
    assert out.returncode == 2 and "RIG_DATABASE_URL" in out.stderr
    assert "s3cret" not in out.stderr + out.stdout


def test_an_unreachable_store_is_a_clear_error_and_the_backlog_waits(tmp_path):
    url = f"postgresql://rig:s3cret@/line?host={tmp_path}/nowhere&connect_timeout=2"
    config = station(tmp_path, "EOL-1", url)
    make_runs(RecordStore.of(config), 2)
    out = rig("records", "sync", "--station", str(station_file(config)))
    assert out.returncode == 3 and "cannot connect" in out.stderr
    assert "s3cret" not in out.stderr + out.stdout and "Traceback" not in out.stderr
    status = json.loads(rig("records", "status", "--json", "--station",
                            str(station_file(config))).stdout)
    assert status["backlog"] == 2 and "cannot connect" in status["last_error"]
    assert "rig:***@" in status["central"] and "s3cret" not in json.dumps(status)


def test_config_show_masks_the_credentials_and_the_token(tmp_path):
    f = tmp_path / "station.toml"
    f.write_text('[daemon]\ntoken = "tok-0123456789abcdef"\n[records]\n'
                 'central = "postgresql://rig:s3cret@db.line/line?sslmode=verify-full'
                 '&sslrootcert=/etc/rig/ca.pem"\n')
    out = rig("config", "show", "--station", str(f))
    assert out.returncode == 0, out.stderr
    assert "s3cret" not in out.stdout and "tok-0123456789abcdef" not in out.stdout
    assert 'central = "postgresql://rig:***@db.line/line?sslmode=verify-full' in out.stdout


def test_libpq_options_pass_through_and_the_station_adds_only_what_is_missing():
    url = ("postgresql://rig:pw@db.line:5433/line?sslmode=verify-full&sslrootcert=/etc/ca.pem"
           "&sslcert=/etc/c.pem&sslkey=/etc/k.pem&connect_timeout=9")
    params = psycopg.conninfo.conninfo_to_dict(Settings(url, 3, 2.5, "rig EOL-1").conninfo())
    assert params["sslmode"] == "verify-full" and params["sslrootcert"] == "/etc/ca.pem"
    assert params["sslcert"] == "/etc/c.pem" and params["sslkey"] == "/etc/k.pem"
    assert params["connect_timeout"] == "9"  # the URL's own wins
    assert "statement_timeout=2500" in params["options"]
    assert params["application_name"] == "rig EOL-1"


@pytest.mark.parametrize(("text", "shown"), [
    ("postgresql://rig:s3cret@db/line", "postgresql://rig:***@db/line"),
    ("postgres://rig:p%40ss@db:5/x?sslmode=require", "postgres://rig:***@db:5/x?sslmode=require"),
    ("postgresql://db/line?user=rig&password=s3cret&sslmode=require",
     "postgresql://db/line?user=rig&password=***&sslmode=require"),
    ("host=db password='s3 cret' user=rig", "host=db password=*** user=rig"),
    ("host=db sslpassword=s3cret", "host=db sslpassword=***"),
    ("postgresql://rig@db/line", "postgresql://rig@db/line"),
])
def test_mask_url(text, shown):
    assert central.mask_url(text) == shown


def test_the_schema_migrations_are_numbered_data_files():
    found = central.migrations()
    assert [m.version for m in found] == list(range(1, central.SCHEMA_VERSION + 1))
    assert "CREATE TABLE runs" in found[0].sql


def test_a_station_without_central_store_says_how_to_set_one(tmp_path):
    f = tmp_path / "station.toml"
    f.write_text(f'records_dir = "{tmp_path}/runs"\n')
    out = rig("records", "sync", "--station", str(f), env={"RIG_DATABASE_URL": None})
    assert out.returncode == 2 and "RIG_DATABASE_URL" in out.stderr


def test_a_probes_previous_calibration_anywhere_on_the_line(tmp_path, pg_url):
    # what an EOL of a probe that comes back to another station compares with (procedures.
    # history): the latest calibration written to it before, with its coefficients
    config = station(tmp_path, "EOL-1", pg_url)
    migrated(config)
    store = RecordStore.of(config)
    ids = make_runs(store, 6, station="EOL-1", serials=2)
    assert sync(config).error is None
    serial = store.load(ids[-1])["probe"]["serial"]
    mine = [r for r in store.list(serial=serial)]  # newest first
    with central.connect(Settings.of(config)) as conn:
        found = central.previous_calibration(conn, serial, "2100-01-01T00:00:00Z")
        assert found["run_id"] == mine[0].run_id and found["station"] == "EOL-1"
        doc = json.loads((store.find(mine[0].run_id) / "coefficients.json").read_text())
        assert found["document"] == doc
        assert central.previous_calibration(conn, serial, mine[-1].started_at) is None
