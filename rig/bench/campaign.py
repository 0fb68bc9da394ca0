"""The station's fault campaign: many simulated EOLs with random faults, each checked
against the station's invariants — ``python -m rig.bench.campaign [--runs N] [--seed S]``.

A benchmark, not a test. Each run is ``rig eol --sim --json`` as a user runs it (its own
process; one records directory for the whole campaign, so each probe's EEPROM carries over
from run to run), with one random fault (``rig.bench.campaign_faults``): of the stand, of
the probe, of the operator, of the config, of the records (a full disk, at the report too;
damaged index files; a clock stepped), a SIGKILL at a random moment or at an exact point
inside the EEPROM write, a Ctrl-C or SIGTERM during start-up — or the EOL is run by `rig
serve` at a 1,024-file limit among clients that connect and hold
(``rig.bench.campaign_daemon``). After each run it checks (``rig.bench.campaign_checks``):

- no traceback reached the user, and no record holds one (a bug);
- the exit code, the JSON answer, ``run.json`` and the index agree; a killed run, once the
  next run has reconciled the records, is ``interrupted`` in both, and what its record and
  its redrawn report say the probe holds is what the EEPROM held after the kill;
- the EEPROM: the block the probe activates at its next power-up (the datasheet's rule
  applied to its EEPROM image) is unambiguous and valid; it is the block the record says was
  written, or else the previous calibration (on a probe that had none: none, or the
  nominal block) — or, for a run killed during its write, that run's own block, which its
  record then says had begun; and the next run's identify step, on a probe powered off and
  on again, reads that very block through the real stack;
- every captured pose is on disk, every run has its report, and no answer names a report
  that does not exist (one the disk refused is drawn by the next start).

It prints the counts per fault and outcome and every violation it found; exit 1 if any.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from rig.bench import campaign_daemon
from rig.bench.campaign_checks import Checks, KilledRun, answer_of, is_block_of, power_up_block
from rig.bench.campaign_checks import set_aside_count as _set_aside
from rig.bench.campaign_faults import KILL_IN_THE_WRITE, Scenario, draw, station_toml
from rig.records import RecordStore

RUN_TIMEOUT_S = 300.0  # wall: a run that takes longer is a hang
SERIALS = ("PR-000123", "PR-000124", "PR-000125")
__all__ = ["Campaign", "Scenario", "power_up_block", "report"]


class Campaign(Checks):
    def __init__(self, root: Path, seed: int) -> None:
        self.root, self.rng = root, random.Random(seed)
        self.records = root / "records"
        self.store = RecordStore(self.records)
        self.counts: collections.Counter[tuple[str, str]] = collections.Counter()
        self.outcomes: collections.Counter[str] = collections.Counter()
        self.violations: list[str] = []
        self.expected: dict[str, int] = {}  # serial → CRC its next power-up must show
        self.tally: collections.Counter[str] = collections.Counter()  # what was checked
        self.killed: list[KilledRun] = []  # runs to check once reconciled
        # runs whose last save failed (a full disk): checked once the next start has
        # turned their journal into the record — (k, run dir, the JSON answer)
        self.journaled: list[tuple[int, Path, dict[str, Any]]] = []
        self.owed: list[tuple[int, Path]] = []  # reports the disk refused: drawn next start
        self.last_run: tuple[int, str] | None = None  # (sequence, started_at) of the last run
        self.unsequenced: list[tuple[str, Scenario, Path]] = []
        self.follow: str | None = None  # the probe put back after a kill in its write
        self.checked = 0

    # ------------------------------------------------------------------ one run

    def run(self, k: int, scenario: Scenario | None = None, serial: str | None = None) -> None:
        s = scenario or draw(self.rng)
        serial = serial or self.follow or self.rng.choice(SERIALS)
        station = self.root / f"station-{k}.toml"
        station.write_text(station_toml(self.records, serial, s))
        eeprom = self.records / ".sim-probe" / f"{serial}.eeprom"
        _, previous, _ = power_up_block(eeprom)
        before = set(self._run_dirs())
        if s.kind == "daemon":
            campaign_daemon.run(self, k, s, serial, station, previous, before)
            return
        damaged = self._damage(s.damage) if s.damage else 0
        args = ["eol", "--sim", "--station", str(station), "--json", *s.args]
        if s.kill_at is not None:  # rig eol, its driver patched to die inside the write
            script = f"KILL_AT = {s.kill_at!r}\nARGS = {args!r}\n" + KILL_IN_THE_WRITE
            cmd = [sys.executable, "-c", script]
        else:
            cmd = [sys.executable, "-m", "rig", *args]
        proc = subprocess.Popen(cmd, cwd=self.root, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        if s.action is not None:
            self._act(proc, s, before)
        try:
            out, err = proc.communicate(timeout=RUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            self.fail(k, s, f"hung for {RUN_TIMEOUT_S:g} s")
        new = sorted(set(self._run_dirs()) - before)
        run_dir = new[-1] if new else None
        if run_dir is not None:  # it reconciled (and read the probe the kill left)
            self.follow = None
        killed = proc.returncode == -signal.SIGKILL
        outcome = "killed" if killed else (answer_of(out) or {}).get("verdict") or \
            f"exit {proc.returncode}"
        self.counts[(s.kind, s.name)] += 1
        self.outcomes[outcome] += 1
        self.checked += 1
        where = f"run {k} ({s.kind}: {s.name}, {serial}, {outcome})"
        if "Traceback" in out + err:
            self.violations.append(f"{where}: a traceback reached the user: {err[-400:]}")
        if len(new) > 1:
            self.violations.append(f"{where}: {len(new)} run directories for one attempt")
        if run_dir is not None:  # it got as far as its record: it reconciled the killed ones
            self._check_reconciled(k)
        if s.damage:
            self._check_damage(where, s.damage, damaged, err, run_dir)
        written_crc, doc = None, None
        journaled = False
        if not killed:
            doc = answer_of(out)
            journaled = bool(doc and doc.get("verdict") == "error"
                             and "could not be saved" in (doc.get("error") or ""))
            written_crc = self._check_answer(where, s, proc.returncode, out, run_dir, journaled)
            self._check_report(where, k, doc, run_dir, journaled)
        # a run whose first save the full disk refused has its directory and no run.json
        # yet (its journal holds the record); one killed right after making its directory
        # has nothing the next start could find
        recorded = run_dir if run_dir is not None and (run_dir / "run.json").exists() else None
        owed = bool(doc and doc.get("run_id") and doc.get("report") is None)  # drawn next
        if recorded is not None:
            self._check_files(where, recorded, killed or journaled or owed)
            self._check_identify(where, recorded, serial)
        if run_dir is not None:
            self._check_sequence(where, s, run_dir)
        self._check_eeprom(where, eeprom, serial, previous, written_crc, killed, recorded)
        if doc is not None and doc.get("run_id") is not None:
            self._check_truth(where, doc, eeprom, previous)
        if killed and recorded is not None:
            _, after, block = power_up_block(eeprom)
            self.killed.append(KilledRun(k, recorded, after, previous,
                                         is_block_of(block, recorded)))
            if s.kill_at is not None:
                self.follow = serial  # the probe goes back in: its reading decides the record
        if journaled and run_dir is not None and doc is not None:
            self.journaled.append((k, run_dir, doc))

    def _act(self, proc: subprocess.Popen[str], s: Scenario, before: set[Path]) -> None:
        deadline = time.monotonic() + (RUN_TIMEOUT_S if s.at_step else s.delay_s)
        while proc.poll() is None and time.monotonic() < deadline:
            if s.at_step and self._in_step(before, s.at_step):
                time.sleep(self.rng.uniform(0.0, 0.02))
                break
            time.sleep(0.002 if s.at_step else 0.02)
        if proc.poll() is not None:
            return
        if s.action == "kill":
            proc.send_signal(signal.SIGKILL)
            return
        signum = signal.SIGINT if "sigint" in s.action else signal.SIGTERM
        if not _rig_handles_signals(proc.pid):
            # Python itself is still starting: nothing of rig's has run, nothing can answer
            # (README, "The end-of-line calibration"); the signal waits for rig's handler
            self.tally["signals held until rig's handler was in place"] += 1
            while proc.poll() is None and not _rig_handles_signals(proc.pid):
                time.sleep(0.001)
            if proc.poll() is not None:
                return
        proc.send_signal(signum)
        if s.action.startswith("double"):
            time.sleep(self.rng.uniform(0.0, 0.02))
            if proc.poll() is None:
                proc.send_signal(signum)

    def _in_step(self, before: set[Path], name: str) -> bool:
        for run_dir in set(self._run_dirs()) - before:
            try:
                steps = json.loads((run_dir / "run.json").read_text())["steps"]
            except (OSError, ValueError, KeyError):
                continue
            if any(st["name"] == name for st in steps):
                return True
        return False

    def _damage(self, damage: str) -> int:
        """Damage the index files as ``damage`` says; returns how many runs.db were set
        aside before (the run must set this one aside too)."""
        db, sequence = self.records / "runs.db", self.records / "sequence"
        self.records.mkdir(parents=True, exist_ok=True)
        if "runs.db" in damage and db.exists():
            if "truncated" in damage:
                data = db.read_bytes()
                db.write_bytes(data[: max(len(data) // 3, 100)])
            else:
                db.write_bytes(b"\x00garbage, not a database\n" * 400)
        if "sequence" in damage:
            sequence.write_bytes(b"{\"last\": \"ten\"")
        if "journal" in damage and not self.journaled:  # never a record it still holds
            (self.records / "journal").write_bytes(os.urandom(4096))
        return _set_aside(self.records)

    # ------------------------------------------------------------------ the end

    def finish(self) -> None:
        """A clean EOL reconciles the last killed runs; then each probe is powered up once
        more and asked what it activated."""
        self.run(10**6, Scenario("clean", "final"))
        for j, _ in self.owed:  # a clean start with room draws every report still owed
            self.violations.append(f"run {j}: its report was never drawn")
        for serial in SERIALS:
            station = self.root / "final.toml"
            station.write_text(station_toml(self.records, serial, Scenario("clean", "check")))
            out = subprocess.run([sys.executable, "-m", "rig", "devices", "check", "--sim",
                                  "--station", str(station), "--json"], cwd=self.root,
                                 capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
            seen = json.loads(out.stdout)["probe"].get("calibration", {}).get("crc")
            want = self.expected.get(serial)
            if want is not None and seen != f"0x{want:08X}":
                self.violations.append(f"{serial}: powered up at the end with {seen}, the "
                                       f"EEPROM says 0x{want:08X}")


def _rig_handles_signals(pid: int) -> bool:
    """Whether process ``pid`` has run rig's first lines, which catch SIGINT and then
    SIGTERM (``rig.__main__``). SIGTERM's bit of SigCgt tells: Python's own start-up
    catches SIGINT already (its KeyboardInterrupt), long before rig has run."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    except (OSError, ValueError):
        pass
    return False


