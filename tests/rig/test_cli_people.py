"""`rig users` and `rig runs release|withdraw` from the command line: accounts with their
roles and argon2id hashes, managed by an admin's credential once there is an admin,
credentials read from standard input when it is not a terminal, personal API tokens shown
once and kept hashed, and signatures — release, withdrawal — by the signer's own
credential or personal token, certificate.pdf printed anew each time."""

import csv
import hashlib
import io
import json
import re
import sqlite3
import unicodedata

import pypdf
import pytest
from typer.testing import CliRunner

import procedures
from rig import config as station_config
from rig.cli import app
from rig.people import account_store
from rig.runner import RunOptions
from tests.helpers import ARGON2_FLOOR_TOML

pytestmark = pytest.mark.long(25)  # wall seconds of a worker: handed out first

runner = CliRunner()


def rig(station, *args, stdin=None):
    return runner.invoke(app, [*args, "--station", str(station)], input=stdin)


def _station(tmp_path, extra=""):
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "runs"\n{extra}[people]\n{ARGON2_FLOOR_TOML}')
    return station


def test_the_first_account_is_an_admin_and_then_an_admins_credential_manages_accounts(
    tmp_path,
):
    station = _station(tmp_path)
    first = rig(station, "users", "add", "alee", "--role", "operator", stdin="4711\n")
    assert first.exit_code == 2 and "its first account must be an admin" in first.output
    out = rig(station, "users", "add", "root", "--role", "admin", "--name", "Ada Min",
              stdin="admin-pass\n")  # the first: no one to ask
    assert out.exit_code == 0 and "added root (Ada Min): admin" in out.output
    # from now on an admin's credential (asked for first), then the new one
    unsigned = rig(station, "users", "add", "alee", "--role", "operator", stdin="4711\n")
    assert unsigned.exit_code == 2 and "takes an admin's credential" in unsigned.output
    wrong = rig(station, "users", "add", "alee", "--role", "operator", "--by", "root",
                stdin="guess\n4711\n")
    assert wrong.exit_code == 2 and "wrong name, badge or credential" in wrong.output
    out = rig(station, "users", "add", "alee", "--role", "operator", "--name", "Ann Lee",
              "--badge", "B-0042", "--by", "root", stdin="admin-pass\n4711\n")
    assert out.exit_code == 0, out.output
    assert rig(station, "users", "add", "raj", "--role", "quality", "--role", "engineer",
               "--by", "root", stdin="admin-pass\nraj-secret\n").exit_code == 0
    not_admin = rig(station, "users", "add", "eve", "--role", "operator", "--by", "raj",
                    stdin="raj-secret\neve-pin\n")
    assert not_admin.exit_code == 2 and "raj (raj) is not an admin" in not_admin.output

    listed = json.loads(rig(station, "users", "list", "--json").output)
    assert [(a["id"], a["roles"], a["badge"], a["state"]) for a in listed] == [
        ("alee", ["operator"], "B-0042", "active"), ("raj", ["quality", "engineer"], None,
                                                     "active"),
        ("root", ["admin"], None, "active")]
    signed = {a["id"]: a["last_sign_in"] for a in listed}
    assert signed["alee"] is None and re.fullmatch(r"\d{4}-\d\d-\d\dT.*Z", signed["raj"])
    assert signed["root"] is not None  # its credential was taken for each change
    table = rig(station, "users", "list").output
    assert "last sign-in" in table and "never" in table and "$argon2" not in table
    # what is stored is an argon2id hash at the station's cost, never the credential
    db = tmp_path / "runs" / "people.db"
    assert db.stat().st_mode & 0o777 == 0o600
    hashes = [h for (h,) in sqlite3.connect(db).execute("SELECT hash FROM accounts")]
    assert all(h.startswith("$argon2id$v=19$m=19456,t=2,p=1$") for h in hashes)
    assert b"4711" not in db.read_bytes() and b"raj-secret" not in db.read_bytes()

    admin = "admin-pass\n"
    for args, stdin, words in (
        (("add", "alee", "--role", "operator"), admin + "5555\n", "exists already"),
        (("add", "bo", "--role", "boss"), None, "expected one of operator"),
        (("add", "Ann Lee", "--role", "operator"), None, "expected a user name"),
        (("add", "cy", "--role", "operator"), admin + "12\n", "4 … 128 printable"),
        (("add", "cy", "--role", "operator", "--badge", "B-0042"), admin + "5555\n",
         "another account"),
        (("add", "cy", "--role", "operator"), admin, "standard input is empty"),
        (("disable", "nobody"), None, "no account nobody"),
        (("disable", "root"), admin, "the station's last admin"),
        (("passwd", "alee"), "raj-secret\n1234\n", "not an admin"),
    ):
        out = rig(station, "users", *args, "--by", "raj" if "passwd" in args else "root",
                  stdin=stdin)
        assert out.exit_code == 2 and words in out.output, (args, out.output)
    # one's own credential: with one's own current one
    assert rig(station, "users", "passwd", "raj", "--by", "raj",
               stdin="raj-secret\nnew-secret\n").exit_code == 0
    assert rig(station, "users", "disable", "alee", "--by", "root", stdin=admin).exit_code == 0
    assert "disabled" in rig(station, "users", "list").output
    accounts = account_store(station_config.load(station))
    assert accounts.verify("raj", "new-secret").id == "raj"


def _text(pdf) -> list[str]:
    return [unicodedata.normalize("NFKC", p.extract_text()) for p in pypdf.PdfReader(pdf).pages]


