"""Reconciling the records on the next start: runs a killed process left ``running`` become
``interrupted`` with what their files show, the index follows the files, and bad records
are skipped and named without losing the good ones (issue 12, item 3 and finding M4)."""

import json
import signal
import subprocess
import sys

import pytest

from rig import reasons
from rig.config import StationConfig
from rig.records import (
    BadRecord,
    RecordStore,
    check_probe,
    new_run_id,
    reconcile,
    write_atomic,
)
from rig.station import open_station
from tests.helpers import cli, poll_until

pytestmark = pytest.mark.long(30)  # wall seconds of a worker: handed out first

RIG = [sys.executable, "-m", "rig"]


def _record(run_id, serial="PR-000001", status="pass", steps=(), started="2026-12-13T10:00Z"):
    return {
        "format": "rig-run/1",
        "run_id": run_id,
        "procedure": "eol",
        "status": status,
        "started_at": started,
        "ended_at": None,
        "probe": {"serial": serial} if serial else None,
        "station": {"name": "sim"},
        "steps": [{"name": n, "status": s, "measurements": [], "data": d} for n, s, d in steps],
        "summary": {"max_inc_err_deg": 0.01},
        "error": None,
    }


def _store_with(tmp_path, *records) -> RecordStore:
    store = RecordStore(tmp_path)
    for record in records:
        files = store.new_run(record)
        files.bind_serial((record.get("probe") or {}).get("serial"))
        files.save()
    return store


def _run_json(store, run_id):
    return json.loads((store.find(run_id) / "run.json").read_text())


# ------------------------------------------------------------------ the index follows files


def test_the_index_follows_a_run_json_written_after_its_last_index_update(tmp_path):
    # a SIGKILL between writing run.json and updating runs.db leaves them disagreeing
    record = _record(new_run_id(), status="running")
    store = _store_with(tmp_path, record)
    run_dir = store.find(record["run_id"])
    write_atomic(run_dir / "run.json", json.dumps({**record, "status": "pass"}))
    assert store.list()[0].status == "running"  # the index alone does not know
    sync = store.sync()
    assert sync.updated == (record["run_id"],)
    assert [r.status for r in store.list()] == ["pass"]
    assert store.sync().updated == ()  # unchanged files are not read again


def test_the_index_drops_runs_whose_files_are_gone(tmp_path):
    a, b = _record(new_run_id()), _record(new_run_id(), serial="PR-000002")
    store = _store_with(tmp_path, a, b)
    (store.find(b["run_id"]) / "run.json").unlink()
    assert store.sync().removed == (b["run_id"],)
    assert [r.run_id for r in store.list()] == [a["run_id"]]


def test_an_index_of_an_older_layout_is_rebuilt_from_the_files(tmp_path):
    import sqlite3

    record = _record(new_run_id())
    store = _store_with(tmp_path, record)
    with sqlite3.connect(store.db_path) as con:
        con.execute("DROP TABLE sources")
        con.execute("UPDATE runs SET status = 'fail'")
    assert [(r.run_id, r.status) for r in store.list()] == [(record["run_id"], "pass")]


# ------------------------------------------------------------------ bad records (M4)


def _bad_files():
    deep = "[" * 100_000 + "]" * 100_000
    return {
        "format-only": '{"format": "rig-run/1"}',
        "nested": '{"format": "rig-run/1", "x": ' + deep + "}",
        "huge": '{"format": "rig-run/1", "pad": "' + "x" * (17 * 1024 * 1024) + '"}',
        "not-json": '{"format": "rig-run/1", ',
        "not-utf8": b'{"format": "rig-run/1", "procedure": "\xff"}',
        "digits": '{"format": "rig-run/1", "n": ' + "9" * 5000 + "}",
        "array": "[1, 2, 3]",
    }


