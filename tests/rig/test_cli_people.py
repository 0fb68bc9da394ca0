"""`rig users` and `rig runs release` from the command line: accounts with their roles and
argon2id hashes, credentials read from standard input when it is not a terminal, and a
release that signs with the signer's own credential and prints certificate.pdf anew."""

import json
import sqlite3
import unicodedata

import pypdf
from typer.testing import CliRunner

import procedures
from rig import config as station_config
from rig.cli import app
from rig.runner import RunOptions

runner = CliRunner()


def rig(station, *args, stdin=None):
    return runner.invoke(app, [*args, "--station", str(station)], input=stdin)


def test_accounts_are_added_listed_disabled_and_given_a_new_credential(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text('records_dir = "runs"\n')
    out = rig(station, "users", "add", "alee", "--role", "operator", "--name", "Ann Lee",
              "--badge", "B-0042", stdin="4711\n")
    assert out.exit_code == 0, out.output
    assert "added alee (Ann Lee): operator" in out.output
    assert rig(station, "users", "add", "raj", "--role", "quality", "--role", "engineer",
               stdin="raj-secret\n").exit_code == 0
    listed = json.loads(rig(station, "users", "list", "--json").output)
    assert [(a["id"], a["roles"], a["badge"]) for a in listed] == [
        ("alee", ["operator"], "B-0042"), ("raj", ["quality", "engineer"], None)]
    # what is stored is an argon2id hash, never the credential; the file is its owner's
    db = tmp_path / "runs" / "people.db"
    assert db.stat().st_mode & 0o777 == 0o600
    hashes = [h for (h,) in sqlite3.connect(db).execute("SELECT hash FROM accounts")]
    assert all(h.startswith("$argon2id$") for h in hashes)
    assert b"4711" not in db.read_bytes() and b"raj-secret" not in db.read_bytes()
    for args, stdin, words in (
        (("add", "alee", "--role", "operator"), "5555\n", "exists already"),
        (("add", "bo", "--role", "boss"), "5555\n", "expected one of operator"),
        (("add", "Ann Lee", "--role", "operator"), "5555\n", "expected a user name"),
        (("add", "cy", "--role", "operator"), "12\n", "4 … 128 printable"),
        (("add", "cy", "--role", "operator", "--badge", "B-0042"), "5555\n", "another account"),
        (("add", "cy", "--role", "operator"), "", "standard input is empty"),
        (("disable", "nobody"), None, "no account nobody"),
    ):
        out = rig(station, "users", *args, stdin=stdin)
        assert out.exit_code == 2 and words in out.output, (args, out.output)
    assert rig(station, "users", "disable", "alee").exit_code == 0
    assert "disabled" in rig(station, "users", "list").output
    assert rig(station, "users", "passwd", "raj", stdin="new-secret\n").exit_code == 0
    config = station_config.load(station)
    from rig.people import account_store

    assert account_store(config).verify("raj", "new-secret").id == "raj"


def _text(pdf) -> str:
    return " ".join(unicodedata.normalize("NFKC", p.extract_text())
                    for p in pypdf.PdfReader(pdf).pages)


def test_rig_runs_release_signs_with_the_credential_and_prints_the_pdf_again(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text('name = "EOL-3"\nrecords_dir = "runs"\n[sim]\ntime_scale = 0\n'
                       '[quality]\nrequire_release = true\n')
    config = station_config.load(station)
    for args, stdin in ((("cop", "--role", "operator", "--name", "C. Op"), "1111\n"),
                        (("qlead", "--role", "quality", "--name", "Q. Lead"), "q-pass\n")):
        assert rig(station, "users", "add", *args, stdin=stdin).exit_code == 0
    result = procedures.execute(RunOptions("eol", requested_by="C. Op",
                                           operator_account="cop"), config, sim=True)
    assert result.status == "pass", result.error
    assert rig(station, "runs", "certificate", result.run_id).exit_code == 0
    pdf = result.run_dir / "certificate.pdf"
    assert "AWAITING RELEASE" in _text(pdf)
    printed = pdf.stat().st_mtime_ns

    # a name typed with the wrong credential, or none, signs nothing
    for stdin in ("Q. Lead\n", ""):
        out = rig(station, "runs", "release", result.run_id, "--by", "qlead", "--reason",
                  "reviewed", stdin=stdin)
        assert out.exit_code == 2, out.output
    out = rig(station, "runs", "release", result.run_id, "--by", "cop", "--reason", "mine",
              stdin="1111\n")
    assert out.exit_code == 2 and "quality role" in out.output
    out = rig(station, "runs", "release", result.run_id, "--by", "qlead", "--reason",
              "reviewed", stdin="q-pass\n")
    assert out.exit_code == 0, out.output
    assert "signed by Q. Lead (qlead, quality)" in out.output
    # certificate.pdf says what report.html says: released, by whom (printed anew)
    assert pdf.stat().st_mtime_ns > printed
    text = _text(pdf)
    assert "AWAITING RELEASE" not in text and "Q. Lead" in text
    shown = rig(station, "runs", "show", result.run_id)
    assert "certificate released by Q. Lead" in shown.output
