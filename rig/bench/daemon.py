"""How fast the daemon answers, on the default simulated bench: ``python -m rig.bench.daemon``.

A real uvicorn server on a free loopback port (as `rig serve --sim` runs it) and a client
of the standard library, measuring
- the latency of ``GET /api/status``, idle and while an EOL runs;
- from ``POST /api/runs`` to its 202 answer, and to the run's first event on an event
  stream opened beforehand;
- the wall time of a whole EOL through the daemon (POST → ``run_ended`` on the stream).
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import resource
import statistics
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from urllib.parse import urlsplit

import uvicorn

from rig.cli.serve import DaemonServer, gate_for, listen, url_of
from rig.config import StationConfig
from rig.daemon import StationService, create_app

TOKEN = "bench-token-0123456789abcdef"


class Client:
    def __init__(self, url: str) -> None:
        parts = urlsplit(url)
        self.host, self.port = parts.hostname, parts.port

    def connection(self) -> http.client.HTTPConnection:
        return http.client.HTTPConnection(self.host, self.port, timeout=60)

    def request(self, conn, method: str, path: str, body: dict | None = None):
        headers = {"Authorization": f"Bearer {TOKEN}"}
        data = None
        if method != "GET":
            data, headers["Content-Type"] = json.dumps(body or {}).encode(), "application/json"
        conn.request(method, path, body=data, headers=headers)
        response = conn.getresponse()
        return response.status, json.loads(response.read() or b"null")


class EventReader(threading.Thread):
    """An SSE client: notes when each event arrived (time.perf_counter)."""

    def __init__(self, client: Client) -> None:
        super().__init__(daemon=True)
        self.conn = client.connection()
        self.conn.request("GET", "/api/events")
        self.response = self.conn.getresponse()
        self.events: list[tuple[float, str, dict]] = []
        self.arrived = threading.Condition()

    def run(self) -> None:
        kind = None
        for raw in self.response:
            line = raw.decode().rstrip("\n")
            if line.startswith("event:"):
                kind = line[6:].strip()
            elif line.startswith("data:"):
                with self.arrived:
                    self.events.append((time.perf_counter(), kind, json.loads(line[5:])))
                    self.arrived.notify_all()

    def wait_for(self, kind: str, after: float, timeout_s: float = 300.0) -> tuple[float, dict]:
        deadline = time.monotonic() + timeout_s
        with self.arrived:
            while True:
                for t, k, data in self.events:
                    if k == kind and t >= after:
                        return t, data
                if not self.arrived.wait(max(0.0, deadline - time.monotonic())):
                    raise TimeoutError(f"no {kind} event within {timeout_s} s")


@contextlib.contextmanager
def serving(service: StationService) -> Iterator[Client]:
    """``service`` (started) served on a free loopback port in a thread, as ``rig serve``
    serves it; a client of it. On leaving, the server stops and the service closes."""
    sock = listen("127.0.0.1", 0)
    server = DaemonServer(
        uvicorn.Config(create_app(service), log_level="warning", lifespan="on"), service,
        gate_for(service, resource.getrlimit(resource.RLIMIT_NOFILE)[0]),
    )
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        while not server.started:
            time.sleep(0.01)
        yield Client(url_of(sock))
    finally:
        server.should_exit = True
        thread.join(60)
        service.close()


def latencies_ms(client: Client, n: int) -> list[float]:
    conn, out = client.connection(), []
    for _ in range(n):
        t0 = time.perf_counter()
        status, _ = client.request(conn, "GET", "/api/status")
        out.append((time.perf_counter() - t0) * 1000)
        assert status == 200
    conn.close()
    return out


def summary(values_ms: list[float]) -> str:
    values = sorted(values_ms)
    p95 = values[min(len(values) - 1, round(0.95 * (len(values) - 1)))]
    return (f"median {statistics.median(values):.2f} ms, p95 {p95:.2f} ms, "
            f"max {values[-1]:.2f} ms (n={len(values)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=300, help="status requests per phase")
    parser.add_argument("--runs", type=int, default=2, help="EOLs to time")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as records:
        config = replace(StationConfig(), records_dir=Path(records))
        with serving(StationService(config, sim=True, token=TOKEN).start()) as client:
            print(f"time scale {config.sim.time_scale:g}, probe over {config.probe.interface}")
            print(f"GET /api/status, idle:        {summary(latencies_ms(client, args.requests))}")
            conn = client.connection()
            client.request(conn, "POST", "/api/sim/probe", {"action": "insert"})
            while client.request(conn, "GET", "/api/status")[1]["state"] != "ready":
                time.sleep(0.05)
            reader = EventReader(client)
            reader.start()
            conn.close()
            for i in range(args.runs):
                conn = client.connection()  # uvicorn closes connections idle for 5 s
                t0 = time.perf_counter()
                status, doc = client.request(conn, "POST", "/api/runs", {"procedure": "eol"})
                conn.close()
                t_answer = time.perf_counter()
                assert status == 202, doc
                t_first, _ = reader.wait_for("run_started", t0)
                if i == 0:
                    busy = latencies_ms(client, args.requests)
                t_end, ended = reader.wait_for("run_ended", t0)
                print(
                    f"EOL {i + 1}: POST → 202 {1000 * (t_answer - t0):.1f} ms, "
                    f"→ first event {1000 * (t_first - t0):.1f} ms, "
                    f"→ run_ended {t_end - t0:.2f} s wall ({ended['data']['status']}, "
                    f"cycle {ended['data']['summary']['cycle_time_s']:.1f} s of stand time)"
                )
            print(f"GET /api/status, during EOL:  {summary(busy)}")


if __name__ == "__main__":
    main()