def test_bad_records_are_skipped_and_named_and_the_good_ones_kept(tmp_path):
    good = [_record(new_run_id()), _record(new_run_id(), serial="PR-000002")]
    store = _store_with(tmp_path, *good)
    for name, content in _bad_files().items():
        path = tmp_path / "PR-000009" / f"bad-{name}"
        path.mkdir(parents=True)
        (path / "run.json").write_bytes(content if isinstance(content, bytes) else content.encode())
    wrong_types = _record(new_run_id(), serial="PR-000003")
    wrong_types["summary"]["max_inc_err_deg"] = "0.01"
    _store_with(tmp_path, wrong_types)  # indexed as written; its next reading refuses it
    (store.find(wrong_types["run_id"]) / "run.json").write_text(json.dumps(wrong_types))
    misfiled = _record(new_run_id(), serial="PR-000004")
    (tmp_path / "PR-000005" / misfiled["run_id"]).mkdir(parents=True)
    (tmp_path / "PR-000005" / misfiled["run_id"] / "run.json").write_text(json.dumps(misfiled))

    assert store.reindex() == 2
    assert {r.run_id for r in store.list()} == {r["run_id"] for r in good}
    reasons = dict(store.skipped())
    assert len(reasons) == len(_bad_files()) + 2
    assert "run_id is missing" in reasons["PR-000009/bad-format-only"]
    assert "nested" in reasons["PR-000009/bad-nested"]
    assert "MiB" in reasons["PR-000009/bad-huge"]
    assert "not valid JSON" in reasons["PR-000009/bad-not-json"]
    assert "not UTF-8" in reasons["PR-000009/bad-not-utf8"]
    assert "not valid JSON" in reasons["PR-000009/bad-digits"]
    assert "expected a JSON object" in reasons["PR-000009/bad-array"]
    assert "max_inc_err_deg is '0.01'" in reasons[f"PR-000003/{wrong_types['run_id']}"]
    assert "filed under PR-000005/" in reasons[f"PR-000005/{misfiled['run_id']}"]
    for path, reason in reasons.items():
        assert reason.startswith(str(tmp_path / path / "run.json"))  # names the file
    # a fresh index (runs.db lost) comes back with the same good runs
    store.db_path.unlink()
    assert {r.run_id for r in store.list()} == {r["run_id"] for r in good}


def test_a_copied_run_directory_is_a_duplicate_not_a_second_run(tmp_path):
    record = _record(new_run_id())
    store = _store_with(tmp_path, record)
    copy = tmp_path / "PR-000001" / "copy"
    copy.mkdir()
    (copy / "run.json").write_text(json.dumps(record))  # also its id mismatches the folder
    assert store.sync().bad[0][0] == "PR-000001/copy"
    assert [r.path for r in store.list()] == [f"PR-000001/{record['run_id']}"]


