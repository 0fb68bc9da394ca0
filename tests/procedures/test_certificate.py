"""The calibration certificate (ISO/IEC 17025 7.8) an EOL files: as found and as left
with their uncertainty and decision rule, the reference equipment with its due dates,
the people, the release by a second person, and certificate.pdf printed by Chromium with
the certificate number, the serial and "page k of n" on every page."""

import dataclasses
import datetime
import json
import shutil
import unicodedata
from pathlib import Path

import pypdf
import pytest

import procedures
from calib import qc
from calib.model import ProbeCoefficients
from rig import report
from rig.captures import read_captures
from rig.config import LaboratoryConfig, QualityConfig, StationConfig, StationInfoConfig
from rig.errors import BadInput
from rig.people import account_store
from rig.records import RecordStore
from rig.records.release import release
from rig.runner import RunOptions
from tests.helpers import people_at_floor
from tests.shared_runs import copy_records, moved, own_environment

pytestmark = pytest.mark.long(35)  # wall seconds of a worker: handed out first


def _config(tmp_path, **sections):
    c = StationConfig()
    sections.setdefault("people", people_at_floor())
    return dataclasses.replace(
        c, name="EOL-3", records_dir=tmp_path,
        sim=dataclasses.replace(c.sim, time_scale=0.0,
                                stand=dataclasses.replace(c.sim.stand, seed=5)),
        **sections,
    )


def _step(record, name):
    return next(s for s in record["steps"] if s["name"] == name)


BROWSER = shutil.which("chromium") or "/usr/bin/chromium"
HELD = QualityConfig(require_release=True)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A probe's first EOL, by Ann (by name), its certificate held for a release: the run
    released by a second account, the calibration the as-found test's and the failed
    certificate's runs find in the probe. A test that changes it works on a copy of its
    records and the probe's EEPROM (``copy_records``)."""
    directory = tmp_path_factory.mktemp("calibrated")
    with own_environment(directory):
        records = directory / "records"
        first = procedures.execute(RunOptions("eol", requested_by="Ann"),
                                   _config(records, quality=HELD), sim=True)
    return records, first


@pytest.fixture(scope="module")
def recalibrated(tmp_path_factory, calibrated):
    """The probe's second EOL, by Ann, not held and printed to certificate.pdf, on a copy
    of the first's records and EEPROM: what it found in the probe, and the PDF's page
    boxes. Read only: no test changes it."""
    shared, _ = calibrated
    directory = tmp_path_factory.mktemp("recalibrated")
    config = _config(copy_records(shared, directory / "records"),
                     quality=QualityConfig(pdf=BROWSER))
    with own_environment(directory):
        return config, procedures.execute(RunOptions("eol", requested_by="Ann"), config,
                                          sim=True)


def test_as_found_is_the_previous_calibration_judged_on_this_runs_captures(
    calibrated, recalibrated,
):
    _, first = calibrated
    assert first.status == "pass", first.error
    found = _step(first.record, "verify")["data"]["as_found"]
    assert found == {"verdict": None, "slot": 0, "note": "the probe had no calibration"}

    config, second = recalibrated
    assert second.status == "pass", second.error
    data = _step(second.record, "verify")["data"]
    found = data["as_found"]
    # the block the first run wrote is the one the second found in the probe
    assert found["crc"] == f"0x{first.record['summary']['coefficients_crc']:08X}"
    assert found["verdict"] == "pass" and second.record["summary"]["as_found"] == "pass"
    # truth: the first run's coefficients, against this run's stand offsets and reference,
    # on this run's validation captures and limits (the EEPROM holds them as float32)
    mine = json.loads((second.run_dir / "coefficients.json").read_text())["fit"]
    doc = json.loads((first.run_dir / "coefficients.json").read_text())
    doc["reference"] = json.loads((second.run_dir / "coefficients.json").read_text())[
        "reference"]
    doc["fit"] = {k: mine[k] for k in ("stand", "seat") if k in mine}
    caps = read_captures(second.run_dir / "validation.csv")
    truth = qc.check(ProbeCoefficients.from_dict(doc), caps.poses_deg, caps.acc, caps.mag,
                     qc.Limits(**dataclasses.asdict(config.limits)), exceedance=False)
    for key in ("max_inc_err_deg", "max_tf_err_deg", "max_az_err_deg"):
        assert found[key] == pytest.approx(truth.to_dict()[key], abs=2e-4), key
    assert found["max_u"]["inc"] > 0 and len(found["poses"]) == len(data["poses"])

    page = (second.run_dir / "report.html").read_text()
    assert "Calibration certificate" in page and "as found: largest |error|" in page
    assert f"No. EOL-3-{second.run_id}" in page
    assert "simple acceptance (ILAC-G8" in page and "k = 2" in page
    assert config_digest(second.record) in page  # the hashes in full
    assert "performed by" in page and "Ann" in page
    # the page boxes: number and serial top, "page k of n" at the foot of every page
    assert f'content: "Calibration certificate EOL-3-{second.run_id}"' in page
    assert 'counter(page) " of " counter(pages)' in page


