"""What the central store costs and how fast it takes runs: ``python -m rig.bench.records``.

A throwaway PostgreSQL (``rig.records.pgcluster``: Debian's server binaries, a Unix
socket, no TCP) and, for a slow or hung store, a proxy on a Unix socket in front of it
that delays every client → server chunk (``--latency-s``, default 1 s) or never passes
anything on. It measures
- sync throughput: a backlog of ``--runs`` synthetic EOL runs (as the station files them)
  pushed by one `rig records sync`, in runs per second;
- the added time of an EOL (`rig eol --sim --json`, in this process, the spawned
  background sync included) with the store up, down (nothing listens), hung (accepts,
  never answers) and slow, against a station with no central store: wall time, and the
  CPU time of the EOL's process (on the virtual clock a simulated EOL is CPU-bound, and
  its CPU time does not depend on what else loads the host); the conditions take turns
  so a change of the host's load is shared;
- what the central store puts on an EOL's own path, part by part;
- the time of a ``GET /metrics`` scrape of `rig serve --sim` (a real uvicorn on a loopback
  port), with the backlog of the throughput run queued.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from rig.config import RecordsConfig, StationConfig
from rig.records import central
from rig.records.central import Settings
from rig.records.outbox import Outbox
from rig.records.pgcluster import PORT, Cluster
from rig.records.store import RecordStore
from rig.records.sync import sync
from rig.records.synthetic import make_runs


class DelayProxy:
    """A Unix-socket proxy to a PostgreSQL socket: each chunk from the client reaches the
    server ``delay_s`` later (None: never), answers come back at once. Latency, not a
    bandwidth limit: chunks in flight overlap."""

    def __init__(self, target: Path, directory: Path, delay_s: float | None) -> None:
        self.target, self.delay_s = target, delay_s
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / f".s.PGSQL.{PORT}"
        self.server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.server.bind(str(self.path))
        self.server.listen(64)
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        if self.delay_s is None:  # hung: take everything, answer nothing
            with contextlib.suppress(OSError):
                while client.recv(65536):
                    pass
            client.close()
            return
        upstream = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        upstream.connect(str(self.target))
        queue: list[tuple[float, bytes]] = []
        ready = threading.Condition()

        def read_client() -> None:
            with contextlib.suppress(OSError):
                while data := client.recv(65536):
                    with ready:
                        queue.append((time.monotonic() + self.delay_s, data))
                        ready.notify()
            with ready:
                queue.append((0.0, b""))
                ready.notify()

        def write_upstream() -> None:
            while True:
                with ready:
                    while not queue:
                        ready.wait()
                    due, data = queue.pop(0)
                time.sleep(max(0.0, due - time.monotonic()))
                if not data:
                    with contextlib.suppress(OSError):
                        upstream.shutdown(socket.SHUT_WR)
                    return
                with contextlib.suppress(OSError):
                    upstream.sendall(data)

        def read_upstream() -> None:
            with contextlib.suppress(OSError):
                while data := upstream.recv(65536):
                    client.sendall(data)
            for s in (client, upstream):
                with contextlib.suppress(OSError):
                    s.close()

        for target in (read_client, write_upstream, read_upstream):
            threading.Thread(target=target, daemon=True).start()

    def close(self) -> None:
        self._stop.set()
        self.server.close()


def _records_base() -> Path:
    # records on tmpfs when there is one: the benchmark measures the sync, not this disk
    shm = Path("/dev/shm")
    return Path(tempfile.mkdtemp(prefix="rig-bench-", dir=shm if shm.is_dir() else None))


def _migrate(url: str) -> None:
    settings = Settings(url)
    with central.connect(settings) as conn:
        central.migrate(conn, settings.shown, "bench")


def throughput(cluster: Cluster, base: Path, runs: int, batch: int) -> tuple[dict[str, Any], Path]:
    url = cluster.create_database("bench_throughput")
    _migrate(url)
    config = StationConfig(name="EOL-B", records_dir=base / "throughput",
                           records=RecordsConfig(central=url, batch_runs=batch))  # fmt: skip
    store = RecordStore.of(config)
    t0 = time.perf_counter()
    make_runs(store, runs, station=config.name, serials=max(1, runs // 5))
    made_s = time.perf_counter() - t0
    backlog = store.outbox.backlog()
    result = sync(config)
    again = sync(config)
    return {
        "runs": runs,
        "backlog": backlog,
        "batch_runs": batch,
        "made_s": round(made_s, 1),
        "sync_s": round(result.seconds, 2),
        "runs_per_s": round(result.pushed / result.seconds, 1) if result.seconds else None,
        "pushed": result.pushed,
        "left": result.backlog,
        "error": result.error,
        "empty_sync_s": round(again.seconds, 3),
    }, Path(config.records_dir)


def _station_file(directory: Path, name: str, url: str | None) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    text = f'name = "{name}"\nrecords_dir = "runs"\n'
    if url:
        text += f'[records]\ncentral = "{url}"\nconnect_timeout_s = 5\n'
    path = directory / "station.toml"
    path.write_text(text)
    return path


def _eol(station: Path) -> tuple[float, float, int]:
    """One `rig eol --sim --json` in this process: (wall s, CPU s of this process, exit)."""
    from typer.testing import CliRunner

    from rig.cli import app

    t0, c0 = time.perf_counter(), time.process_time()
    result = CliRunner().invoke(app, ["eol", "--sim", "--json", "--station", str(station)])
    return time.perf_counter() - t0, time.process_time() - c0, result.exit_code


@contextlib.contextmanager
def _proxy(target: Path, directory: Path, delay_s: float | None) -> Iterator[str]:
    """A ``DelayProxy`` in a process of its own (its work is not the EOL's CPU time)."""
    delay = "hung" if delay_s is None else str(delay_s)
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig.bench.records", "--proxy", str(target), str(directory), delay],
        stdin=subprocess.PIPE,
    )
    socket_file = directory / f".s.PGSQL.{PORT}"
    deadline = time.monotonic() + 30
    while not socket_file.exists():
        if time.monotonic() > deadline or proc.poll() is not None:
            raise RuntimeError("the proxy did not start")
        time.sleep(0.02)
    try:
        yield f"postgresql://rig_admin@/bench_eol?host={directory}&port={PORT}"
    finally:
        proc.stdin.close()  # type: ignore[union-attr]
        proc.wait(30)


