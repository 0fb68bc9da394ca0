"""A smoke test of the fault campaign (`python -m rig.bench.campaign`, a benchmark): it runs,
checks and reports — here two short runs: one killed with SIGKILL, one that refuses the
probe in the fixture (and so first reconciles the killed one)."""

import subprocess
import sys

import pytest

from rig.bench.campaign import Campaign, Scenario, _rig_handles_signals, report

pytestmark = pytest.mark.long(75)  # wall seconds of a worker: handed out first


def test_the_campaign_runs_checks_and_reports(tmp_path, capsys):
    campaign = Campaign(tmp_path, seed=0)
    campaign.run(0, Scenario("kill", "SIGKILL", action="kill", delay_s=2.0), "PR-000123")
    campaign.run(1, Scenario("operator", "wrong probe", args=["--serial", "PR-999999"]),
                 "PR-000123")
    assert campaign.violations == []
    assert campaign.checked == 2 and campaign.outcomes["error"] == 1
    assert campaign.tally["EEPROM images checked"] == 2
    report(campaign, type("Args", (), {"seed": 0})(), 1.0)
    shown = capsys.readouterr().out
    assert "2 runs checked" in shown and "violations: 0" in shown


def test_a_signal_waits_for_rig_s_own_handlers_not_python_s():
    """Python catches SIGINT from its own start-up (its KeyboardInterrupt), long before
    rig's first line has run; rig's first lines catch SIGTERM too, and only that tells the
    campaign rig's handlers are in place (a SIGINT sent before then is Python's)."""
    waiting = "import sys; print(flush=True); sys.stdin.read()"
    for code, rig_s in ((waiting, False), ("import rig.__main__; " + waiting, True)):
        proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        try:
            proc.stdout.readline()  # past the imports: the handlers are what they will be
            assert _rig_handles_signals(proc.pid) is rig_s, code
        finally:
            proc.communicate("")


@pytest.mark.timeout(900)  # four EOLs of their own, each a process: minutes on a busy CI
def test_the_campaign_checks_full_disks_damaged_indexes_and_clock_steps(tmp_path):
    """Issue 20's faults: a disk full from the first save (the outcome kept in the journal
    and written as the record by the next run), a damaged runs.db and sequence file, a
    clock stepped forward an hour and then back a day. The run whose record waited in the
    journal started before the hour-ahead run: its record, once written, must say so, and
    the run after it is judged against it, not against the run before."""
    campaign = Campaign(tmp_path, seed=0)
    campaign.run(0, Scenario("clock", "clock +3600 s",
                             toml={"sim.records": {"clock_step_s": 3600.0}}), "PR-000123")
    campaign.run(1, Scenario("disk", "full at identify",
                             toml={"sim.records": {"full_at": "identify"}}), "PR-000123")
    assert campaign.journaled and campaign.tally["failed saves kept in the journal"] == 1
    assert len(campaign.unsequenced) == 1  # no run.json yet: its journal holds the record
    campaign.run(2, Scenario("index", "runs.db and sequence garbage",
                             damage="runs.db and sequence garbage"), "PR-000123")
    assert campaign.tally["journals written as records"] == 1
    assert campaign.unsequenced == [] and campaign.tally["clock steps back seen"] == 1
    campaign.run(3, Scenario("clock", "clock -86400 s",
                             toml={"sim.records": {"clock_step_s": -86400.0}}), "PR-000123")
    assert campaign.violations == []
    assert campaign.tally["clock steps back seen"] == 2
    assert campaign.tally["answers checked against the EEPROM"] == 4
    assert campaign.tally["sequence numbers checked"] == 4


@pytest.mark.timeout(1200)  # five EOLs and a daemon of their own, each a process
def test_the_campaign_checks_kills_inside_the_write_full_reports_start_up_and_the_daemon(
        tmp_path):
    """Issue 29's faults: a SIGKILL just after the new block was activated (the next start
    reads the probe and the record must say it holds this run's block), a disk that
    refuses the report (the answer says null, the next start draws it), a SIGTERM during
    start-up, and rig serve at a 1,024-file limit among clients that connect and hold."""
    campaign = Campaign(tmp_path, seed=0)
    campaign.run(0, Scenario("write-kill", "SIGKILL activated", kill_at="activated"),
                 "PR-000123")
    assert campaign.outcomes["killed"] == 1 and campaign.follow == "PR-000123"
    campaign.run(1, Scenario("clean", "clean"))  # the same probe, back in the fixture
    assert campaign.tally["killed writes whose block was active"] == 1
    campaign.run(2, Scenario("disk", "full at the report",
                             toml={"sim.records": {"full_at": "report"}}), "PR-000124")
    assert campaign.tally["reports the disk refused"] == 1
    campaign.run(3, Scenario("startup", "sigterm during start-up", action="sigterm",
                             delay_s=0.5), "PR-000124")
    campaign.run(4, Scenario("daemon", "rig serve, 300 clients holding", holders=300),
                 "PR-000123")
    assert campaign.tally["owed reports drawn by the next start"] == 1
    assert campaign.tally["daemon runs among clients that hold"] == 1
    assert campaign.violations == []
    assert campaign.outcomes["aborted"] == 1
