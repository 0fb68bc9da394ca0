"""Issue 20.3: the daemon cannot be starved — event-stream clients are bounded (503 over
it), descriptors are kept for the records, and reads from another machine need the token
unless ``[daemon] public_reads``. Many clients beside a run: the run still files its record.
Every connection here is to 127.0.0.1; the other machine's address is only a string in
the ASGI scope, no traffic goes to it."""

import asyncio
import contextlib
import json
import signal
import socket
import time
from pathlib import Path

import pytest

from rig.bench.daemon import TOKEN as BENCH_TOKEN
from rig.bench.daemon import serving
from rig.daemon import StationService
from rig.daemon.guard import Guard, raise_fd_limit
from tests.helpers import poll_until
from tests.rig.test_daemon import AUTH, TOKEN, WAIT_S, fast_config

pytestmark = pytest.mark.long(20)  # wall seconds of a worker: handed out first

CLIENTS = 60
BOUND = 16


def open_stream(port: int) -> tuple[socket.socket, int]:
    """A raw event-stream client: the status code of its answer, its socket kept open."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
    sock.sendall(f"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
    head = b""
    while b"\r\n" not in head:
        chunk = sock.recv(1024)
        assert chunk, "the daemon closed the connection without an answer"
        head += chunk
    return sock, int(head.split(b" ", 2)[1])


def test_many_event_clients_beside_a_run_get_503_past_the_bound_and_the_run_is_recorded(
        tmp_path):
    service = StationService(fast_config(tmp_path, max_event_clients=BOUND), sim=True,
                             token=BENCH_TOKEN)  # the token the bench's client sends
    with serving(service) as client:

        def ask(method, path, body=None):  # a connection each: idle ones are closed
            conn = client.connection()
            try:
                return client.request(conn, method, path, body)
            finally:
                conn.close()

        assert ask("POST", "/api/sim/probe", {"action": "insert"})[0] == 200
        deadline = time.monotonic() + WAIT_S
        while ask("GET", "/api/status")[1]["state"] != "ready":
            assert time.monotonic() < deadline, "the probe was never seen"
            time.sleep(0.05)
        status, started = ask("POST", "/api/runs", {"procedure": "eol"})
        assert status == 202
        streams = [open_stream(client.port) for _ in range(CLIENTS)]
        try:
            codes = [code for _, code in streams]
            assert codes.count(200) == BOUND and codes.count(503) == CLIENTS - BOUND
            assert service.hub.subscribers == BOUND
            while ask("GET", "/api/status")[1]["run"] is not None:
                assert time.monotonic() < deadline + WAIT_S, "the run never ended"
                time.sleep(0.1)
        finally:
            for sock, _ in streams:
                sock.close()
        status, record = ask("GET", f"/api/runs/{started['run_id']}")
        assert status == 200 and record["status"] == "pass"
        assert record["summary"]["coefficients_written"] is True
        # the streams that went away free their places
        deadline = time.monotonic() + WAIT_S
        while service.hub.subscribers:
            assert time.monotonic() < deadline, "closed streams still counted"
            time.sleep(0.1)
        sock, code = open_stream(client.port)
        sock.close()
        assert code == 200


def _call(guard, method="GET", client="127.0.0.1", headers=(), scheme="http"):
    """One request through the guard alone; (status, what the app saw)."""
    seen, sent = [], []

    async def app(scope, receive, send):
        seen.append(scope["path"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "method": method, "path": "/api/status", "client": (client, 5000),
             "scheme": scheme,
             "headers": [(b"host", b"127.0.0.1"), *headers]}
    asyncio.run(Guard(app, **guard)(scope, receive, send))
    return sent[0]["status"], seen, sent


def test_reads_from_another_machine_need_the_token_unless_public_reads():
    hosts = frozenset({"127.0.0.1"})
    guard = {"hosts": hosts, "token": lambda: TOKEN}
    assert _call(guard)[0] == 200  # loopback reads as before
    status, seen, sent = _call(guard, client="10.0.0.7")
    assert status == 401 and not seen
    assert "public_reads" in json.loads(sent[1]["body"])["detail"]
    bearer = [(b"authorization", AUTH["Authorization"].encode())]
    assert _call(guard, client="10.0.0.7", headers=bearer, scheme="https")[0] == 200
    # the token never crosses the network in clear: over plain HTTP it is refused
    assert _call(guard, client="10.0.0.7", headers=bearer)[0] == 403
    assert _call({**guard, "public_reads": True}, client="10.0.0.7")[0] == 200


def test_a_request_that_would_eat_the_records_descriptors_is_refused():
    guard = {"hosts": frozenset({"127.0.0.1"}), "token": lambda: None, "reserved_fds": 128}
    status, seen, sent = _call({**guard, "fds_left": lambda: 100})
    assert status == 503 and not seen
    assert (b"retry-after", b"5") in sent[0]["headers"]
    assert _call({**guard, "fds_left": lambda: 500})[0] == 200


def test_the_open_file_limit_is_raised_at_start():
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(1024, hard), hard))
        got = raise_fd_limit(4096)
        assert got == min(4096, hard) == resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


# ------------------------------------------------------------------ issue 29.1: the accept gate

LIMIT = 1024  # systemd's default hard open-file limit
HOLDERS = 1100  # more clients that connect, ask for the event stream and hold, than that


def _hold_streams(port, n, timeout_s, quiet_s=2.0):
    """``n`` sockets that connect to the daemon without blocking and, as each connection
    completes, ask for the event stream; done when ``quiet_s`` pass with none completing.
    The kernel completes a handshake for the daemon's accepted connections and for its
    listen backlog, whatever the daemon's load; the rest stay pending (a full backlog)."""
    import select

    pending, poll = {}, select.poll()
    for _ in range(n):
        sock = socket.socket()
        sock.setblocking(False)
        sock.connect_ex(("127.0.0.1", port))
        pending[sock.fileno()] = sock
        poll.register(sock, select.POLLOUT)
    held = list(pending.values())
    ask = f"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode()
    deadline = time.monotonic() + timeout_s
    last = time.monotonic()
    while pending and time.monotonic() < min(deadline, last + quiet_s):
        for fd, _ in poll.poll(200):
            last = time.monotonic()
            sock = pending.pop(fd)
            poll.unregister(fd)
            if sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0:
                with contextlib.suppress(OSError):
                    sock.send(ask)
    return held