def _serve_proxy(target: str, directory: str, delay: str) -> None:
    proxy = DelayProxy(Path(target), Path(directory), None if delay == "hung" else float(delay))
    sys.stdin.read()  # until the benchmark closes it
    proxy.close()


@contextlib.contextmanager
def _conditions(cluster: Cluster, base: Path, latency_s: float) -> Iterator[dict[str, Path]]:
    url = cluster.create_database("bench_eol")
    _migrate(url)
    target = cluster.socket_dir / f".s.PGSQL.{PORT}"
    with (
        _proxy(target, base / "slow-proxy", latency_s) as slow_url,
        _proxy(target, base / "hung-proxy", None) as hung_url,
    ):
        yield {
            "none": _station_file(base / "none", "EOL-none", None),
            "up": _station_file(base / "up", "EOL-up", url),
            "down": _station_file(base / "down", "EOL-down",
                                  f"postgresql://rig_admin@/x?host={base}/nothing&port={PORT}"),
            "hung": _station_file(base / "hung", "EOL-hung", hung_url),
            "slow": _station_file(base / "slow", "EOL-slow", slow_url),
        }  # fmt: skip


def eol_overhead(cluster: Cluster, base: Path, eols: int, latency_s: float) -> dict[str, Any]:
    with _conditions(cluster, base / "eol", latency_s) as stations:
        _eol(stations["up"])  # warm-up: imports, the simulated bench's first start
        walls: dict[str, list[float]] = {name: [] for name in stations}
        cpus: dict[str, list[float]] = {name: [] for name in stations}
        codes: dict[str, list[int]] = {name: [] for name in stations}
        for _ in range(eols):
            for name, station in stations.items():
                wall, cpu, code = _eol(station)
                walls[name].append(wall)
                cpus[name].append(cpu)
                codes[name].append(code)
        # the runs the background syncs forwarded (a slow store takes seconds per sync)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and any(
            Outbox(stations[n].parent / "runs").backlog() for n in ("up", "slow")
        ):
            time.sleep(0.5)
        backlogs = {n: Outbox(s.parent / "runs").backlog() for n, s in stations.items()}
    base_median = statistics.median(walls["none"])
    base_cpu = statistics.median(cpus["none"])
    out: dict[str, Any] = {}
    for name, values in walls.items():
        median, cpu = statistics.median(values), statistics.median(cpus[name])
        out[name] = {
            "median_s": round(median, 3),
            "min_s": round(min(values), 3),
            "added_pct": round(100 * (median - base_median) / base_median, 2),
            "cpu_s": round(cpu, 3),
            "added_cpu_pct": round(100 * (cpu - base_cpu) / base_cpu, 2),
            "exit_codes": sorted(set(codes[name])),
            "backlog_after": backlogs[name],
        }
    return out


def scrape(records: Path, n: int) -> dict[str, Any]:
    from rig.bench.daemon import serving, summary
    from rig.daemon import StationService

    url = f"postgresql://rig_admin@/x?host={records}/nothing&port={PORT}"  # down: it waits
    Outbox(records).requeue_all()  # the worst case: the whole backlog owed
    RecordStore(records, Outbox(records)).catch_up()
    config = replace(StationConfig(), records_dir=records,
                     records=RecordsConfig(central=url, sync_interval_s=3600))  # fmt: skip
    times, size = [], 0
    with serving(StationService(config, sim=True).start()) as client:
        conn = client.connection()
        for _ in range(n):
            t0 = time.perf_counter()
            conn.request("GET", "/metrics")
            response = conn.getresponse()
            body = response.read()
            times.append((time.perf_counter() - t0) * 1000)
            assert response.status == 200, body
            size = len(body)
        conn.close()
    backlog = Outbox(records).backlog()
    return {"scrapes": n, "bytes": size, "backlog": backlog, "summary": summary(times)}


