"""Trends across units (SPC): yields, process capability against the limits and
individuals control charts, as pure functions of plain run data.

The input is a sequence of ``RunPoint`` — one run's numbers, taken from its record and
coefficients by ``run_point`` — whatever store they come from (the local records, the
central database): nothing here reads files or clocks.

Definitions (the README says them too):
- a unit is a probe serial with at least one EOL run in the window; a *verdict* is an EOL
  that ended pass or fail (an error or an abort says nothing about the unit);
- first-pass yield: units whose first verdict was pass / units with a verdict; final
  yield: units whose last verdict was pass / units with a verdict; units calibrated: units
  with a passing EOL;
- capability, for a one-sided limit (the largest error of a run, ≤ its limit):
  Cpk = (limit − mean) / 3σ, no Cp; for a two-sided ±limit (the signed error at each
  validation pose, pooled): Cp = 2·limit / 6σ, Cpk = (limit − |mean|) / 3σ; σ is the
  sample standard deviation; fewer than two values give none;
- individuals (X) chart: centre = mean, σ̂ = mean moving range / 1.128 (d₂ for n = 2),
  control limits centre ± 3σ̂; a point beyond them is out of control.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any

from rig.errors import BadInput

D2 = 1.128  # the expected range of two normal values, in σ

# the largest errors of a run's verification, with the limit key that bounds them
MAX_ERRORS = (
    ("max_inc_err_deg", "inclination_deg", "max INC error", "°"),
    ("max_tf_err_deg", "toolface_deg", "max TF error", "°"),
    ("max_az_err_deg", "azimuth_deg", "max AZ error", "°"),
    ("max_gravity_err_g", "gravity_g", "max |G| error", "g"),
    ("max_field_err_fraction", "field_fraction", "max |B| error", "of F"),
    ("max_dip_err_deg", "dip_deg", "max dip error", "°"),
)
# the signed per-pose errors, with their ± limit key
POSE_ERRORS = (
    ("inc_err_deg", "inclination_deg", "INC error at a pose", "°"),
    ("tf_err_deg", "toolface_deg", "TF error at a pose", "°"),
    ("az_err_deg", "azimuth_deg", "AZ error at a pose", "°"),
    ("gravity_err_g", "gravity_g", "|G| error at a pose", "g"),
    ("field_err_fraction", "field_fraction", "|B| error at a pose", "of F"),
    ("dip_err_deg", "dip_deg", "dip error at a pose", "°"),
)


@dataclass(frozen=True)
class RunPoint:
    """What the trends need of one run."""

    run_id: str
    serial: str | None
    procedure: str
    status: str
    started_at: str  # ISO 8601 UTC: runs are ordered by it
    max_errors: Mapping[str, float] = field(default_factory=dict)  # MAX_ERRORS names
    pose_errors: Mapping[str, Sequence[float]] = field(default_factory=dict)  # POSE_ERRORS
    limits: Mapping[str, float] = field(default_factory=dict)  # the [limits] of the run
    coefficients: Mapping[str, float] = field(default_factory=dict)  # key coefficients
    stand_offsets: Mapping[str, float] = field(default_factory=dict)  # when estimated
    # the station's own count of its runs (run.json ``sequence``): the order of a station's
    # runs whatever its wall clock said (None: a run from before it was counted)
    sequence: int | None = None
    station: str | None = None


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def run_point(record: Mapping[str, Any], coefficients: Mapping[str, Any] | None) -> RunPoint:
    """A run's numbers from its record (run.json) and its coefficients.json (or None)."""
    verify = next((s for s in reversed(record.get("steps") or []) if s.get("name") == "verify"),
                  None)
    data = (verify or {}).get("data") or {}
    max_errors = {m["name"]: m["value"] for m in (verify or {}).get("measurements") or []
                  if m.get("name") in {k for k, *_ in MAX_ERRORS} and _finite(m.get("value"))}
    poses = data.get("poses") if isinstance(data.get("poses"), list) else []
    pose_errors = {
        key: [p[key] for p in poses if _finite(p.get(key))] for key, *_ in POSE_ERRORS
    }
    identify = next((s for s in record.get("steps") or [] if s.get("name") == "identify"), None)
    nominal = ((identify or {}).get("data")) or {}
    return RunPoint(
        run_id=str(record.get("run_id")),
        serial=(record.get("probe") or {}).get("serial"),
        procedure=str(record.get("procedure")),
        status=str(record.get("status")),
        started_at=str(record.get("started_at") or ""),
        max_errors=max_errors,
        pose_errors={k: v for k, v in pose_errors.items() if v},
        limits={k: v for k, v in (data.get("limits") or {}).items() if _finite(v)},
        coefficients=key_coefficients(coefficients, nominal) if coefficients else {},
        stand_offsets=stand_offsets(coefficients) if coefficients else {},
        sequence=record["sequence"] if _is_count(record.get("sequence")) else None,
        station=(record.get("station") or {}).get("name"),
    )


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def key_coefficients(doc: Mapping[str, Any], nominal: Mapping[str, Any]) -> dict[str, float]:
    """Bias, scale error and misalignment per sensor and axis, named for people."""
    out: dict[str, float] = {}
    decomposition = (doc.get("fit") or {}).get("decomposition") or {}
    normalised = (doc.get("reference") or {}).get("total_field_ut") is None
    for sensor, short, nominal_key in (("accelerometer", "acc", "acc_counts_per_g"),
                                       ("magnetometer", "mag", "mag_counts_per_ut")):
        bias = (doc.get(sensor) or {}).get("bias") or []
        for axis, b in zip("xyz", bias, strict=False):
            out[f"{short} bias {axis} (counts)"] = float(b)
        d = decomposition.get(sensor) or {}
        nom = nominal.get(nominal_key)
        if d.get("sensitivity") and _finite(nom) and not (short == "mag" and normalised):
            for axis, s in zip("xyz", d["sensitivity"], strict=False):
                out[f"{short} scale error {axis} (%)"] = 100.0 * (s / nom - 1.0)
        if d.get("misalignment_deg"):
            out[f"{short} misalignment (°)"] = math.sqrt(sum(v * v for v in d["misalignment_deg"]))
    return out