def config_digest(record):
    return _step(record, "verify")["data"]["coefficients_sha256"]


YESTERDAY = datetime.datetime.now(datetime.UTC).date() - datetime.timedelta(days=1)
OVERDUE = StationInfoConfig(stand_asset="ST-0042", stand_calibration_due=YESTERDAY,
                            master_calibration_due=YESTERDAY + datetime.timedelta(days=400))


@pytest.fixture(scope="module")
def circumstances(tmp_path_factory):
    """One EOL for four statements a certificate makes of the circumstances it was made
    in, each independent of the others: the decision rule ([limits] decision = guarded:
    this run's errors and their U are a third of the limits, it passes either way), the
    reference equipment (the stand overdue), the conditions (a probe still warming when
    its thermal wait of 5 s ran out) and a renderer that cannot print the PDF (a browser
    that is not there). A test that changes it works on a copy."""
    from rig.config import CaptureConfig, SimProbeConfig

    directory = tmp_path_factory.mktemp("circumstances")
    c = StationConfig()
    config = _config(directory / "records", station=OVERDUE,
                     limits=dataclasses.replace(c.limits, decision="guarded"),
                     quality=QualityConfig(pdf=str(directory / "no-such-browser")),
                     capture=CaptureConfig(thermal_wait_max_s=5.0))
    config = dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, probe=SimProbeConfig(warmup_c=2.0, warmup_tau_s=300.0)))
    with own_environment(directory):
        return config.records_dir, procedures.execute(RunOptions("eol"), config, sim=True)


def test_a_guarded_decision_is_stated_and_applied_as_found_and_as_left(circumstances):
    _, result = circumstances  # [limits] decision = "guarded"
    page = (result.run_dir / "report.html").read_text()
    assert "guarded acceptance (ILAC-G8" in page and "[limits] decision = guarded" in page


def test_reference_equipment_overdue_is_a_warning_or_a_refusal(tmp_path, circumstances):
    yesterday, info = YESTERDAY, OVERDUE
    _, result = circumstances  # [station] as OVERDUE says
    assert result.status == "pass"
    ref = result.record["reference_equipment"]
    assert ref["stand_asset"] == "ST-0042" and ref["stand_calibration_due"] == str(yesterday)
    assert ref["overdue"] == [f"the stand was due for calibration on {yesterday}"]
    assert ref["overdue"][0] in result.record["warnings"]
    page = (result.run_dir / "report.html").read_text()
    assert f"{yesterday} — OVERDUE" in page and "ST-0042" in page

    refusing = dataclasses.replace(info, on_overdue="refuse")
    result = procedures.execute(RunOptions("eol"), _config(tmp_path / "b", station=refusing),
                                sim=True)
    assert (result.status, result.exit_code) == ("error", 2)
    assert "on_overdue" in result.error and result.record["steps"] == []  # nothing moved


def _accounts(config):
    accounts = account_store(config)
    accounts.add("cop", "1111", ["operator"], name="C. Op")
    accounts.add("bob", "bob-pass", ["quality"], name="Bob Byrne")
    accounts.add("ann", "ann-pass", ["operator", "quality"], name="Ann")
    return accounts