def test_release_and_withdrawal_sign_with_a_credential_or_a_personal_token_and_reprint_the_pdf(
    tmp_path,
):
    station = _station(tmp_path, 'name = "EOL-3"\n[sim]\ntime_scale = 0\n'
                                 '[quality]\nrequire_release = true\n')
    config = station_config.load(station)
    for args, stdin in ((("root", "--role", "admin"), "admin-pass\n"),
                        (("cop", "--role", "operator", "--name", "C. Op", "--by", "root"),
                         "admin-pass\n1111\n"),
                        (("qlead", "--role", "quality", "--name", "Q. Lead", "--by", "root"),
                         "admin-pass\nq-pass\n")):
        assert rig(station, "users", "add", *args, stdin=stdin).exit_code == 0
    # a personal token for Q. Lead's release script: printed once, kept as its SHA-256
    issued = rig(station, "users", "token", "add", "qlead", "--label", "release script",
                 "--by", "qlead", "--json", stdin="q-pass\n")
    assert issued.exit_code == 0, issued.output
    token = json.loads(issued.output)
    secret, token_id = token["token"], token["id"]
    assert re.fullmatch(r"rigp_[a-z0-9]{10}_[A-Za-z0-9_-]{43}", secret)
    db = (tmp_path / "runs" / "people.db").read_bytes()
    assert secret.encode() not in db and hashlib.sha256(secret.encode()).hexdigest().encode() in db
    listed = json.loads(rig(station, "users", "token", "list", "--json").output)
    assert [(t["id"], t["account"], t["state"]) for t in listed] == [
        (token_id, "qlead", "active")] and "token" not in listed[0]
    assert rig(station, "users", "token", "add", "qlead", "--label", "x", "--by", "cop",
               stdin="1111\n").exit_code == 2  # another account's token: an admin's to give

    result = procedures.execute(RunOptions("eol", requested_by="C. Op",
                                           operator_account="cop"), config, sim=True)
    assert result.status == "pass", result.error
    assert rig(station, "runs", "certificate", result.run_id).exit_code == 0
    pdf = result.run_dir / "certificate.pdf"
    assert "AWAITING RELEASE" in " ".join(_text(pdf))
    printed = pdf.stat().st_mtime_ns

    # a name typed with the wrong credential, or none, signs nothing; nor the operator
    for by, stdin, words in (("qlead", "Q. Lead\n", "wrong name"), ("qlead", "", "empty"),
                             ("cop", "1111\n", "quality role"),
                             ("cop", secret + "\n", f"token {token_id} is not cop's")):
        out = rig(station, "runs", "release", result.run_id, "--by", by, "--reason", "x",
                  stdin=stdin)
        assert out.exit_code == 2 and words in out.output, out.output
    out = rig(station, "runs", "release", result.run_id, "--by", "qlead", "--reason",
              "reviewed", "--json", stdin=secret + "\n")
    assert out.exit_code == 0, out.output
    signature = json.loads(out.output)["signature"]
    assert (signature["account"], signature["role"], signature["method"]) == (
        "qlead", "quality", f"personal API token {token_id} (release script)")
    assert pdf.stat().st_mtime_ns > printed  # printed anew: released, by whom
    text = " ".join(_text(pdf))
    assert "AWAITING RELEASE" not in text and "Q. Lead" in text
    assert "certificate released by Q. Lead" in rig(station, "runs", "show",
                                                    result.run_id).output

    # withdrawn: a quality account's credential and a reason, every page says so
    refused = rig(station, "runs", "withdraw", result.run_id, "--by", "cop", "--reason", "x",
                  stdin="1111\n")
    assert refused.exit_code == 2 and "quality role" in refused.output
    printed = pdf.stat().st_mtime_ns
    out = rig(station, "runs", "withdraw", result.run_id, "--by", "qlead", "--reason",
              "the stand was found out of tolerance", stdin="q-pass\n")
    assert out.exit_code == 0 and "withdrawn certificate of run" in out.output, out.output
    assert pdf.stat().st_mtime_ns > printed
    pages = _text(pdf)
    assert len(pages) >= 3 and all("WITHDRAWN" in p for p in pages)
    record = json.loads((result.run_dir / "run.json").read_text())
    assert [t["action"] for t in record["release"]["trail"]] == ["held", "released",
                                                                 "withdrawn"]
    assert record["release"]["withdrawal"]["account"] == "qlead"
    assert record["summary"]["release"] == "withdrawn"
    assert record["release"]["by"] == "Q. Lead"  # what was released stays said
    shown = rig(station, "runs", "show", result.run_id).output
    assert "certificate WITHDRAWN by Q. Lead (qlead, quality)" in shown
    assert "the stand was found out of tolerance" in shown
    assert "its certificate is WITHDRAWN" in rig(station, "runs", "list").output
    exported = rig(station, "runs", "export", "--what", "runs", "--out", "-").output
    row = next(csv.DictReader(io.StringIO(exported)))
    assert (row["release"], row["withdrawn_by"], row["withdrawn_reason"]) == (
        "withdrawn", "Q. Lead", "the stand was found out of tolerance")
    for act in ("release", "withdraw"):
        again = rig(station, "runs", act, result.run_id, "--by", "qlead", "--reason", "x",
                    stdin="q-pass\n")
        assert again.exit_code == 2 and "withdrawn" in again.output, again.output

    # a revoked token proves nobody any more (its owner revokes it with their credential)
    assert rig(station, "users", "token", "revoke", token_id, "--by", "qlead",
               stdin="q-pass\n").exit_code == 0
    assert json.loads(rig(station, "users", "token", "list", "qlead", "--json").output)[0][
        "state"] == "revoked"
    out = rig(station, "users", "passwd", "qlead", "--by", "qlead", stdin=secret + "\nxxxx\n")
    assert out.exit_code == 2 and f"personal token {token_id} is revoked" in out.output
