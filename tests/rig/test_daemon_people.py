"""People at the daemon: the page's sign-in into a session cookie (its attributes, expiry,
sign-out, attempt limits), what the session may do by its roles, reads by session from
another machine, and credentials never over plain HTTP from another machine — then
`rig serve` speaking real TLS with a certificate made here."""

import dataclasses
import os
import re
import shutil
import ssl
import subprocess
import sys
import warnings

import httpx
import pytest
from starlette.exceptions import StarletteDeprecationWarning

from rig.config import DaemonConfig, OperatorConfig, StationConfig
from rig.daemon import StationService, create_app
from rig.people import account_store, accounts_path
from rig.people.tokens import PersonalTokens
from rig.records import RecordStore, RunFiles
from rig.records.synthetic import make_runs
from rig.runner import hold
from tests.certificates import certificate_authority, server_certificate
from tests.helpers import ARGON2_FLOOR_TOML, people_at_floor, poll_until

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

TOKEN = "people-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PEOPLE = (("alee", "4711", ["operator"], "Ann Lee", "B-0042"),
          ("raj", "raj-secret", ["quality"], "Raj Patel", None),
          ("eng", "eng-secret", ["engineer"], "E. Ng", None))


@pytest.fixture(scope="module")
def people_db(tmp_path_factory):
    """The accounts of PEOPLE, added once for the file (each credential's argon2id hash is
    ~0.05 s of CPU): each test gets a copy of its own to change."""
    config = StationConfig(records_dir=tmp_path_factory.mktemp("people"),
                           people=people_at_floor())
    accounts = account_store(config)
    for account, credential, roles, name, badge in PEOPLE:
        accounts.add(account, credential, roles, name=name, badge=badge)
    return accounts_path(config)


@pytest.fixture
def station(tmp_path, people_db):
    """A station config (``**people``: its [people] besides) with its own copy of the
    accounts."""

    def make(**people) -> StationConfig:
        config = StationConfig(records_dir=tmp_path / "records",
                               daemon=DaemonConfig(probe_poll_s=60),
                               people=people_at_floor(max_failures=3, lockout_s=300, **people))
        accounts_path(config).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(people_db, accounts_path(config))
        return config

    return make


@pytest.fixture
def service(station):
    return StationService(station(), sim=True, token=TOKEN)


def client_of(service, address="127.0.0.1", scheme="http"):
    return TestClient(create_app(service), base_url=f"{scheme}://127.0.0.1",
                      client=(address, 50000))


def sign_in(client, login, credential):
    return client.post("/api/session", json={"login": login, "credential": credential})


def test_a_sign_in_is_an_httponly_strict_expiring_cookie_that_acts_for_its_account(service):
    clock = [1000.0]
    service.sessions.now = lambda: clock[0]
    with client_of(service) as client:
        assert client.get("/api/session").json() == {"signed_in": False}
        r = sign_in(client, "B-0042", "4711")  # the badge scanned, then the PIN
        assert r.status_code == 200 and r.json()["account"] == "alee"
        cookie = r.headers["set-cookie"]
        assert re.match(r"rig_session=[A-Za-z0-9_-]{40,};", cookie)
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie
        assert "Max-Age=43200" in cookie and "Secure" not in cookie  # plain HTTP on loopback
        assert "alee" not in cookie and "Ann" not in cookie  # a random value, not a name
        me = client.get("/api/session").json()
        assert (me["name"], me["may_operate"], me["may_release"]) == ("Ann Lee", True, False)
        # signing in at the page makes an operator the operator at the station
        assert client.get("/api/status").json()["operator"]["account"] == "alee"
        # the session changes things without the station token, in its own name only
        sim = client.post("/api/sim/probe", json={"action": "insert"})
        assert sim.status_code == 200
        other = client.post("/api/runs", json={"procedure": "eol", "requested_by": "raj"})
        assert other.status_code == 403 and "own name" in other.json()["detail"]
        fit = client.post("/api/runs", json={"procedure": "fit",
                                             "parent_run": "20200101-000000-abcdef"})
        assert fit.status_code == 403 and "engineer" in fit.json()["detail"]
        clock[0] += 12 * 3600 + 1  # [people] session_h later
        assert client.get("/api/session").json() == {"signed_in": False}
        assert client.post("/api/sim/probe", json={"action": "remove"}).status_code == 401


