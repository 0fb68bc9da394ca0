"""The operator page in a real headless browser: a person signs in at the station with badge
and PIN to start, and another signs the release (and the withdrawal) with their own
credential."""

import json
import re

import pytest
from playwright.sync_api import expect

from rig import config as station_config
from rig.records import RecordStore
from tests.rig.page_daemon import TOKEN, ServedDaemon

pytestmark = pytest.mark.long(25)  # wall seconds of a worker: handed out first

PEOPLE = (("alee", "4711", ["operator", "quality"], "Ann Lee", "B-0042"),
          ("raj", "raj-secret", ["quality"], "Raj Patel", None))


@pytest.fixture
def signing_daemon(tmp_path):
    extra = "[operator]\nrequire_identity = true\n[quality]\nrequire_release = true\n"
    with ServedDaemon(tmp_path, extra, people=PEOPLE, auto_start=True) as d:
        yield d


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