def test_a_held_certificate_is_released_by_the_signature_of_a_second_account(
    tmp_path, calibrated,
):
    shared, held = calibrated  # an EOL by Ann with this config, in a copy: released here
    config = _config(copy_records(shared, tmp_path / "records"), quality=HELD)
    result = dataclasses.replace(held, run_dir=moved(held.run_dir, shared,
                                                     config.records_dir))
    assert result.status == "pass"
    assert result.record["release"]["state"] == "awaiting"
    assert "AWAITING RELEASE" in (result.run_dir / "report.html").read_text()
    store, accounts = RecordStore(config.records_dir), _accounts(config)
    assert store.list()[0].release == "awaiting"
    # the performer (a run by name only: compared in any spelling) cannot release it
    with pytest.raises(BadInput, match="performed by Ann: Ann \\(ann\\) cannot release"):
        release(store, result.run_id, accounts, " ANN ", "ann-pass", "looks fine")
    with pytest.raises(BadInput, match="wrong name, badge or credential"):
        release(store, result.run_id, accounts, "bob", "Bob Byrne", "typed his name")
    with pytest.raises(BadInput, match="quality role"):
        release(store, result.run_id, accounts, "cop", "1111", "not mine to sign")
    with pytest.raises(BadInput, match="--reason"):
        release(store, result.run_id, accounts, "bob", "bob-pass", " ")
    before = json.loads((result.run_dir / "run.json").read_text())["revision"]
    record = release(store, result.run_id, accounts, "bob", "bob-pass", "results reviewed",
                     lambda files: report.rewrite_report(files))
    saved = json.loads((result.run_dir / "run.json").read_text())
    assert saved == record and saved["revision"] == before + 1
    assert saved["release"]["state"] == "released"
    assert (saved["release"]["by"], saved["release"]["account"]) == ("Bob Byrne", "bob")
    assert [t["action"] for t in saved["release"]["trail"]] == ["held", "released"]
    signed = saved["release"]["trail"][1]
    assert signed["reason"] == "results reviewed" and signed["role"] == "quality"
    assert signed["meaning"].startswith("reviewed the results and released the certificate")
    assert "bob-pass" not in json.dumps(saved) and "argon2" not in json.dumps(
        saved).replace("(argon2id)", "")
    assert store.list()[0].release == "released"
    page = (result.run_dir / "report.html").read_text()
    assert "AWAITING RELEASE" not in page and "Bob Byrne" in page
    with pytest.raises(BadInput, match="awaits no release"):
        release(store, result.run_id, accounts, "ann", "ann-pass", "again")
    # a failed or unheld run is never "released"
    other = procedures.execute(RunOptions("identify"), config, sim=True)
    with pytest.raises(BadInput, match="not held"):
        release(store, other.run_id, accounts, "bob", "bob-pass", "x")


@pytest.fixture(scope="module")
def held_by_account(tmp_path_factory):
    """An EOL performed by the account ann (Ann), its certificate held for a release and
    printed to certificate.pdf: the PDF whose every page says so, the run its performer
    cannot release. A test that changes it works on a copy of its records (the accounts
    are there too)."""
    directory = tmp_path_factory.mktemp("held-by-account")
    config = _config(directory / "records", quality=dataclasses.replace(HELD, pdf=BROWSER))
    with own_environment(directory):
        _accounts(config)
        return config.records_dir, procedures.execute(
            RunOptions("eol", requested_by="Ann", operator_account="ann"), config, sim=True)


def test_the_performer_account_cannot_release_under_another_spelling(
    tmp_path, held_by_account,
):
    shared, result = held_by_account  # in a copy: another run is made and released here
    config = _config(copy_records(shared, tmp_path / "records"), quality=HELD)
    accounts = account_store(config)  # _accounts', made before that run
    store = RecordStore(config.records_dir)
    with pytest.raises(BadInput, match="cannot release it"):
        release(store, result.run_id, accounts, "ANN", "ann-pass", "it is fine")
    # by name only: "C. Op" performed it; the quality account "c.op" is him in another
    # spelling (case, spaces and punctuation do not make another person)
    by_name = procedures.execute(RunOptions("eol", requested_by="C. Op"), config, sim=True)
    accounts.add("c.op", "2222", ["quality"], name="Carl Op")
    for login in ("c.op", "C.OP"):
        with pytest.raises(BadInput, match=r"Carl Op \(c\.op\) cannot release it"):
            release(store, by_name.run_id, accounts, login, "2222", "x")
    assert release(store, by_name.run_id, accounts, "bob", "bob-pass", "ok")["release"][
        "state"] == "released"