def path_cost(records: Path, eol_runs: Path, n: int = 200) -> dict[str, Any]:
    """The parts of the central store that lie on an EOL's own path, each timed alone: the
    enqueue at every save of run.json (on a disk, not tmpfs), the catch-up at start over a
    records directory of ``records`` size, and the spawn of the background sync."""
    import json

    from rig.records.outbox import spawn_background_sync

    saves = max(
        (json.loads(p.read_text()).get("revision", 0) for p in eol_runs.glob("*/*/run.json")),
        default=0,
    )
    with tempfile.TemporaryDirectory() as disk:
        box = Outbox(Path(disk))
        box.enqueue("20261201-060000-aaaaaa", "PR-000100/20261201-060000-aaaaaa", 0)
        t0 = time.perf_counter()
        for i in range(n):
            box.enqueue("20261201-060000-aaaaaa", "PR-000100/20261201-060000-aaaaaa", i + 1)
        enqueue_ms = 1000 * (time.perf_counter() - t0) / n
    store = RecordStore(records, Outbox(records))
    t0 = time.perf_counter()
    store.catch_up()
    catch_up_ms = 1000 * (time.perf_counter() - t0)
    down = StationConfig(records_dir=records, records=RecordsConfig(
        central=f"postgresql://rig_admin@/x?host={records}/nothing&port={PORT}"))  # fmt: skip
    t0 = time.perf_counter()
    for _ in range(20):
        spawn_background_sync(down, None)
    spawn_ms = 1000 * (time.perf_counter() - t0) / 20
    return {
        "saves_per_eol": saves,
        "enqueue_ms": round(enqueue_ms, 3),
        "catch_up_ms": round(catch_up_ms, 2),
        "runs_in_records": len(store.revisions()),
        "spawn_ms": round(spawn_ms, 2),
        "total_ms": round(saves * enqueue_ms + catch_up_ms + spawn_ms, 1),
    }


def import_cost_s() -> float:
    """What loading the PostgreSQL client adds to a `rig eol` process (once per process)."""
    code = ("import time, rig.cli; t = time.perf_counter(); import rig.records.central; "
            "print(time.perf_counter() - t)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)  # fmt: skip
    return float(out.stdout)


def main() -> None:
    if sys.argv[1:2] == ["--proxy"]:
        _serve_proxy(*sys.argv[2:5])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1000, help="backlog for the throughput")
    parser.add_argument("--batch", type=int, default=50, help="runs per transaction")
    parser.add_argument("--eols", type=int, default=5, help="EOLs per condition")
    parser.add_argument("--latency-s", type=float, default=1.0, help="the slow store's delay")
    parser.add_argument("--scrapes", type=int, default=200, help="GET /metrics to time")
    args = parser.parse_args()
    base = _records_base()
    print(f"records in {base}; {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    with Cluster() as cluster:
        found, records = throughput(cluster, base, args.runs, args.batch)
        print(f"sync throughput: {found['pushed']} runs in {found['sync_s']} s = "
              f"{found['runs_per_s']} runs/s (backlog {found['backlog']}, {found['batch_runs']} "
              f"per transaction; {found['left']} left, error {found['error']}); a sync with "
              f"nothing to push {found['empty_sync_s']} s; the backlog took "
              f"{found['made_s']} s to file")  # fmt: skip
        print(f"metrics scrape: {scrape(records, args.scrapes)}")
        print(f"loading the PostgreSQL client: {1000 * import_cost_s():.0f} ms once per process")
        overhead = eol_overhead(cluster, base, args.eols, args.latency_s)
        print(f"EOL wall time ({args.eols} per condition, taking turns; slow = "
              f"{args.latency_s:g} s latency):")  # fmt: skip
        for name, row in overhead.items():
            print(f"  {name:5} wall median {row['median_s']:.3f} s (min {row['min_s']:.3f}) "
                  f"{row['added_pct']:+.2f} %; CPU {row['cpu_s']:.3f} s "
                  f"{row['added_cpu_pct']:+.2f} %; exit {row['exit_codes']}, left queued "
                  f"{row['backlog_after']}")  # fmt: skip
        cost = path_cost(records, base / "eol" / "up" / "runs")
        wall = overhead["none"]["median_s"]
        print(f"on the EOL's path, timed alone: {cost['saves_per_eol']} saves x "
              f"{cost['enqueue_ms']} ms enqueue + catch-up {cost['catch_up_ms']} ms "
              f"({cost['runs_in_records']} runs) + spawn {cost['spawn_ms']} ms = "
              f"{cost['total_ms']} ms = {100 * cost['total_ms'] / 1000 / wall:.2f} % of the "
              f"simulated EOL's {wall:.2f} s wall")  # fmt: skip


if __name__ == "__main__":
    main()
