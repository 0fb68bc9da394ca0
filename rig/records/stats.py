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
  sample standard deviation; fewer than two values give none. Capability is of the runs
  judged against the latest run's limit (a run judged against another limit says nothing
  about capability against this one); its 95 % interval is Bissell's,
  Cpk ± 1.96·√(1/(9n) + Cpk²/(2(n − 1))), and under ``MIN_UNITS`` units it is shown as
  "too few units" (a Cpk from a handful of units is mostly noise);
- individuals (X) chart: centre = mean, σ̂ = mean moving range / 1.128 (d₂ for n = 2),
  control limits centre ± 3σ̂, bounded where the quantity is (a largest error is never
  negative: LCL ≥ 0); a point beyond them is out of control. Each point of a largest
  error carries the limit its own run was judged against (``limits``), the points past
  it (``beyond_limit``) and where that limit changed (``limit_changes``);
- run rules (Western Electric) on each chart, in σ̂ of the chart: 1 a point beyond 3σ̂;
  2 two of three in a row beyond 2σ̂ on one side; 3 four of five in a row beyond 1σ̂ on
  one side; 4 eight in a row on one side of the centre. A rule that fires is a
  ``Signal`` naming the chart, the rule and the runs since the shift (from the first run
  of the rule's window back to where the values crossed the centre to that side);
- the seat's watch (``seat_shift``, "rule 0"): iron in the seat adds one constant field
  in the probe's frame, which every probe's fit takes for its own bias, so the three
  magnetometer bias charts shift together; a change-point test of their joint mean (χ²
  with 3 degrees of freedom, false-alarm probability 1e-3 over the window) dates it, and
  ``seat_warning`` says it.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

from calib.quantities import CHECK_TERMS, QUANTITIES
from rig.errors import BadInput

D2 = 1.128  # the expected range of two normal values, in σ
MIN_UNITS = 25  # fewer units than this: a Cpk is shown as "too few units"
Z95 = 1.959964  # the two-sided 95 % normal quantile

_CHART_UNITS = {"deg": "°", "g": "g", "fraction": "of F"}
# the largest errors of a run's verification, with the limit key that bounds them
MAX_ERRORS = tuple(
    (q.max_key, q.limit_key, f"max {q.label} error", _CHART_UNITS[q.unit]) for q in QUANTITIES
)
# the signed per-pose errors, with their ± limit key
POSE_ERRORS = tuple(
    (q.record_key, q.limit_key, f"{q.label} error at a pose", _CHART_UNITS[q.unit])
    for q in QUANTITIES
)


@dataclass(frozen=True)
class RunPoint:
    """What the trends need of one run."""

    run_id: str
    serial: str | None
    procedure: str
    status: str
    started_at: str  # ISO 8601 UTC: a line's runs are ordered by it (a station's: sequence)
    max_errors: Mapping[str, float] = field(default_factory=dict)  # MAX_ERRORS names
    pose_errors: Mapping[str, Sequence[float]] = field(default_factory=dict)  # POSE_ERRORS
    limits: Mapping[str, float] = field(default_factory=dict)  # the [limits] of the run
    coefficients: Mapping[str, float] = field(default_factory=dict)  # key coefficients
    stand_offsets: Mapping[str, float] = field(default_factory=dict)  # when estimated
    # the station's own count of its runs (run.json ``sequence``): the order of a station's
    # runs whatever its wall clock said (None: a run from before it was counted)
    sequence: int | None = None
    station: str | None = None
    # an intermediate check's station terms (calib.quantities.CHECK_TERMS)
    check_terms: Mapping[str, float] = field(default_factory=dict)
    # a returning probe's hard-iron shift since its calibration before (run.json
    # ``history``: ``shift``, ``shift_covariance`` and their ``unit``), for the seat's watch
    hard_iron_shift: Mapping[str, Any] | None = None


# the form of a point the index keeps (RecordStore.eol_points): bump the number when
# run_point reads a record differently, so that the points an older rig kept are read again
POINT_FORM = "1 " + " ".join(f.name for f in dataclasses.fields(RunPoint))


def point_text(point: RunPoint) -> str:
    """A point as the index keeps it: JSON (a non-finite number as JSON's NaN)."""
    return json.dumps(asdict(point), separators=(",", ":"))


def point_of_text(text: str) -> RunPoint:
    """The point ``point_text`` wrote (ValueError or TypeError if it is not one)."""
    return RunPoint(**json.loads(text))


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
    judged = bool(coefficients) and record.get("status") in ("pass", "fail")
    return RunPoint(
        run_id=str(record.get("run_id")),
        serial=(record.get("probe") or {}).get("serial"),
        procedure=str(record.get("procedure")),
        status=str(record.get("status")),
        started_at=str(record.get("started_at") or ""),
        max_errors=max_errors,
        pose_errors={k: v for k, v in pose_errors.items() if v},
        limits=_limits(verify or {}),
        # a run's coefficients are its calibration's only when it was judged (a pass wrote
        # them, a fail was refused them); an error's or an abort's were rolled back or never
        # finished, and are not the process's output
        coefficients=key_coefficients(coefficients, nominal) if judged else {},
        stand_offsets=stand_offsets(coefficients) if judged else {},
        sequence=record["sequence"] if _is_count(record.get("sequence")) else None,
        station=(record.get("station") or {}).get("name"),
        check_terms=_check_terms(record),
        hard_iron_shift=_hard_iron_shift(record),
    )


def _hard_iron_shift(record: Mapping[str, Any]) -> dict[str, Any] | None:
    found = record.get("history")
    if not isinstance(found, Mapping):
        return None
    change, cov = found.get("shift"), found.get("shift_covariance")
    if (isinstance(change, list) and len(change) == 3 and all(map(_finite, change))
            and isinstance(cov, list) and len(cov) == 3
            and all(isinstance(r, list) and len(r) == 3 and all(map(_finite, r)) for r in cov)):
        return {"shift": change, "shift_covariance": cov, "unit": str(found.get("unit"))}
    return None


def _check_terms(record: Mapping[str, Any]) -> dict[str, float]:
    """A check's station terms, each charted as "check: <name> (<unit>)"."""
    if record.get("procedure") != "check":
        return {}
    step = next((s for s in record.get("steps") or [] if s.get("name") == "check"), None)
    units = dict(CHECK_TERMS)
    return {f"check: {m['name']} ({units[m['name']]})": m["value"]
            for m in (step or {}).get("measurements") or []
            if m.get("name") in units and _finite(m.get("value"))}


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _limits(verify: Mapping[str, Any]) -> dict[str, float]:
    """The limits the run was judged against: its verify data's ``limits``, else the
    high limit of each largest-error measurement (an older record's only copy)."""
    keys = {name: key for name, key, *_ in MAX_ERRORS}
    out = {m_key: m["high"] for m in verify.get("measurements") or []
           if (m_key := keys.get(m.get("name"))) and _finite(m.get("high"))}
    data = verify.get("data") or {}
    out.update({k: v for k, v in (data.get("limits") or {}).items() if _finite(v)})
    return out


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
    n: int  # values
    mean: float | None
    sd: float | None
    low: float | None
    high: float | None
    cp: float | None
    cpk: float | None
    cpk_low: float | None = None  # its 95 % confidence interval (Bissell)
    cpk_high: float | None = None
    units: int | None = None  # the probes the values come from (None: not counted)
    enough: bool = False  # at least MIN_UNITS units: the Cpk may be judged
    other_limits: int = 0  # runs left out: they were judged against another limit


def cpk_interval(cpk: float, n: int, z: float = Z95) -> tuple[float, float]:
    """Bissell's approximate confidence interval of a Cpk estimated from ``n`` values."""
    half = z * math.sqrt(1.0 / (9.0 * n) + cpk * cpk / (2.0 * (n - 1)))
    return cpk - half, cpk + half


def capability(values: Sequence[float], low: float | None, high: float | None,
               units: int | None = None) -> Capability:
    """Cp/Cpk of ``values`` against ``low``/``high`` (either may be open), from ``units``
    probes (default: one per value)."""
    x = [float(v) for v in values if _finite(v)]
    n = len(x)
    units = n if units is None else units
    enough = units >= MIN_UNITS
    if n < 2:
        return Capability(n, x[0] if x else None, None, low, high, None, None,
                          units=units, enough=enough)
    mean = sum(x) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in x) / (n - 1))
    if sd == 0.0:
        return Capability(n, mean, sd, low, high, None, None, units=units, enough=enough)
    sides = [s for s in ((high - mean) if high is not None else None,
                         (mean - low) if low is not None else None) if s is not None]
    cpk = min(sides) / (3 * sd) if sides else None
    cp = (high - low) / (6 * sd) if low is not None and high is not None else None
    interval = cpk_interval(cpk, n) if cpk is not None else (None, None)
    return Capability(n, mean, sd, low, high, cp, cpk, *interval, units=units, enough=enough)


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
    # the largest errors: the limit each point's own run was judged against (None: none)
    limits: tuple[float | None, ...] = ()
    beyond_limit: tuple[int, ...] = ()  # indices of points past their own run's limit
    limit_changes: tuple[int, ...] = ()  # indices of points whose limit differs from the last
    signals: tuple[Signal, ...] = ()  # the run rules that fire (named when it is charted)


