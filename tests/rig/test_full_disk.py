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
from pathlib import Path

import pytest

from rig import config, files
from rig.records import RecordStore, reconcile
from tests.helpers import cli
from tests.rig.test_reliability import PATIENT, eol
from tests.shared_runs import copy_records, moved, own_environment

pytestmark = pytest.mark.long(20)  # wall seconds of a worker: handed out first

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


FULL_AT_REPORT = '[sim.records]\nfull_at = "report"\n'


@pytest.fixture(scope="module")
def refused_report(tmp_path_factory):
    """`rig eol --sim --json` (the CLI, in-process: its answer is what is looked at; a real
    `rig eol` meets this disk in the fault campaign's test, tests/rig/test_sim_campaign.py)
    on a disk that refuses the report: its records directory and its answer. The tests
    that draw the report each work on a copy."""
    root = tmp_path_factory.mktemp("report-refused")
    with own_environment(root), pytest.MonkeyPatch.context() as here:
        here.chdir(root)
        done = cli("eol", "--sim", "--station", toml(root, FULL_AT_REPORT), "--json")
    files.simulate_disk(None)
    return root / "records", done


def test_a_report_the_disk_refused_is_owed_not_printed_and_drawn_at_the_next_start(
        tmp_path, refused_report):
    records, done = refused_report
    doc = json.loads(done.stdout)
    root = copy_records(records, tmp_path / "records")
    run_dir = moved(Path(doc["run_dir"]), records, root)
    assert doc["verdict"] == "pass" and done.exit_code == 0  # the unit passed
    assert not (run_dir / "report.html").exists()
    record = json.loads((run_dir / "run.json").read_text())
    assert record["report"] is None
    assert any(w.startswith("report not written") and "No space left on device" in w
               for w in record["warnings"])
    store = RecordStore(root)
    assert store.owed_reports() == [run_dir]
    assert store.list()[0].report is None

    files.simulate_disk(None)  # room again: the next start draws it
    found = reconcile(store, by="the next start")
    assert any("its report, which could not be written when it ended, was drawn by the "
               "next start" in line for line in found.notes())
    page = (run_dir / "report.html").read_text()
    assert doc["run_id"] in page and "PASS" in page
    assert json.loads((run_dir / "run.json").read_text())["report"] == "report.html"
    assert store.owed_reports() == [] and store.list()[0].report == "report.html"
    assert reconcile(store, by="again").notes() == []  # drawn once


@pytest.mark.parametrize("as_json", [True, False])
def test_the_cli_never_prints_a_report_path_that_does_not_exist(tmp_path, monkeypatch,
                                                                 refused_report, as_json):
    monkeypatch.chdir(tmp_path)
    if as_json:  # the module's run, on a copy of its records (this test draws the report)
        records, done = refused_report
        copy_records(records, tmp_path / "records")
    else:  # in-process too (see refused_report)
        done = cli("eol", "--sim", "--station", toml(tmp_path, FULL_AT_REPORT))
    assert done.exit_code == 0 and "Traceback" not in done.stderr, done.stderr[-2000:]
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
    again = cli("run", "identify", "--sim", "--json", "--station", toml(tmp_path))
    assert again.exit_code == 0, again.stderr[-2000:]
    assert "was drawn by rig identify" in again.stderr
    assert (run_dir / "report.html").exists()


# ------------------------------------------------------------------ 4: a real full disk


def on_a_tmpfs(records, size_kb, command, *, copy_from=None, fill=True):
    """``command`` run with ``records`` a tmpfs of ``size_kb`` KiB of its own (a mount
    namespace: nothing outside it sees the mount), holding a copy of ``copy_from`` and,
    with ``fill``, filled to the last block."""
    records.mkdir(parents=True, exist_ok=True)
    script = f"mount -t tmpfs -o size={size_kb}k tmpfs '{records}'"
    if copy_from is not None:
        script += f" && cp -a '{copy_from}'/. '{records}'/"
    if fill:
        script += f" && (dd if=/dev/zero of='{records}/filler' bs=4k 2>/dev/null; true)"
    return ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
            script + ' && exec "$@"', "sh", *command]


def station_at(tmp_path, records, extra=""):
    path = tmp_path / f"station-{records.name}.toml"
    path.write_text(f'records_dir = "{records}"\n{PATIENT}[sim]\ntime_scale = 0\n{extra}')
    return str(path)


@pytest.fixture(scope="module")
def a_run(tmp_path_factory):
    """A records directory with one passed EOL in it (run in-process: what is tested is
    the commands run on a copy of it)."""
    root = tmp_path_factory.mktemp("one-run")
    src = root / "records"
    result = eol(config.load(Path(station_at(root, src))))
    assert result.status == "pass", result.error
    return src, result.run_id


