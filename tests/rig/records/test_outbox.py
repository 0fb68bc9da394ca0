"""The outbox: what the station owes the central store survives, and an entry leaves only
for the revision the store acknowledged."""

from rig.config import RecordsConfig, StationConfig
from rig.records import RecordStore
from rig.records.outbox import Outbox
from rig.records.synthetic import make_runs


def test_a_save_while_a_push_is_in_flight_stays_queued(tmp_path):
    box = Outbox(tmp_path)
    box.enqueue("20261201-060000-aaaaaa", "PR-000100/20261201-060000-aaaaaa", 3)
    (entry,) = box.pending(10)
    box.enqueue(entry.run_id, entry.path, 4)  # the run saved again meanwhile
    box.done({entry.run_id: entry.revision})
    assert [(e.run_id, e.revision) for e in box.pending(10)] == [(entry.run_id, 4)]
    box.done({entry.run_id: 4})
    assert box.pending(10) == [] and box.status().pushed == 1


def test_a_refused_run_goes_last_and_is_said_why(tmp_path):
    box = Outbox(tmp_path)
    for i, run_id in enumerate(("20261201-060000-aaaaaa", "20261201-060100-bbbbbb")):
        box.enqueue(run_id, f"PR-000100/{run_id}", 1 + i)
    box.failed("20261201-060000-aaaaaa", "refused: because")
    assert [e.run_id for e in box.pending(10)] == ["20261201-060100-bbbbbb",
                                                   "20261201-060000-aaaaaa"]
    status = box.status()
    assert (status.backlog, status.failing) == (2, 1)
    assert status.errors == (("20261201-060000-aaaaaa", "refused: because"),)


def test_saves_queue_runs_only_with_a_central_store_and_catch_up_finds_the_rest(tmp_path):
    plain = RecordStore(tmp_path)
    make_runs(plain, 3)
    assert not (tmp_path / "outbox.db").exists()  # no central store: no outbox at all
    config = StationConfig(records_dir=tmp_path, records=RecordsConfig(central="host=db"))
    store = RecordStore.of(config)
    assert store.catch_up() == 3  # runs from before the central store was configured
    assert store.catch_up() == 0
    (run_id,) = make_runs(store, 1, seed=5)
    assert {e.run_id for e in store.outbox.pending(10)} >= {run_id}
    store.outbox.done({e.run_id: e.revision for e in store.outbox.pending(10)})
    assert store.catch_up() == 0 and store.outbox.backlog() == 0
    store.outbox.requeue_all()  # a new central store: everything again
    assert store.catch_up() == 4


def test_a_calibration_never_loads_the_postgresql_client(tmp_path):
    # rig eol's path with a central store configured: config, the CLI, the procedures, the
    # store with its outbox, the spawn of the background sync — none of it needs psycopg
    import subprocess
    import sys

    station = tmp_path / "station.toml"
    station.write_text('[records]\ncentral = "postgresql://rig:pw@db.line/line"\n')
    code = (
        "import sys; from rig import config; import rig.cli, procedures;"
        " from rig.records import RecordStore, reconcile;"
        f" c = config.load({str(station)!r}); reconcile(RecordStore.of(c), 'test');"
        " print('psycopg' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