@dataclass(frozen=True)
class Signal:
    """A run rule that fired on a control chart."""

    chart: str
    rule: int  # Western Electric rule 1–4
    words: str  # the rule in words
    side: str  # "high" or "low"
    since_run: str  # the first run of the shift
    run_ids: tuple[str, ...]  # the runs since the shift, in time order
    sustained: bool  # a shift of several runs (rules 2–4), not one point out
    message: str
    fired: tuple[str, ...] = ()  # the runs whose points make the rule fire

    @classmethod
    def of(cls, chart: str, rule: int, words: str, side: str, ids: Sequence[str],
           fired: Sequence[str] = ()) -> Signal:
        fired = tuple(fired) or (ids[-1],)
        since = "" if ids[0] in fired else f"; shifted since run {ids[0]}"
        message = (f"{chart or 'chart'}: {words} ({side}, rule {rule}) at "
                   f"run{'s' if len(fired) != 1 else ''} {', '.join(fired)}{since}")
        return cls(chart, rule, words, side, ids[0], tuple(ids), rule > 1, message, fired)


# rule → (points in the window, how many of them, beyond how many σ̂, words)
RUN_RULES = (
    (1, 1, 1, 3.0, "a point beyond 3σ"),
    (2, 3, 2, 2.0, "2 of 3 in a row beyond 2σ on one side"),
    (3, 5, 4, 1.0, "4 of 5 in a row beyond 1σ on one side"),
    (4, 8, 8, 0.0, "8 in a row on one side of the centre"),
)


