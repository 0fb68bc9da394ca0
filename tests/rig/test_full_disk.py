"""Issue 29.3 and 29.4: never a PASS with a report path that does not exist, and a full
records disk crashes nothing.

Two full disks, both real in what they refuse: the simulated bench's (``[sim.records]``,
``rig.files.consume``: the records' own writes fail with ENOSPC where a real disk's
would), and a real tmpfs of a few hundred KiB mounted over the records directory in a
mount namespace of the command's own (``unshare``), which SQLite and the lock file meet
as well."""

import json
import subprocess
import sys

import pytest

from rig import files
from rig.records import RecordStore, reconcile
from tests.rig.test_reliability import PATIENT, eol, on_disk, station

RIG = [sys.executable, "-m", "rig"]


@pytest.fixture(autouse=True)
def real_disk():
    yield
    files.simulate_disk(None)
    files.simulate_clock_step(0)


def toml(tmp_path, extra=""):
    path = tmp_path / "station.toml"
    path.write_text(f'records_dir = "{tmp_path / "records"}"\n{PATIENT}[sim]\ntime_scale = 0\n'
                    f"{extra}")
    return path


# ------------------------------------------------------------------ 3: the report


def test_a_report_the_disk_refused_is_owed_not_printed_and_drawn_at_the_next_start(tmp_path):
    result = eol(station(tmp_path, '[sim.records]\nfull_at = "report"\n'))
    assert result.status == "pass" and result.exit_code == 0  # the unit passed
    assert not (result.run_dir / "report.html").exists()
    record = on_disk(result)
    assert record["report"] is None
    assert any(w.startswith("report not written") and "No space left on device" in w
               for w in record["warnings"])
    store = RecordStore(tmp_path / "records")
    assert store.owed_reports() == [result.run_dir]
    assert store.list()[0].report is None

    files.simulate_disk(None)  # room again: the next start draws it
    found = reconcile(store, by="the next start")
    assert any("its report, which could not be written when it ended, was drawn by the "
               "next start" in line for line in found.notes())
    page = (result.run_dir / "report.html").read_text()
    assert result.run_id in page and "PASS" in page
    assert on_disk(result)["report"] == "report.html"
    assert store.owed_reports() == [] and store.list()[0].report == "report.html"
    assert reconcile(store, by="again").notes() == []  # drawn once


@pytest.mark.parametrize("as_json", [True, False])
def test_the_cli_never_prints_a_report_path_that_does_not_exist(tmp_path, as_json):
    args = [*RIG, "eol", "--sim", "--station", str(toml(tmp_path, '[sim.records]\n'
                                                       'full_at = "report"\n'))]
    done = subprocess.run([*args, *(["--json"] if as_json else [])], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr[-2000:]
    run_dir = next((tmp_path / "records").glob("PR-*/*/run.json")).parent
    assert not (run_dir / "report.html").exists()
    if as_json:
        doc = json.loads(done.stdout)
        assert doc["verdict"] == "pass" and doc["report"] is None
        assert any(w.startswith("report not written") for w in doc["warnings"])
    else:
        assert "PASS" in done.stdout
        assert not any(line.startswith("report ") for line in done.stdout.splitlines())
        assert "no report: report not written" in done.stdout
        assert "drawn at the next start" in done.stdout
    # the next command that takes the station lock draws it
    again = subprocess.run([*RIG, "run", "identify", "--sim", "--json", "--station",
                            str(toml(tmp_path))], cwd=tmp_path, capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "was drawn by rig identify" in again.stderr
    assert (run_dir / "report.html").exists()
