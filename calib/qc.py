"""Checks: what a calibration gives at known poses, against limits, with a verdict.

Per pose: the inclination, toolface and azimuth errors against the stand's read-back
corrected by the stand's zero offsets that the coefficients' own fit estimated (else a
0.5° azimuth zero would show as a 0.5° error), with toolface and azimuth skipped above a
configurable |inclination| where they are undefined or meaningless; ``|G| − 1 g``,
``|B| −`` the reference total field and the dip deviation. Each error comes with its
expanded uncertainty (k = 2, calib.uncertainty) and is decided by the rule of
``Limits.decision`` ("simple" or "guarded"); the result also holds the probability that
the calibrated probe exceeds the INC, TF and AZ limits anywhere in orientation space.

``Limits`` has the same field names and defaults as the station config's ``[limits]``
section, so ``Limits(**dataclasses.asdict(config.limits))`` works (the stand-offset
limits are the fit step's, carried here so that the two stay one list).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames, stand, uncertainty
from calib.errors import InputDataError
from calib.inputs import INTEGER16_LIMIT, observations
from calib.model import ProbeCoefficients
from calib.quantities import ANGLES, DIP, FIELD, GRAVITY, QUANTITIES
from calib.uncertainty import COVERAGE_FACTOR, DECISION_RULES, Decision


@dataclass(frozen=True)
class Limits:
    """± limits; toolface and azimuth are checked only up to the given |inclination|."""

    inclination_deg: float = 0.1
    azimuth_deg: float = 1.5
    toolface_deg: float = 0.5
    azimuth_max_inclination_deg: float = 80.0
    toolface_max_inclination_deg: float = 80.0
    gravity_g: float = 0.005  # | |G| − 1 g |
    field_fraction: float = 0.01  # | |B| − F | / F
    dip_deg: float = 0.5  # against the coefficients' reference dip
    decision: Decision = "simple"  # or "guarded": |error| + U ≤ limit (calib.uncertainty)
    # a quantity whose largest U is above this fraction of its limit cannot be judged: the
    # verdict is "too uncertain" (0: no such rule)
    max_u_fraction: float = 0.25
    # the fit step's: the stand's azimuth zero against magnetic north, its inclination zero
    stand_azimuth_zero_deg: float = 1.0
    stand_inclination_zero_deg: float = 0.25

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if name == "decision":
                if value not in DECISION_RULES:
                    raise InputDataError(
                        f"limit decision: expected one of {', '.join(DECISION_RULES)}, "
                        f"got {value!r}"
                    )
                continue
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise InputDataError(f"limit {name}: expected a number ≥ 0, got {value!r}")


@dataclass(frozen=True, eq=False)
class PoseErrors:
    """Per-pose errors (n,) in degrees, g and the field's unit; NaN where not checked."""

    inc_err_deg: NDArray[np.float64]
    tf_err_deg: NDArray[np.float64]
    az_err_deg: NDArray[np.float64]
    gravity_err_g: NDArray[np.float64]
    field_err: NDArray[np.float64]  # µT, or fraction of the field when it is normalised
    dip_err_deg: NDArray[np.float64]


def pose_errors(
    gravity_cal: ArrayLike,
    field_cal: ArrayLike,
    rotations: ArrayLike,
    dip_deg: float,
    total_field: float,
    limits: Limits = Limits(),
) -> PoseErrors:
    """Errors of calibrated vectors (n, 3) against poses given as rotations (n, 3, 3)."""
    g = np.asarray(gravity_cal, float)
    b = np.asarray(field_cal, float)
    r = np.asarray(rotations, float)
    g_ref, north_ref = r[:, 2, :], r[:, 0, :]
    inc_ref = frames.inclination_deg(g_ref)
    a = frames.attitude(g, b)
    steep = np.abs(inc_ref)
    tf_err = frames.wrap_deg(a.toolface_deg - frames.toolface_deg(g_ref))
    az_err = frames.wrap_deg(a.azimuth_deg - frames.azimuth_deg(g_ref, north_ref))
    return PoseErrors(
        a.inclination_deg - inc_ref,
        np.where(steep <= limits.toolface_max_inclination_deg, tf_err, np.nan),
        np.where(steep <= limits.azimuth_max_inclination_deg, az_err, np.nan),
        np.linalg.norm(g, axis=1) - 1.0,
        np.linalg.norm(b, axis=1) - total_field,
        frames.dip_deg(g, b) - dip_deg,
    )


def attitudes(state: uncertainty.FitState, poses_deg: ArrayLike) -> NDArray[np.float64]:
    """The probe's true attitude (n, 3, 3) at stand read-backs, as the fit of ``state``
    holds it: through the stand's geometry and zero offsets, then the seat it sat in."""
    rotations = stand.rotation(np.asarray(poses_deg, float), state.geometry, *state.offsets_deg)
    if state.seat is not None:  # fitted in a known seat: the probe sat at R·seat
        rotations = rotations @ state.seat
    return rotations


