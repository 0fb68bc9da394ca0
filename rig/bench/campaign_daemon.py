"""The fault campaign's daemon run (``rig.bench.campaign``): descriptor exhaustion. `rig
serve --sim` runs in a process whose open-file limit is systemd's default (1,024, soft and
hard) with the campaign's records; the probe is put in, a number of clients connect, ask
for the event stream and hold, and the EOL is started through the API among them. Then
the clients go, SIGTERM stops the daemon, and the run is checked as every run is (record,
index, EEPROM, captures, report) — and the daemon's descriptors never came near the limit
(its records' reserve untouched), its log has no "Too many open files" and no traceback,
it exited 0."""

from __future__ import annotations

import contextlib
import json
import resource
import select
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from rig.bench.campaign_checks import Checks
from rig.bench.campaign_faults import Scenario

LIMIT = 1024  # systemd's default open-file limit
RESERVED_FDS = 128  # [daemon] reserved_fds, the default
WAIT_S = 300.0  # wall: the longest any one wait may take


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (LIMIT, LIMIT))


def hold(port: int, n: int, timeout_s: float = 60.0) -> list[socket.socket]:
    """``n`` clients that connect without blocking and ask for the event stream as each
    connection completes (some wait in the kernel's backlog); their sockets, open."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < n + 256:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, n + 1024), hard))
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
    while pending and time.monotonic() < deadline:
        for fd, _ in poll.poll(200):
            sock = pending.pop(fd)
            poll.unregister(fd)
            if sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0:
                with contextlib.suppress(OSError):
                    sock.send(ask)
    return held


def run(c: Checks, k: int, s: Scenario, serial: str, station: Path, previous: int,
        before: set[Path]) -> None:
    log = c.root / f"serve-{k}.log"
    eeprom = c.records / ".sim-probe" / f"{serial}.eeprom"
    with log.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rig", "serve", "--sim", "--port", "0", "--station",
             str(station)], cwd=c.root, stdout=subprocess.PIPE, stderr=err, text=True,
            preexec_fn=_limited)
    held: list[socket.socket] = []
    status: dict[str, Any] = {}
    most, problem = 0, None
    where = f"run {k} (daemon: {s.name}, {serial})"
    try:
        url = proc.stdout.readline().split("listening on ")[-1].strip()  # type: ignore[union-attr]

        def ask(method: str, path: str, body: Any = None) -> tuple[int, Any]:
            req = urllib.request.Request(
                url + path, method=method, headers={"Content-Type": "application/json"},
                data=None if body is None else json.dumps(body).encode())
            try:
                with urllib.request.urlopen(req, timeout=WAIT_S) as answer:
                    return answer.status, json.loads(answer.read())
            except urllib.error.HTTPError as exc:
                return exc.code, exc.read().decode(errors="replace")

        def fds() -> int:
            with contextlib.suppress(OSError):
                return len(list(Path(f"/proc/{proc.pid}/fd").iterdir()))
            return 0

        def until(what: str, ok: Any) -> dict[str, Any]:
            nonlocal most
            deadline = time.monotonic() + WAIT_S
            while time.monotonic() < deadline:
                most = max(most, fds())
                got = ask("GET", "api/status")[1]
                if isinstance(got, dict) and ok(got):
                    return got
                time.sleep(0.2)
            raise TimeoutError(f"{what} did not happen within {WAIT_S:g} s")

        until("the daemon's start", lambda st: st["state"] != "starting")
        ask("POST", "api/sim/probe", {"action": "insert", "serial": serial})
        until("the probe to be seen", lambda st: st["state"] in ("ready", "finished"))
        held = hold(int(url.rstrip("/").rsplit(":", 1)[1]), s.holders)
        code, started = ask("POST", "api/runs", {"procedure": "eol", "again": True})
        if code != 202:
            problem = f"the EOL was refused: {code} {started}"
        else:
            status = until("the run's end", lambda st: st["run"] is None
                           and (st["last_result"] or {}).get("run_id") == started["run_id"])
    except (OSError, TimeoutError, ValueError, IndexError) as exc:
        problem = f"{type(exc).__name__}: {exc}"
    finally:
        for sock in held:
            sock.close()
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
            problem = problem or "it did not stop within 300 s of SIGTERM"
    result = status.get("last_result") or {}
    c.counts[(s.kind, s.name)] += 1
    c.outcomes[result.get("status") or "daemon failed"] += 1
    c.checked += 1
    c.tally["daemon runs among clients that hold"] += 1
    text = log.read_text()
    if problem:
        c.violations.append(f"{where}: {problem}")
    if code != 0:
        c.violations.append(f"{where}: rig serve exited {code} after SIGTERM")
    if "Too many open files" in text or "Traceback" in text:
        c.violations.append(f"{where}: its log says: {text[-600:]}")
    if most > LIMIT - RESERVED_FDS:
        c.violations.append(f"{where}: {most} descriptors open, the records' reserve touched")
    c.tally["most descriptors of a daemon among clients"] = max(
        c.tally["most descriptors of a daemon among clients"], most)
    new = sorted(set(c._run_dirs()) - before)
    run_dir = new[-1] if new else None
    if run_dir is not None:
        c.follow = None
    recorded = run_dir if run_dir is not None and (run_dir / "run.json").exists() else None
    if recorded is not None:
        c._check_reconciled(k)  # its start reconciled the records, as any start does
    if recorded is None or not result:
        c._check_eeprom(where, eeprom, serial, previous, None, False, None)
        return
    record = json.loads((recorded / "run.json").read_text())
    if not (record["status"] == result["status"] == c._indexed(recorded.name)):
        c.violations.append(f"{where}: the daemon said {result['status']}, run.json "
                            f"{record['status']}, index {c._indexed(recorded.name)}")
    if result.get("report") is not None and not (recorded / "report.html").exists():
        c.violations.append(f"{where}: the daemon links a report that does not exist")
    written = result.get("coefficients_crc") if result.get("coefficients_written") else None
    c._check_files(where, recorded, False)
    c._check_identify(where, recorded, serial)
    c._check_sequence(where, s, recorded)
    c._check_eeprom(where, eeprom, serial, previous, written, False, recorded)
    summary = record.get("summary") or {}
    c._check_truth(where, {"probe_calibration": summary.get("probe_calibration"),
                           "instruction": result.get("instruction"),
                           "coefficients_crc": summary.get("coefficients_crc")},
                   eeprom, previous)