def test_sign_out_ends_the_session_and_a_quality_account_is_not_the_operator(service):
    with client_of(service) as client:
        assert sign_in(client, "raj", "raj-secret").status_code == 200
        assert client.get("/api/status").json()["operator"]["account"] is None
        forbidden = client.post("/api/sim/probe", json={"action": "insert"})
        assert forbidden.status_code == 403 and "operator" in forbidden.json()["detail"]
        out = client.post("/api/session/end", json={})
        assert out.status_code == 200 and 'rig_session=""' in out.headers["set-cookie"]
        assert client.get("/api/session").json() == {"signed_in": False}


def test_wrong_credentials_are_limited_per_account_and_per_client(service):
    with client_of(service) as client:
        for _ in range(3):  # [people] max_failures = 3
            r = sign_in(client, "alee", "0000")
            assert r.status_code == 401 and r.json()["detail"] == (
                "wrong name, badge or credential")
        locked = sign_in(client, "alee", "4711")  # the right one, too late
        assert locked.status_code == 401 and "locked after 3 wrong" in locked.json()["detail"]
        assert "rig users passwd" in locked.json()["detail"]
    # a client that guesses names waits too, whichever it tries (3 × max_failures)
    with client_of(service, address="127.0.0.2") as guesser:
        for i in range(9):
            assert sign_in(guesser, f"nobody{i}", "guess").status_code == 401
        r = sign_in(guesser, "raj", "raj-secret")
        assert r.status_code == 401 and "too many wrong sign-ins" in r.json()["detail"]
    account_store(service.config).passwd("alee", "4712")  # an admin resets it
    with client_of(service) as client:
        assert sign_in(client, "alee", "4712").status_code == 200


def test_a_disabled_account_is_signed_out_at_once(service):
    with client_of(service) as client:
        assert sign_in(client, "alee", "4711").status_code == 200
        account_store(service.config).disable("alee")
        assert client.get("/api/session").json() == {"signed_in": False}
        assert sign_in(client, "alee", "4711").json()["detail"] == "account alee is disabled"


def test_from_another_machine_credentials_need_tls_and_a_session_reads_without_public_reads(
    service,
):
    with client_of(service, address="10.0.0.9") as plain:
        for r in (sign_in(plain, "alee", "4711"),
                  plain.get("/api/status", headers=AUTH),
                  plain.post("/api/runs/20200101-000000-abcdef/release",
                             json={"by": "raj", "credential": "raj-secret", "reason": "x"})):
            assert r.status_code == 403 and "in clear" in r.json()["detail"]
        assert plain.get("/api/status").status_code == 401  # no public_reads
    with client_of(service, address="10.0.0.9", scheme="https") as tls:
        assert tls.get("/api/runs").status_code == 401
        r = sign_in(tls, "alee", "4711")
        assert r.status_code == 200 and "Secure" in r.headers["set-cookie"]
        # the session reads as the page does: status, runs, the page itself
        assert tls.get("/api/status").json()["operator"]["account"] == "alee"
        assert tls.get("/api/runs").status_code == 200 and tls.get("/").status_code == 200


