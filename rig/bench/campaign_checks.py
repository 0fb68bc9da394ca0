"""What the fault campaign (``rig.bench.campaign``) checks after each run: the answer
against the exit code, run.json and the index; the EEPROM against what the record and the
answer say (the block the probe activates at its next power-up, by the datasheet's rule);
the captures and the report on disk; the sequence; a damaged index set aside; and, once
the next run has reconciled them, the records of killed runs (against the EEPROM as the
kill left it) and of saves the full disk refused."""

from __future__ import annotations

import collections
import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.bench.campaign_faults import Scenario
from rig.captures import CapturesError, parse_captures
from rig.files import RUN_ID_PATTERN
from rig.probe.block import BlockError, block_crc_field, decode_block, power_up_slot
from rig.sim.eeprom import Eeprom

EXIT_OF = {"pass": {0}, "fail": {1}, "error": {2, 3}, "aborted": {4}}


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


class Checks:
    """The checks, as a part of ``Campaign`` (its counts, its records directory)."""

    records: Path
    violations: list[str]
    tally: collections.Counter[str]
    expected: dict[str, int]
    killed: list[KilledRun]
    owed: list[tuple[int, Path]]
    journaled: list[tuple[int, Path, dict[str, Any]]]
    last_run: tuple[int, str] | None
    unsequenced: list[tuple[str, Scenario, Path]]  # runs whose record was not yet written
    root: Path  # the campaign's directory: station configs, logs, the records below it
    follow: str | None  # the probe put back in the fixture after a kill in its write

    def _run_dirs(self) -> list[Path]:
        """Every run directory, with its run.json or not yet."""
        return [p for p in self.records.glob("*/*")
                if RUN_ID_PATTERN.fullmatch(p.name) and p.is_dir()]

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

    def _check_files(self, where: str, run_dir: Path, no_report_yet: bool) -> None:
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
        if not no_report_yet and not (run_dir / "report.html").exists():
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
        previous run (a clock stepped back) says so in its record. A run whose record is
        still in its journal (the disk was full) is checked when the next start has written
        it, before that run — it is the run the next one follows."""
        if not (run_dir / "run.json").exists():
            self.unsequenced.append((where, s, run_dir))
            return
        for earlier in self.unsequenced:  # none left has a record: killed before any save
            if (earlier[2] / "run.json").exists():
                self._check_next_in_sequence(*earlier)
        self.unsequenced.clear()
        self._check_next_in_sequence(where, s, run_dir)

    def _check_next_in_sequence(self, where: str, s: Scenario, run_dir: Path) -> None:
        try:
            record = json.loads((run_dir / "run.json").read_text())
        except (OSError, ValueError):
            self.violations.append(f"{where}: run.json cannot be read")
            return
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
            after = set_aside_count(self.records)
            if after != before + 1 or "could not be read" not in err:
                self.violations.append(f"{where}: the damaged runs.db was not set aside and "
                                       f"named ({after - before} set aside)")
        if run_dir is None:
            self.violations.append(f"{where}: a damaged {damage} stopped the run")

    def _check_reconciled(self, k: int) -> None:
        owed, self.owed = self.owed, []  # those found now are owed until the next start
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
                if "report" in record and record["report"] is None:  # refused: drawn next
                    self.owed.append((j, run_dir))
                    self.tally["reports the disk refused"] += 1
                else:
                    self.violations.append(f"{where}: no report")
            self.tally["journals written as records"] += 1
        self.journaled.clear()

        for j, run_dir in owed:
            if not (run_dir / "report.html").exists():
                if json.loads((run_dir / "run.json").read_text()).get("report", 0) is None:
                    self.owed.append((j, run_dir))  # the disk refused it again: owed still
                    continue
                self.violations.append(f"run {j} (its report owed; reconciled by run {k}): "
                                       "the next start did not draw its report")
            self.tally["owed reports drawn by the next start"] += 1

        for killed in self.killed:
            self._check_killed(k, killed)
        self.killed.clear()

    def _check_killed(self, k: int, killed: KilledRun) -> None:
        """A killed run, reconciled: interrupted in both, a report; and, for one whose write
        had begun, what its record and report say the probe holds is what the EEPROM held
        after the kill (read by the next start when that probe was in the fixture)."""
        j, run_dir = killed.k, killed.run_dir
        record = json.loads((run_dir / "run.json").read_text())
        indexed = self._indexed(run_dir.name)
        where = f"run {j} (killed; reconciled by run {k})"
        # killed after its record was closed, it keeps its outcome; else interrupted
        if record["status"] == "running" or record["status"] != indexed:
            self.violations.append(f"{where}: run.json {record['status']}, index {indexed}")
        has_report = (run_dir / "report.html").exists()
        if not has_report and "report" in record and record["report"] is None:
            self.owed.append((j, run_dir))  # the disk refused it: the next start draws it
            self.tally["reports the disk refused"] += 1
        elif not has_report:
            self.violations.append(f"{where}: no report")
            return
        info = record.get("interrupted") or {}
        after = info.get("probe_after") or {}
        wrote = any(st["name"] == "write" for st in record["steps"])
        if after.get("same_as_before") is False and not wrote:
            self.violations.append(f"{where}: its probe's calibration changed, yet its "
                                   "record has no write step")
        if info.get("write_step") != "began, did not end":
            return
        summary = record.get("summary") or {}
        state = summary.get("probe_calibration")
        report = (run_dir / "report.html").read_text() if has_report else None

        def says(words: str) -> bool:  # an owed report is checked once it is drawn
            return report is None or words in report

        def omits(words: str) -> bool:
            return report is None or words not in report

        self.tally["killed writes reconciled against the EEPROM"] += 1
        if not after:  # its probe was not in the fixture at the next start
            if state != "unknown" or not says("not known"):
                self.violations.append(f"{where}: its probe was not read, yet the record says "
                                       f"{state}")
            return
        if after.get("active_crc") != f"0x{killed.crc_after:08X}":
            self.violations.append(f"{where}: the next start read {after.get('active_crc')}, "
                                   f"the EEPROM held 0x{killed.crc_after:08X} after the kill")
        if killed.own_block:
            self.tally["killed writes whose block was active"] += 1
            crc = f"CRC 0x{killed.crc_after:08X}"
            if not (state == "written" and summary.get("coefficients_written") is True
                    and summary.get("coefficients_crc") == killed.crc_after
                    and says(crc) and omits("unchanged (nothing written)")
                    and says("not verified")):
                written = summary.get("coefficients_written")
                self.violations.append(f"{where}: the probe holds this run's block "
                                       f"(0x{killed.crc_after:08X}), the record says {state}, "
                                       f"coefficients_written {written}")
        elif killed.crc_after == killed.crc_before:
            if state != "untouched" or summary.get("coefficients_written") or \
                    not says("unchanged (nothing written)"):
                self.violations.append(f"{where}: the probe kept its calibration, the record "
                                       f"says {state}")
        elif state != "unknown":
            self.violations.append(f"{where}: the probe holds neither its calibration nor "
                                   f"this run's block, the record says {state}")

    def _check_report(
        self, where: str, k: int, doc: dict[str, Any] | None, run_dir: Path | None,
        journaled: bool,
    ) -> None:
        """Never a report path that does not exist; one the disk refused is owed."""
        if doc is None or doc.get("run_id") is None or run_dir is None:
            return
        path = doc.get("report")
        if path is not None:
            self.tally["report paths checked"] += 1
            if not Path(path).exists():
                self.violations.append(f"{where}: the answer names {path}, which does not exist")
        elif not journaled:
            if not any(str(w).startswith("report not written") for w in doc.get("warnings")
                       or []):
                self.violations.append(f"{where}: report null without a warning saying why")
            self.owed.append((k, run_dir))
            self.tally["reports the disk refused"] += 1


@dataclass(frozen=True)
class KilledRun:
    k: int
    run_dir: Path
    crc_after: int  # what the EEPROM activates at power-up after the kill
    crc_before: int  # before the run
    own_block: bool  # that is the block this run was writing


def set_aside_count(records: Path) -> int:
    """The damaged runs.db files set aside (not their -journal, -wal, -shm beside them)."""
    return sum(1 for p in records.glob("runs.db.damaged-*")
               if not p.name.endswith(("-journal", "-wal", "-shm")))


def answer_of(out: str) -> dict[str, Any] | None:
    """The one JSON answer of a run (None: none, or not an object)."""
    try:
        doc = json.loads(out)
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None
