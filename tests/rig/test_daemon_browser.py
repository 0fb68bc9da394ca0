"""The operator page in a real headless browser: Debian's Chromium driven by Playwright
(never a downloaded browser), against `rig serve --sim` started as a process on a free
loopback port — then stopped with SIGTERM in the middle of a run, as systemd would."""

import dataclasses
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from playwright.sync_api import expect

from rig import config as station_config
from rig.people import account_store
from rig.records import RecordStore
from rig.station import station_lock
from tests.helpers import ARGON2_FLOOR_TOML, poll_until

TOKEN = "browser-test-token-0123456789"
# as in test_daemon: an EOL in ~6 s of wall time at the default dry run's probe throughput
STATION_TOML = """\
records_dir = "records"
[probe]
sample_rate_hz = 50
[probe.can]
heartbeat_timeout_s = 10.0
[capture]
samples_per_pose = 50
settle_window_samples = 10
[daemon]
probe_poll_s = 0.1
sse_keepalive_s = 1.0
[sim]
time_scale = 40.0
[people]
""" + ARGON2_FLOOR_TOML


class Daemon:
    """`python -m rig serve --sim` as a child process."""

    def __init__(self, tmp_path: Path, extra: str = "", people=(), args=()) -> None:
        self.station = tmp_path / "station.toml"
        self.station.write_text(STATION_TOML + extra)
        accounts = account_store(station_config.load(self.station))
        for account, credential, roles, name, badge in people:
            accounts.add(account, credential, roles, name=name, badge=badge)
        self.log = tmp_path / "serve.log"
        self._lines: queue.Queue[str] = queue.Queue()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rig", "serve", "--sim", "--port", "0",
             "--station", str(self.station), *args],
            stdout=subprocess.PIPE, stderr=self.log.open("w"), text=True,
            env={**os.environ, "RIG_TOKEN": TOKEN}, cwd=tmp_path,
        )
        threading.Thread(target=self._read, daemon=True).start()
        self.url = self._wait_for_url()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)

    def _wait_for_url(self, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            if m := re.search(r"listening on (http://\S+)", line):
                return m.group(1)
        raise AssertionError(f"rig serve did not start:\n{self.log.read_text()}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path)
    try:
        yield d
    finally:
        d.stop()


def wait_for_pose(page, above: int, timeout_s: float = 30.0) -> int:
    """Wait until the page shows "pose k of n" with k > ``above``; returns k. (Polled from
    here: the page's Content-Security-Policy rightly forbids evaluating strings.)"""

    def pose():
        m = re.search(r"pose (\d+) of (\d+)", page.locator("#detail").inner_text())
        return int(m.group(1)) if m else 0

    return poll_until(
        pose, f"the page to show a pose above {above}", accept=lambda k: k > above,
        timeout_s=timeout_s, every_s=0.02,
    )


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
    d = Daemon(tmp_path, "[operator]\nconfirm_seated = true\n")
    try:
        yield d
    finally:
        d.stop()


def test_a_prompt_is_answered_on_the_page_and_the_trends_page_shows(
    asking_daemon, tmp_path, browser
):
    daemon = asking_daemon
    page = browser.new_page()
    page.goto(daemon.url)
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    page.click("#sim-insert")
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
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


PEOPLE = (("alee", "4711", ["operator", "quality"], "Ann Lee", "B-0042"),
          ("raj", "raj-secret", ["quality"], "Raj Patel", None))


@pytest.fixture
def signing_daemon(tmp_path):
    d = Daemon(tmp_path, "[operator]\nrequire_identity = true\n[quality]\nrequire_release = true\n",
               people=PEOPLE, args=["--auto-start"])
    try:
        yield d
    finally:
        d.stop()


def sign_in(page, badge, pin):
    # the badge scanner types the badge and presses Enter; then the PIN
    page.fill("#operator", badge)
    page.press("#operator", "Enter")
    expect(page.locator("#pin")).to_be_focused()
    page.fill("#pin", pin)
    page.press("#pin", "Enter")


def test_a_person_signs_in_to_start_and_another_signs_the_release(signing_daemon, browser):
    daemon = signing_daemon
    page = browser.new_page()
    page.goto(daemon.url)
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    # nobody signed in: the page says what it waits for, not "starts by itself"
    expect(page.locator("#detail")).to_have_text("sign in, then insert the probe")
    expect(page.locator("#who")).to_have_class(re.compile(r"\bmissing\b"))
    sign_in(page, "B-0042", "0000")
    expect(page.locator("#notice")).to_have_text("wrong name, badge or credential")
    sign_in(page, "B-0042", "4711")
    expect(page.locator("#who-name")).to_have_text("signed in: Ann Lee")
    expect(page.locator("#notice")).to_have_text("")
    # the session does what the token did: no token is asked for
    page.click("#sim-insert")
    expect(page.locator("#token-dialog")).not_to_be_visible()
    expect(page.locator("#state")).to_have_text("PASS", timeout=90_000)  # auto start
    row = page.locator("#runs tr").first
    expect(row).to_contain_text("certificate (awaiting release)")
    # the performer cannot release it; a name without its credential signs nothing
    assert row.locator("button.release").bounding_box()["height"] >= 44  # gloves
    row.locator("button.release").click()
    release = page.locator("#release-dialog")
    for button in release.locator("button").all():
        assert button.bounding_box()["height"] >= 44
    for login, credential, refusal in (("alee", "4711", "a second person"),
                                       ("raj", "Raj Patel", "wrong name")):
        page.fill("#release-by", login)
        page.fill("#release-credential", credential)
        page.fill("#release-reason", "results reviewed")
        page.click("#release-ok")
        expect(page.locator("#release-error")).to_contain_text(refusal)
        expect(page.locator("#release-progress")).to_have_text("")
    page.fill("#release-by", "raj")
    page.fill("#release-credential", "raj-secret")
    page.click("#release-ok")
    expect(page.locator("#release-progress")).to_contain_text(
        re.compile(r"^released: signed by Raj Patel \(raj\) at "), timeout=60_000)
    expect(page.locator("#release-error")).to_have_text("")
    expect(page.locator("#release-ok")).to_be_hidden()
    page.click("#release-dialog button[value=cancel]")
    expect(release).not_to_be_visible()
    expect(page.locator("#runs tr").first.locator("a")).to_have_text("report",
                                                                     timeout=15_000)
    href = page.locator("#runs tr").first.locator("a").get_attribute("href")
    certificate = page.request.get(daemon.url.rstrip("/") + href).text()
    assert "Raj Patel" in certificate and "AWAITING RELEASE" not in certificate
    # Ann holds the quality role too: she withdraws it, signing with her own PIN
    row = page.locator("#runs tr").first
    row.locator("button.withdraw").click()
    expect(page.locator("#release-what")).to_contain_text("Withdraw the certificate")
    expect(page.locator("#release-meaning")).to_contain_text("every page of it says WITHDRAWN")
    expect(page.locator("#release-by")).to_have_value("alee")
    page.fill("#release-credential", "4711")
    page.fill("#release-reason", "the stand's certificate was out of date")
    page.click("#release-ok")
    expect(page.locator("#release-progress")).to_contain_text(
        re.compile(r"^withdrawn: signed by Ann Lee \(alee\) at "), timeout=60_000)
    page.click("#release-dialog button[value=cancel]")
    expect(page.locator("#runs tr").first.locator("a")).to_have_text(
        "certificate (WITHDRAWN)", timeout=15_000)
    expect(page.locator("#runs tr").first.locator("button")).to_have_count(0)
    certificate = page.request.get(daemon.url.rstrip("/") + href).text()
    assert "<div class=state-banner role=alert>WITHDRAWN</div>" in certificate
    # signed out, the probe back in: READY waits for a person, Start with it
    page.click("#who-out")
    page.click("#sim-remove")
    expect(page.locator("#token-dialog")).to_be_visible()  # no session: the token
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    page.click("#sim-insert")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
    expect(page.locator("#detail")).to_have_text("sign in to start")
    expect(page.locator("#start")).to_be_disabled()
    config = station_config.load(daemon.station)
    (run,) = RecordStore(config.records_dir).list()
    record = json.loads((config.records_dir / run.path / "run.json").read_text())
    assert (record["operator"], record["operator_account"]) == ("Ann Lee", "alee")
    assert run.release == "withdrawn"
    trail = record["release"]["trail"]
    assert [(t["action"], t["by"]) for t in trail] == [
        ("held", "rig"), ("released", "Raj Patel"), ("withdrawn", "Ann Lee")]
    assert (trail[1]["account"], trail[1]["role"]) == ("raj", "quality")
    assert record["release"]["withdrawal"]["reason"] == "the stand's certificate was out of date"


@pytest.fixture
def unqualified_daemon(tmp_path):
    d = Daemon(tmp_path, '[qualification]\nmaster_serial = "PR-000900"\n')
    try:
        yield d
    finally:
        d.stop()


def test_an_unqualified_station_says_so_and_is_qualified_from_the_page(unqualified_daemon, browser):
    daemon = unqualified_daemon
    page = browser.new_page()
    page.goto(daemon.url)
    banner = page.locator("#qualification")
    expect(banner).to_contain_text("NOT QUALIFIED: the EOL is refused", timeout=15_000)
    expect(banner).to_have_class(re.compile(r"\brefused\b"))
    page.fill("#sim-serial", "PR-000900")  # the station's master probe
    page.click("#sim-insert")
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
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
    d = Daemon(tmp_path, "[sim.stand.faults]\nestop_on_move = 3\n")
    try:
        yield d
    finally:
        d.stop()


def test_an_emergency_stop_is_an_error_in_its_own_colour_and_the_way_back(estop_daemon, browser):
    daemon = estop_daemon
    page = browser.new_page()
    page.goto(daemon.url)
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    page.click("#sim-insert")
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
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
    d = Daemon(tmp_path, '[sim.probe]\nstuck_axis = "acc_y"\nstuck_counts = 1200\n')
    try:
        yield d
    finally:
        d.stop()


READ_AT_2M = re.compile(r"^(5[6-9]|[6-9][0-9])(\.[0-9]+)?px$")  # ≥ 56 px on the tablet


def test_a_unit_failed_for_rework_says_so_once_and_its_next_step_is_the_big_one(
    stuck_daemon, browser
):
    daemon = stuck_daemon
    page = browser.new_page()
    page.goto(daemon.url)
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    page.click("#sim-insert")
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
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
    d = Daemon(tmp_path, "[sim.probe.faults]\ncalibrated_offset_g = 0.05\n")
    try:
        yield d
    finally:
        d.stop()


def test_a_probe_that_misapplies_its_calibration_is_the_unit_s_fail_not_an_error(
    misapplying_daemon, browser
):
    page = browser.new_page()
    page.goto(misapplying_daemon.url)
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    page.click("#sim-insert")
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
    page.click("#start")
    expect(page.locator("#state")).to_have_text("FAIL", timeout=60_000)
    expect(page.locator("#detail")).not_to_contain_text("a station problem")
    expect(page.locator("#reason")).to_contain_text("the probe does not apply what was written")
    expect(page.locator("#instruction")).to_have_text(
        "set the probe aside for rework: it keeps its previous calibration")
    expect(page.locator("#start")).to_have_class(re.compile(r"\bsecondary\b"))
    expect(page.locator("#runs tr").first.locator(".v-fail")).to_have_count(1)


def test_a_temperature_calibration_starts_from_the_page(daemon, browser):
    page = browser.new_page()
    page.goto(daemon.url)
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    expect(page.locator("#thermal")).to_be_disabled()
    page.click("#sim-insert")
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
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
    d = Daemon(tmp_path, '[qualification]\nmaster_serial = "PR-000900"\n'
                         "[checks]\nsamples_per_pose = 20\n")
    try:
        yield d
    finally:
        d.stop()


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
    page.click("#sim-insert")
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)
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
