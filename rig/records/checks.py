"""The station's intermediate checks (ISO/IEC 17025 §6.4.10): their history beside the
qualifications, what they are judged against, and when the next one is due.

Files, under the records directory:

- ``qualification/checks/<run id>.json`` (``rig-check/1``): every finished check, pass or
  fail, written once and never rewritten (the history is the directory);
- ``qualification/checks/events.jsonl``: what makes a check due that no run records —
  ``rig serve`` started, a device reconnected, the idle stand in alarm — one JSON object a
  line, appended.

A check is judged against the station's latest passing qualification: its ``check_baseline``
(the same model fitted to the master's captures at the qualification, calib.check) when
the check standard is its master, else the station's terms it measured (the standard's
certificate taken as exact). The state (``CheckState``) counts from the last passing check
or that qualification, whichever is later: a check is **due** after ``[checks]
every_runs`` EOLs with a verdict, ``every_hours``, at the first EOL after ``rig serve``
started or a shift began (``at_start``), and after a stand alarm or emergency stop, a
device error or reconnect, or a seat warning; a station whose last check **failed** runs
no EOL until a check passes (or it is qualified again). The runs a failed check puts under
review are rig.records.suspects'.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, Literal

import numpy as np

from calib.check import N_QUANTITIES, QUANTITY_NAMES, Estimate
from calib.errors import InputDataError
from calib.stand import N_GEOMETRY
from rig.config import StationConfig
from rig.errors import BadInput
from rig.files import RUN_ID_PATTERN, utc_now, write_atomic
from rig.records import qualification as station
from rig.records.qualification import BadQualification, Qualification
from rig.records.store import RecordStore, RunSummary

FORMAT = "rig-check/1"
DIRECTORY = "checks"  # under the qualifications' directory
EVENTS = "events.jsonl"
EVENT_KINDS = ("start", "reconnect", "alarm")
MAX_DOCUMENT_BYTES = 1 << 20
VERDICTS = ("pass", "fail")
CAUSES = ("seat", "stand", "standard", "check")

State = Literal["off", "none", "ok", "due", "failed"]
log = logging.getLogger("rig.records")


class NotChecked(BadInput):
    """The station's checks do not allow this EOL (a check is due, or the last failed)."""


def limits(config: StationConfig) -> dict[str, float]:
    """Each judged group's limit on its change since the qualification (calib.check
    GROUPS): ``[checks]``, else derived — the seat's field from the qualification's limit,
    the seat's tilt and the stand's axes from the master's INC drift limit (an encoder's
    scale: that over 90° of travel), the zero offsets from the fit's own limits."""
    c, q, lim = config.checks, config.qualification, config.limits
    derived = {
        "seat_field": (c.seat_field_nt, q.max_seat_field_nt),
        "seat_tilt": (c.seat_tilt_deg, q.drift_inclination_deg),
        "stand_azimuth_zero": (c.stand_azimuth_zero_deg, lim.stand_azimuth_zero_deg),
        "stand_inclination_zero": (c.stand_inclination_zero_deg, lim.stand_inclination_zero_deg),
        "stand_axis_tilt": (c.stand_axis_tilt_deg, q.drift_inclination_deg),
        "stand_encoder_scale": (c.stand_encoder_scale_ppm,
                                q.drift_inclination_deg / 90.0 * 1e6),
    }
    return {k: float(given if given is not None else default)
            for k, (given, default) in derived.items()}


def standard_serial(config: StationConfig) -> str | None:
    """The check standard: ``[checks] standard_serial``, else the master probe."""
    return config.checks.standard_serial or config.qualification.master_serial


# ---------------------------------------------------------------- what a check is judged against


@dataclass(frozen=True, eq=False)
class Baseline:
    """The station's terms at its qualification, as a check compares them."""

    qualification: str  # its run id
    estimate: Estimate  # by the check's own model (the master), or the station's terms
    qualified: np.ndarray  # the station's terms the qualification reports (NaN: none)
    how: Literal["check model", "station terms"]


def _number(doc: Mapping[str, Any], key: str, where: str) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise BadQualification(f"{where}.{key}: expected a number, got {value!r}")
    return float(value)