def test_rig_runs_list_shows_the_good_runs_and_names_the_bad(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text('records_dir = "runs"\n')
    good = _record(new_run_id())
    _store_with(tmp_path / "runs", good)
    bad = tmp_path / "runs" / "PR-000001" / "20261213-100000-abcdef"
    bad.mkdir()
    (bad / "run.json").write_text('{"format": "rig-run/1"}')
    RecordStore(tmp_path / "runs").sync()
    out = cli("runs", "list", "--json", "--station", station)  # its answer: in-process
    assert out.exit_code == 0, out.stderr
    assert [r["run_id"] for r in json.loads(out.stdout)] == [good["run_id"]]
    assert "record skipped" in out.stderr and "20261213-100000-abcdef" in out.stderr


# ------------------------------------------------------------------ interrupted runs


def test_a_run_left_running_becomes_interrupted_with_what_its_files_show(tmp_path):
    record = _record(new_run_id(), status="running", steps=[
        ("identify", "pass", {"active_crc": "0x00000000"}), ("capture", "running", {})])
    other = _record(new_run_id(), serial="PR-000002")
    store = _store_with(tmp_path, record, other)
    run_dir = store.find(record["run_id"])
    (run_dir / "captures.csv").write_text("pose,acc_x\nC01,1\nC02,2\nC03,3\n")

    found = reconcile(store, by="rig eol")

    (r,) = found.interrupted
    assert (r.run_id, r.step, r.write_began) == (record["run_id"], "capture", False)
    doc = _run_json(store, record["run_id"])
    assert doc["status"] == "interrupted"
    assert [s["status"] for s in doc["steps"]] == ["pass", "interrupted"]
    assert doc["error"]["type"] == "Interrupted" and "in step capture" in doc["error"]["message"]
    info = doc["interrupted"]
    assert info["found_by"] == "rig eol" and info["step"] == "capture"
    assert info["captured_poses"] == {"captures.csv": 3}
    assert info["write_step"] == "not begun"
    assert "INTERRUPTED" in (run_dir / "report.html").read_text()
    assert {row.run_id: row.status for row in store.list()} == {
        record["run_id"]: "interrupted", other["run_id"]: "pass"}
    assert "recorded as interrupted" in found.notes()[0]
    assert reconcile(store, by="rig eol").interrupted == ()  # once only
    assert _run_json(store, other["run_id"])["status"] == "pass"  # ended runs untouched


def test_a_write_that_began_is_said_and_the_probe_active_block_recorded(tmp_path):
    config = StationConfig(records_dir=tmp_path)
    with open_station(config, sim=True, stand=False) as st:
        serial = st.probe.identify().serial
        crc_now = f"0x{st.probe.read_active_calibration().crc:08X}"
        steps = [("identify", "pass", {"active_crc": crc_now}), ("verify", "pass", {}),
                 ("write", "running", {})]
        same = _record(new_run_id(), serial=serial, status="running", steps=steps)
        steps = [("identify", "pass", {"active_crc": "0x12345678"}), ("write", "running", {})]
        changed = _record(new_run_id(), serial=serial, status="running", steps=steps)
        elsewhere = _record(new_run_id(), serial="PR-000777", status="running", steps=[
            ("write", "running", {"eeprom": "writing"})])
        store = _store_with(tmp_path, same, changed, elsewhere)

        found = reconcile(store, by="rig eol")
        assert {r.run_id: r.write_began for r in found.interrupted} == {
            same["run_id"]: True, changed["run_id"]: True, elsewhere["run_id"]: True}
        assert "its write to the probe had begun" in " ".join(found.notes())
        lines = check_probe(store, found.interrupted, st.probe, "rig eol")

    assert len(lines) == 2  # not the run of the probe that is not in the fixture
    after = _run_json(store, same["run_id"])["interrupted"]["probe_after"]
    assert after["same_as_before"] is True and after["active_crc"] == crc_now
    assert "still has the calibration it had before" in after["note"]
    after = _run_json(store, changed["run_id"])["interrupted"]["probe_after"]
    assert after["same_as_before"] is False and after["crc_before_run"] == "0x12345678"
    assert _run_json(store, same["run_id"])["interrupted"]["write_step"] == "began, did not end"
    away = _run_json(store, elsewhere["run_id"])
    assert "probe_after" not in away["interrupted"]
    # its probe not read: what it holds is not known, and the record and report say so
    assert away["summary"]["probe_calibration"] == "unknown"
    assert "not known" in (store.find(elsewhere["run_id"]) / "report.html").read_text()


def test_a_killed_eol_is_interrupted_at_the_next_start_with_the_probe_checked(
    tmp_path, records_home, monkeypatch
):
    """The EOL is a real process killed with SIGKILL; the next start, whose answer and
    records are looked at, runs in-process (tests.helpers.cli)."""
    proc = subprocess.Popen([*RIG, "eol", "--sim", "--json"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def two_poses():
        found = list(records_home.glob("rig/runs/PR-*/*/captures.csv"))
        return found[0] if found and found[0].read_text().count("\n") >= 3 else None

    try:
        captures = poll_until(two_poses, "two captured poses")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    run_dir = captures.parent
    assert json.loads((run_dir / "run.json").read_text())["status"] == "running"

    monkeypatch.chdir(tmp_path)
    out = cli("run", "identify", "--sim", "--json")
    assert out.exit_code == 0, out.stderr
    assert f"run {run_dir.name} (eol, probe PR-000123) never ended (in step capture)" in out.stderr
    assert "still has the calibration it had before the run" in out.stderr
    doc = json.loads((run_dir / "run.json").read_text())
    assert doc["status"] == "interrupted"
    assert doc["interrupted"]["captured_poses"]["captures.csv"] >= 2
    assert doc["interrupted"]["probe_after"]["same_as_before"] is True
    listed = cli("runs", "list", "--verdict", "interrupted", "--json")
    assert [r["run_id"] for r in json.loads(listed.stdout)] == [run_dir.name]


def test_the_daemon_reconciles_when_it_starts(tmp_path):
    from rig.daemon import StationService

    record = _record(new_run_id(), status="running", steps=[("capture", "running", {})])
    store = _store_with(tmp_path, record)
    service = StationService(StationConfig(records_dir=tmp_path), sim=True)
    service.start()
    try:
        assert _run_json(store, record["run_id"])["interrupted"]["found_by"] == "rig serve"
    finally:
        service.close()


# a rig eol that a SIGKILL (a power cut) ends inside its EEPROM write, at the point AT:
# just after the probe was told to activate the new block ("activated"), just before that
# with the block whole in the inactive slot ("block written": the probe's power-up picks it
# all the same, by its sequence), or before a byte of it was written ("block encoded")
KILLED_IN_THE_WRITE = """
import os, signal, sys
import rig.probe.driver as driver
import rig.probe.od as od

real_write, real_encode = driver.ProbeDriver.write, driver.encode_block

def write(self, index, sub, value):
    if AT == "block written" and index == od.ACTIVE_SLOT:
        os.kill(os.getpid(), signal.SIGKILL)
    real_write(self, index, sub, value)
    if AT == "activated" and index == od.ACTIVE_SLOT:
        os.kill(os.getpid(), signal.SIGKILL)

def encode_block(*args, **kwargs):
    block = real_encode(*args, **kwargs)
    if AT == "block encoded":
        os.kill(os.getpid(), signal.SIGKILL)
    return block

driver.ProbeDriver.write, driver.encode_block = write, encode_block
sys.argv = ["rig", "eol", "--sim", "--json"]
from rig.__main__ import main
main()
"""


@pytest.mark.parametrize("at", ["activated", "block written", "block encoded"])
def test_a_power_loss_inside_the_write_is_recorded_as_what_the_probe_holds(
        tmp_path, records_home, monkeypatch, at):
    """Issue 29.2: the next start's reading of the probe decides the record. The power
    loss is a real `rig eol` process's SIGKILL; the next start runs in-process."""
    from rig.bench.campaign import power_up_block

    script = f"AT = {at!r}\n" + KILLED_IN_THE_WRITE
    killed = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True,
                            text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    run_dir = next(records_home.glob("rig/runs/PR-*/*/run.json")).parent
    before = json.loads((run_dir / "run.json").read_text())
    assert before["status"] == "running" and before["steps"][-1]["data"]["eeprom"] == "writing"

    monkeypatch.chdir(tmp_path)
    out = cli("run", "identify", "--sim", "--json")
    assert out.exit_code == 0, out.stderr
    record = json.loads((run_dir / "run.json").read_text())
    assert record["status"] == "interrupted"
    _, crc, _ = power_up_block(records_home / "rig" / "runs" / ".sim-probe" / "PR-000123.eeprom")
    after = record["interrupted"]["probe_after"]
    assert after["active_crc"] == f"0x{crc:08X}"  # what the EEPROM powers up with
    summary, write = record["summary"], record["steps"][-1]["data"]
    report = (run_dir / "report.html").read_text()
    if at != "block encoded":  # the new block is active: the record says so, everywhere
        assert after["holds"] == "this run's" and after["same_as_before"] is False
        assert summary["coefficients_written"] is True and summary["coefficients_crc"] == crc
        assert summary["probe_calibration"] == "written"
        assert write["eeprom"] == "written" and write["verified"] is False
        words = reasons.instruction(record)
        assert "holds this run's new calibration" in words and "not verified" in words
        assert "nothing was written" not in words
        assert f"CRC 0x{crc:08X}" in report and "written but not verified" in report
        assert "unchanged (nothing written)" not in report
        assert "written but not verified" in out.stderr
    else:  # nothing of it reached the EEPROM: the probe keeps its previous calibration
        assert after["holds"] == "previous" and after["same_as_before"] is True
        assert summary["coefficients_written"] is False
        assert summary["probe_calibration"] == "untouched" and write["eeprom"] == "untouched"
        assert "unchanged (nothing written)" in report


def test_a_damaged_run_json_is_set_aside_and_its_run_listed_from_its_index_row(tmp_path):
    """Issue 29.6: an old run's run.json garbled on disk neither vanishes from the list nor
    is read again and again: the next start moves it aside and keeps the run's row."""
    old, other = _record(new_run_id()), _record(new_run_id(), serial="PR-000002")
    store = _store_with(tmp_path, old, other)
    run_dir = store.find(old["run_id"])
    (run_dir / "run.json").write_text('{"format": "rig-run/1", "run_id": "garbl')

    notes = reconcile(store, by="rig eol").notes()
    aside = list(run_dir.glob("run.json.damaged-*"))
    assert len(aside) == 1 and not (run_dir / "run.json").exists()
    assert aside[0].read_text().startswith('{"format": "rig-run/1", "run_id": "garbl')
    said = [n for n in notes if old["run_id"] in n]
    assert said and f"set aside to {aside[0].name}" in said[0]
    assert "listed from its index row" in said[0] and "not valid JSON" in said[0]
    for _ in range(2):  # and so at every start, until a good run.json is back
        assert {r.run_id: r.status for r in store.list()} == {
            old["run_id"]: "pass", other["run_id"]: "pass"}
        again = reconcile(store, by="rig eol").notes()
        assert any(old["run_id"] in n and "listed from its index row" in n for n in again)
    with pytest.raises(BadRecord, match="damaged and moved aside"):
        store.load(old["run_id"])
    # a good run.json back in its place: read again, no longer named
    (run_dir / "run.json").write_text(json.dumps({**old, "status": "fail"}))
    assert not [n for n in reconcile(store, by="rig eol").notes() if old["run_id"] in n]
    assert {r.run_id: r.status for r in store.list()}[old["run_id"]] == "fail"


def test_rig_runs_list_lists_a_run_whose_record_was_set_aside_and_says_so(tmp_path,
                                                                          monkeypatch):
    station = tmp_path / "station.toml"
    station.write_text('records_dir = "runs"\n')
    old = _record(new_run_id())
    store = _store_with(tmp_path / "runs", old)
    (store.find(old["run_id"]) / "run.json").write_bytes(b"\x00" * 64)
    store.sync()  # the next start's
    monkeypatch.chdir(tmp_path)
    out = cli("runs", "list", "--json", "--station", station)  # its answer: in-process
    assert out.exit_code == 0, out.stderr
    assert [r["run_id"] for r in json.loads(out.stdout)] == [old["run_id"]]
    assert "record set aside to run.json.damaged-" in out.stderr
    assert f"run {old['run_id']} is listed from its index row" in out.stderr