def stand_offsets(doc: Mapping[str, Any]) -> dict[str, float]:
    """The stand's zero offsets the fit estimated (``fit.stand``), in degrees."""
    stand = (doc.get("fit") or {}).get("stand") or {}
    if not stand.get("estimated"):
        return {}
    return {
        key.removesuffix("_deg").replace("_", " ") + " (°)": float(v)
        for key, v in stand.items()
        if key.endswith("_deg") and not key.endswith("_se_deg") and _finite(v)
    }


def since_text(value: str, where: str = "since") -> str:
    """A date (YYYY-MM-DD, from its midnight UTC) or an ISO date and time as the UTC text
    the records are ordered by; anything else is refused (BadInput, naming ``where``)."""
    try:
        moment = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except (TypeError, ValueError):
        shown = repr(value) if len(str(value)) <= 40 else (
            f"{str(value)[:40]!r}… ({len(str(value))} characters)")
        raise BadInput(
            f"{where}: {shown} is not a date (YYYY-MM-DD) or an ISO date and time"
        ) from None
    if moment.tzinfo is not None:
        moment = moment.astimezone(UTC).replace(tzinfo=None)
    return moment.isoformat(timespec="milliseconds")


# ------------------------------------------------------------------ the statistics


@dataclass(frozen=True)
class Yields:
    units: int  # serials with an EOL in the window
    with_verdict: int  # of them, with an EOL that ended pass or fail
    calibrated: int  # with a passing EOL
    passed_first: int
    passed_last: int
    first_pass_yield: float | None
    final_yield: float | None
    runs: int  # EOL runs
    not_concluded: int  # EOL runs that ended in an error or were aborted


def yields(points: Sequence[RunPoint]) -> Yields:
    eol = in_order([p for p in points if p.procedure == "eol" and p.serial])
    verdicts: dict[str, list[str]] = {}
    for p in eol:
        if p.status in ("pass", "fail"):
            verdicts.setdefault(p.serial, []).append(p.status)  # type: ignore[arg-type]
    units = {p.serial for p in eol}
    first = sum(1 for v in verdicts.values() if v[0] == "pass")
    last = sum(1 for v in verdicts.values() if v[-1] == "pass")
    n = len(verdicts)
    return Yields(
        units=len(units), with_verdict=n,
        calibrated=sum(1 for v in verdicts.values() if "pass" in v),
        passed_first=first, passed_last=last,
        first_pass_yield=first / n if n else None, final_yield=last / n if n else None,
        runs=len(eol), not_concluded=sum(1 for p in eol if p.status not in ("pass", "fail")),
    )


@dataclass(frozen=True)
class Capability:
    n: int
    mean: float | None
    sd: float | None
    low: float | None
    high: float | None
    cp: float | None
    cpk: float | None


def capability(values: Sequence[float], low: float | None, high: float | None) -> Capability:
    """Cp/Cpk of ``values`` against ``low``/``high`` (either may be open)."""
    x = [float(v) for v in values if _finite(v)]
    n = len(x)
    if n < 2:
        return Capability(n, x[0] if x else None, None, low, high, None, None)
    mean = sum(x) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in x) / (n - 1))
    if sd == 0.0:
        return Capability(n, mean, sd, low, high, None, None)
    sides = [s for s in ((high - mean) if high is not None else None,
                         (mean - low) if low is not None else None) if s is not None]
    cpk = min(sides) / (3 * sd) if sides else None
    cp = (high - low) / (6 * sd) if low is not None and high is not None else None
    return Capability(n, mean, sd, low, high, cp, cpk)