def _numbers(doc: Mapping[str, Any], key: str, n: int, where: str) -> list[float]:
    value = doc.get(key)
    if not isinstance(value, list) or len(value) != n:
        raise BadQualification(f"{where}.{key}: expected {n} numbers, got {value!r:.80}")
    return [_number({"v": v}, "v", f"{where}.{key}") for v in value]


def station_terms(q: Qualification) -> Estimate:
    """The station's terms a qualification measured (calib.check's QUANTITY_NAMES) with
    their covariance: the seat's field, tilt and toolface zero, the stand's zero offsets and
    geometry (``BadQualification`` saying what it lacks)."""
    doc = q.document
    seat = doc.get("seat") if isinstance(doc.get("seat"), Mapping) else {}
    stand = doc.get("stand") if isinstance(doc.get("stand"), Mapping) else {}
    if "field_nt" not in seat:
        raise BadQualification(
            "seat.field_nt: the qualification did not measure the seat's field in µT (its "
            "master's certificate is normalised)"
        )
    if q.stand_geometry is None or q.stand_geometry_covariance is None:
        raise BadQualification("stand.geometry: the qualification did not measure it")
    values = np.zeros(N_QUANTITIES)
    cov = np.zeros((N_QUANTITIES, N_QUANTITIES))
    values[0:3] = _numbers(seat, "field_nt", 3, "seat")
    cov[0:3, 0:3] = np.diag(np.square(_numbers(seat, "field_se_nt", 3, "seat")))
    values[3:5] = q.seat_tilt_deg
    se = q.seat_tilt_se_deg
    rho = seat.get("tilt_correlation", 0.0)
    rho = float(rho) if isinstance(rho, int | float) and abs(rho) <= 1 else 0.0
    cov[3:5, 3:5] = [[se[0] ** 2, rho * se[0] * se[1]], [rho * se[0] * se[1], se[1] ** 2]]
    for k, (block, key) in enumerate(((seat, "toolface_zero_deg"), (stand, "azimuth_zero_deg"),
                                      (stand, "inclination_zero_deg")), start=5):
        where = "seat" if block is seat else "stand"
        values[k] = _number(block, key, where)
        cov[k, k] = _number(block, key.replace("_deg", "_se_deg"), where) ** 2
    g = q.stand_geometry
    values[8:13] = [g.inclination_axis_tilt_deg, g.toolface_axis_tilt_deg, *g.encoder_scale_ppm]
    units = np.array([math.degrees(1.0)] * 2 + [1e6] * 3)  # from radians and fractions
    geometry_cov = np.array(q.stand_geometry_covariance, float).reshape(N_GEOMETRY, N_GEOMETRY)
    cov[8:13, 8:13] = geometry_cov * np.outer(units, units)
    return Estimate(values, cov)


def baseline(q: Qualification, standard: str) -> Baseline:
    """What a check with ``standard`` is judged against, from qualification ``q``: the
    check model fitted to the master's captures when ``standard`` is its master (its own
    drift since its certificate then cancels), else the station's terms it measured."""
    try:
        qualified = station_terms(q)
    except BadQualification as exc:
        raise BadInput(f"the station's qualification (run {q.run_id}) cannot be checked "
                       f"against: {exc}; qualify the station again (rig qualify)") from None
    found = q.document.get("check_baseline")
    if standard == q.master_serial and isinstance(found, Mapping):
        try:
            estimate = Estimate.from_dict(found.get("estimate"), "check_baseline.estimate")
        except InputDataError as exc:
            raise BadInput(f"the qualification (run {q.run_id}): {exc}") from None
        return Baseline(q.run_id, estimate, qualified.values, "check model")
    return Baseline(q.run_id, qualified, qualified.values, "station terms")


# ---------------------------------------------------------------- the documents