def main() -> None:
    global RUN_TIMEOUT_S
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=300, help="simulated EOLs (default 300)")
    parser.add_argument("--seed", type=int, default=0, help="the faults drawn (default 0)")
    parser.add_argument("--dir", type=Path, default=None,
                        help="keep the records here (default: a temporary directory)")
    parser.add_argument("--run-timeout-s", type=float, default=RUN_TIMEOUT_S,
                        help="wall time after which a run counts as hung (default "
                        f"{RUN_TIMEOUT_S:g}; more on a loaded machine)")
    parser.add_argument("--budget-s", type=float, default=None,
                        help="start no run after this much wall time (then finish, report)")
    args = parser.parse_args()
    RUN_TIMEOUT_S = args.run_timeout_s
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="rig-faults-") as tmp:
        root = args.dir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        campaign = Campaign(root.resolve(), args.seed)
        for k in range(args.runs):
            if args.budget_s is not None and time.monotonic() - started > args.budget_s:
                print(f"wall-time budget spent after {k} runs", file=sys.stderr, flush=True)
                break
            seen = len(campaign.violations)
            campaign.run(k)
            for v in campaign.violations[seen:]:
                print(f"violation: {v}", file=sys.stderr, flush=True)
            if (k + 1) % 10 == 0:
                print(f"{k + 1} runs, {len(campaign.violations)} violations, "
                      f"{time.monotonic() - started:.0f} s", file=sys.stderr, flush=True)
        campaign.finish()
    report(campaign, args, time.monotonic() - started)
    sys.exit(1 if campaign.violations else 0)


def report(c: Campaign, args: argparse.Namespace, wall_s: float) -> None:
    print(f"fault campaign: {c.checked} runs checked (seed {args.seed}), {wall_s:.0f} s wall")
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in c.outcomes.most_common()))
    print("checked: " + ", ".join(f"{k} {v}" for k, v in c.tally.most_common()))
    for (kind, name), n in sorted(c.counts.items()):
        print(f"  {kind:9} {name:28} {n}")
    print(f"violations: {len(c.violations)}")
    for v in c.violations:
        print(f"  - {v}")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()