def run_rules(chart: ControlChart, name: str = "") -> tuple[Signal, ...]:
    """The Western Electric rules on an individuals chart: for each rule and side, the
    first window where it fires (the shift is then dated back to where the values last
    crossed the centre to that side), at most one signal per rule and side."""
    if chart.sigma is None or not chart.sigma > 0 or chart.centre is None:
        return ()
    z = [(v - chart.centre) / chart.sigma for v in chart.values]
    out = []
    for rule, window, need, beyond, words in RUN_RULES:
        for side, sign in (("high", 1.0), ("low", -1.0)):
            over = [sign * v > beyond for v in z]
            count = sum(over[: window - 1])  # of the window ending at ``end``: kept as it slides
            for end in range(window - 1, len(z)):
                count += over[end] - (over[end - window] if end >= window else 0)
                if count < need or (rule == 1 and not over[end]):
                    continue
                hits = [i for i in range(window) if over[end - window + 1 + i]]
                first = end - window + 1 + hits[0]
                while first > 0 and sign * z[first - 1] > 0:
                    first -= 1
                ids = chart.run_ids[first:]
                fired = [chart.run_ids[end - window + 1 + i] for i in hits]
                out.append(Signal.of(name, rule, words, side, ids, fired))
                break
    return tuple(out)


SEAT_FALSE_ALARM = 1e-3  # of the seat's shift test over a whole window
SEAT_MIN_RUNS = 3  # a shift is of at least this many runs (one odd probe is not a seat)
SEAT_CHARTS = tuple(f"mag bias {axis} (counts)" for axis in "xyz")


