"""Issue 20: the operator is never told a wrong thing, a full disk or a broken index file
never loses an outcome.

The full disk is the project's own: ``[sim.records]`` puts a disk that fills under the
records' atomic writes and appends (``rig.files.consume``), so a save fails with
ENOSPC where a real disk would; the signals are real (``signal.raise_signal``)."""

import json
import signal
import sqlite3

import pytest

import procedures
from rig import config as station_config
from rig import files, reasons
from rig.cli.run import cancel_on_signals
from rig.errors import BadInput
from rig.probe.driver import ProbeDriver
from rig.records import RecordStore, reconcile
from rig.records.journal import Journal
from rig.records.outbox import Outbox
from rig.runner import RunOptions

pytestmark = pytest.mark.long(20)  # wall seconds of a worker: handed out first


@pytest.fixture(autouse=True)
def real_disk():
    yield
    files.simulate_disk(None)
    files.simulate_clock_step(0)


# the simulated devices answer over real stacks whose timeouts are wall time: generous
# ones, so that a loaded machine makes no device error of what these tests look at
PATIENT = ("[stand]\ntimeout_s = 10\n[probe.can]\nsdo_timeout_s = 10\n"
           "heartbeat_timeout_s = 30\n")


def station(tmp_path, extra=""):
    text = f'records_dir = "{tmp_path / "records"}"\n{PATIENT}[sim]\ntime_scale = 0\n{extra}'
    return station_config.loads(text, "station.toml")


def eol(config, **kwargs):
    return procedures.execute(RunOptions("eol"), config, sim=True, **kwargs)


def on_disk(result):
    return json.loads((result.run_dir / "run.json").read_text())


# ------------------------------------------------------------------ 1: the truth about the probe

def test_two_sigterms_during_the_write_say_the_probe_holds_the_new_calibration(
        tmp_path, monkeypatch):
    real = ProbeDriver.write_calibration

    def interrupted_write(self, coefficients):
        signal.raise_signal(signal.SIGTERM)  # the first asks for a safe abort
        signal.raise_signal(signal.SIGTERM)  # the second waits for the write to end
        return real(self, coefficients)

    monkeypatch.setattr(ProbeDriver, "write_calibration", interrupted_write)
    with cancel_on_signals() as cancel:
        result = eol(station(tmp_path), cancel=cancel)
    record = on_disk(result)
    assert result.status == "aborted" and record["status"] == "aborted", result.error
    assert record["summary"]["coefficients_written"] is True
    assert record["summary"]["probe_calibration"] == "written"
    words = reasons.instruction(record)
    assert "holds this run's new calibration" in words and "nothing was written" not in words
    assert f"0x{record['summary']['coefficients_crc']:08X}" in words
    assert "SIGTERM" in record["error"]["message"] and "Ctrl-C" not in record["error"]["message"]
    assert record["steps"][-1]["data"]["eeprom"] == "written"


def test_a_first_signal_names_itself_in_the_abort(tmp_path):
    from rig.runner import Cancel

    cancel = Cancel()
    cancel.request("system", "SIGTERM at the station")
    result = eol(station(tmp_path), cancel=cancel)
    assert result.status == "aborted" and result.error == "run aborted: SIGTERM at the station"
    assert reasons.instruction(result.record) == \
        "nothing was written to the probe: start again when ready"


@pytest.mark.parametrize(("data", "state"), [
    ({"eeprom": "writing"}, "unknown"),
    ({"eeprom": "restored", "rollback": {"ok": True, "changed": True}}, "restored"),
    ({"eeprom": "unknown", "rollback": {"ok": False, "changed": True}}, "unknown"),
    ({"eeprom": "untouched"}, "untouched"),
])
def test_what_the_probe_holds_comes_from_the_write_steps_own_account(data, state):
    for status in ("error", "aborted", "interrupted"):
        record = {"status": status, "summary": {"coefficients_written": False},
                  "error": {"type": "WriteBackError", "message": "x", "exit_code": 3},
                  "steps": [{"name": "write", "status": status, "data": data}]}
        assert reasons.probe_state(record) == state
        words = reasons.instruction(record)
        if state == "unknown":
            assert "not known" in words and "rig run identify" in words
        elif state == "restored":
            assert "previous calibration was put back" in words
        else:
            assert "new calibration" not in words and "not known" not in words