@dataclass(frozen=True)
class ControlChart:
    """An individuals chart: the values in time order and their control limits."""

    run_ids: tuple[str, ...]
    started_at: tuple[str, ...]
    values: tuple[float, ...]
    centre: float | None
    sigma: float | None  # from the mean moving range
    ucl: float | None
    lcl: float | None
    out_of_control: tuple[int, ...]  # indices of points beyond the control limits


def individuals_chart(
    values: Sequence[float], run_ids: Sequence[str] = (), started_at: Sequence[str] = ()
) -> ControlChart:
    x = [float(v) for v in values]
    ids = tuple(run_ids) or tuple(str(i) for i in range(len(x)))
    times = tuple(started_at) or ("",) * len(x)
    if not x:
        return ControlChart(ids, times, (), None, None, None, None, ())
    centre = sum(x) / len(x)
    if len(x) < 2:
        return ControlChart(ids, times, tuple(x), centre, None, None, None, ())
    mr = [abs(b - a) for a, b in itertools.pairwise(x)]
    sigma = sum(mr) / len(mr) / D2
    ucl, lcl = centre + 3 * sigma, centre - 3 * sigma
    beyond = tuple(i for i, v in enumerate(x) if v > ucl or v < lcl) if sigma > 0 else ()
    return ControlChart(ids, times, tuple(x), centre, sigma, ucl, lcl, beyond)


@dataclass(frozen=True)
class Measurement:
    """One verification quantity across units: its spread against the limit, in time."""

    name: str
    words: str
    unit: str
    capability: Capability
    chart: ControlChart | None  # for the max errors (one value per run)


@dataclass(frozen=True)
class Stats:
    runs: int  # runs in the window (any procedure)
    since: str | None
    until: str | None
    yields: Yields
    max_errors: tuple[Measurement, ...]
    pose_errors: tuple[Measurement, ...]
    coefficients: tuple[tuple[str, ControlChart], ...]
    stand_offsets: tuple[tuple[str, ControlChart], ...]

    def to_dict(self) -> dict[str, Any]:
        return _plain(asdict(self))


def compute(points: Sequence[RunPoint]) -> Stats:
    """The trends of the EOL runs among ``points`` (the max errors and coefficients of the
    runs that reached verification, in time order)."""
    ordered = in_order(points)
    eol = [p for p in ordered if p.procedure == "eol"]
    verified = [p for p in eol if p.max_errors]
    latest_limits = verified[-1].limits if verified else {}
    max_errors = []
    for name, limit_key, words, unit in MAX_ERRORS:
        runs = [p for p in verified if name in p.max_errors]
        if not runs:
            continue
        values = [p.max_errors[name] for p in runs]
        max_errors.append(Measurement(
            name, words, unit, capability(values, None, latest_limits.get(limit_key)),
            individuals_chart(values, [p.run_id for p in runs], [p.started_at for p in runs]),
        ))
    pose_errors = []
    for name, limit_key, words, unit in POSE_ERRORS:
        values = [v for p in verified for v in p.pose_errors.get(name, ())]
        if not values:
            continue
        limit = latest_limits.get(limit_key)
        pose_errors.append(Measurement(
            name, words, unit,
            capability(values, None if limit is None else -limit, limit), None,
        ))
    return Stats(
        runs=len(ordered),
        since=ordered[0].started_at if ordered else None,
        until=ordered[-1].started_at if ordered else None,
        yields=yields(ordered),
        max_errors=tuple(max_errors),
        pose_errors=tuple(pose_errors),
        coefficients=_charts(eol, "coefficients"),
        stand_offsets=_charts(eol, "stand_offsets"),
    )


def _charts(points: Sequence[RunPoint], attribute: str) -> tuple[tuple[str, ControlChart], ...]:
    names: list[str] = []
    for p in points:
        names += [n for n in getattr(p, attribute) if n not in names]
    out = []
    for name in names:
        runs = [p for p in points if name in getattr(p, attribute)]
        out.append((name, individuals_chart([getattr(p, attribute)[name] for p in runs],
                                            [p.run_id for p in runs],
                                            [p.started_at for p in runs])))
    return tuple(out)


def in_order(points: Sequence[RunPoint]) -> list[RunPoint]:
    """The runs in the order they happened: one station's by its sequence number (a clock
    that stepped back does not swap them; the uncounted runs from before come first), a
    line's by their start time."""
    one_station = len({p.station for p in points}) <= 1
    if one_station and any(p.sequence is not None for p in points):
        return sorted(points, key=lambda p: (p.sequence is not None, p.sequence or 0,
                                             p.started_at, p.run_id))
    return sorted(points, key=lambda p: (p.started_at, p.run_id))


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value
