"""What every request passes before the daemon's API (rig.daemon.guard): the Host check
(DNS rebinding), the token before the body, JSON only for changes, a bounded body, and the
security headers; and what the API answers to garbage (no paths, no echoed input)."""

import asyncio
import warnings

import pytest
from starlette.exceptions import StarletteDeprecationWarning

from rig.config import DaemonConfig, StationConfig
from rig.daemon import StationService, create_app
from rig.daemon.guard import MAX_BODY_BYTES, Guard
from rig.hosts import allowed_hosts, host_of

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

TOKEN = "guard-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    root = tmp_path_factory.mktemp("guard")
    config = StationConfig(
        records_dir=root / "secret-records-dir",
        daemon=DaemonConfig(allowed_hosts=("station-7.line.example",), probe_poll_s=60),
    )
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service, listen_host="10.1.2.3"),
                    base_url="http://127.0.0.1", client=("127.0.0.1", 50000)) as c:
        yield c


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8080", "127.0.0.1.evil.example",
                                  "", "[::1", "localhost:http", "a b"])
def test_a_foreign_host_header_is_refused_for_reading_and_changing(client, host):
    for method, path in (("GET", "/api/status"), ("GET", "/"), ("POST", "/api/runs")):
        r = client.request(method, path, headers={"Host": host, **AUTH}, json={"procedure": "x"})
        assert r.status_code == 400, (host, path, r.text)
        assert "allowed_hosts" in r.json()["detail"]


@pytest.mark.parametrize("host", ["localhost", "LOCALHOST:8080", "127.0.0.1:8080", "[::1]:8080",
                                  "10.1.2.3:80", "station-7.line.example.",
                                  "Station-7.line.example"])
def test_the_names_the_daemon_is_reached_by_are_accepted(client, host):
    assert client.get("/api/status", headers={"Host": host}).status_code == 200


def test_allowed_hosts_are_loopback_the_listen_address_and_the_configured_names():
    assert allowed_hosts("0.0.0.0", ["A.example"]) == {"localhost", "127.0.0.1", "::1",
                                                       "a.example"}
    assert "192.168.1.5" in allowed_hosts("192.168.1.5", [])
    assert host_of("[::1]:80") == "::1" and host_of("x:y") is None


@pytest.mark.parametrize(
    "headers",
    [{}, {"Content-Type": "text/plain"}, {"Content-Type": "application/x-www-form-urlencoded"},
     {"Content-Type": "multipart/form-data; boundary=x"}, {"Content-Type": "application/jsonx"}],
    ids=["none", "text", "form", "multipart", "jsonx"],
)
def test_changes_must_be_json_whatever_the_fastapi_version(client, headers):
    for path in ("/api/runs", "/api/runs/20200101-000000-abcdef/abort", "/api/sim/probe"):
        r = client.post(path, content=b'{"procedure": "eol"}', headers={**AUTH, **headers})
        assert r.status_code == 415, (path, r.text)
    assert client.get("/api/status").json()["run"] is None


def test_json_with_a_charset_is_json(client):
    r = client.post("/api/runs", content=b'{"procedure": "nope"}',
                    headers={**AUTH, "Content-Type": "application/json; charset=utf-8"})
    assert r.status_code == 422 and "unknown procedure" in r.json()["detail"]