def seat_shift(charts: Mapping[str, ControlChart]) -> Signal | None:
    """Have the magnetometer biases of the probes calibrated here shifted together since
    some run? Iron in the seat adds one field in the probe's frame to every probe's bias.
    For each candidate first run s (at least ``SEAT_MIN_RUNS`` after it, as many before),
    T_s = Σ_axes (mean after − mean before)² / (σ̂²·(1/m + 1/(N − m))), χ²(3) when nothing
    shifted (σ̂ each chart's, from its moving range); the largest T_s, Bonferroni-corrected
    over the candidates, against ``SEAT_FALSE_ALARM``."""
    from calib.distributions import chi2

    found = [charts[name] for name in SEAT_CHARTS if name in charts]
    if len(found) < 3 or len({c.run_ids for c in found}) != 1:
        return None
    ids = found[0].run_ids
    n = len(ids)
    if any(c.sigma is None or not c.sigma > 0 for c in found):
        return None
    # each axis's running sums: every candidate's two means in O(1), a year's runs in O(N)
    sums = [list(itertools.accumulate((v / c.sigma for v in c.values), initial=0.0))  # type: ignore[operator]
            for c in found]
    candidates = range(SEAT_MIN_RUNS, n - SEAT_MIN_RUNS + 1)
    best, at = 0.0, None
    for start in candidates:
        m = n - start
        t = sum(((a[n] - a[start]) / m - a[start] / start) ** 2 for a in sums)
        t /= 1.0 / m + 1.0 / start
        if t > best:
            best, at = t, start
    if at is None or chi2.sf(best, 3) * len(candidates) >= SEAT_FALSE_ALARM:
        return None
    words = "the magnetometer's biases shifted together"
    return Signal.of("mag bias (x, y, z)", 0, words, "shift", ids[at:], ids[at:])


def seat_signal(points: Sequence[RunPoint]) -> Signal | None:
    """The seat's shift among ``points`` (``compute``'s rule-0 signal), from the charts of
    the magnetometer biases alone: what an EOL asks before it captures."""
    eol = [p for p in in_order(points) if p.procedure == "eol"]
    return seat_shift(dict(_charts(eol, "coefficients", SEAT_CHARTS)))


def seat_warning(shift: Signal | None) -> str | None:
    """What the operator and the next EOLs are told when the magnetometer biases have
    shifted (None when they have not)."""
    if shift is None:
        return None
    return (f"the seat may be magnetised since run {shift.since_run} (the magnetometer "
            f"biases of the {len(shift.run_ids)} probes since then shifted together): "
            "qualify the station")


def individuals_chart(
    values: Sequence[float],
    run_ids: Sequence[str] = (),
    started_at: Sequence[str] = (),
    *,
    lower_bound: float | None = None,
    limits: Sequence[float | None] = (),
    name: str = "",
) -> ControlChart:
    """The chart of ``values`` in time order; ``lower_bound``: where the quantity ends (the
    LCL is not drawn below it); ``limits``: each point's own (one-sided, high) limit."""
    x = [float(v) for v in values]
    ids = tuple(run_ids) or tuple(str(i) for i in range(len(x)))
    times = tuple(started_at) or ("",) * len(x)
    own = tuple(limits)
    judged = {
        "limits": own,
        "beyond_limit": tuple(i for i, (v, lim) in enumerate(zip(x, own, strict=False))
                              if lim is not None and v > lim),
        "limit_changes": tuple(i for i in range(1, len(own)) if own[i] != own[i - 1]),
    }
    if not x:
        return ControlChart(ids, times, (), None, None, None, None, (), **judged)
    centre = sum(x) / len(x)
    if len(x) < 2:
        return ControlChart(ids, times, tuple(x), centre, None, None, None, (), **judged)
    mr = [abs(b - a) for a, b in itertools.pairwise(x)]
    sigma = sum(mr) / len(mr) / D2
    ucl, lcl = centre + 3 * sigma, centre - 3 * sigma
    if lower_bound is not None:
        lcl = max(lcl, lower_bound)
    beyond = tuple(i for i, v in enumerate(x) if v > ucl or v < lcl) if sigma > 0 else ()
    chart = ControlChart(ids, times, tuple(x), centre, sigma, ucl, lcl, beyond, **judged)
    return dataclasses.replace(chart, signals=run_rules(chart, name))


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
    signals: tuple[Signal, ...] = ()  # of every chart, in chart order
    checks: tuple[tuple[str, ControlChart], ...] = ()  # the intermediate checks' terms
    seat_warning: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return _plain(asdict(self))


