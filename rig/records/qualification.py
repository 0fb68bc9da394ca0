"""The station's qualification: its history beside the records, and what it says now.

Every finished qualification (`rig qualify`, pass or fail) leaves one document,
``<records_dir>/qualification/<run id>.json`` (``rig-qualification/1``), written once and
never rewritten: the history is the directory. The station's state is its latest one:

- ``valid``: it passed and is younger than ``[qualification] max_age_h``;
- ``stale``: it passed longer ago (or is dated in the future: the clock is wrong);
- ``failed``: it failed — the station is out of its limits until qualified again;
- ``none``: there is none.

The correction an EOL applies (the seat's tilt) is the latest qualification's when it
passed, stale or not; a failed one applies none. With ``[qualification] master_serial``
set the station *requires* a valid one: otherwise the EOL is refused, or with
``on_stale = "warn"`` it runs with the reason as a warning. Without it the EOL applies a
passing qualification if there is one and warns about a stale or failed one.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputDataError
from calib.fit import KnownGeometry
from calib.seat import swing
from calib.stand import N_GEOMETRY, StandGeometry
from rig.config import QualificationConfig, StationConfig
from rig.errors import BadInput
from rig.files import validate_run_id, write_atomic

FORMAT = "rig-qualification/1"
DIRECTORY = "qualification"
GAUGE_FORMAT = "rig-gauge/1"  # a gauge study's finding, in DIRECTORY/gauge/<run id>.json
GAUGE_DIRECTORY = "gauge"
MSA_CATEGORIES = ("acceptable", "conditionally acceptable", "unacceptable")
MAX_DOCUMENT_BYTES = 1 << 20
MAX_TILT_DEG = 10.0  # a document claiming more is not a seat's tilt
FUTURE_SLACK_H = 0.1  # clocks disagree by minutes; a qualification hours ahead is an error

State = Literal["valid", "stale", "failed", "none"]


class NotQualified(BadInput):
    """The station's qualification does not allow this run (stale, failed or none)."""


class BadQualification(ValueError):
    """A qualification document that cannot be used, with what is wrong with it."""


def document_run_id(doc: Any, fmt: str) -> str:
    """The run id of a filed document, after its shape and format are checked."""
    if not isinstance(doc, Mapping):
        raise BadQualification("expected a JSON object")
    if doc.get("format") != fmt:
        raise BadQualification(f"format: expected {fmt!r}, got {doc.get('format')!r}")
    try:
        return validate_run_id(doc.get("run_id"))
    except BadInput as exc:
        raise BadQualification(f"run_id: {exc}") from None



@dataclass(frozen=True)
class Qualification:
    """One finished qualification, as its document says."""

    run_id: str
    station: str
    qualified_at: datetime  # when it ended, UTC
    verdict: Literal["pass", "fail"]
    reason: str | None  # why it failed
    master_serial: str
    seat_tilt_deg: tuple[float, float]  # about the probe's y and z axes
    seat_tilt_se_deg: tuple[float, float]
    document: Mapping[str, Any] = field(repr=False, compare=False, default_factory=dict)
    # the stand's geometry it measured (None: a qualification from before it was measured)
    stand_geometry: StandGeometry | None = None
    stand_geometry_covariance: tuple[tuple[float, ...], ...] | None = None

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"

    def seat_matrix(self) -> NDArray[np.float64]:
        """The correction: the seat's tilt as a rotation (calib.seat.swing)."""
        return swing(np.radians(self.seat_tilt_deg))

    def summary(self) -> dict[str, Any]:
        out = {
            "run_id": self.run_id,
            "verdict": self.verdict,
            "qualified_at": _iso(self.qualified_at),
            "master_serial": self.master_serial,
            "seat_tilt_deg": list(self.seat_tilt_deg),
            "seat_tilt_se_deg": list(self.seat_tilt_se_deg),
        }
        if self.stand_geometry is not None:
            out["stand_geometry"] = self.stand_geometry.to_dict()
            out["stand_geometry_covariance"] = [list(r) for r in self.stand_geometry_covariance]
        return out

    @classmethod
    def from_dict(cls, doc: Any) -> Qualification:
        run_id = document_run_id(doc, FORMAT)
        verdict = doc.get("verdict")
        if verdict not in ("pass", "fail"):
            raise BadQualification(f"verdict: expected 'pass' or 'fail', got {verdict!r}")
        seat = doc.get("seat")
        if not isinstance(seat, Mapping):
            raise BadQualification("seat: expected an object")
        stand = doc.get("stand") if isinstance(doc.get("stand"), Mapping) else {}
        geometry = stand_geometry(stand, "stand") if verdict == "pass" else (None, None)
        return cls(
            run_id=run_id,
            station=_text(doc, "station"),
            qualified_at=document_time(doc.get("qualified_at")),
            verdict=verdict,
            reason=doc.get("reason") if isinstance(doc.get("reason"), str) else None,
            master_serial=_text(doc.get("master") or {}, "serial", "master.serial"),
            seat_tilt_deg=_pair(seat, "tilt_deg", verdict == "pass"),
            seat_tilt_se_deg=_pair(seat, "tilt_se_deg", verdict == "pass"),
            document=doc,
            stand_geometry=geometry[0],
            stand_geometry_covariance=geometry[1],
        )