def test_a_body_over_the_limit_is_refused_before_it_is_parsed(client):
    big = b'{"procedure": "' + b"x" * MAX_BODY_BYTES + b'"}'
    r = client.post("/api/runs", content=big,
                    headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 413 and str(MAX_BODY_BYTES) in r.json()["detail"]


def _call(guard, headers, chunks):
    """Run one request through the guard alone; returns (status, chunks read, app called)."""
    pulled, called, sent = [], [], []

    async def receive():
        chunk = chunks[len(pulled)] if len(pulled) < len(chunks) else b""
        pulled.append(chunk)
        return {"type": "http.request", "body": chunk, "more_body": len(pulled) < len(chunks)}

    async def send(message):
        sent.append(message)

    async def app(scope, receive, send):
        called.append(True)
        await send({"type": "http.response.start", "status": 204, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    scope = {"type": "http", "method": "POST", "path": "/api/runs", "client": ("127.0.0.1", 1),
             "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()]}
    asyncio.run(Guard(app, hosts=frozenset({"localhost"}), token=lambda: TOKEN)(
        scope, receive, send))
    return sent[0]["status"], len(pulled), bool(called)


def test_the_token_is_checked_before_a_byte_of_the_body_is_read():
    headers = {"Host": "localhost", "Content-Type": "application/json",
               "Content-Length": str(200 * 1024 * 1024)}
    assert _call(Guard, headers, [b"x" * 1024] * 10) == (401, 0, False)
    # with the token, a declared length over the limit is refused unread too
    assert _call(Guard, headers | AUTH, [b"x" * 1024] * 10) == (413, 0, False)


def test_a_chunked_body_is_read_only_up_to_the_limit():
    headers = {"Host": "localhost", "Content-Type": "application/json", **AUTH}
    chunks = [b"x" * 1024] * 1000  # 1 MB without a Content-Length
    status, pulled, called = _call(Guard, headers, chunks)
    assert (status, called) == (413, False) and pulled == MAX_BODY_BYTES // 1024 + 1
    assert _call(Guard, headers, [b"{}"]) == (204, 1, True)


@pytest.mark.parametrize("value", [b"\xb2", "9" * 5000, "-1", "1e3", "\u0661"])
def test_a_last_event_id_that_is_not_an_event_number_is_400(client, value):
    if isinstance(value, str):
        value = value.encode("utf-8")
    r = client.get("/api/events", headers={"Last-Event-ID": value})
    assert r.status_code == 400 and "Last-Event-ID" in r.json()["detail"]


def test_not_found_never_names_where_the_records_are(client):
    for path in ("/api/runs/20200101-000000-abcdef", "/api/runs/20200101-000000-abcdef/report"):
        r = client.get(path)
        assert r.status_code == 404 and "secret-records-dir" not in r.text
    r = client.post("/api/runs", json={"procedure": "fit", "parent_run": "20200101-000000-abcdef"},
                    headers=AUTH)
    assert r.status_code in (422, 503) and "secret-records-dir" not in r.text


def test_a_validation_error_does_not_echo_the_input(client):
    r = client.post("/api/runs", json={"procedure": "eol", "serial": "x" * 60_000},
                    headers=AUTH)
    assert r.status_code == 422 and len(r.content) < 2_000  # clipped, not 60 kB
    r = client.post("/api/runs", json={f"k{i}": i for i in range(2_000)}, headers=AUTH)
    assert r.status_code == 422 and len(r.content) < 10_000


@pytest.mark.parametrize("path", ["/api/status", "/", "/api/runs/nope", "/static/app.js",
                                  "/openapi.json"])
def test_every_answer_says_nosniff_and_no_framing(client, path):
    r = client.get(path)
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["x-frame-options"] == "DENY"
    assert "frame-ancestors 'none'" in r.headers["content-security-policy"]


@pytest.mark.parametrize(("method", "path"), [
    ("GET", "/api/runs/" + "2" * 5_000),  # a run id in the URL
    ("GET", "/api/runs/" + "2" * 5_000 + "/report"),
    ("GET", "/api/runs?serial=" + "P" * 5_000),  # a serial in the query
    ("POST", "/api/runs/20200101-000000-abcdef/prompts/" + "p" * 5_000),
    ("POST", "/api/runs/" + "2" * 5_000 + "/abort"),
])
def test_no_answer_echoes_a_long_input_whole(client, method, path):
    """Issue 29.6: a 5,000-character run id (serial, prompt id) is clipped where an error
    echoes it."""
    r = client.request(method, path, headers=AUTH, json={"answer": "OK"} if "prompts" in path
                       else None)
    assert 400 <= r.status_code < 500 and len(r.content) < 500, (r.status_code, len(r.content))
    echoed = max(("2" * 70, "P" * 70, "p" * 70), key=lambda run: run in r.text)
    assert echoed not in r.text  # clipped where it is echoed at all
    if echoed[:40] in r.text:
        assert "5000 characters" in r.text


def test_the_cli_clips_a_long_run_id_too(tmp_path):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "rig", "runs", "show", "2" * 5_000],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and len(out.stderr) < 300 and "5000 characters" in out.stderr


@pytest.mark.parametrize(("client_address", "loopback"), [
    ("::ffff:127.0.0.1", True),  # an IPv4 client of a dual-stack socket
    ("::ffff:127.3.2.1", True),
    ("::1", True),
    ("::ffff:10.0.0.7", False),
    ("10.0.0.7", False),
])
def test_an_ipv4_mapped_loopback_client_is_loopback(client_address, loopback):
    """Issue 29.6: reading without the token is loopback's, however its address is written."""
    from rig.daemon.auth import is_loopback

    assert is_loopback(client_address) is loopback
    seen = []

    async def app(scope, receive, send):
        seen.append(scope["path"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    sent = []

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "method": "GET", "path": "/api/status", "headers": [
        (b"host", b"127.0.0.1")], "client": (client_address, 50000)}
    asyncio.run(Guard(app, hosts=frozenset({"127.0.0.1"}), token=lambda: TOKEN)(
        scope, receive, send))
    assert (sent[0]["status"] == 200) is loopback and bool(seen) is loopback
