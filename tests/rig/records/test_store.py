import json
from pathlib import Path

import pytest

from rig.errors import BadInput
from rig.records import RecordStore, new_run_id, validate_run_id, write_atomic


def _record(run_id, serial="PR-000001", status="pass", started="2026-12-13T10:00:00.000Z"):
    return {
        "format": "rig-run/1",
        "run_id": run_id,
        "procedure": "eol",
        "status": status,
        "started_at": started,
        "probe": {"serial": serial} if serial else None,
        "station": {"name": "sim"},
        "steps": [],
        "summary": {"max_inc_err_deg": 0.01, "cycle_time_s": 120.0},
    }


def test_run_directory_index_and_lookup(tmp_path: Path):
    store = RecordStore(tmp_path)
    files = store.new_run(_record(new_run_id()))
    d = files.bind_serial("PR-000001")
    assert d == tmp_path / "PR-000001" / files.run_id
    files.write("captures.csv", "pose\n")
    files.save()
    assert json.loads((d / "run.json").read_text())["run_id"] == files.run_id
    assert store.find(files.run_id) == d
    (row,) = store.list(serial="PR-000001")
    assert row.status == "pass" and row.max_inc_err_deg == 0.01 and row.cycle_time_s == 120.0
    assert store.list(status="fail") == []


def test_list_is_newest_first_and_filters(tmp_path: Path):
    store = RecordStore(tmp_path)
    for i, (serial, status) in enumerate([("PR-000001", "pass"), ("PR-000002", "fail"),
                                          ("PR-000001", "aborted")]):
        f = store.new_run(_record(new_run_id(), serial, status, f"2026-12-13T10:0{i}:00.000Z"))
        f.bind_serial(serial)
        f.save()
    assert [r.status for r in store.list()] == ["aborted", "fail", "pass"]
    assert [r.status for r in store.list(serial="PR-000001")] == ["aborted", "pass"]
    assert [r.serial for r in store.list(status="fail")] == ["PR-000002"]


def test_index_is_rebuilt_from_run_files(tmp_path: Path):
    store = RecordStore(tmp_path)
    f = store.new_run(_record(new_run_id()))
    f.bind_serial("PR-000001")
    f.save()
    store.db_path.unlink()
    assert [r.run_id for r in RecordStore(tmp_path).list()] == [f.run_id]
    assert store.reindex() == 1


def test_the_index_finds_the_run_files_a_glob_finds_in_its_order(tmp_path: Path):
    from rig.records.store import _run_files

    for rel in ("PR-000001/r2", "PR-000001/r1", "PR-000001-x/r0", "PR-0000010/r9",
                "unidentified/u1", ".hidden/r3", "PR-000002/.r4", "PR-000003/r5/run.json"):
        (tmp_path / rel).mkdir(parents=True)
        if not rel.endswith("run.json"):
            (tmp_path / rel / "run.json").write_text("{}")
    (tmp_path / "PR-000002" / "no-record").mkdir()  # a run directory with no run.json yet
    (tmp_path / "runs.db").write_text("")  # files beside the serials' directories
    (tmp_path / "PR-000001" / "stray.txt").write_text("")
    (tmp_path / "linked").symlink_to(tmp_path / "PR-000001")
    by_glob = [p.parent.relative_to(tmp_path).as_posix()
               for p in sorted(tmp_path.glob("*/*/run.json"))]
    assert [rel for rel, _ in _run_files(tmp_path)] == by_glob
    assert by_glob[:4] == [".hidden/r3", "PR-000001/r1", "PR-000001/r2", "PR-000001-x/r0"]
    assert "linked/r1" in by_glob and "PR-000003/r5" in by_glob  # a run.json that is no file
    stamps = dict(_run_files(tmp_path))
    assert stamps["PR-000001/r1"].st_ino == (tmp_path / "PR-000001/r1/run.json").stat().st_ino
    assert _run_files(tmp_path / "none") == []


def test_run_without_serial_goes_to_unidentified(tmp_path: Path):
    f = RecordStore(tmp_path).new_run(_record(new_run_id(), serial=None))
    assert f.bind_serial(None).parent.name == "unidentified"


@pytest.mark.parametrize("bad", ["../../x", "PR-12345", "PR-0000001", "pr-000001", "PR-00000a"])
def test_untrusted_serial_never_becomes_a_path(tmp_path: Path, bad):
    f = RecordStore(tmp_path).new_run(_record(new_run_id()))
    with pytest.raises(BadInput, match="PR-nnnnnn"):
        f.bind_serial(bad)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "bad", ["../etc", "20261213-101010-xyz123", "", "20261213-101010-abcdef/.."]
)
def test_run_ids_are_validated(tmp_path: Path, bad):
    with pytest.raises(BadInput):
        validate_run_id(bad)
    with pytest.raises(BadInput):
        RecordStore(tmp_path).find(bad)


def test_artifact_names_are_plain(tmp_path: Path):
    f = RecordStore(tmp_path).new_run(_record(new_run_id()))
    f.bind_serial("PR-000001")
    for bad in ["../run.json", "/etc/passwd", "a/b", ".hidden"]:
        with pytest.raises(ValueError):
            f.path(bad)


def test_atomic_write_replaces_whole_file(tmp_path: Path):
    p = tmp_path / "x.json"
    write_atomic(p, "old")
    write_atomic(p, "new")
    assert p.read_text() == "new"
    assert [q.name for q in tmp_path.iterdir()] == ["x.json"]  # no temp files left
    assert p.stat().st_mode & 0o777 == 0o644  # records are read by other people


def test_reading_never_creates_the_records_root(tmp_path: Path):
    store = RecordStore(tmp_path / "nowhere")
    assert store.list() == []
    with pytest.raises(BadInput, match="no records"):
        store.find(new_run_id())
    assert not (tmp_path / "nowhere").exists()