# ------------------------------------------------------------------ 2: a full disk

def test_a_full_disk_before_the_run_is_refused_naming_the_directory(tmp_path):
    config = station(tmp_path, "[sim.records]\nfree_mb = 1\n")
    with pytest.raises(BadInput, match="not enough room") as caught:
        eol(config)
    assert str(tmp_path / "records") in str(caught.value) and caught.value.exit_code == 2
    assert not list((tmp_path / "records").glob("*/*/run.json"))  # nothing was done


@pytest.mark.parametrize("full_at", [
    "identify", "capture", "fit:end", "verify", "write", "write:end",
])
def test_a_disk_that_fills_at_any_step_ends_the_run_as_an_error_and_keeps_its_outcome(
        tmp_path, full_at):
    config = station(tmp_path, f'[sim.records]\nfull_at = "{full_at}"\n')
    result = eol(config)
    assert result.status == "error" and result.exit_code == 3
    assert "could not be saved" in result.error, result.error
    record = result.record
    assert "traceback" not in record
    assert "could not be saved" in record["error"]["message"]
    assert "No space left on device" in record["error"]["message"]
    written = full_at == "write:end"
    assert record["summary"]["probe_calibration"] == ("written" if written else "untouched")
    words = reasons.instruction(record)
    assert ("holds this run's new calibration" in words) == written
    # the record the disk did not take is in the journal, and the next start writes it
    kept = Journal(tmp_path / "records").read()
    assert kept is not None and kept["run_id"] == result.run_id and kept["status"] == "error"
    files.simulate_disk(None)  # room again
    store = RecordStore(tmp_path / "records")
    found = reconcile(store, by="the next start")
    assert any("kept in the journal" in line for line in found.notes())
    saved = on_disk(result)
    assert saved["status"] == "error"
    assert saved["summary"]["outcome_before_save_failed"] in ("pass", "error")
    assert saved["summary"]["probe_calibration"] == record["summary"]["probe_calibration"]
    assert store.list()[0].status == "error"
    assert Journal(tmp_path / "records").read() is None


def test_the_cli_gives_exit_3_and_the_outcome_never_a_traceback(tmp_path):
    """The CLI's answer, in-process (tests.helpers.cli: an exception it let through
    fails there); the real binary's exit 3 on a full disk: tests/rig/test_full_disk.py."""
    from tests.helpers import cli

    toml = tmp_path / "station.toml"
    toml.write_text(f'records_dir = "{tmp_path / "records"}"\n{PATIENT}[sim]\ntime_scale = 0\n'
                    '[sim.records]\nfull_at = "write:end"\n')
    out = cli("eol", "--sim", "--station", toml, "--json")
    assert out.exit_code == 3 and "Traceback" not in out.stderr
    doc = json.loads(out.stdout)
    assert doc["verdict"] == "error" and doc["coefficients_written"] is True
    assert doc["probe_calibration"] == "written" and "new calibration" in doc["instruction"]


# ------------------------------------------------------------------ 4: index files are caches