def test_rig_serve_speaks_tls_with_the_configured_certificate(tmp_path, station):
    ca_file, ca = certificate_authority(tmp_path, "line-ca")
    crt, key = server_certificate(tmp_path, ca)
    config = station()
    (tmp_path / "station.toml").write_text(
        f'records_dir = "{config.records_dir}"\n[daemon]\ntls_certificate = "{crt.name}"\n'
        f'tls_key = "{key.name}"\nprobe_poll_s = 0.2\n[people]\n{ARGON2_FLOOR_TOML}')
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig", "serve", "--sim", "--port", "0", "--station",
         str(tmp_path / "station.toml")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, env={**os.environ, "RIG_TOKEN": TOKEN}, cwd=tmp_path)
    try:
        line = proc.stdout.readline()
        url = re.search(r"listening on (https://\S+)", line).group(1)
        trust = ssl.create_default_context(cafile=str(ca_file))
        with httpx.Client(base_url=url, verify=trust, timeout=30) as client:
            r = client.post("/api/session", json={"login": "alee", "credential": "4711"})
            assert r.status_code == 200 and "Secure" in r.headers["set-cookie"]
            assert client.get("/api/session").json()["account"] == "alee"
        with pytest.raises(httpx.HTTPError):  # plain HTTP on the TLS port gets nothing
            httpx.get(url.replace("https://", "http://") + "api/status", timeout=30)
    finally:
        proc.terminate()
        proc.wait(60)
    bad = tmp_path / "bad.toml"
    bad.write_text(f'[daemon]\ntls_certificate = "{crt.name}"\n')
    done = subprocess.run([sys.executable, "-m", "rig", "serve", "--sim", "--port", "0",
                           "--station", str(bad)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "give both" in done.stderr


def test_a_signed_in_operator_answers_and_aborts_as_their_account(station):
    config = dataclasses.replace(station(), operator=OperatorConfig(confirm_seated=True))
    service = StationService(config, sim=True, token=TOKEN)
    with client_of(service) as client:
        assert sign_in(client, "alee", "4711").status_code == 200
        client.post("/api/sim/probe", json={"action": "insert"})
        poll_until(lambda: client.get("/api/status").json()["state"], "the probe to be seen",
                   accept=lambda s: s == "ready")
        run_id = client.post("/api/runs", json={"procedure": "eol"}).json()["run_id"]
        prompt = poll_until(lambda: (client.get("/api/status").json()["run"] or {}).get(
            "prompt"), "the question to be asked")
        answered = client.post(f"/api/runs/{run_id}/prompts/{prompt['id']}",
                               json={"answer": "seated"})
        assert answered.status_code == 200 and answered.json()["by"] == "Ann Lee"
        assert client.post(f"/api/runs/{run_id}/abort", json={}).status_code == 202
        poll_until(lambda: client.get("/api/status").json()["state"], "the run to end",
                   accept=lambda s: s == "finished")
    record = RecordStore(config.records_dir).load(run_id)
    assert (record["operator"], record["operator_account"]) == ("Ann Lee", "alee")
    assert (record["prompts"][0]["by"], record["prompts"][0]["by_account"]) == ("Ann Lee",
                                                                               "alee")
    assert (record["abort"]["by"], record["abort"]["by_account"]) == ("Ann Lee", "alee")


def _held_runs(service, n=2):
    """``n`` passed EOLs held for release, as the runner files them."""
    store = service.store
    ids = make_runs(store, n, station=service.config.name, serials=1)
    for run_id in ids:
        record = store.load(run_id)
        hold(record)
        files = RunFiles(store, record)
        files.dir = store.find(run_id)
        files.save()
    return ids


def test_a_personal_token_acts_for_its_account_with_its_roles_and_the_station_token_signs_nothing(
    service,
):
    tokens = PersonalTokens(account_store(service.config))
    _, operator = tokens.issue("alee", "line tool")
    quality, raj = tokens.issue("raj", "release script")
    held, other = _held_runs(service)
    with client_of(service) as client:
        # the token is the account: it changes things in its roles, no station token
        as_alee = {"Authorization": f"Bearer {operator}"}
        assert client.post("/api/sim/probe", json={"action": "insert"},
                           headers=as_alee).status_code == 200
        assert client.post("/api/operator", json={"name": "raj"},
                           headers=as_alee).status_code == 403  # a person names no one
        as_raj = {"Authorization": f"Bearer {raj}"}
        r = client.post("/api/sim/probe", json={"action": "remove"}, headers=as_raj)
        assert r.status_code == 403 and "Raj Patel (raj) may not" in r.json()["detail"]
        bogus = operator[:-4] + "AAAA"
        for headers in ({"Authorization": f"Bearer {bogus}"}, {"Authorization": "Bearer x"}):
            assert client.post("/api/sim/probe", json={"action": "insert"},
                               headers=headers).status_code == 401
        # a signature: the personal token as the bearer, no credential in the body
        url = f"/api/runs/{held}/release"
        r = client.post(url, json={"by": "raj", "reason": "x"}, headers=AUTH)
        assert r.status_code == 401 and "station's token is a machine's" in r.json()["detail"]
        r = client.post(url, json={"by": "alee", "reason": "x"}, headers=as_raj)
        assert r.status_code == 401 and f"token {quality.id} is not alee's" in r.json()[
            "detail"]
        r = client.post(url, json={"by": "alee", "reason": "x"}, headers=as_alee)
        assert r.status_code == 422 and "quality role" in r.json()["detail"]
        r = client.post(url, json={"by": "raj", "reason": "reviewed"}, headers=as_raj)
        assert r.status_code == 200, r.json()
        assert r.json()["signature"]["method"] == (
            f"personal API token {quality.id} (release script)")
        # withdrawn by a quality account's credential; nobody releases it again
        r = client.post(f"/api/runs/{other}/withdraw",
                        json={"by": "eng", "credential": "eng-secret", "reason": "x"})
        assert r.status_code == 422 and "quality role" in r.json()["detail"]
        r = client.post(f"/api/runs/{other}/withdraw", json={
            "by": "raj", "credential": "raj-secret", "reason": "the stand was out"})
        assert r.status_code == 200 and r.json()["state"] == "withdrawn"
        assert r.json()["withdrawal"]["account"] == "raj"
        r = client.post(f"/api/runs/{other}/release",
                        json={"by": "raj", "credential": "raj-secret", "reason": "x"})
        assert r.status_code == 422 and "it is withdrawn" in r.json()["detail"]
        listed = {row["run_id"]: row["release"] for row in client.get("/api/runs").json()}
        assert listed == {held: "released", other: "withdrawn"}
        tokens.revoke(quality.id)
        r = client.get("/api/runs", headers=as_raj)
        assert r.status_code == 401 and "is revoked" in r.json()["detail"]
    record = service.store.load(other)
    assert [t["action"] for t in record["release"]["trail"]] == ["held", "withdrawn"]
    page = (service.store.find(other) / "report.html").read_text()
    assert "<div class=state-banner role=alert>WITHDRAWN</div>" in page
    assert "never issued: withdrawn before its release" in page
    # from another machine a personal token is a credential: never over plain HTTP
    with client_of(service, address="10.0.0.9") as plain:
        r = plain.get("/api/status", headers={"Authorization": f"Bearer {operator}"})
        assert r.status_code == 403 and "in clear" in r.json()["detail"]
    with client_of(service, address="10.0.0.9", scheme="https") as tls:
        assert tls.get("/api/status").status_code == 401
        assert tls.get("/api/status", headers=as_alee).status_code == 200


def test_a_calibration_under_review_is_cleared_through_the_api_by_a_quality_signature(
    service,
):
    from datetime import UTC, datetime

    from rig.records import suspects
    from rig.records.checks import Since
    from rig.report import rewrite_report

    (run_id,) = make_runs(service.store, 1, station=service.config.name, serials=1)
    since = Since("20261201-050000-0abcde", datetime(2026, 12, 1, 5, tzinfo=UTC),
                  "qualification")
    assert suspects.mark(service.store, service.store.after(None), "20261201-090000-0c0c0c",
                         since, "the seat's field changed", rewrite_report) == [run_id]
    assert "UNDER REVIEW" in (service.store.find(run_id) / "report.html").read_text()
    _, raj = PersonalTokens(account_store(service.config)).issue("raj", "review script")
    url = f"/api/runs/{run_id}/clear-suspect"
    with client_of(service) as client:
        r = client.post(url, json={"by": "raj", "reason": "within limits"}, headers=AUTH)
        assert r.status_code == 401 and "signs nothing" in r.json()["detail"]
        r = client.post(url, json={"by": "eng", "credential": "eng-secret", "reason": "x"})
        assert r.status_code == 422 and "quality role" in r.json()["detail"]
        r = client.post(url, json={"by": "raj", "reason": "within limits"},
                        headers={"Authorization": f"Bearer {raj}"})
        assert r.status_code == 200, r.json()
        assert r.json()["state"] == "cleared"
        assert (r.json()["cleared"]["by"], r.json()["cleared"]["account"]) == ("Raj Patel",
                                                                              "raj")
        r = client.post(url, json={"by": "raj", "credential": "raj-secret", "reason": "x"})
        assert r.status_code == 422 and "is not suspect" in r.json()["detail"]
    assert "UNDER REVIEW" not in (service.store.find(run_id) / "report.html").read_text()
