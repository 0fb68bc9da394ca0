"""A smoke test of the fault campaign (`python -m rig.bench.campaign`, a benchmark): it runs,
checks and reports — here two short runs: one killed with SIGKILL, one that refuses the
probe in the fixture (and so first reconciles the killed one)."""

import pytest

from rig.bench.campaign import Campaign, Scenario, report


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


@pytest.mark.timeout(900)  # three EOLs of its own, each a process: minutes on a busy CI
def test_the_campaign_checks_full_disks_damaged_indexes_and_clock_steps(tmp_path):
    """Issue 20's faults: a disk that fills after the write (the outcome kept in the journal
    and written as the record by the next run), a damaged runs.db and sequence file, a
    clock stepped back a day."""
    campaign = Campaign(tmp_path, seed=0)
    campaign.run(0, Scenario("disk", "full at write:end",
                             toml={"sim.records": {"full_at": "write:end"}}), "PR-000123")
    assert campaign.journaled and campaign.tally["failed saves kept in the journal"] == 1
    campaign.run(1, Scenario("index", "runs.db and sequence garbage",
                             damage="runs.db and sequence garbage"), "PR-000123")
    assert campaign.tally["journals written as records"] == 1
    campaign.run(2, Scenario("clock", "clock -86400 s",
                             toml={"sim.records": {"clock_step_s": -86400.0}}), "PR-000123")
    assert campaign.violations == []
    assert campaign.tally["clock steps back seen"] == 1
    assert campaign.tally["answers checked against the EEPROM"] == 3
    assert campaign.tally["sequence numbers checked"] == 3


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
