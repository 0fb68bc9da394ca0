"""A second Ctrl-C / SIGTERM interrupts a run at once — except the EEPROM write and the
record keeping, which it waits for: the record, the index and the result then agree.

The signals are real (``signal.raise_signal`` runs the station's handler, as the kernel
would, at that very point of the run), so nothing here depends on timing."""

import json
import signal
import sqlite3

import pytest

from rig.cli.run import cancel_on_signals
from rig.clock import WallClock
from rig.config import StationConfig
from rig.interrupts import critical, interrupt, interruptible
from rig.records import RecordStore
from rig.runner import RunOptions, run


def two_signals(signum=signal.SIGTERM):
    signal.raise_signal(signum)  # the first asks for a safe abort
    signal.raise_signal(signum)  # the second would interrupt at once


def test_outside_a_critical_section_the_second_signal_interrupts_at_once():
    with cancel_on_signals() as cancel, pytest.raises(KeyboardInterrupt):
        two_signals()
    assert cancel.is_set()


def test_a_critical_section_finishes_then_the_interrupt_comes():
    done = []
    with cancel_on_signals(), pytest.raises(KeyboardInterrupt):
        with critical("writing"):
            two_signals(signal.SIGINT)
            done.append("the rest of the write")
        done.append("never: the interrupt came at the end of the section")
    assert done == ["the rest of the write"]


def test_an_interrupt_is_dropped_when_the_section_ends_the_work_anyway():
    with cancel_on_signals(), critical("recording", interrupt_after=False):
        two_signals()
    with (
        pytest.raises(KeyboardInterrupt),
        critical("recording", interrupt_after=False),
        interruptible(),
    ):
        interrupt()  # inside the procedure it interrupts at once


def _index_status(root, run_id):
    with sqlite3.connect(root / "runs.db") as con:
        return con.execute("SELECT status FROM runs WHERE run_id = ?", (run_id,)).fetchone()[0]


def _run(tmp_path, procedure, finalize=None):
    config = StationConfig(records_dir=tmp_path)
    store = RecordStore(tmp_path)
    with cancel_on_signals() as cancel:
        result = run(procedure, RunOptions("write"), config, WallClock(), store,
                     cancel=cancel, finalize=finalize)
    record = json.loads((result.run_dir / "run.json").read_text())
    return result, record


def test_signals_during_the_write_wait_until_probe_and_record_agree(tmp_path):
    def write(ctx):
        with ctx.step("write"):
            with critical("writing the calibration into the probe's EEPROM"):
                two_signals()  # 0 ms after "▶ write"
                ctx.files.record["summary"].update(coefficients_written=True,
                                                   coefficients_crc=0x1234)
            raise AssertionError("the deferred interrupt comes before this")

    result, record = _run(tmp_path, write)
    assert result.status == "aborted" and result.exit_code == 4
    assert record["status"] == "aborted" and _index_status(tmp_path, result.run_id) == "aborted"
    # the write finished and the record says so, as the probe would
    assert record["summary"]["coefficients_written"] is True
    assert record["steps"][0]["status"] == "aborted"


def test_signals_during_the_final_save_cannot_cut_it(tmp_path):
    def passes(ctx):
        with ctx.step("identify"):
            pass

    def report(ctx):  # the report is written during the final record keeping
        two_signals()

    result, record = _run(tmp_path, passes, finalize=report)
    assert result.status == "pass" and result.exit_code == 0
    assert record["status"] == "pass" and _index_status(tmp_path, result.run_id) == "pass"


def test_signals_while_the_devices_close_after_a_run_keep_its_outcome(tmp_path, monkeypatch):
    """The teardown after the run (devices closed, the simulated bench stopped) happens
    inside procedures.execute, after the record is closed: an interrupt there must not turn
    the outcome into "interrupted before the run began"."""
    from typer.testing import CliRunner

    import procedures
    from rig.cli import app

    config = StationConfig(records_dir=tmp_path)

    def execute(options, config_, **kwargs):
        def passes(ctx):
            with ctx.step("identify"):
                pass

        result = run(passes, options, config, WallClock(), RecordStore(tmp_path))
        two_signals()  # while the devices close
        return result

    monkeypatch.setattr(procedures, "execute", execute)
    r = CliRunner().invoke(app, ["eol", "--json"])
    doc = json.loads(r.stdout)
    assert r.exit_code == 0 and doc["verdict"] == "pass" and doc["run_id"] is not None