@pytest.fixture(scope="module")
def one_pass(tmp_path_factory):
    """Records of one passed EOL, for tests that damage a copy of them."""
    made = tmp_path_factory.mktemp("one-pass")
    first = eol(station(made))
    assert first.status == "pass"
    return made / "records", first.run_id, first.record["revision"]


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_a_damaged_index_and_outbox_are_set_aside_and_rebuilt(tmp_path, one_pass, damage):
    from tests.shared_runs import copy_records

    records, run_id, revision = one_pass
    root = copy_records(records, tmp_path / "records")  # each damage its own copy
    outbox = Outbox(root)
    outbox.done({run_id: revision})  # the central store has it
    outbox._local.con.close()  # as the process that wrote it would, at its exit
    for name in ("runs.db", "outbox.db"):
        path = root / name
        if damage == "garbage":
            path.write_bytes(b"this is not a database" * 100)
        else:
            data = path.read_bytes()
            path.write_bytes(data[: len(data) // 3])
    store = RecordStore(root, Outbox(root))
    found = reconcile(store, by="rig eol")
    notes = "\n".join(found.notes())
    assert "runs.db could not be read" in notes and "outbox.db could not be read" in notes
    assert len(list(root.glob("runs.db.damaged-*"))) == 1
    assert len(list(root.glob("outbox.db.damaged-*"))) == 1
    assert [r.run_id for r in store.list()] == [run_id]  # rebuilt from run.json
    # the run the store had is owed again (its upsert is idempotent)
    assert [e.run_id for e in store.outbox.pending(10)] == [run_id]
    with sqlite3.connect(root / "runs.db") as con:
        assert con.execute("PRAGMA quick_check").fetchone() == ("ok",)


# ------------------------------------------------------------------ 7: the lock per device, the 422

def test_two_configs_with_other_records_dirs_cannot_drive_one_bench(tmp_path):
    from rig.station import StationBusy, station_lock

    one = station_config.loads(f'records_dir = "{tmp_path / "a"}"\n')
    other = station_config.loads(f'records_dir = "{tmp_path / "b"}"\n[stand]\nport = 502\n')
    elsewhere = station_config.loads(f'records_dir = "{tmp_path / "c"}"\n[stand]\nport = 5020\n'
                                     '[probe.can]\nchannel = "can1"\n')
    with station_lock(one, "rig serve"):
        with (
            pytest.raises(StationBusy, match=r"stand at 127\.0\.0\.1:502 is in use by rig serve"),
            station_lock(other, "rig eol"),
        ):
            pass
        with station_lock(elsewhere, "rig eol"):  # another bench: its own devices
            pass
        with station_lock(other, "rig eol", devices=False):  # a simulated bench of its own
            pass
    with station_lock(other, "rig eol"):  # released with the first
        pass


def test_a_bad_since_is_refused_with_a_clipped_echo():
    from rig.records.stats import since_text

    with pytest.raises(BadInput) as caught:
        since_text("x" * 100_000)
    assert len(str(caught.value)) < 200 and "100000 characters" in str(caught.value)


# ------------------------------------------------------------------ 5: time

def test_a_clock_that_steps_back_swaps_no_runs_and_is_a_warning(tmp_path):
    from rig.records import stats

    fail = eol(station(tmp_path, "[limits]\ninclination_deg = 0.0005\n"))
    assert fail.status == "fail"
    # the rework, on a station whose clock stepped back a day
    rework = eol(station(tmp_path, "[sim.records]\nclock_step_s = -86400\n"))
    assert rework.status == "pass"
    assert rework.record["started_at"] < fail.record["started_at"]  # the clock says before
    assert rework.record["sequence"] == fail.record["sequence"] + 1
    assert any("clock stepped back" in w for w in on_disk(rework)["warnings"])
    store = RecordStore(tmp_path / "records")
    assert [r.run_id for r in store.list()] == [rework.run_id, fail.run_id]
    assert [r.sequence for r in store.list()] == [2, 1]
    result = stats.compute(store.eol_points())
    assert result.yields.first_pass_yield == 0.0 and result.yields.final_yield == 1.0
    chart = result.max_errors[0].chart
    assert list(chart.run_ids) == [fail.run_id, rework.run_id]
    # the count survives a lost sequence file and a rebuilt index
    (tmp_path / "records" / "sequence").unlink()
    store.reindex()
    assert store.next_sequence("2026-01-01T00:00:00.000Z")[0] == 3
