"""The stations forward on their own: `rig serve` syncs in the background and says so on
/metrics, `rig eol` and `rig run` leave a sync behind them; a central store that is down
never fails a run — the backlog grows and drains when the store is back (a real
PostgreSQL). The runs here are `identify` (a second of wall time, no capture): what is
tested is the forwarding, the same for every procedure; the EOL's added time with the
store up, down and slow is measured by ``python -m rig.bench.records``."""

import dataclasses
import json
import re
import subprocess
import sys
import time
import warnings

import psycopg
import pytest
from starlette.exceptions import StarletteDeprecationWarning

from rig.config import RecordsConfig
from rig.daemon import StationService, create_app
from rig.records import central
from rig.records.central import Settings
from tests.rig.test_daemon import AUTH, BASE, TOKEN, fast_config, insert_probe, wait_for

pytestmark = pytest.mark.long(15)  # wall seconds of a worker: handed out first

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

WAIT_S = 300.0  # wall: far above what a sync or a run takes on a loaded host


def _metric(text: str, name: str, labels: str = "") -> float | None:
    m = re.search(rf"^{re.escape(name)}{re.escape(labels)} (\S+)$", text, re.MULTILINE)
    return None if m is None else float(m.group(1))


def _migrate(url: str) -> None:
    settings = Settings(url)
    with central.connect(settings) as conn:
        central.migrate(conn, settings.shown, "test")


def _central_runs(url: str) -> list[tuple]:
    with psycopg.connect(url) as conn:
        return conn.execute("SELECT run_id, station, status FROM runs").fetchall()


def _until(predicate, what, timeout_s=WAIT_S):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = predicate()
        if found:
            return found
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_the_daemon_runs_with_the_store_down_and_its_backlog_drains_when_it_is_back(
    tmp_path, pg_url, pg_cluster
):
    _migrate(pg_url)
    config = dataclasses.replace(
        fast_config(tmp_path), name="EOL-7",
        records=RecordsConfig(central=pg_url, sync_interval_s=1.0, connect_timeout_s=2),
    )  # fmt: skip
    service = StationService(config, sim=True, token=TOKEN)
    pg_cluster.stop()  # the central store is down before the shift starts
    try:
        with TestClient(create_app(service), base_url=BASE, client=("127.0.0.1", 50000)) as client:
            metrics = client.get("/metrics")
            assert metrics.status_code == 200
            assert metrics.headers["content-type"].startswith("text/plain")
            assert _metric(metrics.text, "rig_probe_present") == 0.0
            assert _metric(metrics.text, "rig_sync_configured") == 1.0
            insert_probe(client)
            r = client.post("/api/runs", json={"procedure": "identify"}, headers=AUTH)
            assert r.status_code == 202, r.text
            run_id = r.json()["run_id"]
            status = wait_for(client, lambda s: s["last_result"] is not None, "the run to end")
            assert status["last_result"]["status"] == "pass", status["last_result"]

            text = client.get("/metrics").text
            assert _metric(text, "rig_runs_total", '{procedure="identify",verdict="pass"}') == 1
            assert _metric(text, "rig_cycle_time_seconds_count", '{procedure="identify"}') == 1
            assert _metric(text, "rig_step_duration_seconds_count", '{step="identify"}') == 1
            assert _metric(text, "rig_probe_present") == 1.0
            assert _metric(text, "rig_sync_backlog_runs") == 1.0
            assert _metric(text, "rig_sync_up") == 0.0

            pg_cluster.start()  # back: the background sync drains the backlog by itself
            _until(lambda: _central_runs(pg_url), "the run in the central store")
            assert _central_runs(pg_url) == [(run_id, "EOL-7", "pass")]

            def synced():
                text = client.get("/metrics").text
                return text if _metric(text, "rig_sync_up") == 1.0 else None

            text = _until(synced, "a sync to succeed")
            assert _metric(text, "rig_sync_backlog_runs") == 0.0
            assert _metric(text, "rig_sync_last_success_age_seconds") >= 0.0
    finally:
        if not _up(pg_cluster):  # the server is shared by the session's tests
            pg_cluster.start()


def _up(cluster) -> bool:
    try:
        cluster.wait_ready(timeout_s=0.5)
    except psycopg.OperationalError:
        return False
    return True


def test_rig_run_leaves_a_sync_behind_that_forwards_its_run(tmp_path, pg_url):
    _migrate(pg_url)
    station = tmp_path / "station.toml"
    station.write_text(f'name = "EOL-3"\nrecords_dir = "runs"\n[records]\ncentral = "{pg_url}"\n')
    out = subprocess.run([sys.executable, "-m", "rig", "run", "identify", "--sim", "--json",
                          "--station", str(station)], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    run_id = json.loads(out.stdout)["run_id"]
    found = _until(lambda: _central_runs(pg_url), "the detached sync to push the run")
    assert found == [(run_id, "EOL-3", "pass")]