def compute(points: Sequence[RunPoint]) -> Stats:
    """The trends of the EOL runs among ``points`` (the max errors and coefficients of the
    runs that reached verification, in time order). Capability is against the latest
    run's limit, of the runs judged against that limit; the charts show every run against
    its own."""
    ordered = in_order(points)
    eol = [p for p in ordered if p.procedure == "eol"]
    verified = [p for p in eol if p.max_errors]
    latest_limits = verified[-1].limits if verified else {}
    max_errors = []
    for name, limit_key, words, unit in MAX_ERRORS:
        runs = [p for p in verified if name in p.max_errors]
        if not runs:
            continue
        limit = latest_limits.get(limit_key)
        same = _same_limit(runs, limit_key, limit)
        max_errors.append(Measurement(
            name, words, unit,
            _judged(capability([p.max_errors[name] for p in same], None, limit,
                               units=_units(same)), len(runs) - len(same)),
            individuals_chart([p.max_errors[name] for p in runs], [p.run_id for p in runs],
                              [p.started_at for p in runs], lower_bound=0.0,
                              limits=[p.limits.get(limit_key) for p in runs], name=words),
        ))
    pose_errors = []
    for name, limit_key, words, unit in POSE_ERRORS:
        runs = [p for p in verified if p.pose_errors.get(name)]
        if not runs:
            continue
        limit = latest_limits.get(limit_key)
        same = _same_limit(runs, limit_key, limit)
        values = [v for p in same for v in p.pose_errors[name]]
        pose_errors.append(Measurement(
            name, words, unit,
            _judged(capability(values, None if limit is None else -limit, limit,
                               units=_units(same)), len(runs) - len(same)),
            None,
        ))
    coefficients = _charts(eol, "coefficients")
    offsets = _charts(eol, "stand_offsets")
    checks = _charts([p for p in ordered if p.procedure == "check"], "check_terms")
    charts = [m.chart for m in max_errors if m.chart] + [
        c for _, c in (*coefficients, *offsets, *checks)]
    shift = seat_shift(dict(coefficients))
    signals = tuple(s for c in charts for s in c.signals) + ((shift,) if shift else ())
    return Stats(
        runs=len(ordered),
        since=min(p.started_at for p in ordered) if ordered else None,
        until=max(p.started_at for p in ordered) if ordered else None,
        yields=yields(ordered),
        max_errors=tuple(max_errors),
        pose_errors=tuple(pose_errors),
        coefficients=coefficients,
        stand_offsets=offsets,
        signals=signals,
        seat_warning=seat_warning(shift),
        checks=checks,
    )


def pooled_pose_errors(points: Sequence[RunPoint]) -> dict[str, list[float]]:
    """The signed per-pose errors by name, pooled over the verified EOL runs judged against
    the latest run's limit: the values of ``compute``'s per-pose capability."""
    verified = [p for p in in_order(points) if p.procedure == "eol" and p.max_errors]
    latest = verified[-1].limits if verified else {}
    return {
        name: [v for p in _same_limit(verified, key, latest.get(key))
               for v in p.pose_errors.get(name, ())]
        for name, key, *_ in POSE_ERRORS
    }


def _same_limit(points: Sequence[RunPoint], key: str, limit: float | None) -> list[RunPoint]:
    return [p for p in points if p.limits.get(key) == limit]


def _units(points: Sequence[RunPoint]) -> int:
    return len({p.serial or p.run_id for p in points})


def _judged(c: Capability, other_limits: int) -> Capability:
    return replace(c, other_limits=other_limits)


def _charts(
    points: Sequence[RunPoint], attribute: str, only: tuple[str, ...] | None = None
) -> tuple[tuple[str, ControlChart], ...]:
    names: list[str] = []
    for p in points:
        names += [n for n in getattr(p, attribute)
                  if n not in names and (only is None or n in only)]
    out = []
    for name in names:
        runs = [p for p in points if name in getattr(p, attribute)]
        out.append((name, individuals_chart([getattr(p, attribute)[name] for p in runs],
                                            [p.run_id for p in runs],
                                            [p.started_at for p in runs], name=name)))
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
