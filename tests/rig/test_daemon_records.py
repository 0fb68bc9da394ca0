"""Issue 29.1, 29.3, 29.4 at the daemon: a full records disk keeps `rig serve` up, says so
(``records: "full"`` in the status, ``rig_records_full`` in /metrics) and refuses starts
until there is room, and the reports the disk refused are drawn as soon as there is; a
run whose thread never ends after the abort is recorded when the daemon stops.

The full disk is the simulated bench's (``[sim.records]``, ``rig.files``): the records'
own writes fail with ENOSPC where a real disk's would."""

import dataclasses
import json
import threading
import warnings

import pytest
from starlette.exceptions import StarletteDeprecationWarning

from rig import files
from rig.config import SimRecordsConfig
from rig.daemon import StationService, create_app
from tests.helpers import poll_until
from tests.rig.test_daemon import AUTH, BASE, LOOPBACK, TOKEN, fast_config, insert_probe, wait_for

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient


@pytest.fixture(autouse=True)
def real_disk():
    yield
    files.simulate_disk(None)
    files.simulate_clock_step(0)


def metric(client, name):
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"no {name} in /metrics")


def test_a_refused_report_makes_the_records_full_and_is_drawn_when_there_is_room(tmp_path):
    config = fast_config(tmp_path)
    config = dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, records=SimRecordsConfig(full_at="report")))
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        insert_probe(client)
        assert client.get("/api/status").json()["records"] == "ok"
        assert metric(client, "rig_records_full") == 0.0
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 202, r.text
        run_id = r.json()["run_id"]
        status = wait_for(client, lambda s: s["run"] is None and s["last_result"],
                          "the run to end")
        last = status["last_result"]
        assert last["run_id"] == run_id and last["status"] == "pass"
        assert last["report"] is None  # never a link to a report that does not exist
        assert client.get("/api/runs").json()[0]["report"] is None
        assert client.get(f"/api/runs/{run_id}/report").status_code == 404
        # the disk has less room than a run needs now: said, and starts refused
        status = wait_for(client, lambda s: s["records"] == "full", "records: full")
        assert status["records_disk"]["owed_reports"] == 1
        assert "min_free_mb" in status["records_disk"]["problem"]
        assert metric(client, "rig_records_full") == 1.0
        assert metric(client, "rig_records_owed_reports") == 1.0
        r = client.post("/api/runs", json={"procedure": "eol", "again": True}, headers=AUTH)
        assert r.status_code == 503 and "records disk is full" in r.json()["detail"]
        assert r.headers["retry-after"] == "5"

        files.simulate_disk(None)  # room again: the watcher draws the report it owes
        wait_for(client, lambda s: s["records"] == "ok"
                 and s["records_disk"]["owed_reports"] == 0, "the owed report to be drawn")
        page = client.get(f"/api/runs/{run_id}/report")
        assert page.status_code == 200 and run_id in page.text
        record = client.get(f"/api/runs/{run_id}").json()
        assert record["report"] == "report.html"
        assert any("was drawn by rig serve" in w for w in record["warnings"])
        assert client.get("/api/runs").json()[0]["report"] == f"/api/runs/{run_id}/report"
        assert metric(client, "rig_records_full") == 0.0


def test_a_full_disk_at_the_start_keeps_the_daemon_up_and_it_catches_up_later(tmp_path):
    files.simulate_disk(files.SimulatedDisk(0))  # full before the daemon starts
    service = StationService(fast_config(tmp_path), sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        status = client.get("/api/status").json()
        assert status["records"] == "full" and status["records_disk"]["free_mb"] == 0.0
        insert_probe(client)
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 503 and "records disk is full" in r.json()["detail"]
        files.simulate_disk(None)
        wait_for(client, lambda s: s["records"] == "ok", "room again")
        r = client.post("/api/runs", json={"procedure": "identify"}, headers=AUTH)
        assert r.status_code == 202, r.text


def test_a_run_that_never_ends_after_the_abort_is_recorded_when_the_daemon_stops(
        tmp_path, monkeypatch):
    import procedures
    from rig.daemon import service as service_module

    stuck, release = threading.Event(), threading.Event()
    real = procedures.PROCEDURES["identify"]

    def hangs(ctx):  # then a step that neither ends nor heeds the abort (a call stuck)
        real.run(ctx)
        with ctx.step("stuck"):
            stuck.set()
            release.wait(600)

    monkeypatch.setitem(procedures.PROCEDURES, "identify",
                        dataclasses.replace(real, run=hangs))
    for wait in ("SHUTDOWN_WAIT_S", "DEVICES_WAIT_S", "UNENDED_WAIT_S"):
        monkeypatch.setattr(service_module, wait, 0.5)
    service = StationService(fast_config(tmp_path), sim=True, token=TOKEN)
    try:
        with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
            insert_probe(client)
            r = client.post("/api/runs", json={"procedure": "identify"}, headers=AUTH)
            assert r.status_code == 202, r.text
            run_id = r.json()["run_id"]
            assert stuck.wait(60)
        # the daemon has stopped (the TestClient's lifespan ended): the run is recorded
        run_json = next(tmp_path.glob(f"*/{run_id}/run.json"))
        record = json.loads(run_json.read_text())
        assert record["status"] == "interrupted"
        assert "did not end within 0.5 s of its abort when the daemon stopped" in \
            record["error"]["message"]
        assert [s["status"] for s in record["steps"]] == ["pass", "interrupted"]
    finally:
        release.set()


def test_a_run_that_cannot_save_ends_error_and_its_journal_is_written_when_there_is_room(
        tmp_path):
    """Issue 29.1: a run whose record the disk refuses ends as an error (never running for
    ever), the daemon says records: full and keeps it in the journal, and writes that as
    the run's record as soon as there is room."""
    config = fast_config(tmp_path)
    config = dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, records=SimRecordsConfig(full_at="capture")))
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        insert_probe(client)
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 202, r.text
        run_id = r.json()["run_id"]
        status = wait_for(client, lambda s: s["run"] is None and s["last_result"],
                          "the run to end")
        last = status["last_result"]
        assert last["run_id"] == run_id and last["status"] == "error"
        assert "could not be saved" in last["reason"]
        status = wait_for(client, lambda s: s["records"] == "full", "records: full")
        files.simulate_disk(None)  # room again: the journal becomes the run's record
        wait_for(client, lambda s: s["records"] == "ok", "room again")
        record = poll_until(lambda: _on_disk(tmp_path, run_id), "the journal written",
                            accept=lambda rec: rec is not None and rec["status"] == "error")
        assert any("kept in the journal and written as its run.json by rig serve" in w
                   for w in record["warnings"])
        assert client.get("/api/runs").json()[0]["status"] == "error"


def _on_disk(root, run_id):
    found = list(root.glob(f"*/{run_id}/run.json"))
    return json.loads(found[0].read_text()) if found else None