@pytest.mark.parametrize("size_kb", [200, 400])
def test_rig_eol_on_a_tiny_disk_exits_3_naming_the_records_never_a_traceback(tmp_path, size_kb):
    records = tmp_path / "records"
    station = station_at(tmp_path, records, "[records]\nmin_free_mb = 0\nmin_free_inodes = 0\n")
    done = subprocess.run(on_a_tmpfs(records, size_kb, [*RIG, "eol", "--sim", "--json",
                                                        "--station", station], fill=False),
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 3 and "Traceback" not in done.stderr, done.stderr[-3000:]
    doc = json.loads(done.stdout)
    assert doc["verdict"] == "error" and doc["exit_code"] == 3
    assert (str(records) in doc["error"] and "No space left" in doc["error"] + \
        " ".join(doc.get("warnings") or [])) or "disk is full" in doc["error"]
    assert doc["coefficients_written"] is False


def test_rig_runs_list_on_a_full_disk_that_must_rebuild_its_index_reads_read_only(
        tmp_path, a_run):
    src, run_id = a_run
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-a", str(src), str(copy)], check=True)
    (copy / "runs.db").unlink()  # it must be rebuilt, and the disk cannot take it
    records = tmp_path / "records"
    station = station_at(tmp_path, records)
    for args in (["runs", "list", "--json"], ["runs", "show", run_id, "--json"]):
        done = subprocess.run(on_a_tmpfs(records, 2048, [*RIG, *args, "--station", station],
                                         copy_from=copy),
                              cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr[-3000:]
        doc = json.loads(done.stdout)
        assert (doc[0] if isinstance(doc, list) else doc)["run_id"] == run_id
        assert "cannot be written" in done.stderr and "read-only" in done.stderr


def test_rig_serve_on_a_full_disk_stays_up_says_full_and_refuses_starts(tmp_path, a_run):
    import signal
    import urllib.error
    import urllib.request

    src, _ = a_run
    records = tmp_path / "records"
    station = station_at(tmp_path, records)
    err = (tmp_path / "serve.log").open("w")
    proc = subprocess.Popen(
        on_a_tmpfs(records, 2048, [*RIG, "serve", "--sim", "--port", "0", "--station", station],
                   copy_from=src), cwd=tmp_path, stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        url = proc.stdout.readline().split("listening on ")[1].strip()

        def ask(method, path, body=None):
            req = urllib.request.Request(
                url + path, method=method, headers={"Content-Type": "application/json"},
                data=None if body is None else json.dumps(body).encode())
            try:
                with urllib.request.urlopen(req, timeout=60) as answer:
                    return answer.status, answer.read().decode()
            except urllib.error.HTTPError as exc:
                return exc.code, exc.read().decode()

        status = json.loads(ask("GET", "api/status")[1])
        assert status["records"] == "full" and status["records_disk"]["free_mb"] < 1
        assert "rig_records_full 1.0" in ask("GET", "metrics")[1]
        assert ask("POST", "api/sim/probe", {"action": "insert"})[0] == 200
        code, body = ask("POST", "api/runs", {"procedure": "identify"})
        assert code == 503 and "records disk is full" in body
        assert ask("GET", "api/runs")[0] == 200  # reading goes on
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(120)
        err.close()
    log = (tmp_path / "serve.log").read_text()
    assert code == 0 and "Traceback" not in log, log[-3000:]


@pytest.mark.parametrize("failure", [
    OSError(28, "No space left on device", "/var/lib/rig/out.csv"),
    OSError(30, "Read-only file system", "/var/lib/rig/out.csv"),
    __import__("sqlite3").OperationalError("database or disk is full"),
])
def test_a_write_no_command_caught_exits_3_saying_so_never_a_traceback(monkeypatch, failure):
    """The last net under every command: a write a full (read-only, failing) disk refused
    where nothing caught it ends with exit 3 and one line saying what."""
    from typer.testing import CliRunner

    import procedures
    from rig.cli import app

    class Failing(dict):
        def values(self):
            raise failure

    monkeypatch.setattr(procedures, "PROCEDURES", Failing(procedures.PROCEDURES))
    r = CliRunner().invoke(app, ["procedures", "--json"])
    assert r.exit_code == 3 and not isinstance(r.exception, OSError | ValueError), r.output
    assert "Traceback" not in r.output
    assert "the disk is full, read-only or failing" in r.output
    if isinstance(failure, OSError):
        assert failure.filename in r.output


def test_any_other_exception_keeps_its_traceback(monkeypatch):
    from typer.testing import CliRunner

    import procedures
    from rig.cli import app

    class Failing(dict):
        def values(self):
            raise ValueError("a bug")

    monkeypatch.setattr(procedures, "PROCEDURES", Failing(procedures.PROCEDURES))
    r = CliRunner().invoke(app, ["procedures", "--json"])
    assert isinstance(r.exception, ValueError)  # a bug is not dressed up as a disk problem