def stand_geometry(
    doc: Mapping[str, Any], where: str, prefix: str = ""
) -> tuple[StandGeometry | None, tuple[tuple[float, ...], ...] | None]:
    """The stand's geometry and its covariance from a qualification's ``stand`` block (or a
    record's ``applied`` with ``prefix`` "stand_"); (None, None) when it has none."""
    g = doc.get(f"{prefix}geometry")
    if g is None:
        return None, None
    try:
        geometry = StandGeometry.from_dict(g, f"{where}.{prefix}geometry")
    except InputDataError as exc:
        raise BadQualification(str(exc)) from None
    cov = doc.get(f"{prefix}geometry_covariance")
    rows = cov if isinstance(cov, list) and len(cov) == N_GEOMETRY else None
    if rows is None or not all(
        isinstance(r, list) and len(r) == N_GEOMETRY
        and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in r)
        for r in rows
    ):
        raise BadQualification(
            f"{where}.{prefix}geometry_covariance: expected {N_GEOMETRY}×{N_GEOMETRY} "
            f"finite numbers, got {cov!r:.80}"
        )
    matrix = np.array(rows, float)
    if not np.allclose(matrix, matrix.T) or np.any(np.linalg.eigvalsh(matrix) < -1e-30):
        raise BadQualification(
            f"{where}.{prefix}geometry_covariance: not a covariance (symmetric, ≥ 0)"
        )
    return geometry, tuple(tuple(float(v) for v in r) for r in rows)


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def _text(doc: Mapping[str, Any], key: str, path: str | None = None) -> str:
    value = doc.get(key) if isinstance(doc, Mapping) else None
    if not isinstance(value, str) or not value:
        raise BadQualification(f"{path or key}: expected text, got {value!r}")
    return value


def document_time(value: Any, key: str = "qualified_at") -> datetime:
    """A filed document's time (``key`` names it in the error), UTC."""
    if not isinstance(value, str):
        raise BadQualification(f"{key}: expected an ISO time, got {value!r}")
    try:
        t = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        raise BadQualification(f"{key}: not an ISO time: {value!r}") from None
    if t.tzinfo is None:
        raise BadQualification(f"{key}: no time zone in {value!r}")
    return t.astimezone(UTC)


def _pair(seat: Mapping[str, Any], key: str, required: bool) -> tuple[float, float]:
    """Two angles; a failed qualification's are never used (it may have measured nothing,
    or nonsense): unreadable ones are NaN."""
    try:
        return _angles(seat, key)
    except BadQualification:
        if required:
            raise
        return (math.nan, math.nan)


def _angles(seat: Mapping[str, Any], key: str) -> tuple[float, float]:
    value = seat.get(key)
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        or not all(math.isfinite(v) and abs(v) <= MAX_TILT_DEG for v in value)
    ):
        raise BadQualification(
            f"seat.{key}: expected two finite angles within ±{MAX_TILT_DEG:g}°, got {value!r}"
        )
    return (float(value[0]), float(value[1]))


@dataclass(frozen=True)
class SeatCorrection:
    """The correction an EOL applies: the seat's tilt and the stand's geometry, from one
    qualification."""

    tilt_deg: tuple[float, float]
    qualification: str  # the run id of the qualification it comes from
    geometry: StandGeometry | None = None  # None: that qualification did not measure it
    geometry_covariance: tuple[tuple[float, ...], ...] | None = None

    @classmethod
    def of(cls, q: Qualification) -> SeatCorrection:
        return cls(q.seat_tilt_deg, q.run_id, q.stand_geometry, q.stand_geometry_covariance)

    def known_geometry(self) -> KnownGeometry:
        """The stand's geometry the fit holds (the ideal stand when none was measured)."""
        if self.geometry is None:
            return KnownGeometry()
        return KnownGeometry(self.geometry, np.array(self.geometry_covariance, float), True)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> SeatCorrection | None:
        """The correction a run's record says it applied (``qualification.applied``)."""
        applied = (record.get("qualification") or {}).get("applied")
        if not isinstance(applied, Mapping):
            return None
        try:
            tilt = _pair(applied, "seat_tilt_deg", True)
            run_id = validate_run_id(applied.get("run_id"))
            geometry, cov = stand_geometry(applied, "applied", "stand_")
        except (BadQualification, BadInput) as exc:
            raise BadInput(f"run {record.get('run_id')}: qualification.applied: {exc}") from None
        return cls(tilt, run_id, geometry, cov)

    def matrix(self) -> NDArray[np.float64]:
        return swing(np.radians(self.tilt_deg))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"tilt_deg": list(self.tilt_deg), "qualification": self.qualification}
        if self.geometry is not None:
            out["stand_geometry"] = self.geometry.to_dict()
        return out


