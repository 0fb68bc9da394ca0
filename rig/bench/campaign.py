"""The station's fault campaign: many simulated EOLs with random faults, each checked
against the station's invariants — ``python -m rig.bench.campaign [--runs N] [--seed S]``.

A benchmark, not a test. Each run is ``rig eol --sim --json`` as a user runs it (its own
process; one records directory for the whole campaign, so each probe's EEPROM carries over
from run to run), with one random fault: of the stand, of the probe (dropped or garbled
frames, a reboot, busy answers, a power loss during the EEPROM write, a firmware that
misapplies the written block), of the operator (Ctrl-C or SIGTERM, once or twice in a row,
at a random moment or during the write; the wrong probe), of the config (limits it cannot
meet, noise, a key that does not exist), or a SIGKILL at a random moment or during the
write. After each run it checks:

- no traceback reached the user, and no record holds one (a bug);
- the exit code, the JSON answer, ``run.json`` and the index agree; a killed run, once the
  next run has reconciled the records, is ``interrupted`` in both;
- the EEPROM: the block the probe activates at its next power-up (the datasheet's rule
  applied to its EEPROM image) is unambiguous and valid; it is the block the record says was
  written, or else the previous calibration (on a probe that had none: none, or the
  nominal block) — or, for a run killed during its write, that run's own block, which its
  record then says had begun; and the next run's identify step, on a probe powered off and
  on again, reads that very block through the real stack;
- every captured pose is on disk (each captures file parses; a capture that finished has
  all its poses) and every run has its report.

It prints the counts per fault and outcome and every violation it found; exit 1 if any.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.captures import CapturesError, parse_captures
from rig.probe.block import BlockError, block_crc_field, decode_block, power_up_slot
from rig.records import RUN_ID_PATTERN, RecordStore
from rig.sim.probe_core import Eeprom

EXIT_OF = {"pass": {0}, "fail": {1}, "error": {2, 3}, "aborted": {4}}
RUN_TIMEOUT_S = 300.0  # wall: a run that takes longer is a hang
SERIALS = ("PR-000123", "PR-000124", "PR-000125")


@dataclass
class Scenario:
    kind: str  # clean, stand, probe, operator, config, kill
    name: str
    toml: dict[str, dict[str, Any]] = field(default_factory=dict)
    args: list[str] = field(default_factory=list)
    action: str | None = None  # sigint, sigterm, double-sigint, double-sigterm, kill
    at_step: str | None = None  # act when this step begins (else after delay_s)
    delay_s: float = 0.0
    refused: bool = False  # the config is invalid: refused before any run
    damage: str | None = None  # index files damaged before the run (see DAMAGES)

    @property
    def at_write(self) -> bool:
        return self.at_step == "write"


STEPS = ("identify", "capture", "fit", "verify", "write")
# what is done to the station's index files before a run: each is a cache the run must
# rebuild (runs.db from the run records, the sequence from the index) without a crash
DAMAGES = ("runs.db garbage", "runs.db truncated", "sequence garbage",
           "runs.db and sequence garbage", "journal garbage")


def _step_at(rng: random.Random) -> str:
    return rng.choices(STEPS, [2, 3, 1, 1, 3])[0]


def draw(rng: random.Random) -> Scenario:
    kind = rng.choices(
        ["clean", "stand", "probe", "operator", "config", "kill", "disk", "index", "clock"],
        [4, 10, 14, 16, 7, 14, 18, 9, 8])[0]
    s = Scenario(kind, kind)
    axis = rng.choice(["azimuth", "inclination", "toolface"])
    move = rng.randint(1, 45)
    if kind == "stand":
        s.name, faults = rng.choice([
            ("no_reply_every=7", {"no_reply_every": 7}),
            ("no_reply_every=1", {"no_reply_every": 1}),
            ("exception_every=40", {"exception_every": 40}),
            ("stall", {"stall_axis": axis, "stall_at_deg": rng.uniform(-80, 300)}),
            ("alarm", {"alarm_axis": axis, "alarm_on_move": move}),
            ("estop", {"estop_on_move": move}),
        ])
        s.toml["sim.stand.faults"] = faults
        if faults.get("no_reply_every") == 1:
            s.toml["stand"] = {"timeout_s": 0.05, "retries": 1}
    elif kind == "probe":
        s.name, faults = rng.choice([
            ("drop_rate", {"drop_rate": rng.choice([0.002, 0.02, 0.2])}),
            ("reboot", {"reboot_after_samples": rng.randint(200, 8000)}),
            ("torn_write", {"torn_write_bytes": rng.randint(0, 119), "power_off_s": 0.2}),
            ("busy", {"busy_requests": rng.randint(2, 8)}),
            ("misapplied_block", {"calibrated_offset_g": 0.05}),
            ("corrupt_rate", {"corrupt_rate": rng.choice([0.001, 0.01])}),
        ])
        s.toml["sim.probe.faults"] = faults
        if s.name == "corrupt_rate":
            s.toml["probe"] = {"interface": "serial"}
    elif kind == "operator":
        s.name, s.action = rng.choice([
            ("ctrl-c", "sigint"), ("sigterm", "sigterm"), ("ctrl-c twice", "double-sigint"),
            ("sigterm twice", "double-sigterm"), ("wrong probe", None),
        ])
        if s.action is None:
            s.args = ["--serial", "PR-999999"]
        elif rng.random() < 0.7:  # at the start of a step, else at a random moment
            s.at_step = _step_at(rng)
            s.name += f" at {s.at_step}"
        s.delay_s = rng.uniform(0.3, 9.0)
    elif kind == "config":
        s.name, s.toml, s.refused = rng.choice([
            ("tight limits, noisy probe", {
                "limits": {"inclination_deg": 1.0, "toolface_deg": 3.0, "azimuth_deg": 5.0,
                           "dip_deg": 3.0, "gravity_g": 0.02},
                "sim.probe": {"acc_noise_mg": 10.0}}, False),
            ("unmeetable limits", {"limits": {"inclination_deg": 0.0005}}, False),
            ("few samples", {"capture": {"samples_per_pose": 10, "settle_window_samples": 5}},
             False),
            ("unknown key", {"capture": {"samples_per_pse": 10}}, True),
            ("nan", {"stand": {"timeout_s": float("nan")}}, True),
        ])
    elif kind == "kill":
        s.name, s.action = "SIGKILL", "kill"
        if rng.random() < 0.4:
            s.at_step = "write"
        s.delay_s = rng.uniform(0.2, 9.0)
        if rng.random() < 0.3:  # a write that fails and is being rolled back
            s.toml["sim.probe.faults"] = {"calibrated_offset_g": 0.05}
            s.name = "SIGKILL, misapplied block"
    elif kind == "disk":  # the records disk fills: before the run, or as a step starts/ends
        if rng.random() < 0.1:
            s.name, s.refused = "full before the run", True
            s.toml["sim.records"] = {"free_mb": rng.choice([0.0, 1.0])}
        else:
            step = _step_at(rng)
            full_at = step + rng.choice(["", ":end"])
            s.name = f"full at {full_at}"
            s.toml["sim.records"] = {"full_at": full_at}
    elif kind == "index":
        s.damage = s.name = rng.choice(DAMAGES)
    elif kind == "clock":
        step_s = rng.choice([-86400.0, -3600.0, -30.0, 3600.0])
        s.name = f"clock {step_s:+g} s"
        s.toml["sim.records"] = {"clock_step_s": step_s}
    if rng.random() < 0.25 and "probe" not in s.toml:
        s.toml["probe"] = {"interface": "serial"}
    return s


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float) and v != v:
        return "nan"
    return repr(v)


def station_toml(records: Path, serial: str, scenario: Scenario) -> str:
    tables = {"sim": {"time_scale": 0.0}, "sim.probe": {"serial": serial}}
    for name, table in scenario.toml.items():
        tables[name] = {**tables.get(name, {}), **table}
    lines = [f"records_dir = {json.dumps(str(records))}"]
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def power_up_block(eeprom: Path) -> tuple[str, int, bytes | None]:
    """("ok" or why not, CRC of the block activated at power-up (0: none), its bytes)."""
    if not eeprom.exists():
        return "ok", 0, None
    image = Eeprom(eeprom)  # the simulator's own layout of the slots
    slots = {1: image.slot(1), 2: image.slot(2)}
    slot = power_up_slot(slots)
    if slot is None:
        return "two different valid blocks with the same sequence", -1, None
    if slot == 0:
        return "ok", 0, None
    return "ok", block_crc_field(slots[slot]), slots[slot]


def is_nominal(block: bytes | None) -> bool:
    if block is None:
        return False
    b = decode_block(block)
    return b.sequence == 0 and not np.any(b.acc_bias) and np.allclose(b.acc_matrix, np.eye(3) / 1e4)


def is_block_of(block: bytes | None, run_dir: Path | None) -> bool:
    """Whether ``block`` holds the coefficients this run fitted (within float32)."""
    path = None if run_dir is None else run_dir / "coefficients.json"
    if block is None or path is None or not path.exists():
        return False
    doc, b = json.loads(path.read_text()), decode_block(block)
    return all(
        np.allclose(np.asarray(doc[s][k], float), got, rtol=1e-6, atol=1e-9)
        for s, k, got in (("accelerometer", "matrix", b.acc_matrix),
                          ("accelerometer", "bias", b.acc_bias),
                          ("magnetometer", "matrix", b.mag_matrix),
                          ("magnetometer", "bias", b.mag_bias))
    )


class Campaign:
    def __init__(self, root: Path, seed: int) -> None:
        self.root, self.rng = root, random.Random(seed)
        self.records = root / "records"
        self.store = RecordStore(self.records)
        self.counts: collections.Counter[tuple[str, str]] = collections.Counter()
        self.outcomes: collections.Counter[str] = collections.Counter()
        self.violations: list[str] = []
        self.expected: dict[str, int] = {}  # serial → CRC its next power-up must show
        self.tally: collections.Counter[str] = collections.Counter()  # what was checked
        self.killed: list[tuple[int, Path]] = []  # runs to check once reconciled
        # runs whose last save failed (a full disk): checked once the next start has
        # turned their journal into the record — (k, run dir, the JSON answer)
        self.journaled: list[tuple[int, Path, dict[str, Any]]] = []
        self.last_run: tuple[int, str] | None = None  # (sequence, started_at) of the last run
        self.checked = 0

    # ------------------------------------------------------------------ one run

    def run(self, k: int, scenario: Scenario | None = None, serial: str | None = None) -> None:
        s = scenario or draw(self.rng)
        serial = serial or self.rng.choice(SERIALS)
        station = self.root / f"station-{k}.toml"
        station.write_text(station_toml(self.records, serial, s))
        eeprom = self.records / ".sim-probe" / f"{serial}.eeprom"
        _, previous, _ = power_up_block(eeprom)
        before = set(self._run_dirs())
        damaged = self._damage(s.damage) if s.damage else 0
        cmd = [sys.executable, "-m", "rig", "eol", "--sim", "--station", str(station), "--json",
               *s.args]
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
        killed = proc.returncode == -signal.SIGKILL
        outcome = "killed" if killed else _verdict(out) or f"exit {proc.returncode}"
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
            doc = _answer(out)
            journaled = bool(doc and doc.get("verdict") == "error"
                             and "could not be saved" in (doc.get("error") or ""))
            written_crc = self._check_answer(where, s, proc.returncode, out, run_dir, journaled)
        # a run whose first save the full disk refused has its directory and no run.json
        # yet (its journal holds the record); one killed right after making its directory
        # has nothing the next start could find
        recorded = run_dir if run_dir is not None and (run_dir / "run.json").exists() else None
        if recorded is not None:
            self._check_files(where, recorded, killed or journaled)
            self._check_identify(where, recorded, serial)
            self._check_sequence(where, s, recorded)
        self._check_eeprom(where, eeprom, serial, previous, written_crc, killed, recorded)
        if doc is not None and doc.get("run_id") is not None:
            self._check_truth(where, doc, eeprom, previous)
        if killed and recorded is not None:
            self.killed.append((k, recorded))
        if journaled and run_dir is not None and doc is not None:
            self.journaled.append((k, run_dir, doc))

    def _run_dirs(self) -> list[Path]:
        """Every run directory, with its run.json or not yet."""
        return [p for p in self.records.glob("*/*")
                if RUN_ID_PATTERN.fullmatch(p.name) and p.is_dir()]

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

    # ------------------------------------------------------------------ checks

    def fail(self, k: int, s: Scenario, what: str) -> None:
        self.violations.append(f"run {k} ({s.kind}: {s.name}): {what}")

    def _check_answer(
        self, where: str, s: Scenario, code: int, out: str, run_dir: Path | None,
        journaled: bool = False,
    ) -> int | None:
        """The JSON answer against the exit code, run.json and the index (a run whose last
        save failed: once the next start has written its record, ``_check_reconciled``);
        returns the CRC the answer says was written (None: nothing)."""
        try:
            doc = json.loads(out)
        except ValueError:
            self.violations.append(f"{where}: no JSON answer (exit {code}): {out[-200:]!r}")
            return None
        verdict = doc.get("verdict")
        if code not in EXIT_OF.get(verdict, ()) or doc.get("exit_code") != code:
            self.violations.append(f"{where}: verdict {verdict}, exit_code "
                                   f"{doc.get('exit_code')}, process exit {code}")
        if s.refused and (doc.get("run_id") is not None or code != 2):
            self.violations.append(f"{where}: a refused config made a run (exit {code})")
        if doc.get("run_id") is None:  # refused or interrupted before any run began
            if run_dir is not None:
                self.violations.append(f"{where}: the answer names no run, yet it made "
                                       f"{run_dir.name}")
            return None
        if run_dir is None or doc.get("run_id") != run_dir.name:
            self.violations.append(f"{where}: the answer's run {doc.get('run_id')} is not the "
                                   f"record on disk ({run_dir})")
            return None
        if journaled:
            if code != 3:
                self.violations.append(f"{where}: a failed save exited {code}, not 3")
            if s.kind != "disk":
                self.violations.append(f"{where}: a save failed without a full disk: "
                                       f"{doc.get('error')}")
            self.tally["failed saves kept in the journal"] += 1
            return doc.get("coefficients_crc") if doc.get("coefficients_written") else None
        record = json.loads((run_dir / "run.json").read_text())
        indexed = self._indexed(run_dir.name)
        if not (record["status"] == verdict == indexed):
            self.violations.append(f"{where}: answer {verdict}, run.json {record['status']}, "
                                   f"index {indexed}")
        if "traceback" in record:
            self.violations.append(f"{where}: the record holds a traceback (a bug): "
                                   f"{record['traceback'][-300:]}")
        written = doc.get("coefficients_written")
        if written != (record.get("summary") or {}).get("coefficients_written", False):
            self.violations.append(f"{where}: coefficients_written differs between the answer "
                                   "and run.json")
        if verdict == "pass" and not written:
            self.violations.append(f"{where}: a passed EOL wrote nothing")
        return doc.get("coefficients_crc") if written else None

    def _indexed(self, run_id: str) -> str | None:
        with sqlite3.connect(self.records / "runs.db") as con:
            row = con.execute("SELECT status FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        return None if row is None else row[0]

    def _check_files(self, where: str, run_dir: Path, killed: bool) -> None:
        record = json.loads((run_dir / "run.json").read_text())
        capture = next((st for st in record["steps"] if st["name"] == "capture"), {})
        planned = (capture.get("data") or {}).get("pose_sets") or {}
        for name, role in (("captures.csv", "calibration"), ("validation.csv", "validation")):
            path = run_dir / name
            if not path.exists():
                continue
            text = path.read_text()
            complete = text[: text.rfind("\n") + 1]  # a kill may cut the last line
            rows = 0
            if complete.count("\n") > 1:
                try:
                    rows = len(parse_captures(complete, str(path)))
                except CapturesError as exc:
                    self.violations.append(f"{where}: {name} does not parse: {exc}")
                    continue
            n = (planned.get(role) or {}).get("poses_planned")
            if capture.get("status") in ("pass", "fail") and n and rows != n:
                self.violations.append(f"{where}: {name} has {rows} of {n} poses")
            self.tally["captures files checked"] += 1
        if not killed and not (run_dir / "report.html").exists():
            self.violations.append(f"{where}: no report")

    def _check_identify(self, where: str, run_dir: Path, serial: str) -> None:
        """The probe was powered off and on since the last run: what it activated."""
        record = json.loads((run_dir / "run.json").read_text())
        identify = next((st for st in record["steps"] if st["name"] == "identify"), None)
        if identify is None or identify["status"] != "pass" or serial not in self.expected:
            return
        seen = identify["data"].get("active_crc")
        want = f"0x{self.expected[serial]:08X}"
        self.tally["power-ups read back through the stack"] += 1
        if seen != want:
            self.violations.append(f"{where}: after a power cycle the probe activated {seen}, "
                                   f"the EEPROM says {want}")

    def _check_eeprom(
        self, where: str, eeprom: Path, serial: str, previous: int, written: int | None,
        killed: bool, run_dir: Path | None,
    ) -> None:
        state, crc, block = power_up_block(eeprom)
        try:
            if block is not None:
                decode_block(block)
        except BlockError as exc:
            state = f"the block activated at power-up is invalid: {exc}"
        if state != "ok":
            self.violations.append(f"{where}: EEPROM: {state}")
            return
        self.expected[serial] = crc
        self.tally["EEPROM images checked"] += 1
        if run_dir is not None:
            for st in json.loads((run_dir / "run.json").read_text())["steps"]:
                if st["name"] == "write" and "rollback" in (st.get("data") or {}):
                    self.tally["write-backs rolled back"] += 1
        if written is not None:
            self.tally["calibrations written"] += 1
        ok_previous = crc == previous or (previous == 0 and is_nominal(block))
        if written is not None:
            if crc != written:
                self.violations.append(f"{where}: the record says 0x{written:08X} was written, "
                                       f"the probe powers up with 0x{crc:08X}")
        elif killed:
            if not (ok_previous or is_block_of(block, run_dir)):
                self.violations.append(f"{where}: killed, and the probe powers up with "
                                       f"0x{crc:08X}: neither its previous calibration "
                                       f"(0x{previous:08X}) nor this run's block")
        elif not ok_previous:
            self.violations.append(f"{where}: did not write, yet the probe powers up with "
                                   f"0x{crc:08X} instead of its previous 0x{previous:08X}")

    def _check_truth(self, where: str, doc: dict[str, Any], eeprom: Path, previous: int) -> None:
        """What the operator is told about the probe is what its EEPROM holds."""
        _, crc, block = power_up_block(eeprom)
        state, words = doc.get("probe_calibration"), doc.get("instruction") or ""
        changed = not (crc == previous or (previous == 0 and is_nominal(block)))
        self.tally["answers checked against the EEPROM"] += 1
        if state == "written":
            if doc.get("coefficients_crc") != crc:
                self.violations.append(f"{where}: told the probe holds this run's calibration, "
                                       f"it powers up with 0x{crc:08X}")
        elif state in ("untouched", "restored") and changed:
            self.violations.append(f"{where}: told the probe keeps its calibration ({state}), "
                                   f"it powers up with 0x{crc:08X}, not 0x{previous:08X}")
        elif state not in ("untouched", "restored", "unknown"):
            self.violations.append(f"{where}: probe_calibration {state!r} in the answer")
        if changed and "nothing was written" in words:
            self.violations.append(f"{where}: told {words!r}, yet the probe changed")

    def _check_sequence(self, where: str, s: Scenario, run_dir: Path) -> None:
        """Each run has the next number of the station's count; one that starts before the
        previous run (a clock stepped back) says so in its record."""
        try:
            record = json.loads((run_dir / "run.json").read_text())
        except (OSError, ValueError):
            return  # a run killed before its first save
        number, started = record.get("sequence"), record.get("started_at")
        if not isinstance(number, int):
            self.violations.append(f"{where}: run.json has no sequence number ({number!r})")
            return
        if self.last_run is not None:
            last, last_started = self.last_run
            if number <= last:
                self.violations.append(f"{where}: sequence {number} after {last}")
            warned = any("clock stepped back" in w for w in record.get("warnings") or [])
            lost = s.damage is not None and "sequence" in s.damage  # the previous start is lost
            if started < last_started and not warned and not lost:
                self.violations.append(f"{where}: started {started}, before the previous run "
                                       f"({last_started}), and no warning says so")
            if started < last_started:
                self.tally["clock steps back seen"] += 1
        self.tally["sequence numbers checked"] += 1
        self.last_run = (number, started)

    def _check_damage(
        self, where: str, damage: str, before: int, err: str, run_dir: Path | None
    ) -> None:
        """A damaged index file was set aside, named, and rebuilt (the run went on)."""
        self.tally["damaged index files"] += 1
        if "runs.db" in damage:
            after = _set_aside(self.records)
            if after != before + 1 or "could not be read" not in err:
                self.violations.append(f"{where}: the damaged runs.db was not set aside and "
                                       f"named ({after - before} set aside)")
        if run_dir is None:
            self.violations.append(f"{where}: a damaged {damage} stopped the run")

    def _check_reconciled(self, k: int) -> None:
        for j, run_dir, doc in self.journaled:
            where = f"run {j} (its save failed; its journal written by run {k})"
            record = json.loads((run_dir / "run.json").read_text())
            indexed = self._indexed(run_dir.name)
            if not (record["status"] == "error" == indexed):
                self.violations.append(f"{where}: run.json {record['status']}, index {indexed}")
            state = (record.get("summary") or {}).get("probe_calibration")
            if state != doc.get("probe_calibration"):
                self.violations.append(f"{where}: its record says the probe is {state}, the "
                                       f"answer said {doc.get('probe_calibration')}")
            if not (run_dir / "report.html").exists():
                self.violations.append(f"{where}: no report")
            self.tally["journals written as records"] += 1
        self.journaled.clear()

        for j, run_dir in self.killed:
            record = json.loads((run_dir / "run.json").read_text())
            indexed = self._indexed(run_dir.name)
            where = f"run {j} (killed; reconciled by run {k})"
            # killed after its record was closed, it keeps its outcome; else interrupted
            if record["status"] == "running" or record["status"] != indexed:
                self.violations.append(f"{where}: run.json {record['status']}, index {indexed}")
            if not (run_dir / "report.html").exists():
                self.violations.append(f"{where}: no report")
            after = record.get("interrupted", {}).get("probe_after", {})
            wrote = any(st["name"] == "write" for st in record["steps"])
            if after.get("same_as_before") is False and not wrote:
                self.violations.append(f"{where}: its probe's calibration changed, yet its "
                                       "record has no write step")
        self.killed.clear()

    # ------------------------------------------------------------------ the end

    def finish(self) -> None:
        """A clean EOL reconciles the last killed runs; then each probe is powered up once
        more and asked what it activated."""
        self.run(10**6, Scenario("clean", "final"))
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


def _set_aside(records: Path) -> int:
    """The damaged runs.db files set aside (not their -journal, -wal, -shm beside them)."""
    return sum(1 for p in records.glob("runs.db.damaged-*")
               if not p.name.endswith(("-journal", "-wal", "-shm")))


def _answer(out: str) -> dict[str, Any] | None:
    try:
        doc = json.loads(out)
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


def _verdict(out: str) -> str | None:
    try:
        return json.loads(out).get("verdict")
    except ValueError:
        return None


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
