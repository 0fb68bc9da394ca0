"""The operator page in a real headless browser when things go wrong: an unqualified station
qualified from the page, an emergency stop and the way back, a unit failed for rework, a
probe that misapplies its calibration."""

import re

import pytest
from playwright.sync_api import expect

from rig import config as station_config
from rig.records import RecordStore
from tests.rig.page_daemon import ServedDaemon, insert_probe, ready_page

pytestmark = pytest.mark.long(45)  # wall seconds of a worker: handed out first


@pytest.fixture
def unqualified_daemon(tmp_path):
    # 50 samples a pose and 2 revisits a half, not 200 and 6: the page's flow is what is
    # tested here (the banner, the turn asked and answered, PASS, the station qualified);
    # the qualification still passes its default limits (half the run's CPU)
    qualification = ('[qualification]\nmaster_serial = "PR-000900"\nsamples_per_pose = 50\n'
                     "revisits = 2\n")
    with ServedDaemon(tmp_path, qualification) as d:
        yield d


def test_an_unqualified_station_says_so_and_is_qualified_from_the_page(unqualified_daemon, browser):
    daemon = unqualified_daemon
    page = browser.new_page()
    page.goto(daemon.url)
    banner = page.locator("#qualification")
    expect(banner).to_contain_text("NOT QUALIFIED: the EOL is refused", timeout=15_000)
    expect(banner).to_have_class(re.compile(r"\brefused\b"))
    page.fill("#sim-serial", "PR-000900")  # the station's master probe
    insert_probe(page)
    expect(page.locator("#qualify")).to_be_enabled()
    page.click("#qualify")
    # half-way the operator turns the master in its seat and says so on the page
    expect(page.locator("#prompt-message")).to_contain_text("180°", timeout=60_000)
    page.locator("#prompt-choices button", has_text="turned").click()
    expect(page.locator("#state")).to_have_text("PASS", timeout=120_000)
    expect(banner).to_contain_text("station qualified", timeout=15_000)
    expect(banner).to_have_class(re.compile(r"\bok\b"))
    config = station_config.load(daemon.station)
    (run,) = RecordStore(config.records_dir).list()
    assert (run.procedure, run.serial, run.status) == ("qualify", "PR-000900", "pass")
    states = list((config.records_dir / "qualification").glob("*.json"))
    assert [p.stem for p in states] == [run.run_id]


@pytest.fixture
def estop_daemon(tmp_path):
    with ServedDaemon(tmp_path, "[sim.stand.faults]\nestop_on_move = 3\n") as d:
        yield d


def test_an_emergency_stop_is_an_error_in_its_own_colour_and_the_way_back(estop_daemon, browser):
    daemon = estop_daemon
    page = ready_page(browser, daemon)
    page.click("#start")
    expect(page.locator("#state")).to_have_text("ERROR", timeout=60_000)
    # not FAIL's words nor its red: the station's problem, and what to do first
    expect(page.locator("#detail")).to_contain_text("a station problem, not the unit's")
    expect(page.locator("#reason")).to_contain_text("emergency stop")
    expect(page.locator("#instruction")).to_contain_text(
        re.compile(r"^release the emergency stop"))
    panel = page.locator("#panel")
    expect(panel).to_have_css("background-color", "rgb(106, 27, 154)")
    expect(page.locator("#runs tr").first.locator(".v-error")).to_have_css(
        "color", "rgb(106, 27, 154)")
    assert page.locator("body").get_attribute("data-end-sound") == "verdict:error"
    # the e-stop is still latched: Start waits (and says why), whatever the verdict
    expect(page.locator("#start")).to_have_text("Start again")
    expect(page.locator("#start")).to_be_disabled(timeout=15_000)
    expect(page.locator("#qualify")).to_be_disabled()
    expect(page.locator("#instruction")).to_contain_text("release the emergency stop")
    expect(page.locator("#runs tr")).to_have_count(1)  # no second ERROR at once
    # the next probe: the idle screen says the stand must be reset, not "by itself"
    page.click("#sim-remove")
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    expect(page.locator("#instruction")).to_contain_text(
        "the emergency stop is pressed: release it", timeout=15_000)
    expect(page.locator("#detail")).to_have_text("nothing starts until the stand is reset")
    page.click("#sim-insert")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
    expect(page.locator("#start")).to_be_disabled()
    expect(page.locator("#notice")).to_have_text("")


@pytest.fixture
def stuck_daemon(tmp_path):
    stuck = '[sim.probe]\nstuck_axis = "acc_y"\nstuck_counts = 1200\n'
    with ServedDaemon(tmp_path, stuck) as d:
        yield d


READ_AT_2M = re.compile(r"^(5[6-9]|[6-9][0-9])(\.[0-9]+)?px$")  # ≥ 56 px on the tablet


def test_a_unit_failed_for_rework_says_so_once_and_its_next_step_is_the_big_one(
    stuck_daemon, browser
):
    daemon = stuck_daemon
    page = ready_page(browser, daemon)
    page.click("#start")
    expect(page.locator("#state")).to_have_text("FAIL", timeout=60_000)
    # reason and instruction from one source: the calibrator's cause, one action
    expect(page.locator("#reason")).to_contain_text("is stuck")
    expect(page.locator("#reason")).to_contain_text("set the probe aside for rework")
    expect(page.locator("#instruction")).to_have_text(
        "set the probe aside for rework: a sensor axis does not respond; it keeps its "
        "previous calibration")
    assert "repair" not in page.locator("#panel").inner_text()
    # the unit goes to rework: calibrating it again is there, but not the big green one
    start = page.locator("#start")
    expect(start).to_have_text("Calibrate again anyway…")
    expect(start).to_have_class(re.compile(r"\bsecondary\b"))
    expect(start).not_to_have_css("background-color", "rgb(27, 127, 59)")
    # read at 2 m; pressed with gloves on
    for part in ("#detail", "#reason", "#instruction"):
        expect(page.locator(part)).to_have_css("font-size", READ_AT_2M)
    for control in ("#start", "#abort", "#qualify", "#who-ok", "#sim-insert",
                    "#sim-remove"):
        box = page.locator(control).bounding_box()
        assert box["height"] >= 44 and box["width"] >= 44, control
    start.click()
    expect(page.locator("#again-dialog")).to_be_visible()
    for button in page.locator("#again-dialog button").all():
        assert button.bounding_box()["height"] >= 44
    page.click("#again-dialog button[value=cancel]")


@pytest.fixture
def misapplying_daemon(tmp_path):
    with ServedDaemon(tmp_path, "[sim.probe.faults]\ncalibrated_offset_g = 0.05\n") as d:
        yield d


def test_a_probe_that_misapplies_its_calibration_is_the_unit_s_fail_not_an_error(
    misapplying_daemon, browser
):
    page = ready_page(browser, misapplying_daemon)
    page.click("#start")
    expect(page.locator("#state")).to_have_text("FAIL", timeout=60_000)
    expect(page.locator("#detail")).not_to_contain_text("a station problem")
    expect(page.locator("#reason")).to_contain_text("the probe does not apply what was written")
    expect(page.locator("#instruction")).to_have_text(
        "set the probe aside for rework: it keeps its previous calibration")
    expect(page.locator("#start")).to_have_class(re.compile(r"\bsecondary\b"))
    expect(page.locator("#runs tr").first.locator(".v-fail")).to_have_count(1)


