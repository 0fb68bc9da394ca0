"""The operator page's daemon for the browser tests: `python -m rig serve --sim` started as a
process on a free loopback port (stopped with SIGTERM in the middle of a run where a test
says so, as systemd would), or the same server in the test's own process where the process
is not what a test is about, and what the tests wait for on the page."""

import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import uvicorn
from playwright.sync_api import expect

from rig import config as station_config
from rig.cli.serve import DaemonServer, gate_for, listen, url_of
from rig.daemon import StationService, create_app
from rig.people import account_store
from tests.helpers import ARGON2_FLOOR_TOML, poll_until

TOKEN = "browser-test-token-0123456789"
# as in test_daemon: an EOL in ~6 s of wall time at the default dry run's probe throughput.
# The fixture is empty for the daemon once it has heard no heartbeat for
# heartbeat_timeout_s: each page waits that long for INSERT PROBE. 3 s is six heartbeats;
# a daemon that starts EOLs on its own hears for 10 s, so that a late heartbeat thread
# never looks like a removal and a second insertion (a second, unasked EOL).
STATION_TOML = """\
records_dir = "records"
[probe]
sample_rate_hz = 50
[probe.can]
heartbeat_timeout_s = {heartbeat_timeout_s}
[capture]
samples_per_pose = 50
settle_window_samples = 10
[daemon]
probe_poll_s = 0.1
sse_keepalive_s = 1.0
[sim]
time_scale = 40.0
[people]
""" + ARGON2_FLOOR_TOML


def _station(tmp_path: Path, extra: str, people, auto_start=None) -> Path:
    """The station config the daemon serves, and its accounts."""
    station = tmp_path / "station.toml"
    heard_s = 10.0 if auto_start else 3.0
    station.write_text(STATION_TOML.format(heartbeat_timeout_s=heard_s) + extra)
    accounts = account_store(station_config.load(station))
    for account, credential, roles, name, badge in people:
        accounts.add(account, credential, roles, name=name, badge=badge)
    return station


class Daemon:
    """`python -m rig serve --sim` as a child process (for the tests of the process: its
    SIGTERM, its exit code, the station lock it releases)."""

    def __init__(self, tmp_path: Path, extra: str = "", people=(), args=()) -> None:
        self.station = _station(tmp_path, extra, people)
        self.log = tmp_path / "serve.log"
        self._lines: queue.Queue[str] = queue.Queue()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rig", "serve", "--sim", "--port", "0",
             "--station", str(self.station), *args],
            stdout=subprocess.PIPE, stderr=self.log.open("w"), text=True,
            env={**os.environ, "RIG_TOKEN": TOKEN}, cwd=tmp_path,
        )
        threading.Thread(target=self._read, daemon=True).start()
        self.url = self._wait_for_url()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)

    def _wait_for_url(self, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            if m := re.search(r"listening on (http://\S+)", line):
                return m.group(1)
        raise AssertionError(f"rig serve did not start:\n{self.log.read_text()}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


    def __enter__(self) -> "Daemon":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class ServedDaemon:
    """What `rig serve --sim --port 0` serves (rig.cli.serve: the station config, the
    token, the accept gate, uvicorn over a loopback socket), in this process: a page test
    that is not about the process pays no second interpreter's imports (~2 s of CPU)."""

    def __init__(self, tmp_path: Path, extra: str = "", people=(), auto_start=None) -> None:
        self.station = _station(tmp_path, extra, people, auto_start)
        config = station_config.load(self.station)
        self.service = StationService(config, sim=True, token=TOKEN, auto_start=auto_start)
        sock = listen("127.0.0.1", 0)
        try:
            self.service.start()
            self.server = DaemonServer(
                uvicorn.Config(create_app(self.service, listen_host="127.0.0.1"),
                               log_level="warning", lifespan="on", access_log=False),
                self.service, gate_for(self.service, None))
        except BaseException:
            self.service.close()
            sock.close()
            raise
        self._sock = sock
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]},
                                        name="served daemon", daemon=True)
        self._thread.start()
        poll_until(lambda: self.server.started or not self._thread.is_alive(),
                   "the daemon to serve", timeout_s=60.0)
        assert self.server.started, "the in-process daemon did not start"
        self.url = url_of(sock)

    def stop(self) -> None:
        """As SIGTERM stops `rig serve`: the run in progress aborted, the station closed."""
        self.server.should_exit = True
        self._thread.join(60.0)
        self.service.close()
        self._sock.close()

    def __enter__(self) -> "ServedDaemon":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def wait_for_pose(page, above: int, timeout_s: float = 30.0) -> int:
    """Wait until the page shows "pose k of n" with k > ``above``; returns k. (Polled from
    here: the page's Content-Security-Policy rightly forbids evaluating strings.)"""

    def pose():
        m = re.search(r"pose (\d+) of (\d+)", page.locator("#detail").inner_text())
        return int(m.group(1)) if m else 0

    return poll_until(
        pose, f"the page to show a pose above {above}", accept=lambda k: k > above,
        timeout_s=timeout_s, every_s=0.02,
    )



def insert_probe(page) -> None:
    """Put the simulated probe in from the page (the token given when the dialog asks)
    and wait for READY."""
    page.click("#sim-insert")
    page.fill("#token", TOKEN)
    page.click("#token-ok")
    expect(page.locator("#state")).to_have_text("READY", timeout=15_000)


def ready_page(browser, daemon: Daemon):
    """A page on ``daemon`` from its empty fixture to READY with the probe in."""
    page = browser.new_page()
    page.goto(daemon.url)
    expect(page.locator("#state")).to_have_text("INSERT PROBE", timeout=15_000)
    insert_probe(page)
    return page
