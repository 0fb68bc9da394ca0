"""Issue 29.5: a signal at any moment of a `rig` command gives exit code 4 and, with
``--json``, one answer — while rig itself loads, while the command loads, while it reads
its config, while a command works — and a signal during the write step is recorded and
ends the run ``aborted`` with the write completed.

The signals are real and sent by the process to itself (``os.kill``) at an exact point:
when a given module is first imported (a finder on ``sys.meta_path`` trips on its name),
so nothing here depends on how fast the host is."""

import importlib
import json
import signal
import subprocess
import sys

import pytest

from rig import interrupts, reasons
from rig.cli.run import cancel_on_signals
from rig.probe.driver import ProbeDriver
from tests.rig.test_reliability import eol, on_disk, station

# runs rig as its console script does, with a real signal sent when MODULE is imported
TRIP = """
import importlib.abc, json, os, signal, sys

class Trip(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == MODULE:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), SIGNUM)
        return None

sys.meta_path.insert(0, Trip())
sys.argv = ["rig", *ARGS]
from rig.__main__ import main
sys.exit(main())
"""


def rig_tripped(tmp_path, module, signum, *args):
    script = f"MODULE = {module!r}\nSIGNUM = {int(signum)}\nARGS = {list(args)!r}\n" + TRIP
    return subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)


def toml(tmp_path):
    path = tmp_path / "station.toml"
    path.write_text(f'records_dir = "{tmp_path / "records"}"\n[sim]\ntime_scale = 0\n')
    return str(path)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("module", [
    "rig.cli",  # rig itself loads
    "procedures",  # the command loads (its numerics, its device stacks)
    "tomllib",  # it reads its config
])
def test_a_signal_while_rig_eol_starts_is_answered_exit_4_and_nothing_is_done(
        tmp_path, module, signum):
    done = rig_tripped(tmp_path, module, signum, "eol", "--sim", "--json",
                       "--station", toml(tmp_path))
    assert done.returncode == 4, (done.returncode, done.stderr[-2000:])
    assert "Traceback" not in done.stderr
    doc = json.loads(done.stdout)  # exactly one JSON answer
    assert doc["verdict"] == "aborted" and doc["exit_code"] == 4
    assert doc["coefficients_written"] is False
    name = signal.Signals(signum).name
    if doc["run_id"] is None:  # before the run began: nothing was done
        assert name in doc["error"] and "nothing was done" in doc["error"]
        assert not list((tmp_path / "records").glob("*/*/run.json"))
    else:  # the run's own handler had it: the run began and was recorded as aborted
        record = json.loads(next((tmp_path / "records").glob("*/*/run.json")).read_text())
        assert record["status"] == "aborted" and record["run_id"] == doc["run_id"]


def test_a_signal_while_a_light_command_works_is_answered_too(tmp_path):
    done = rig_tripped(tmp_path, "sqlite3", signal.SIGTERM, "runs", "list", "--json",
                       "--station", toml(tmp_path))
    assert done.returncode == 4 and "Traceback" not in done.stderr, done.stderr[-2000:]
    doc = json.loads(done.stdout)
    assert doc["exit_code"] == 4 and doc["interrupted_by"] == "SIGTERM"
    assert "error: interrupted by SIGTERM" in done.stderr


def test_a_signal_after_the_answer_changes_nothing(capsys):
    """Once the outcome is out (``interrupts.answered``: the JSON answer, a run's verdict),
    a signal neither interrupts nor changes the answer or the exit code."""
    usual = {s: signal.getsignal(s) for s in interrupts.SIGNALS}
    try:
        interrupts.install()
        with pytest.raises(KeyboardInterrupt, match="interrupted by SIGTERM"):
            signal.raise_signal(signal.SIGTERM)
        interrupts.answered()
        signal.raise_signal(signal.SIGTERM)  # nothing happens
        signal.raise_signal(signal.SIGINT)
        assert interrupts.answer(["eol", "--json"]) == 4  # and no second answer is given
        assert capsys.readouterr().out == ""
    finally:
        for s, handler in usual.items():
            signal.signal(s, handler)


def test_a_second_signal_while_the_first_interrupt_unwinds_cuts_nothing(capsys):
    """A double Ctrl-C while rig loads: the second signal comes while the first interrupt
    is still on its way to ``answer`` (the fault campaign caught one in an import, with a
    traceback and no answer). It is the same interrupt: one answer, naming the first."""
    usual = {s: signal.getsignal(s) for s in interrupts.SIGNALS}
    try:
        interrupts.install()
        with pytest.raises(KeyboardInterrupt, match="interrupted by SIGINT"):
            try:
                signal.raise_signal(signal.SIGINT)
            finally:  # a handler on the way up (closing what was opened) …
                signal.raise_signal(signal.SIGTERM)  # … is not cut short
                signal.raise_signal(signal.SIGINT)
        assert interrupts.answer(["eol", "--json"]) == 4
        assert json.loads(capsys.readouterr().out)["error"].startswith(
            "interrupted by SIGINT before the run began")
    finally:
        for s, handler in usual.items():
            signal.signal(s, handler)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_one_signal_during_the_write_ends_the_run_aborted_with_the_write_done(
        tmp_path, monkeypatch, signum):
    real = ProbeDriver.write_calibration

    def write_signalled(self, coefficients):
        signal.raise_signal(signum)  # one: a safe abort, which the write must not leave undone
        return real(self, coefficients)

    monkeypatch.setattr(ProbeDriver, "write_calibration", write_signalled)
    with cancel_on_signals() as cancel:
        result = eol(station(tmp_path), cancel=cancel)
    record = on_disk(result)
    assert result.status == "aborted" and result.exit_code == 4, result.error
    assert record["status"] == "aborted" and record["abort"]["reason"].endswith("at the station")
    assert record["summary"]["coefficients_written"] is True
    assert record["steps"][-1]["name"] == "write"
    assert record["steps"][-1]["data"]["eeprom"] == "written"
    assert "holds this run's new calibration" in reasons.instruction(record)


def test_an_abort_asked_before_the_eeprom_write_writes_nothing(tmp_path, monkeypatch):
    write_step = importlib.import_module("procedures.write")  # the module, not its function
    capture = ProbeDriver.capture

    def sanity_signalled(self, n):  # the sanity reading just before the write
        if n == write_step.SANITY_SAMPLES:
            signal.raise_signal(signal.SIGTERM)
        return capture(self, n)

    monkeypatch.setattr(ProbeDriver, "capture", sanity_signalled)
    with cancel_on_signals() as cancel:
        result = eol(station(tmp_path), cancel=cancel)
    record = on_disk(result)
    assert result.status == "aborted" and record["summary"]["coefficients_written"] is False
    assert record["summary"]["probe_calibration"] == "untouched"
    assert record["steps"][-1]["name"] == "write" and record["steps"][-1]["status"] == "aborted"
