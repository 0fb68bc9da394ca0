"""A smoke test of the fault campaign (`python -m rig.bench.campaign`, a benchmark): it runs,
checks and reports — here two short runs: one killed with SIGKILL, one that refuses the
probe in the fixture (and so first reconciles the killed one)."""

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