@dataclass(frozen=True)
class Check:
    """One finished check, as its document says."""

    run_id: str
    station: str
    checked_at: datetime
    verdict: Literal["pass", "fail"]
    cause: str | None
    reason: str | None
    standard: str
    document: Mapping[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"

    def summary(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "checked_at": _iso(self.checked_at),
                "verdict": self.verdict, "cause": self.cause, "reason": self.reason,
                "standard": self.standard}

    @classmethod
    def from_dict(cls, doc: Any) -> Check:
        run_id = station.document_run_id(doc, FORMAT)
        verdict = doc.get("verdict")
        if verdict not in VERDICTS:
            raise BadQualification(f"verdict: expected 'pass' or 'fail', got {verdict!r}")
        cause = doc.get("cause")
        if cause is not None and cause not in CAUSES:
            raise BadQualification(f"cause: expected one of {CAUSES} or null, got {cause!r}")
        standard = (doc.get("standard") or {}).get("serial") if isinstance(
            doc.get("standard"), Mapping) else None
        if not isinstance(standard, str):
            raise BadQualification("standard.serial: expected text")
        station_name = doc.get("station")
        if not isinstance(station_name, str) or not station_name:
            raise BadQualification("station: expected text")
        return cls(run_id, station_name, station.document_time(doc.get("checked_at"),
                                                               "checked_at"),
                   verdict, cause, doc.get("reason") if isinstance(doc.get("reason"), str)
                   else None, standard, doc)


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def directory(records_dir: Path) -> Path:
    return station.directory(records_dir) / DIRECTORY


def save(records_dir: Path, document: Mapping[str, Any]) -> Path:
    """File a finished check (checked as a reader would), once."""
    found = Check.from_dict(document)
    path = directory(records_dir) / f"{found.run_id}.json"
    if path.exists():
        raise BadInput(f"{path}: a check is filed for run {found.run_id} already")
    write_atomic(path, json.dumps(document, indent=2, allow_nan=False) + "\n")
    return path


def read(path: Path) -> Check:
    try:
        if path.stat().st_size > MAX_DOCUMENT_BYTES:
            raise BadQualification(f"over {MAX_DOCUMENT_BYTES} bytes")
        found = Check.from_dict(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise BadQualification(str(exc)) from None
    if f"{found.run_id}.json" != path.name:
        raise BadQualification(f"filed as {path.name} but it is run {found.run_id}")
    return found


# a check filed this long before the qualification it is asked after is not read: its file
# is named for its run, whose id begins with the UTC time it started (a check takes minutes)
FILED_BEFORE = timedelta(days=1)


def history(
    records_dir: Path, station_name: str, since: datetime | None = None
) -> tuple[list[Check], list[tuple[str, str]]]:
    """The station's checks, oldest first, and the files that could not be read; with
    ``since`` (a qualification's time), only the checks from it on: the files started
    more than ``FILED_BEFORE`` earlier are not read, so an EOL does not read a year of
    checks."""
    folder = directory(records_dir)
    found, bad = [], []
    # the names compare as the times they begin with
    cutoff = None if since is None else f"{since.astimezone(UTC) - FILED_BEFORE:%Y%m%d-%H%M%S}"
    try:
        names = sorted(n for n in os.listdir(folder) if n.endswith(".json"))
    except OSError:  # no folder yet: no checks (as a glob finds none)
        names = []
    for name in names:
        if (cutoff is not None and RUN_ID_PATTERN.fullmatch(name.removesuffix(".json"))
                and name[:15] < cutoff):
            continue
        path = folder / name
        try:
            check = read(path)
        except BadQualification as exc:
            bad.append((str(path), str(exc)))
            continue
        if check.station == station_name and (since is None or check.checked_at >= since):
            found.append(check)
    found.sort(key=lambda c: (c.checked_at, c.run_id))
    return found, bad


# ---------------------------------------------------------------- events no run records


@dataclass(frozen=True)
class Event:
    kind: str  # EVENT_KINDS
    at: datetime
    detail: str


def note_event(config: StationConfig, kind: str, detail: str) -> None:
    """Note an event that makes a check due (a station that checks itself only)."""
    if kind not in EVENT_KINDS:
        raise ValueError(f"unknown check event {kind!r}")
    if not config.checks.enabled:
        return
    path = directory(config.records_dir) / EVENTS
    line = json.dumps({"kind": kind, "at": utc_now(), "detail": detail, "station": config.name})
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a", encoding="utf-8") as f:
            f.write(line + "\n")
    except OSError as exc:  # never the end of what noted it: said, and no check made due
        log.warning("%s: the event %r (%s) not noted: %s", path, kind, detail, exc)


def events(records_dir: Path, station_name: str) -> list[Event]:
    """The station's events, oldest first; a line that cannot be read is left out."""
    path = directory(records_dir) / EVENTS
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return []
    out = []
    for line in lines[-10_000:]:
        try:
            doc = json.loads(line)
            if doc.get("station") != station_name or doc.get("kind") not in EVENT_KINDS:
                continue
            out.append(Event(doc["kind"], station.document_time(doc.get("at"), "at"),
                             str(doc.get("detail") or "")))
        except (ValueError, AttributeError, BadQualification):
            continue
    return out


# ---------------------------------------------------------------- the state


@dataclass(frozen=True)
class Since:
    """What a check's count starts from: the last passing check or qualification."""

    run_id: str
    at: datetime
    what: Literal["check", "qualification"]

    def to_dict(self) -> dict[str, str]:
        return {"run_id": self.run_id, "at": _iso(self.at), "what": self.what}


@dataclass(frozen=True)
class CheckState:
    """What the station's checks allow now, and when the next one is due."""

    enabled: bool
    state: State
    standard: str | None
    on_due: str
    qualification: str | None  # the passing qualification checks are judged against
    last: Check | None  # the station's latest check since it
    since: Since | None
    eols_since: int = 0
    every_runs: int = 0
    every_hours: float = 0.0
    due: tuple[str, ...] = ()  # why a check is due now
    next_due_at: datetime | None = None
    reason: str | None = None  # why EOLs are refused (or warned), in words
    skipped: tuple[tuple[str, str], ...] = ()

    @property
    def refused(self) -> bool:
        return self.state == "failed" or (self.state == "due" and self.on_due == "refuse")

    def to_dict(self) -> dict[str, Any]:
        runs_left = (max(self.every_runs - self.eols_since, 0) if self.every_runs else None)
        return {
            "enabled": self.enabled,
            "state": self.state,
            "standard": self.standard,
            "on_due": self.on_due,
            "refused": self.enabled and self.refused,
            "qualification": self.qualification,
            "last": self.last.summary() if self.last else None,
            "since": self.since.to_dict() if self.since else None,
            "eols_since": self.eols_since,
            "every_runs": self.every_runs,
            "runs_left": runs_left,
            "every_hours": self.every_hours,
            "next_due_at": _iso(self.next_due_at) if self.next_due_at else None,
            "due": list(self.due),
            "reason": self.reason,
        }


def runs_after(store: RecordStore, since: Since) -> list[RunSummary]:
    """The station's runs after ``since``, oldest first."""
    try:
        return store.after(since.run_id)
    except BadInput:  # that run's record is gone: count by time
        start = _iso(since.at)
        return [r for r in store.after(None) if r.started_at > start]


def _troubles(store: RecordStore, runs: Sequence[RunSummary]) -> list[str]:
    """The stand alarms, emergency stops and device errors of these runs, in words."""
    out = []
    for r in runs:
        if r.status != "error":
            continue
        try:
            error = store.load(r.run_id).get("error") or {}
        except BadInput:
            continue
        alarms = error.get("alarms") if isinstance(error.get("alarms"), list) else []
        if alarms:
            said = ", ".join(str(a.get("meaning")) for a in alarms if isinstance(a, Mapping))
            out.append(f"the stand's alarm in run {r.run_id} ({said})")
        elif error.get("exit_code") == 3:
            out.append(f"the device error in run {r.run_id} (the devices were opened again)")
    return out


def _shift_began(starts: Sequence[str], after: datetime, now: datetime) -> datetime | None:
    """The latest shift start (local times "HH:MM") after ``after`` and not after ``now``."""
    local = now.astimezone()
    found = None
    for day in (0, 1):
        for text in starts:
            h, m = (int(x) for x in text.split(":"))
            t = (local - timedelta(days=day)).replace(hour=h, minute=m, second=0, microsecond=0)
            if after < t <= now and (found is None or t > found):
                found = t
    return found


def _since(qualified: Qualification, checks: Sequence[Check]) -> tuple[Check | None, Since]:
    """The latest check since the qualification, and what the count starts from."""
    own = [k for k in checks if k.checked_at >= qualified.qualified_at]
    passed = [k for k in own if k.passed]
    since = (Since(passed[-1].run_id, passed[-1].checked_at, "check") if passed
             else Since(qualified.run_id, qualified.qualified_at, "qualification"))
    return (own[-1] if own else None), since


def since(config: StationConfig) -> tuple[Qualification, Since] | None:
    """The passing qualification a check is judged against and the last passing check or
    that qualification, whichever is later (None: the station has no passing one)."""
    qualified = station.station_state(config).applied
    if qualified is None:
        return None
    checks = history(config.records_dir, config.name, qualified.qualified_at)[0]
    return qualified, _since(qualified, checks)[1]


def check_state(
    config: StationConfig,
    store: RecordStore | None = None,
    now: datetime | None = None,
    seat_since_run: str | None = None,
) -> CheckState:
    """The station's checks now: their state, why one is due, when the next one is.
    ``seat_since_run``: the first run of a seat warning (rig.records.seat_watch), if any."""
    c = config.checks
    serial = standard_serial(config)
    base = {"standard": serial, "on_due": c.on_due, "every_runs": c.every_runs,
            "every_hours": c.every_hours}
    if not c.enabled:
        return CheckState(False, "off", qualification=None, last=None, since=None, **base)
    now = now or datetime.now(UTC)
    qualified = station.station_state(config, now).applied
    checks, bad = history(config.records_dir, config.name,
                          None if qualified is None else qualified.qualified_at)
    if qualified is None:
        return CheckState(True, "none", qualification=None, last=None, since=None,
                          reason=None, skipped=tuple(bad), **base)
    # without a named standard or master the check's standard is the qualification's master
    serial = serial or qualified.master_serial
    base["standard"] = serial
    last, since = _since(qualified, checks)
    store = store or RecordStore(config.records_dir)
    runs = runs_after(store, since)
    eols = [r for r in runs if r.procedure == "eol" and r.status in VERDICTS]
    due = []
    if c.every_runs and len(eols) >= c.every_runs:
        due.append(f"{len(eols)} EOLs since the last {since.what} (run {since.run_id}; "
                   f"[checks] every_runs = {c.every_runs})")
    next_due_at = since.at + timedelta(hours=c.every_hours) if c.every_hours else None
    if next_due_at is not None and now >= next_due_at:
        due.append(f"{(now - since.at).total_seconds() / 3600:.1f} h since the last "
                   f"{since.what} (run {since.run_id}; [checks] every_hours = {c.every_hours:g})")
    if c.at_start:
        started = [e for e in events(config.records_dir, config.name)
                   if e.kind == "start" and e.at > since.at]
        if started:
            due.append(f"rig serve started at {_iso(started[-1].at)} ({started[-1].detail})")
        shift = _shift_began(c.shift_starts, since.at, now)
        if shift is not None:
            due.append(f"a shift began at {shift:%H:%M}")
    due += _troubles(store, runs)
    for e in events(config.records_dir, config.name):
        if e.at > since.at and e.kind == "reconnect":
            due.append(f"{e.detail} reconnected at {_iso(e.at)}")
        elif e.at > since.at and e.kind == "alarm":
            due.append(f"{e.detail} at {_iso(e.at)}")
    if seat_since_run is not None and seat_since_run in {r.run_id for r in runs}:
        due.append(f"the seat warning since run {seat_since_run}")
    how = f"check the station with its check standard{f' {serial}' if serial else ''} (rig check)"
    if last is not None and not last.passed:
        state: State = "failed"
        reason = (f"the station's last check (run {last.run_id}) failed: {last.reason}; EOLs "
                  f"are refused until a check passes: correct it, then {how}")
    elif due:
        state = "due"
        reason = f"a check is due ({'; '.join(due)}): {how}"
    else:
        state, reason = "ok", None
    return CheckState(True, state, qualification=qualified.run_id, last=last, since=since,
                      eols_since=len(eols), due=tuple(due), next_due_at=next_due_at,
                      reason=reason, skipped=tuple(bad), **base)


def document(
    run_id: str, config: StationConfig, verdict: str, cause: str | None, reason: str | None,
    action: str | None, standard: Mapping[str, Any], **found: Any,
) -> dict[str, Any]:
    """A finished check's document (``rig-check/1``)."""
    return {
        "format": FORMAT, "run_id": run_id, "station": config.name, "checked_at": utc_now(),
        "verdict": verdict, "cause": cause, "reason": reason, "action": action,
        "standard": dict(standard), "quantities": list(QUANTITY_NAMES), **found,
    }

