"""The operator page in a real headless browser (Debian's Chromium driven by Playwright,
never a downloaded browser) against `rig serve --sim` (a process where the test stops it
with SIGTERM, else the same server in the test's process): an EOL live to its verdict and
SIGTERM in the middle of one, a prompt answered on the page, the trends page, a
temperature calibration and a due check started from the page."""

import dataclasses
import json
import re
import signal

import pytest
from playwright.sync_api import expect

from rig import config as station_config
from rig.records import RecordStore
from rig.station import station_lock
from tests.rig.page_daemon import (
    TOKEN,
    Daemon,
    ServedDaemon,
    insert_probe,
    ready_page,
    wait_for_pose,
)

pytestmark = pytest.mark.long(45)  # wall seconds of a worker: handed out first


@pytest.fixture
def daemon(tmp_path):
    """`rig serve --sim` as a process: the test stops it with SIGTERM."""
    with Daemon(tmp_path) as d:
        yield d


@pytest.fixture
def served(tmp_path):
    with ServedDaemon(tmp_path) as d:
        yield d



def test_the_operator_page_runs_an_eol_live_to_pass_and_sigterm_aborts_a_run(
    daemon, tmp_path, browser
):
    try:
        page = browser.new_page()  # a tablet
        page.goto(daemon.url)
        expect(page.locator("#link")).to_have_text("live")
        expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
        expect(page.locator("#start")).to_be_disabled()

        # a person puts a probe in (the simulator), and gives the token once
        page.click("#sim-insert")
        expect(page.locator("#token-dialog")).to_be_visible()
        page.fill("#token", TOKEN)
        page.click("#token-ok")
        expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
        expect(page.locator("#probe")).to_have_text("PR-000123")

        page.click("#start")
        expect(page.locator("#state")).to_have_text("RUNNING", timeout=15_000)
        expect(page.locator("#detail")).to_contain_text("capture · pose", timeout=15_000)
        first = wait_for_pose(page, above=0)
        wait_for_pose(page, above=first)  # it moves by itself, live from the event stream
        expect(page.locator("#detail")).to_contain_text("left")
        expect(page.locator("#abort")).to_be_enabled()

        expect(page.locator("#state")).to_have_text("PASS", timeout=60_000)
        # the max errors against their limits, and what to do with the unit
        expect(page.locator("#detail")).to_contain_text("PR-000123 · INC ")
        expect(page.locator("#detail")).to_contain_text("/ ±0.1° · TF ")
        expect(page.locator("#instruction")).to_have_text("calibrated: remove the probe")
        # a verdict: the next probe (the big step), or this one again only when the
        # operator says so (a small grey button, and it asks first)
        expect(page.locator("#start")).to_have_text("Calibrate again anyway…")
        expect(page.locator("#start")).to_have_class(re.compile(r"\bsecondary\b"))
        page.click("#start")
        expect(page.locator("#again-dialog")).to_be_visible()
        expect(page.locator("#again-message")).to_contain_text("PR-000123 has a verdict")
        page.click("#again-dialog button[value=cancel]")
        expect(page.locator("#again-dialog")).not_to_be_visible()
        expect(page.locator("#state")).to_have_text("PASS")  # nothing started
        assert page.locator("body").get_attribute("data-end-sound") == "verdict:pass"
        expect(page.locator("#tally")).to_contain_text("today: 1 unit · 1 calibrated")
        expect(page.locator("#tally")).to_contain_text("first-pass yield 100 %")
        first_row = page.locator("#runs tr").first
        expect(first_row).to_contain_text("PASS")
        expect(first_row).to_contain_text("PR-000123")
        href = first_row.locator("a").get_attribute("href")
        run_id = re.fullmatch(r"/api/runs/(\S+)/report", href).group(1)
        report = page.request.get(daemon.url.rstrip("/") + href)
        assert report.ok and run_id in report.text()

        # the end of the shift: the probe out and in again, a second run, stopped by
        # SIGTERM part-way; the run in progress heads the results
        page.click("#sim-remove")
        expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
        page.click("#sim-insert")
        expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
        page.click("#start")
        expect(page.locator("#token-dialog")).not_to_be_visible()  # the token was kept
        expect(page.locator("#detail")).to_contain_text("capture · pose", timeout=15_000)
        expect(page.locator("#detail")).to_contain_text("step 2 of 5 · capture")
        expect(page.locator("#detail")).to_contain_text("elapsed")
        expect(page.locator("#runs tr").first).to_contain_text("RUNNING")
    finally:
        daemon.proc.send_signal(signal.SIGTERM)
    assert daemon.proc.wait(60) == 0, daemon.log.read_text()
    config = station_config.load(daemon.station)
    runs = RecordStore(config.records_dir).list()
    assert [r.status for r in runs] == ["aborted", "pass"]
    aborted = json.loads((config.records_dir / runs[0].path / "run.json").read_text())
    assert aborted["steps"][-1]["status"] == "aborted" and aborted["error"]["type"] == "Aborted"
    with station_lock(config, "rig eol"):  # the daemon released the station
        pass
    assert "aborting run" in daemon.log.read_text()