def _pages_text(pdf: Path) -> list[str]:
    pages = pypdf.PdfReader(pdf).pages
    # NFKC: Chromium sets "fi" as a ligature
    return [unicodedata.normalize("NFKC", p.extract_text()) for p in pages]


def test_certificate_pdf_has_number_serial_and_page_k_of_n_on_every_page(recalibrated):
    if not Path(BROWSER).exists():
        pytest.fail("Chromium is needed to print certificate.pdf (apt-get install chromium)")
    _, result = recalibrated  # [quality] pdf = Chromium, not held
    assert result.status == "pass", result.error
    assert result.record["certificate"] == "certificate.pdf"
    pages = _pages_text(result.run_dir / "certificate.pdf")
    n = len(pages)
    assert n >= 3  # a certificate, its results and the per-pose detail
    for k, text in enumerate(pages, start=1):
        assert f"Calibration certificate EOL-3-{result.run_id}" in text, k
        assert "probe PR-000123" in text, k
        assert f"page {k} of {n}" in text, k
    assert f"End of certificate EOL-3-{result.run_id}" in " ".join(pages[-1].split()).replace(
        "- ", "-")  # a line may break after a hyphen


def test_a_broken_renderer_leaves_the_html_certificate_and_says_why(circumstances):
    _, result = circumstances  # [quality] pdf: a browser that is not there
    assert result.status == "pass"
    assert not (result.run_dir / "certificate.pdf").exists()
    assert (result.run_dir / "report.html").exists()
    assert any("certificate.pdf not written" in w for w in result.record["warnings"])


def test_rig_runs_certificate_prints_one_on_demand_and_refuses_what_is_no_certificate(
    tmp_path, circumstances,
):
    from typer.testing import CliRunner

    from rig.cli import app

    station = tmp_path / "station.toml"
    station.write_text('name = "EOL-3"\nrecords_dir = "runs"\n[sim]\ntime_scale = 0\n')
    # a certificate the EOL could not print (its renderer is missing), in a copy of its
    # records: the command prints into its run directory
    shared, result = circumstances
    config = _config(copy_records(shared, tmp_path / "runs"))
    run_dir = moved(result.run_dir, shared, config.records_dir)
    assert not (run_dir / "certificate.pdf").exists()
    out = CliRunner().invoke(app, ["runs", "certificate", result.run_id, "--station",
                                   str(station)])
    assert out.exit_code == 0, out.output
    pages = _pages_text(run_dir / "certificate.pdf")
    assert f"page 1 of {len(pages)}" in pages[0]
    other = procedures.execute(RunOptions("identify"), config, sim=True)
    out = CliRunner().invoke(app, ["runs", "certificate", other.run_id, "--station",
                                   str(station)])
    assert out.exit_code == 2 and "is not a calibration certificate" in out.output


def test_due_dates_are_toml_dates_or_iso_text_and_a_bad_one_is_named():
    from rig import config as station_config
    from rig.errors import ConfigError

    c = station_config.loads('[station]\nstand_calibration_due = 2027-03-31\n'
                             'master_calibration_due = "2027-06-30"\n')
    assert c.station.stand_calibration_due == datetime.date(2027, 3, 31)
    assert c.station.master_calibration_due == datetime.date(2027, 6, 30)
    again = station_config.loads(station_config.to_toml(c))
    assert again.station == c.station  # rig config show prints what loads back
    for bad in ('"2027-13-01"', "2027-03-31T10:00:00", "20270331"):
        with pytest.raises(ConfigError, match=r"station\.stand_calibration_due: expected a date"):
            station_config.loads(f"[station]\nstand_calibration_due = {bad}\n")


def test_a_thermal_wait_that_ran_out_is_a_warning_in_the_conditions(circumstances):
    _, result = circumstances  # warmup_c 2 °C, warmup_tau_s 300 s, thermal_wait_max_s 5 s
    assert result.status == "pass", result.record["summary"].get("reason")
    (warning,) = [w for w in result.record["warnings"] if "thermal wait" in w]
    assert "the thermal wait ended after 5 s unsettled" in warning
    waits = _step(result.record, "capture")["data"]["thermal_waits"]
    assert waits and not waits[0]["settled"]
    page = (result.run_dir / "report.html").read_text()
    conditions = page.split("<h2>Conditions</h2>")[1].split("<h2>")[0]
    assert "thermal wait ended after 5 s unsettled" in conditions