def _max_abs(x: NDArray) -> float | None:
    x = np.abs(x[~np.isnan(x)])
    return float(x.max()) if len(x) else None


def _rms(x: NDArray) -> float | None:
    x = x[~np.isnan(x)]
    return float(np.sqrt(np.mean(x**2))) if len(x) else None


def error_summary(e: PoseErrors, rows: ArrayLike | None = None,
                  total_field: float | None = None) -> dict[str, float | None]:
    """The angles' RMS and largest |error| over ``rows`` (all when None), keyed by the
    quantities' table; with ``total_field`` the largest |G|, |B| (its fraction) and dip
    errors too, as a fit's residuals are summarised."""
    pick = slice(None) if rows is None else np.asarray(rows)
    out: dict[str, float | None] = {}
    for q in ANGLES:
        x = getattr(e, q.error_field)[pick]
        out[q.rms_key], out[q.max_key] = _rms(x), _max_abs(x)
    if total_field is not None:
        for q in (GRAVITY, FIELD, DIP):
            x = getattr(e, q.error_field)[pick]
            out[q.max_key] = _max_abs(x / total_field if q is FIELD else x)
    return out


# A source of U (calib.uncertainty.SOURCE_WORDS) named as what inflated it past
# ``max_u_fraction``, with what to do; a source is named when it is this share of U² or more
INFLATED_SHARE = 0.2
U_ACTIONS = {
    "vibration": "stop what shakes the stand or the probe (noise slower than a capture "
                 "window), then calibrate the probe again",
    "warm-up": "let the probe reach a steady temperature, then calibrate it again",
    "stand": "the stand repeats too coarsely for these limits: have it serviced and qualify "
             "the station",
    "fit": "average more samples per calibration pose ([capture] samples_per_pose)",
    "validation": "average more samples per validation pose ([capture] "
                  "validation_samples_per_pose)",
}


@dataclass(frozen=True)
class TooUncertain:
    """A quantity whose largest expanded uncertainty is above ``max_u_fraction`` of its
    limit: what it is, where, and which sources make it (shares of U², largest first)."""

    quantity: str  # calib.quantities key: "inc", "tf", …
    pose: str
    u: float  # expanded, k = 2
    limit: float
    fraction: float  # u / limit
    shares: tuple[tuple[str, float], ...]  # (source, share of u²), largest first

    @property
    def causes(self) -> tuple[str, ...]:
        """The sources that inflated U (at least the largest)."""
        named = tuple(s for s, share in self.shares if share >= INFLATED_SHARE)
        return named or (self.shares[0][0],)

    def sentence(self, max_fraction: float) -> str:
        q = QUANTITIES[[x.key for x in QUANTITIES].index(self.quantity)]
        scale, unit = (100.0, " %") if q.unit == "fraction" else (1.0, q.symbol)
        made = ", ".join(f"{uncertainty.SOURCE_WORDS[s]} {100 * share:.0f} %"
                         for s, share in self.shares if share >= 0.05)
        return (
            f"too uncertain to judge: the {q.label} error's U (k = 2) is "
            f"{scale * self.u:.3g}{unit} at pose {self.pose}, above {max_fraction:g} of its "
            f"±{scale * self.limit:g}{unit} limit ({scale * max_fraction * self.limit:.3g}"
            f"{unit}); U² is {made} — "
            + "; ".join(U_ACTIONS[c] for c in self.causes)
        )

    def to_dict(self) -> dict:
        return {"quantity": self.quantity, "pose": self.pose, "u": self.u,
                "limit": self.limit, "fraction": self.fraction,
                "shares": dict(self.shares), "causes": list(self.causes)}