@pytest.fixture
def asking_daemon(tmp_path):
    with ServedDaemon(tmp_path, "[operator]\nconfirm_seated = true\n") as d:
        yield d


def test_a_prompt_is_answered_on_the_page_and_the_trends_page_shows(
    asking_daemon, tmp_path, browser
):
    daemon = asking_daemon
    page = ready_page(browser, daemon)
    # the operator scans a badge (the scanner types it and presses Enter)
    page.fill("#operator", "Eve Ross")
    page.press("#operator", "Enter")
    expect(page.locator("#who-name")).to_have_text("signed in: Eve Ross")
    page.click("#start")
    # the station asks before the stand moves: a dialog with big buttons
    dialog = page.locator("#prompt-dialog")
    expect(dialog).to_be_visible(timeout=15_000)
    expect(page.locator("#prompt-message")).to_contain_text("Seat the probe")
    # how long the operator has (600 s by default), counting down
    expect(page.locator("#prompt-left")).to_contain_text(
        re.compile(r"^(10:00|9:[0-5][0-9]) left to answer, then the run is aborted$"))
    button = page.locator("#prompt-choices button", has_text="seated")
    assert button.bounding_box()["height"] >= 60  # pressed with gloves on
    expect(page.locator("#prompt-text")).not_to_be_visible()  # choices, not typing
    button.click()
    expect(dialog).not_to_be_visible(timeout=15_000)
    expect(page.locator("#detail")).to_contain_text("capture · pose", timeout=15_000)
    page.click("#abort")
    expect(page.locator("#state")).to_have_text("ABORTED", timeout=30_000)

    trends = browser.new_page()
    trends.set_viewport_size({"width": 1280, "height": 900})
    trends.goto(daemon.url + "stats")
    expect(trends.locator("body")).to_contain_text("first-pass yield")
    expect(trends.locator(".tile").first).to_contain_text("units")
    config = station_config.load(daemon.station)
    run = RecordStore(config.records_dir).list()[0]
    record = json.loads((config.records_dir / run.path / "run.json").read_text())
    assert record["prompts"][0]["answer"] == "seated"
    # who ran it, answered and aborted is the person who identified at the page
    assert record["operator"] == "Eve Ross"
    assert record["prompts"][0]["by"] == "Eve Ross"
    assert record["abort"]["by"] == "Eve Ross"
    assert record["abort"]["reason"] == "aborted on the operator page"


def test_a_temperature_calibration_starts_from_the_page(served, browser):
    page = browser.new_page()
    page.goto(served.url)
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    expect(page.locator("#thermal")).to_be_disabled()
    insert_probe(page)
    page.click("#thermal")
    expect(page.locator("#state")).to_have_text("RUNNING", timeout=15_000)
    # the sweep counts no poses: the page says the probe's temperature, never "pose null"
    expect(page.locator("#detail")).to_contain_text(
        re.compile(r"^sweep -10 … 150 °C · probe -?\d+\.\d °C · "), timeout=30_000)
    expect(page.locator("#detail")).not_to_contain_text(re.compile("null|NaN"))
    expect(page.locator("#bar")).to_be_hidden()
    expect(page.locator("#runs tr").first).to_contain_text("thermal")
    page.click("#abort")
    expect(page.locator("#state")).to_have_text("ABORTED", timeout=60_000)


@pytest.fixture
def checking_daemon(tmp_path):
    from tests.rig.test_daemon_checks import _qualified

    config = station_config.loads('name = "sim-bench"\n', base_dir=tmp_path)
    _qualified(dataclasses.replace(config, records_dir=tmp_path / "records"))
    with ServedDaemon(tmp_path, '[qualification]\nmaster_serial = "PR-000900"\n'
                "[checks]\nsamples_per_pose = 20\n") as d:
        yield d


def test_a_check_due_at_the_start_is_run_from_the_page_with_the_check_standard(
        checking_daemon, browser):
    daemon = checking_daemon
    page = browser.new_page()
    page.goto(daemon.url)
    banner = page.locator("#qualification")
    expect(banner).to_contain_text("CHECK DUE: the EOL is refused", timeout=15_000)
    expect(banner).to_contain_text("rig serve started")
    expect(banner).to_have_class(re.compile(r"\brefused\b"))
    page.fill("#sim-serial", "PR-000900")  # the check standard: the master
    insert_probe(page)
    expect(page.locator("#check")).to_be_enabled()
    page.click("#check")  # the page asks for the check standard first
    expect(page.locator("#check-message")).to_contain_text(
        "Put the check standard PR-000900 in the fixture")
    page.click("#check-ok")
    expect(page.locator("#state")).to_have_text("PASS", timeout=120_000)
    expect(banner).to_contain_text("next check due after 25 more EOLs", timeout=15_000)
    expect(banner).to_have_class(re.compile(r"\bok\b"))
    config = station_config.load(daemon.station)
    (run,) = RecordStore(config.records_dir).list()
    assert (run.procedure, run.serial, run.status) == ("check", "PR-000900", "pass")
