"""The release of a certificate reaches the central store: the released revision, with
its audit trail, replaces the held one, and the line's list and export say so."""

import csv
import io
import json
from pathlib import Path

import psycopg
from typer.testing import CliRunner

from rig.cli import app
from rig.config import RecordsConfig, StationConfig
from rig.people import account_store
from rig.records import RecordStore, RunFiles, central
from rig.records.central import Settings
from rig.records.sync import sync
from rig.records.synthetic import make_runs
from rig.runner import hold
from tests.helpers import ARGON2_FLOOR_TOML, people_at_floor


def _station(tmp_path: Path, url: str) -> tuple[StationConfig, Path]:
    config = StationConfig(name="EOL-4", records_dir=tmp_path / "EOL-4",
                           records=RecordsConfig(central=url), people=people_at_floor())
    path = tmp_path / "EOL-4.toml"
    path.write_text(f'name = "EOL-4"\nrecords_dir = "{config.records_dir}"\n'
                    f'[records]\ncentral = "{url}"\n[people]\n{ARGON2_FLOOR_TOML}')
    settings = Settings.of(config)
    with central.connect(settings) as conn:
        central.migrate(conn, settings.shown, "test")
    return config, path


def _central_release(url: str, run_id: str) -> dict:
    with psycopg.connect(url) as conn:
        return conn.execute("SELECT record->'release' FROM runs WHERE run_id = %s",
                            (run_id,)).fetchone()[0]


def test_a_release_reaches_the_central_store_with_its_trail(tmp_path, pg_url):
    config, path = _station(tmp_path, pg_url)
    store = RecordStore.of(config)
    run_id = make_runs(store, 3, station="EOL-4", serials=2)[1]
    record = store.load(run_id)
    hold(record)
    files = RunFiles(store, record)
    files.dir = store.find(run_id)
    files.save()  # as the runner saves a held run: queued for the central store
    assert sync(config).error is None
    assert _central_release(pg_url, run_id)["state"] == "awaiting"

    account_store(config).add("raj", "raj-secret", ["quality"], name="Raj")
    runner = CliRunner()
    out = runner.invoke(app, ["runs", "release", run_id, "--by", "raj", "--reason",
                              "reviewed", "--station", str(path)], input="raj-secret\n")
    assert out.exit_code == 0, out.output
    assert store.outbox.backlog() == 1  # the released revision waits for the store
    assert sync(config).error is None
    release = _central_release(pg_url, run_id)
    assert release["state"] == "released" and release["by"] == "Raj"
    assert [t["action"] for t in release["trail"]] == ["held", "released"]
    # the electronic signature: its account, role, meaning and time, in the line's copy
    signed = release["trail"][1]
    assert (signed["account"], signed["role"]) == ("raj", "quality")
    assert signed["meaning"].startswith("reviewed the results") and signed["at"]
    assert release["signature"]["at"] == signed["at"] == release["at"]

    listed = runner.invoke(app, ["runs", "list", "--central", "--json", "--station", str(path)])
    assert listed.exit_code == 0, listed.output
    rows = {r["run_id"]: r for r in json.loads(listed.stdout)}
    assert rows[run_id]["release"] == "released" and len(rows) == 3
    exported = runner.invoke(app, ["runs", "export", "--what", "runs", "--central", "--out", "-",
                                   "--station", str(path)])
    assert exported.exit_code == 0, exported.output
    table = {r["run_id"]: r for r in csv.DictReader(io.StringIO(exported.stdout))}
    assert table[run_id]["release"] == "released" and table[run_id]["released_by"] == "Raj"
    assert set(table) == set(rows)