@dataclass(frozen=True, eq=False)
class CheckResult:
    pose_ids: tuple[str, ...]
    poses_deg: NDArray[np.float64]  # the stand's read-back
    errors: PoseErrors
    limits: Limits
    total_field_ut: float | None
    pose_pass: NDArray[np.bool_]
    failures: tuple[str, ...]  # one sentence per failed pose and quantity
    # (n, 6) expanded uncertainty (k = 2) of INC, TF, AZ (°), |G| (g), |B| (fraction), dip
    expanded_uncertainty: NDArray[np.float64]
    stand_offsets_deg: tuple[float, float]  # azimuth zero, inclination zero applied
    uncertainty_sources: tuple[str, ...]
    exceedance: dict = field(default_factory=dict)
    seat_corrected: bool = False  # the coefficients' seat (fit.seat) applied to the poses
    too_uncertain: tuple[TooUncertain, ...] = ()  # quantities U leaves unjudged
    # per quantity at its largest U: each source's share of U² (calib.uncertainty keys)
    budget: dict = field(default_factory=dict)

    @property
    def verdict(self) -> str:
        """"pass", "fail", or "too uncertain" (a U above ``max_u_fraction`` of its limit:
        neither a pass nor a fail is worth its word)."""
        if self.too_uncertain:
            return "too uncertain"
        return "pass" if not self.failures else "fail"

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"

    @property
    def too_uncertain_causes(self) -> tuple[str, ...]:
        """What inflated U where it is too large (calib.uncertainty's source keys)."""
        return tuple(dict.fromkeys(c for t in self.too_uncertain for c in t.causes))

    def too_uncertain_reasons(self) -> list[str]:
        return [t.sentence(self.limits.max_u_fraction) for t in self.too_uncertain]

    def max_u_fraction(self) -> float:
        """The largest U over its limit of any quantity (0 when none is known)."""
        ratios = [u / getattr(self.limits, q.limit_key)
                  for q in QUANTITIES
                  if (u := self.max_uncertainty(q.key)) is not None
                  and getattr(self.limits, q.limit_key) > 0]
        return max(ratios, default=0.0)

    def max_abs(self, name: str) -> float | None:
        """Largest |error| of one PoseErrors field over the checked poses."""
        return _max_abs(self._relative(name))

    def _relative(self, name: str) -> NDArray:
        e = getattr(self.errors, name)
        if name == "field_err":
            return e / (self.total_field_ut if self.total_field_ut is not None else 1.0)
        return e

    def max_with_uncertainty(self, name: str) -> float | None:
        """Largest |error| + U of one quantity ("inc", "tf", …) over the checked poses."""
        col = [q.key for q in QUANTITIES].index(name)
        e = np.abs(self._relative(QUANTITIES[col].error_field))
        return _max_abs(e + self.expanded_uncertainty[:, col])

    def max_uncertainty(self, name: str) -> float | None:
        """Largest U of one quantity over the poses where it is checked."""
        col = [q.key for q in QUANTITIES].index(name)
        e = self._relative(QUANTITIES[col].error_field)
        return _max_abs(np.where(np.isnan(e), np.nan, self.expanded_uncertainty[:, col]))

    def to_dict(self) -> dict:
        e = self.errors
        fu = self.total_field_ut

        def num(x: float) -> float | None:
            return None if np.isnan(x) else float(x)

        poses = []
        for i, pid in enumerate(self.pose_ids):
            field = float(e.field_err[i])
            poses.append(
                {
                    "pose": pid,
                    "azimuth_deg": float(self.poses_deg[i, 0]),
                    "inclination_deg": float(self.poses_deg[i, 1]),
                    "toolface_deg": float(self.poses_deg[i, 2]),
                    **{q.record_key: num(getattr(e, q.error_field)[i])
                       for q in (*ANGLES, GRAVITY)},
                    "field_err_ut": field if fu is not None else None,
                    FIELD.record_key: field / fu if fu is not None else field,
                    DIP.record_key: num(e.dip_err_deg[i]),
                    **{
                        f"{q.key}_u": float(self.expanded_uncertainty[i, k])
                        for k, q in enumerate(QUANTITIES)
                    },
                    "pass": bool(self.pose_pass[i]),
                }
            )
        return {
            "verdict": self.verdict,
            **{q.max_key: self.max_abs(q.error_field) for q in QUANTITIES},
            "decision": self.limits.decision,
            "coverage_factor": COVERAGE_FACTOR,
            "uncertainty_sources": list(self.uncertainty_sources),
            "max_u": {q.key: self.max_uncertainty(q.key) for q in QUANTITIES},
            "max_err_plus_u": {q.key: self.max_with_uncertainty(q.key) for q in QUANTITIES},
            "stand_offsets_applied_deg": dict(
                zip(("azimuth_zero", "inclination_zero"), self.stand_offsets_deg, strict=True)
            ),
            "exceedance": self.exceedance,
            "seat_corrected": self.seat_corrected,
            "max_u_fraction": self.limits.max_u_fraction,
            "u_over_limit": self.max_u_fraction(),
            "too_uncertain": [t.to_dict() for t in self.too_uncertain],
            "too_uncertain_reasons": self.too_uncertain_reasons(),
            "uncertainty_budget": self.budget,
            "limits": asdict(self.limits),
            "failures": list(self.failures),
            "poses": poses,
        }