# ---------------------------------------------------------------- the files


def directory(records_dir: Path) -> Path:
    return Path(records_dir) / DIRECTORY


def save(records_dir: Path, document: Mapping[str, Any]) -> Path:
    """File a finished qualification (checked as a reader would), once: a document for
    the same run is never replaced."""
    q = Qualification.from_dict(document)
    path = directory(records_dir) / f"{q.run_id}.json"
    if path.exists():
        raise BadInput(f"{path}: a qualification is filed for run {q.run_id} already")
    write_atomic(path, json.dumps(document, indent=2, allow_nan=False) + "\n")
    return path


def read(path: Path) -> Qualification:
    """One filed qualification (``BadQualification`` saying what is wrong)."""
    try:
        if path.stat().st_size > MAX_DOCUMENT_BYTES:
            raise BadQualification(f"over {MAX_DOCUMENT_BYTES} bytes")
        q = Qualification.from_dict(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadQualification(str(exc)) from None
    if f"{q.run_id}.json" != path.name:
        raise BadQualification(f"filed as {path.name} but it is run {q.run_id}")
    return q


def _files(records_dir: Path) -> list[Path]:
    """The filed documents, oldest first (a run id begins with its UTC start time)."""
    folder = directory(records_dir)
    return sorted(folder.glob("*.json")) if folder.is_dir() else []


def history(records_dir: Path) -> tuple[list[Qualification], list[tuple[str, str]]]:
    """Every qualification filed, oldest first, and the files that could not be read
    (name, what is wrong) — skipped, never the end of the others."""
    found, bad = [], []
    for path in _files(records_dir):
        try:
            found.append(read(path))
        except BadQualification as exc:
            bad.append((str(path), str(exc)))
    found.sort(key=lambda q: (q.qualified_at, q.run_id))
    return found, bad


def latest(
    records_dir: Path, station: str
) -> tuple[Qualification | None, list[tuple[str, str]]]:
    """The station's latest qualification (reading from the newest file back until one of
    this station's), and the files skipped on the way."""
    bad = []
    for path in reversed(_files(records_dir)):
        try:
            q = read(path)
        except BadQualification as exc:
            bad.append((str(path), str(exc)))
            continue
        if q.station == station:
            return q, bad
    return None, bad


# ---------------------------------------------------------------- the state


@dataclass(frozen=True)
class QualificationState:
    """What the station's qualification allows now, and the correction it gives."""

    station: str
    required: bool  # [qualification] master_serial is set
    on_stale: Literal["refuse", "warn"]
    max_age_h: float
    state: State
    latest: Qualification | None
    applied: Qualification | None  # whose correction an EOL applies
    age_h: float | None
    reason: str | None  # why the state is not valid, in words an operator acts on
    skipped: tuple[tuple[str, str], ...] = ()
    gauge: Mapping[str, Any] | None = None  # the latest gauge study's finding (gauge_summary)

    @property
    def refused(self) -> bool:
        """An EOL may not run."""
        return self.required and self.state != "valid" and self.on_stale == "refuse"

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "required": self.required,
            "on_stale": self.on_stale,
            "max_age_h": self.max_age_h,
            "age_h": None if self.age_h is None else round(self.age_h, 3),
            "run_id": self.latest.run_id if self.latest else None,
            "qualified_at": _iso(self.latest.qualified_at) if self.latest else None,
            "applied": self.applied.summary() if self.applied else None,
            "reason": self.reason,
            "gauge": dict(self.gauge) if self.gauge else None,
        }


