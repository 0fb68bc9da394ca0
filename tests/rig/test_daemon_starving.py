"""Issue 20.3: the daemon cannot be starved — event-stream clients are bounded (503 over
it), descriptors are kept for the records, and reads from another machine need the token
unless ``[daemon] public_reads``. Many clients beside a run: the run still files its record.
Every connection here is to 127.0.0.1; the other machine's address is only a string in
the ASGI scope, no traffic goes to it."""

import asyncio
import json
import socket
import time

from rig.bench.daemon import TOKEN as BENCH_TOKEN
from rig.bench.daemon import serving
from rig.daemon import StationService
from rig.daemon.guard import Guard, raise_fd_limit
from tests.rig.test_daemon import AUTH, TOKEN, WAIT_S, fast_config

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
                assert time.monotonic() < deadline + 5 * WAIT_S, "the run never ended"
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