def check(
    coefficients: ProbeCoefficients,
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    limits: Limits = Limits(),
    pose_ids: Sequence[str] | None = None,
    saturation_counts: float = INTEGER16_LIMIT,
    *,
    acc_sigma_counts: ArrayLike | None = None,
    mag_sigma_counts: ArrayLike | None = None,
    stand_repeatability_deg: float = 0.0,
    exceedance: bool = True,
) -> CheckResult:
    """Apply the coefficients to captured readings and compare with the poses (corrected
    by the coefficients' own stand offsets) and the limits. ``*_sigma_counts``: the
    standard errors of the readings (n, 3), for their share of the uncertainty;
    ``exceedance``: also the chance of exceeding INC, TF, AZ anywhere (needs the fit's
    covariance in ``coefficients.fit``)."""
    obs = observations(poses_deg, acc_raw, mag_raw, pose_ids, saturation_counts)
    ref = coefficients.reference
    total = 1.0 if ref.total_field_ut is None else ref.total_field_ut
    a, m = coefficients.accelerometer, coefficients.magnetometer
    state = uncertainty.fit_state(
        a.matrix, a.bias, m.matrix, m.bias, ref.dip_deg, total, coefficients.fit
    )
    g = a.apply(obs.acc)
    b = m.apply(obs.mag)
    e = pose_errors(g, b, attitudes(state, obs.poses_deg), ref.dip_deg, total, limits)
    sigma = None
    if acc_sigma_counts is not None and mag_sigma_counts is not None:
        sigma = np.hstack([np.asarray(acc_sigma_counts, float), np.asarray(mag_sigma_counts)])
    parts = uncertainty.uncertainty_budget(
        state, np.hstack([obs.acc, obs.mag]), obs.poses_deg, sigma, stand_repeatability_deg
    )
    u = COVERAGE_FACTOR * np.sqrt(sum(parts.values(), np.zeros((len(obs), 6))))
    sources = tuple(uncertainty.SOURCE_WORDS[k] for k in uncertainty.SOURCE_WORDS
                    if k in parts)
    budget, unjudged = _judge_uncertainty(obs.pose_ids, e, total, u, parts, limits)
    ok = np.ones(len(obs), dtype=bool)
    failures = []
    rule = limits.decision
    for i in range(len(obs)):
        for k, q in enumerate(QUANTITIES):
            err = getattr(e, q.error_field)[i] / (total if q.unit == "fraction" else 1.0)
            limit = getattr(limits, q.limit_key)
            unit = q.symbol
            if uncertainty.conforms(err, u[i, k], limit, rule):
                continue
            ok[i] = False
            name = q.label
            if rule == "simple":
                failures.append(
                    f"{obs.where(i)}: {name} error {err:+.4g}{unit} outside ±{limit:g}{unit}"
                )
            else:
                failures.append(
                    f"{obs.where(i)}: {name} error {err:+.4g}{unit} with its uncertainty "
                    f"±{u[i, k]:.2g}{unit} (k = 2) is not inside ±{limit:g}{unit} "
                    "(guarded decision)"
                )
    chances = {}
    if exceedance:
        chances = uncertainty.exceedance(
            state,
            {"inc": limits.inclination_deg, "tf": limits.toolface_deg, "az": limits.azimuth_deg},
            limits.azimuth_max_inclination_deg,
        )
    return CheckResult(
        obs.pose_ids, obs.poses_deg, e, limits, ref.total_field_ut, ok, tuple(failures),
        u, state.offsets_deg, sources, chances, state.seat is not None, unjudged, budget,
    )


def _judge_uncertainty(
    pose_ids: Sequence[str], e: PoseErrors, total: float, u: NDArray,
    parts: dict[str, NDArray], limits: Limits,
) -> tuple[dict, tuple[TooUncertain, ...]]:
    """Per quantity, at the pose of its largest U: each source's share of U², and the
    quantities whose U is above ``max_u_fraction`` of their limit."""
    budget: dict = {}
    unjudged = []
    for k, q in enumerate(QUANTITIES):
        err = getattr(e, q.error_field) / (total if q.unit == "fraction" else 1.0)
        checked = np.flatnonzero(~np.isnan(err))
        if not len(checked):
            continue
        i = int(checked[np.argmax(u[checked, k])])
        var = {name: float(v[i, k]) for name, v in parts.items()}
        whole = sum(var.values())
        shares = tuple(sorted(((n, v / whole) for n, v in var.items() if whole > 0),
                              key=lambda x: -x[1]))
        budget[q.key] = {"pose": pose_ids[i], "u": float(u[i, k]), "shares": dict(shares)}
        limit = getattr(limits, q.limit_key)
        if limits.max_u_fraction > 0 and limit > 0 and shares and \
                u[i, k] > limits.max_u_fraction * limit:
            unjudged.append(TooUncertain(q.key, pose_ids[i], float(u[i, k]), float(limit),
                                         float(u[i, k] / limit), shares))
    return budget, tuple(unjudged)
