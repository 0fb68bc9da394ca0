"""Reconcile the records with what happened while nobody was looking.

A run's process can die without closing its record (SIGKILL, a crash, a power cut): its
run.json then says ``running`` for ever, and the index may lag the file it was about to
follow. The next process that takes the station lock (`rig eol`, `rig run`, `rig serve`)
calls ``reconcile`` before anything else. Holding the lock proves that no run of this
station is in progress any more, so every run still ``running`` lost its holder: it
becomes ``interrupted``, with what its files show (the step it was in, whether a write to
the probe's EEPROM had begun, the poses captured). When the probe of such a run is in the
fixture, ``check_probe`` adds what its active calibration block is now.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig import reasons
from rig.devices import ActiveCalibration, Probe
from rig.errors import BadInput, RecordsError
from rig.files import (
    UNIDENTIFIED,
    records_io,
    utc_now,
    validate_run_id,
    write_atomic,
)
from rig.records.journal import Journal
from rig.records.record import BadRecord, check_record, read_run
from rig.records.store import IndexSync, RecordStore, RunFiles, bad_record_note
from rig.report import render

if TYPE_CHECKING:
    from calib.model import ProbeCoefficients

CAPTURE_FILES = ("captures.csv", "validation.csv")
_LIMIT = 1_000_000


@dataclass(frozen=True)
class Interrupted:
    run_id: str
    serial: str | None
    procedure: str
    step: str | None  # the step in progress when it stopped (None: between steps)
    write_began: bool  # a write step began and did not end: the EEPROM may have changed
    run_dir: Path

    def note(self) -> str:
        where = f"in step {self.step}" if self.step else "between steps"
        text = (
            f"run {self.run_id} ({self.procedure}, probe {self.serial or 'unidentified'}) "
            f"never ended ({where}): recorded as interrupted"
        )
        if self.write_began:
            text += "; its write to the probe had begun: check the probe's active calibration"
        return text


@dataclass(frozen=True)
class Reconciliation:
    interrupted: tuple[Interrupted, ...]
    index: IndexSync
    warnings: tuple[str, ...] = ()  # damaged index files set aside, a journal turned into a record

    def notes(self) -> list[str]:
        """What a person should hear about, one line each."""
        lines = list(self.warnings)
        lines += [r.note() for r in self.interrupted]
        lines += [bad_record_note(reason) for _, reason in self.index.bad]
        return lines


def reconcile(store: RecordStore, by: str) -> Reconciliation:
    """Turn a record kept in the journal (its save failed) into its run.json, bring the
    index up to date with the files (a damaged index or outbox is set aside and rebuilt),
    then close every run left ``running`` as ``interrupted``. Call it only while holding
    the station lock. ``by`` names who found them (`rig eol`, `rig serve`)."""
    if not store.root.is_dir():
        return Reconciliation((), IndexSync(0, (), (), ()))
    recovered = recover_journal(store, by)
    index = store.sync()
    found = []
    for row in store.list(status="running", limit=_LIMIT):
        run_dir = store.root / row.path
        try:
            record = read_run(run_dir / "run.json", run_dir=run_dir)
        except BadRecord:
            continue  # it changed since the sync; the next start looks again
        if record["status"] == "running":
            found.append(_close(store, record, run_dir, by))
    drawn = draw_owed_reports(store, by)
    store.catch_up()  # the central store gets what it has not seen (with an outbox)
    return Reconciliation(tuple(found), index, tuple(recovered + drawn + store.warnings))


def draw_owed_reports(store: RecordStore, by: str) -> list[str]:
    """Draw the reports the records owe (a report that could not be written when its run
    ended: a full disk) from their records; a line for each. One that still cannot be
    written stops the others (the disk is still full) and stays owed, as does one that
    cannot be drawn from its record (named at every start)."""
    from rig.report import rewrite_report

    notes = []
    for run_dir in store.owed_reports():
        try:
            record = read_run(run_dir / "run.json", run_dir=run_dir)
        except BadRecord:
            continue  # named by the index
        files = RunFiles(store, record)
        files.dir = run_dir
        try:
            rewrite_report(files)
        except RecordsError as exc:
            notes.append(f"run {record['run_id']}: its report is still owed ({exc})")
            break
        except Exception as exc:  # named at every start until someone looks at it
            notes.append(f"run {record['run_id']}: its report cannot be drawn ({exc})")
            continue
        note = (f"run {record['run_id']}: its report, which could not be written when it "
                f"ended, was drawn by {by} at {utc_now()}")
        record.setdefault("warnings", []).append(note)
        try:
            files.save()
        except RecordsError as exc:  # drawn, and owed again until its record says so
            notes.append(f"run {record['run_id']}: its report is drawn, its record not "
                         f"saved ({exc})")
            break
        notes.append(note)
    return notes


def recover_journal(store: RecordStore, by: str) -> list[str]:
    """The record of a run whose last save failed (kept in the journal) becomes its
    run.json — over the one on disk, which is older — and the journal is emptied. A
    journal that still cannot be turned into a record (the disk is still full) stays, and
    ``RecordsError`` says why."""
    journal = Journal(store.root)
    kept = journal.read()
    if kept is None:
        return []
    try:
        kept = check_record(kept, f"{journal.path}")
    except BadRecord as exc:
        journal.clear()
        return [f"the journal held no usable record ({exc}): emptied"]
    run_id = validate_run_id(kept["run_id"])
    serial = (kept.get("probe") or {}).get("serial")
    run_dir = store.root / (serial or UNIDENTIFIED) / run_id
    record = kept
    try:
        on_disk = read_run(run_dir / "run.json", run_dir=run_dir)
    except BadRecord:
        on_disk = None
    if kept.pop("journal_trimmed", False) and on_disk is not None:
        # the journal kept the steps without their data: the data is the disk's
        steps = on_disk.get("steps") or []
        merged = []
        for i, step in enumerate(kept.get("steps") or []):
            base = steps[i] if i < len(steps) and steps[i].get("name") == step.get("name") else {}
            merged.append({**base, **step})
        record = {**on_disk, **kept, "steps": merged}
    record["revision"] = max(kept.get("revision") or 0,
                             (on_disk or {}).get("revision") or 0) + 1
    note = (f"run {run_id}: its last save failed ({(kept.get('error') or {}).get('message')}); "
            f"its record was kept in the journal and written as its run.json by {by} at "
            f"{utc_now()}")
    record.setdefault("warnings", []).append(note)
    with records_io(run_dir, "make the run directory"):
        run_dir.mkdir(parents=True, exist_ok=True)
    _save(store, record, run_dir)
    journal.clear()
    return [note]


def close_unended(store: RecordStore, run_id: str, by: str, why: str) -> bool:
    """Record a run whose holder is giving it up unended (its thread stuck past the abort as
    the daemon stops) as the next start would find it: ``interrupted``, saying ``why``.
    False if its record is not on disk or has ended meanwhile."""
    run_dir = store.find(run_id)
    record = read_run(run_dir / "run.json", run_dir=run_dir)
    if record["status"] != "running":
        return False
    _close(store, record, run_dir, by, why)
    return True


def _close(
    store: RecordStore, record: dict[str, Any], run_dir: Path, by: str,
    why: str = "the run stopped without ending (killed, crashed or lost power)",
) -> Interrupted:
    now = utc_now()
    last_written = datetime.fromtimestamp((run_dir / "run.json").stat().st_mtime, UTC)
    found = f"{why}; {by} found it at {now}"
    step = None
    for s in record["steps"]:
        if s["status"] == "running":
            step = s["name"]
            s["status"] = "interrupted"
            s["error"] = {"type": "Interrupted", "message": found}
    write_began = any(
        s["name"] == "write" and s["status"] == "interrupted" for s in record["steps"]
    )
    record["status"] = "interrupted"
    message = found + (f", in step {step}" if step else ", between steps")
    if write_began:
        message += "; its write to the probe's EEPROM had begun"
    record["error"] = {"type": "Interrupted", "message": message}
    summary = record.setdefault("summary", {})
    summary["reason"] = message  # as rig.reasons words it
    summary["probe_calibration"] = reasons.probe_state(record)  # a write begun: unknown
    record["interrupted"] = {
        "found_at": now,
        "found_by": by,
        "last_written_at": _iso(last_written),
        "step": step,
        "write_step": "began, did not end" if write_began else _write_state(record),
        "captured_poses": {
            name: _rows(run_dir / name) for name in CAPTURE_FILES if (run_dir / name).exists()
        },
        "files": sorted(p.name for p in run_dir.iterdir() if not p.name.startswith(".")),
    }
    _save(store, record, run_dir)
    return Interrupted(
        record["run_id"],
        (record.get("probe") or {}).get("serial"),
        record["procedure"],
        step,
        write_began,
        run_dir,
    )


def check_probe(
    store: RecordStore, interrupted: Sequence[Interrupted], probe: Probe, by: str
) -> list[str]:
    """For the interrupted runs of the probe in the fixture, record what its active
    calibration block is now against the one it had when the run identified it — and, for
    a run whose write had begun, let that reading decide what the record says the probe
    holds (``probe_calibration``, ``coefficients_written``, the redrawn report): this
    run's block (written, not verified by the run), its previous calibration (nothing
    written), or neither (not known). Returns a line per run for the person at the
    station."""
    serial = probe.identify().serial
    mine = [r for r in interrupted if r.serial == serial]
    if not mine:
        return []
    active = probe.read_active_calibration()
    now_crc = f"0x{active.crc:08X}"
    lines = []
    for r in mine:
        try:
            record = read_run(r.run_dir / "run.json", run_dir=r.run_dir)
        except BadRecord:
            continue
        before = next(
            (
                (s.get("data") or {}).get("active_crc")
                for s in record["steps"]
                if s["name"] == "identify" and s["status"] == "pass"
            ),
            None,
        )
        holds = _holds(store, record, r.run_dir, active, before)
        if holds == "this run's":
            note = (f"probe {serial} has this run's new calibration active ({now_crc}), "
                    "written but not verified: set it aside for the line engineer")
        elif before is None:
            note = f"probe {serial} has the calibration {now_crc} active now"
        elif before == now_crc:
            note = f"probe {serial} still has the calibration it had before the run ({now_crc})"
        else:
            note = (
                f"probe {serial} has another calibration active ({now_crc}) than before the "
                f"run ({before})"
            )
        record.setdefault("interrupted", {})["probe_after"] = {
            "checked_at": utc_now(),
            "checked_by": by,
            "active_slot": active.slot,
            "active_sequence": active.sequence,
            "active_crc": now_crc,
            "crc_before_run": before,
            "same_as_before": None if before is None else before == now_crc,
            "holds": holds,
            "note": note,
        }
        _settle_write(record, active, holds, by)
        _save(store, record, r.run_dir)
        lines.append(f"run {r.run_id}: {note}")
    return lines


def _holds(
    store: RecordStore, record: dict[str, Any], run_dir: Path, active: ActiveCalibration,
    before: str | None,
) -> str | None:
    """Which calibration the probe has active: "this run's" (the coefficients this run
    was writing, or of the run it came from, to float32), "previous" (the CRC the run
    identified), "other", or None (nothing to compare with)."""
    mine = _coefficients_of(store, record, run_dir)
    if mine is not None and active.coefficients is not None and _same_numbers(
            mine, active.coefficients):
        return "this run's"
    if before is None:
        return None
    return "previous" if before == f"0x{active.crc:08X}" else "other"


def _coefficients_of(
    store: RecordStore, record: dict[str, Any], run_dir: Path
) -> dict[str, Any] | None:
    """The coefficients document this run fitted, or of the run it came from."""
    seen: set[str] = set()
    while True:
        with contextlib.suppress(OSError, ValueError, RecursionError):
            doc = json.loads((run_dir / "coefficients.json").read_text(encoding="utf-8"))
            if isinstance(doc, dict):
                return doc
        parent = record.get("parent_run")
        if not isinstance(parent, str) or parent in seen:
            return None
        seen.add(parent)
        try:
            run_dir = store.find(parent)
            record = read_run(run_dir / "run.json", run_dir=run_dir)
        except (BadInput, BadRecord):
            return None


def _same_numbers(doc: dict[str, Any], active: ProbeCoefficients) -> bool:
    """Whether the block's numbers (float32) are the document's."""
    import numpy as np  # only with a probe in the fixture: the devices have loaded it

    try:
        pairs = [(np.asarray(doc[sensor][key], dtype=float),
                  np.asarray(getattr(getattr(active, sensor), key), dtype=float))
                 for sensor in ("accelerometer", "magnetometer") for key in ("matrix", "bias")]
        return all(a.shape == b.shape and np.allclose(a, b, rtol=1e-6, atol=1e-9)
                   for a, b in pairs)
    except (KeyError, TypeError, ValueError, AttributeError):
        return False


def _settle_write(
    record: dict[str, Any], active: ActiveCalibration, holds: str | None, by: str
) -> None:
    """A write that began and never ended: what the probe holds now is its outcome."""
    write = next((s for s in reversed(record.get("steps") or []) if s.get("name") == "write"),
                 None)
    data = None if write is None else write.setdefault("data", {})
    if data is None or write["status"] != "interrupted" or data.get("eeprom") == "written":
        return
    summary = record.setdefault("summary", {})
    if holds == "this run's":
        data.update(eeprom="written", verified=False, found_by=by, slot=active.slot,
                    sequence=active.sequence, crc=f"0x{active.crc:08X}")
        summary.update(coefficients_written=True, coefficients_crc=active.crc)
    elif holds == "previous":
        data["eeprom"] = "untouched"
        summary["coefficients_written"] = False
    else:
        data["eeprom"] = "unknown"
    summary["probe_calibration"] = reasons.probe_state(record)


def _write_state(record: dict[str, Any]) -> str:
    ended = [s["status"] for s in record["steps"] if s["name"] == "write"]
    return f"ended: {ended[-1]}" if ended else "not begun"


def _save(store: RecordStore, record: dict[str, Any], run_dir: Path) -> None:
    """The report redrawn with the verdict, then the record and its index row."""
    coefficients = None
    with contextlib.suppress(OSError, ValueError, RecursionError):  # drawn without them
        coefficients = json.loads((run_dir / "coefficients.json").read_text(encoding="utf-8"))
    try:
        write_atomic(run_dir / "report.html", render(record, coefficients))
        record["report"] = "report.html"
    except Exception as exc:  # the record matters more than its report: it is owed
        record["report"] = None
        record.setdefault("warnings", []).append(f"report not written: {exc}")
    record["revision"] = (record.get("revision") or 0) + 1
    write_atomic(run_dir / "run.json", json.dumps(record, indent=2, default=str) + "\n")
    store.index(record, run_dir)


def _rows(path: Path) -> int:
    with path.open("rb") as f:
        return max(sum(1 for line in f if line.strip()) - 1, 0)  # less the header


def _iso(t: datetime) -> str:
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")