def test_at_a_1024_file_limit_clients_that_connect_and_hold_starve_no_run(tmp_path):
    """rig serve --sim in a process whose open-file limit is 1024 (soft and hard), 1,100
    clients that connect and hold: the daemon never holds more connections than its bound,
    its descriptors stay below the limit less the records' reserve, nothing in its log says
    "Too many open files", the EOL started meanwhile passes and is recorded, and SIGTERM
    ends it with exit 0."""
    import resource
    import subprocess
    import sys
    import urllib.request

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < HOLDERS + 200:  # this process holds the clients' sockets
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 4096), hard))
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{tmp_path / "records"}"\n[sim]\ntime_scale = 0\n'
                       "[stand]\ntimeout_s = 10\n[probe.can]\nsdo_timeout_s = 10\n"
                       "heartbeat_timeout_s = 30\n")
    log = tmp_path / "serve.log"

    def limited():
        resource.setrlimit(resource.RLIMIT_NOFILE, (LIMIT, LIMIT))

    with log.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rig", "serve", "--sim", "--port", "0", "--station",
             str(station)], cwd=tmp_path, stdout=subprocess.PIPE, stderr=err, text=True,
            preexec_fn=limited)
    held = []
    try:
        url = proc.stdout.readline().split("listening on ")[1].strip()
        port = int(url.rsplit(":", 1)[1].strip("/"))

        def ask(method, path, body=None):
            req = urllib.request.Request(
                url + path.lstrip("/"), method=method,
                data=None if body is None else json.dumps(body).encode(),
                headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(req, timeout=WAIT_S) as answer:
                return json.loads(answer.read())

        def fds():
            return len(list((Path("/proc") / str(proc.pid) / "fd").iterdir()))

        # the probe put in as soon as the daemon answers (with the fixture empty it would
        # listen heartbeat_timeout_s, 30 s here, before it said "waiting-for-probe")
        poll_until(lambda: ask("GET", "/api/status")["state"], "the daemon to serve")
        ask("POST", "/api/sim/probe", {"action": "insert"})
        poll_until(lambda: ask("GET", "/api/status")["state"], "the probe to be seen",
                   accept=lambda s: s == "ready", timeout_s=WAIT_S)
        bound = ask("GET", "/api/status")["connections"]["max"]
        assert bound < LIMIT - 128  # below the limit, with the records' reserve to spare
        held = _hold_streams(port, HOLDERS, timeout_s=30.0)  # the rest wait in the backlog
        most = fds()
        run_id = ask("POST", "/api/runs", {"procedure": "eol"})["run_id"]

        def ended():
            nonlocal most
            most = max(most, fds())
            return ask("GET", "/api/status")["run"] is None

        poll_until(ended, "the run to end", timeout_s=WAIT_S)
        most = max(most, fds())
        status = ask("GET", "/api/status")
        assert status["connections"]["open"] <= bound
        assert most <= LIMIT - 128, most  # the records' reserve was never touched
        record = ask("GET", f"/api/runs/{run_id}")
        assert record["status"] == "pass", record.get("error")
        assert record["summary"]["coefficients_written"] is True
    finally:
        for sock in held:
            sock.close()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(WAIT_S)
    assert code == 0
    text = log.read_text()
    assert "Too many open files" not in text and "Traceback" not in text, text[-3000:]
    assert "connections up to" in text


def test_the_accept_gate_serves_tls_when_the_server_is_configured_for_it(tmp_path):
    """The gate accepts in uvicorn's place: a server configured with a certificate still
    speaks TLS only (a plain request gets no HTTP answer), verified against its CA."""
    import ssl
    import threading
    import urllib.request

    import uvicorn

    from rig.cli.serve import DaemonServer, gate_for, listen, url_of
    from rig.daemon import create_app
    from tests.rig.records.test_central_tls import certificate_authority, server_certificate

    ca_file, ca = certificate_authority(tmp_path, "station-ca")
    crt, key = server_certificate(tmp_path, ca)
    service = StationService(fast_config(tmp_path), sim=True, token=TOKEN)
    sock = listen("127.0.0.1", 0)
    server = DaemonServer(
        uvicorn.Config(create_app(service), log_level="warning", lifespan="on",
                       ssl_certfile=str(crt), ssl_keyfile=str(key)),
        service, gate_for(service, None))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        poll_until(lambda: server.started, "the server to start", timeout_s=WAIT_S)
        url = url_of(sock).replace("http://", "https://")
        context = ssl.create_default_context(cafile=str(ca_file))
        with urllib.request.urlopen(url + "api/status", context=context,
                                    timeout=WAIT_S) as answer:
            assert json.loads(answer.read())["station"] == service.config.name
        plain = socket.create_connection(sock.getsockname()[:2], timeout=WAIT_S)
        plain.sendall(b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert not plain.recv(1024).startswith(b"HTTP/")  # no plain-text answer
        plain.close()
    finally:
        server.should_exit = True
        thread.join(WAIT_S)
        service.close()