LAB = LaboratoryConfig(name="Acme Sensors GmbH, calibration laboratory",
                       address="Werkstraße 5, 38100 Braunschweig", accreditation="D-K-12345-01-00",
                       method_document="WI-CAL-017 rev. C")


def test_the_certificate_names_its_laboratory_customer_method_issue_authoriser_and_traces(
    tmp_path,
):
    info = StationInfoConfig(stand_asset="ST-0042", stand_certificate="DKD-K-0815/2026",
                             stand_certificate_issuer="Kalibrierlabor Nord",
                             stand_calibration_due=datetime.date(2099, 3, 31), laboratory=LAB)
    config = _config(tmp_path, station=info, quality=QualityConfig(
        require_release=True, specification="INC-3AM data sheet rev. B, table 4"))
    accounts = _accounts(config)
    result = procedures.execute(RunOptions("eol", requested_by="C. Op", operator_account="cop",
                                           customer="Borehole Services, WO-4711"),
                                config, sim=True)
    assert result.status == "pass", result.error
    page = (result.run_dir / "report.html").read_text()
    for words in (LAB.name, LAB.address, "accreditation D-K-12345-01-00",
                  "Borehole Services, WO-4711", "date of issue", "not issued yet",
                  "rig-eol/two-stage, version ", "described in WI-CAL-017 rev. C",
                  "C. Op (cop)", "awaiting release by a quality account",
                  "conforms to INC-3AM data sheet rev. B, table 4: INC ±0.1°",
                  "DKD-K-0815/2026", "Kalibrierlabor Nord", "2099-03-31"):
        assert words in page, words
    # the state mark: a banner above the verdict, every printed page's top, a watermark
    assert page.index("<div class=state-banner role=alert>AWAITING RELEASE</div>") < page.index(
        'class="verdict')
    assert '@top-center { content: "AWAITING RELEASE' in page and "state-mark" in page
    release(RecordStore(tmp_path), result.run_id, accounts, "bob", "bob-pass", "reviewed",
            lambda files: report.rewrite_report(files))
    page = (result.run_dir / "report.html").read_text()
    today = json.loads((result.run_dir / "run.json").read_text())["release"]["at"][:10]
    assert f"<td>date of issue</td><td>{today}</td>" in page
    assert "<b>Bob Byrne</b> (bob), quality — electronic signature at" in page
    assert "AWAITING RELEASE" not in page and "state-mark" not in page.split("</style>")[1]


def test_a_failed_certificate_says_the_probe_holds_what_it_came_with(tmp_path, calibrated):
    c = StationConfig()
    tight = dataclasses.replace(c.limits, inclination_deg=0.001)
    shared, first = calibrated  # the probe calibrated by an EOL that passed
    config = _config(copy_records(shared, tmp_path / "records"), limits=tight)
    result = procedures.execute(RunOptions("eol"), config, sim=True)
    assert first.status == "pass" and result.status == "fail"
    assert not result.record["summary"]["coefficients_written"]
    page = (result.run_dir / "report.html").read_text()
    assert "as left (unchanged: the calibration it came with, nothing written)" in page
    assert "The calibration this run made, not written to the probe" in page
    found = _step(result.record, "verify")["data"]["as_found"]
    rows = page.split("as left (unchanged")[1].split("The calibration this run made")[0]
    # the as-left column repeats the as-found results: what the probe holds
    inc = f"{found['max_inc_err_deg']:.4g}°"
    assert rows.count(inc) == 2, inc
    assert "does not conform to" in page
    assert "unchanged (nothing written)" in page  # the unit's table agrees


def test_every_page_of_a_held_certificate_pdf_says_awaiting_release(held_by_account):
    _, result = held_by_account  # [quality] pdf = Chromium, require_release = true
    pages = _pages_text(result.run_dir / "certificate.pdf")
    assert len(pages) >= 3
    for k, text in enumerate(pages, start=1):
        assert "AWAITING RELEASE" in text, k