def assess(
    qualifications: Sequence[Qualification],
    settings: QualificationConfig,
    station: str,
    now: datetime,
) -> QualificationState:
    """The station's state from its qualifications (of this station only) at ``now``."""
    own = [q for q in qualifications if q.station == station]
    latest = own[-1] if own else None
    applied = latest if latest is not None and latest.passed else None
    how = _how(settings)
    age_h = None
    required = settings.master_serial is not None
    if latest is None:  # a station that does not require one runs as it always has
        state: State = "none"
        reason = f"station {station} has not been qualified: {how}" if required else None
    else:
        age_h = (now - latest.qualified_at).total_seconds() / 3600.0
        when = f"run {latest.run_id}, {_iso(latest.qualified_at)}"
        if not latest.passed:
            state = "failed"
            why = f": {latest.reason}" if latest.reason else ""
            reason = (f"station {station} failed its last qualification ({when}){why}; "
                      f"correct that, then {how}")
        elif age_h < -FUTURE_SLACK_H:
            state = "stale"
            reason = (f"station {station}'s qualification ({when}) is dated {-age_h:.1f} h in "
                      f"the future: check the station's clock, then {how}")
        elif age_h > settings.max_age_h:
            state = "stale"
            reason = (f"station {station}'s qualification ({when}) is {age_h:.1f} h old, "
                      f"over the {settings.max_age_h:g} h allowed ([qualification] "
                      f"max_age_h): {how}")
        else:
            state, reason = "valid", None
    return QualificationState(
        station=station,
        required=required,
        on_stale=settings.on_stale,
        max_age_h=settings.max_age_h,
        state=state,
        latest=latest,
        applied=applied,
        age_h=age_h,
        reason=reason,
    )


def _how(settings: QualificationConfig) -> str:
    master = f" {settings.master_serial}" if settings.master_serial else ""
    return f"qualify it with the master probe{master} (rig qualify)"


def station_state(config: StationConfig, now: datetime | None = None) -> QualificationState:
    """The state of the station ``config`` describes, from its records directory, with
    its latest gauge study's finding."""
    last, bad = latest(config.records_dir, config.name)
    state = assess([last] if last else [], config.qualification, config.name,
                   now or datetime.now(UTC))
    gauge, bad_gauges = latest_gauge(config.records_dir, config.name)
    return dataclasses.replace(state, skipped=tuple(bad + bad_gauges), gauge=gauge)


# ---------------------------------------------------------------- gauge studies


def gauge_summary(doc: Any) -> dict[str, Any]:
    """A filed gauge study as the station's state shows it (``BadQualification`` saying
    what is wrong): its run, when, the station's AIAG MSA category, and per quantity its
    %GRR, category and number of distinct categories."""
    run_id = document_run_id(doc, GAUGE_FORMAT)
    category = doc.get("category")
    if category is not None and category not in MSA_CATEGORIES:
        raise BadQualification(f"category: expected one of {MSA_CATEGORIES}, got {category!r}")
    quantities = doc.get("quantities")
    if not isinstance(quantities, Mapping):
        raise BadQualification("quantities: expected an object")
    document_time(doc.get("studied_at"), "studied_at")
    return {
        "run_id": run_id,
        "station": _text(doc, "station"),
        "studied_at": doc["studied_at"],
        "verdict": doc.get("verdict"),
        "category": category,
        "grr_limit_percent": doc.get("grr_limit_percent"),
        "quantities": {str(k): dict(v) for k, v in quantities.items()
                       if isinstance(v, Mapping)},
    }


def save_gauge(records_dir: Path, document: Mapping[str, Any]) -> Path:
    """File a gauge study's finding (checked as a reader would), once."""
    found = gauge_summary(document)
    path = directory(records_dir) / GAUGE_DIRECTORY / f"{found['run_id']}.json"
    if path.exists():
        raise BadInput(f"{path}: a gauge study is filed for run {found['run_id']} already")
    write_atomic(path, json.dumps(document, indent=2, allow_nan=False) + "\n")
    return path


def latest_gauge(
    records_dir: Path, station: str
) -> tuple[dict[str, Any] | None, list[tuple[str, str]]]:
    """The station's latest gauge study (its ``gauge_summary``), and the files skipped."""
    folder = directory(records_dir) / GAUGE_DIRECTORY
    bad = []
    for path in reversed(sorted(folder.glob("*.json")) if folder.is_dir() else []):
        try:
            if path.stat().st_size > MAX_DOCUMENT_BYTES:
                raise BadQualification(f"over {MAX_DOCUMENT_BYTES} bytes")
            found = gauge_summary(json.loads(path.read_text(encoding="utf-8")))
            if f"{found['run_id']}.json" != path.name:
                raise BadQualification(f"filed as {path.name} but it is run {found['run_id']}")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, BadQualification) as exc:
            bad.append((str(path), str(exc)))
            continue
        if found["station"] == station:
            return found, bad
    return None, bad
