"""Why captures do not fit, and when a misfit is only noise: the explanation that fits
them best, named for the operator with what to do.

``judge`` screens the captures in units of their noise (calib.consistency: every
inconsistent pose, a turn in the seat, the χ² of the whole fit) and, when they do not
pass, weighs every explanation on one scale — the χ² it leaves plus the price of its
parameters at the false-alarm probability (the screening's own exchange rate):

- the screening's: poses left out (each its cause, calib.diagnosis), a turn in the seat;
- the stand's geometry (calib.hypotheses.stand_geometry_test, fitted);
- structure a few parameters explain, scored on the fit of every pose
  (calib.hypotheses): the probe's temperature (its readings' biases drifting), the
  accelerometer's nonlinearity (residuals in the square of its readings), a field fixed
  to the stand's cradle (it turns with azimuth and inclination, not with toolface), a
  magnetised object near the stand (a field that changes across the space the
  magnetometer is turned through), a jump of the probe's magnetisation (its
  magnetometer bias stepping in capture order);
- noise the capture windows cannot see (calib.excess), spread evenly over the poses:
  ``−2 log L`` of the fit with the noise scaled to its χ², ``ν·(1 + log(χ²/ν))``, plus the
  price of two parameters (an excess variance per sensor).

A misfit that lives in the magnetometer alone (the accelerometer consistent by its own
χ²) is a magnetic one and never noise: a field fixed to the cradle, an object near the
stand, a jump, a disturbance at some poses. The cheapest explanation wins: structure is
refused naming its cause; excess noise is estimated (per sensor, with its interval) and
the captures screened again at the noise with it — what they pass is accepted, with the
excess carried into the coefficients' covariance and every verification U. Excess beyond
``MAX_EXCESS_RATIO`` times the stated noise is refused as vibration.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib import consistency, hypotheses
from calib.diagnosis import sigmas
from calib.distributions import chi2 as chi2_dist
from calib.distributions import f as f_dist
from calib.errors import (
    CAUSES,
    InconsistentPoseError,
    MagneticFieldError,
    MisfitError,
    NonlinearSensorError,
    ProbeMovedError,
    StandGeometryError,
)
from calib.excess import MAX_EXCESS_RATIO, ExcessVariance, estimate_excess
from calib.hypotheses import Score, StandFinding
from calib.refine import N_PARAMS, PoseNoise, RawModel, refine

# a pose finding's cause (calib.diagnosis) as the refusal names it
FINDING_CAUSES = {
    "read-back": "stand read-back",
    "magnetic": "magnetic disturbance",
    "accelerometer": "vibration",
    "disturbed": "vibration",
}
# The accelerometer is taken as consistent (a misfit is the magnetometer's alone) when
# its own χ² is at least this likely.
SENSOR_CONSISTENT_P = 1e-3
MAGNETIC = ("magnetic fixture", "magnetic object", "magnetisation jump")


@dataclass(frozen=True, eq=False)
class Captures:
    """What the judge weighs: the model of the rows, their readings and noise, the free
    parameters, the capture order, the stand the fit holds and the temperatures."""

    model: RawModel
    theta0: NDArray[np.float64]
    observed: NDArray[np.float64]
    pose_ids: Sequence[str]
    noise: PoseNoise | None
    free: NDArray[np.bool_]
    order: NDArray[np.int64]
    false_alarm: float
    held_covariance: NDArray[np.float64] | None = None
    qualified: bool = False
    temperature_c: NDArray[np.float64] | None = None


@dataclass(frozen=True, eq=False)
class Judgement:
    """The screening the captures pass, at the noise it used (the stated noise, or with
    the excess the windows could not see), and what was weighed."""

    screening: consistency.Screening
    noise: PoseNoise | None
    excess: ExcessVariance | None
    geometry: StandFinding | None
    details: dict[str, Any]


def judge(c: Captures) -> Judgement:
    """The screening of the captures, or the refusal of the explanation that fits their
    misfit best (a ``CalibrationError`` naming its cause and poses)."""
    s = consistency.screen(c.model, c.theta0, c.observed, c.pose_ids, c.noise, c.free,
                           order=c.order, false_alarm=c.false_alarm)
    details: dict[str, Any] = {"consistency": s.to_dict()}
    if c.noise is None:  # estimated from these residuals: no χ² to weigh
        if not s.consistent:
            _refuse_screening(s, c.pose_ids, details, magnetic=False)
        return Judgement(s, None, None, None, details)
    return _weigh(c, s, c.noise, details, allow_excess=True)


def _weigh(
    c: Captures, s: consistency.Screening, noise: PoseNoise, details: dict[str, Any],
    allow_excess: bool,
) -> Judgement:
    n = len(c.model)
    r = s.refinement
    # the stand's geometry as these captures show it: with the poses the screening kept
    # when it found nothing, else with all of them (a stand off its geometry puts every
    # pose a little off, which the screening reads as many things)
    rows = np.arange(n) if not s.consistent else s.retained
    geometry = hypotheses.stand_geometry_test(
        c.model, r.theta, c.observed, noise, c.free, rows, c.held_covariance,
        c.false_alarm, c.qualified,
    )
    if geometry is not None:
        details["consistency"]["stand_geometry"] = geometry.to_dict()
    if s.consistent:
        if geometry is not None and geometry.significant:
            _refuse_geometry(geometry, s, c.pose_ids, details)
        return Judgement(s, noise, None, geometry, details)
    everything = r
    if len(s.retained) < n or s.change_point is not None:
        everything = refine(c.model, r.theta[:N_PARAMS], c.observed, noise, c.free, True)
    # the accelerometer on its own (the magnetometer's weight taken away: the stand's
    # repeatability couples the two, and a field that is off would lean on it)
    alone = refine(c.model, everything.theta[:N_PARAMS], c.observed,
                   PoseNoise(noise.acc_counts, noise.mag_counts * 1e4, noise.stand_rad),
                   c.free, True)
    (acc_chi2, acc_dof), _ = hypotheses.sensor_chi2(alone)
    _, (mag_chi2, mag_dof) = hypotheses.sensor_chi2(everything)
    acc_ok = chi2_dist.sf(acc_chi2, acc_dof) > SENSOR_CONSISTENT_P
    mag_bad = chi2_dist.sf(mag_chi2, mag_dof) < c.false_alarm
    # the magnetometer's misfit its own (F-test of the two reduced χ²): noise both
    # sensors share is not magnetic
    ratio = (mag_chi2 / mag_dof) / max(acc_chi2 / acc_dof, 1.0)
    magnetic = acc_ok and mag_bad and float(f_dist.sf(ratio, mag_dof, acc_dof)) < c.false_alarm
    alternatives = _alternatives(c, everything, noise, acc_ok, mag_bad)
    # a screening that found nothing but failed its χ² gate explains nothing
    explained = bool(s.findings) or s.change_point is not None
    costs = {"screening": consistency.screening_cost(s) if explained else np.inf}
    for name, (found, _, left) in alternatives.items():
        # an explanation leaves at most what noise the windows missed could be, and stands
        # out of the noise it leaves (noise larger than stated lifts every score alike)
        scale = max(1.0, left / max(everything.dof - found.dof, 1))
        taken = everything.chi2 - left
        if scale <= MAX_EXCESS_RATIO**2 and taken / scale > found.price(c.false_alarm):
            costs[name] = left + found.price(c.false_alarm)
    if geometry is not None and geometry.significant and geometry.fits:
        costs["stand geometry"] = geometry.cost()
    if allow_excess and not magnetic:
        nu = everything.dof
        costs["excess noise"] = (nu * (1.0 + np.log(max(everything.chi2, nu) / nu))
                                 + float(chi2_dist.isf(c.false_alarm, 2)))
    details["consistency"]["explanations"] = {
        k: float(v) for k, v in costs.items() if np.isfinite(v)}
    details["consistency"]["sensors_chi2"] = {
        "accelerometer": {"chi2": acc_chi2, "dof": acc_dof},
        "magnetometer": {"chi2": mag_chi2, "dof": mag_dof},
    }
    best = min(costs, key=lambda k: costs[k])
    worst = consistency.worst_poses(everything, np.arange(n), c.pose_ids)
    if best == "excess noise":
        return _with_excess(c, everything, noise, details, worst)
    if best == "stand geometry" and geometry is not None:
        _refuse_geometry(geometry, s, c.pose_ids, details)
    if best in alternatives and np.isfinite(costs[best]):
        found, extra, _ = alternatives[best]
        _refuse_alternative(best, found, extra, c, everything, worst, details)
    _refuse_screening(s, c.pose_ids, details, magnetic)
    raise AssertionError("unreachable: a screening that did not pass is refused")


def _with_excess(
    c: Captures, everything: Any, noise: PoseNoise, details: dict[str, Any],
    worst: list[str],
) -> Judgement:
    """Noise the windows could not see: estimated, and the captures screened again with
    it; what they pass is accepted with it (too much of it is vibration)."""
    n = len(c.model)
    excess, fitted = estimate_excess(c.model, everything.theta[:N_PARAMS], c.observed, noise,
                                     c.free, np.arange(n))
    details["excess_variance"] = excess.to_dict()
    ratio = max(excess.ratio)
    if ratio > MAX_EXCESS_RATIO:
        details.update(cause="vibration", poses=worst)
        raise MisfitError(
            f"the captures scatter {ratio:.1f} times their stated noise alike at every pose "
            f"(more than {MAX_EXCESS_RATIO:g} times: χ² {excess.chi2:.0f} for {excess.dof} "
            f"degrees of freedom; worst at poses {', '.join(worst)}): the probe or the stand "
            "vibrates more slowly than a pose's window can show, or the stand repeats worse "
            "than the configured stand_repeatability_deg; " + CAUSES["vibration"],
            details,
        )
    s2 = consistency.screen(c.model, fitted.theta[:N_PARAMS], c.observed, c.pose_ids,
                            excess.noise, c.free, order=c.order, false_alarm=c.false_alarm)
    again = {"consistency": s2.to_dict(), "excess_variance": excess.to_dict()}
    judged = _weigh(c, s2, excess.noise, again, allow_excess=False)
    return replace(judged, excess=excess)


def _alternatives(
    c: Captures, r: Any, noise: PoseNoise, acc_ok: bool, mag_bad: bool
) -> dict[str, tuple[Score, Any, float]]:
    """The structured explanations the misfit may have, each fitted to every pose:
    cause → (its score on the fit without it, what it found — the temperature's span, a
    jump's position in capture order —, the χ² of the fit with it)."""
    out: dict[str, tuple[Score, Any, float]] = {}
    model, theta = c.model, r.theta
    candidates: list[tuple[str, Any, Any]] = []
    if c.temperature_c is not None and np.ptp(c.temperature_c) > 0:
        temps = hypotheses.temperature_columns(c.temperature_c)
        candidates.append(("temperature", lambda th, x=temps: x, float(np.ptp(c.temperature_c))))
    if not acc_ok:
        candidates.append(("accelerometer nonlinearity",
                           lambda th: hypotheses.nonlinear_columns(model, th), None))
    if mag_bad:
        candidates.append(("magnetic fixture",
                           lambda th: hypotheses.fixture_columns(model, th), None))
        candidates.append(("magnetic object",
                           lambda th: hypotheses.gradient_columns(model, th), None))
        jump, at = hypotheses.jump_score(r, c.order)
        if jump is not None:
            after = np.zeros((len(model), 6, 3))
            after[c.order[at:], 3:6, :] = np.eye(3)
            candidates.append(("magnetisation jump", lambda th, x=after: x, at))
    for cause, columns, extra in candidates:
        found = hypotheses.score(r, columns(theta))
        if found is None:
            continue
        left = hypotheses.fit_with(model, theta, c.observed, noise, c.free, columns)
        if cause == "magnetisation jump":  # the best of the candidate positions
            found = replace(found, candidates=max(1, len(model) - 3))
        out[cause] = (found, extra, left)
    return out


def _field_words(value: float, model: RawModel) -> str:
    """A field in the model's unit as people read it: nT (µT fits), or a fraction."""
    if model.total_field != 1.0:
        return f"{1000.0 * value:.0f} nT"
    return f"{100.0 * value:.2g} % of the field"


def _refuse_alternative(
    cause: str, found: Score, extra: Any, c: Captures, r: Any, worst: list[str],
    details: dict[str, Any],
) -> None:
    z = sigmas(found.statistic, found.dof)
    where = f"worst at poses {', '.join(worst)}"
    details.update(cause=cause, poses=worst)
    details[cause.replace(" ", "_")] = {
        "chi2": found.statistic, "dof": found.dof, "sigma": z,
        "estimate": found.estimate.tolist(),
        "standard_errors": np.sqrt(np.diag(found.covariance)).tolist(),
    }
    if cause == "temperature":
        details["temperature"] = {"span_c": extra, "sigma": z}
        raise MisfitError(
            f"the residuals follow the probe's temperature, which moved {extra:.2f} °C "
            f"during the tour ({z:.1f} σ; {where}): " + CAUSES["temperature"], details)
    if cause == "accelerometer nonlinearity":
        largest = float(np.max(np.abs(
            hypotheses.nonlinear_columns(c.model, r.theta)[:, :3, :] @ found.estimate)))
        raise NonlinearSensorError(
            "the accelerometer's residuals follow the square of its own readings "
            f"({z:.1f} σ, up to {largest:.1f} counts; {where}), alike at every pose, which "
            "no recapture changes: " + CAUSES[cause], details)
    if cause == "magnetisation jump":
        order = [str(c.pose_ids[i]) for i in c.order]
        before, after = order[extra - 1], order[extra]
        step = _field_words(float(np.linalg.norm(r.theta[12:21].reshape(3, 3)
                                                 @ found.estimate)), c.model)
        details.update(poses=order[extra:])
        raise MagneticFieldError(
            f"the magnetometer's bias stepped by {step} between poses {before} and {after} "
            f"({z:.1f} σ) while the accelerometer agrees with every pose: the probe's "
            "magnetisation changed part-way — " + CAUSES[cause], details)
    if cause == "magnetic fixture":
        size = _field_words(float(np.linalg.norm(found.estimate)), c.model)
        raise MagneticFieldError(
            "the magnetometer's residuals turn with the stand's cradle as a field of "
            f"{size} fixed to it would ({z:.1f} σ; the accelerometer agrees; {where}): "
            + CAUSES[cause], details)
    raise MagneticFieldError(
        "the magnetometer alone does not fit within its noise while the accelerometer "
        f"does, in the pattern of a field that changes across the space the stand turns the "
        f"probe through ({z:.1f} σ; {where}): " + CAUSES["magnetic object"], details)


def _refuse_geometry(
    geometry: StandFinding, s: consistency.Screening, pose_ids: Sequence[str],
    details: dict[str, Any],
) -> None:
    details.update(cause="stand geometry",
                   poses=consistency.worst_poses(s.refinement, s.retained, pose_ids))
    raise StandGeometryError(geometry.message, details)


def _refuse_screening(
    s: consistency.Screening, pose_ids: Sequence[str], details: dict[str, Any],
    magnetic: bool,
) -> None:
    """The refusal of a screening that did not pass, naming the poses it means, the likely
    cause (calib.errors.CAUSES) and what to do (``magnetic``: the misfit is the
    magnetometer's alone)."""
    r = s.refinement
    n = len(pose_ids)
    findings = [f.pose for f in s.findings]
    worst = consistency.worst_poses(r, s.retained, pose_ids)
    if s.too_many:
        names = ", ".join(findings)
        cause = "magnetic object" if magnetic else _finding_cause(s)
        details.update(cause=cause, poses=findings)
        raise InconsistentPoseError(
            f"more than {len(findings)} of {n} poses disagree with the others ({names} "
            "and more): too many to trust the rest — "
            + (CAUSES[cause] if magnetic else
               "check that the probe sits firmly in its mount and that nothing magnetic is "
               "near the stand, then calibrate it again"),
            s.findings,
            details,
            recapturable=False,
        )
    if not s.chi2_passed:
        # of the poses kept: what is left is not noise either
        gate = f"χ² {r.chi2:.0f} for {r.dof} degrees of freedom, limit {s.chi2_limit:.0f}"
        where = f"worst at poses {', '.join(worst)}"
        if magnetic:
            details.update(cause="magnetic object", poses=worst)
            raise MagneticFieldError(
                f"the magnetometer alone does not fit within its noise ({gate}; {where}) "
                "while the accelerometer does, alike over the tour: the field changes as "
                "the stand turns the probe — " + CAUSES["magnetic object"], details)
        details.update(cause="vibration", poses=worst)
        raise MisfitError(
            f"the captures as a whole do not fit within their noise ({gate} at a "
            f"false-alarm probability of {s.false_alarm:g}; {where}), alike at every pose: "
            "the probe or the stand vibrates more slowly than a pose's window can show, the "
            "stand repeats worse than the configured stand_repeatability_deg, or the probe "
            "drifted during the captures; " + CAUSES["vibration"],
            details,
        )
    if s.change_point is not None:
        ch = s.change_point
        after = [str(p) for p in pose_ids if str(p) in _after(s, pose_ids, ch.after)]
        details.update(cause="seat turn", poses=after)
        raise ProbeMovedError(ch.message, details)
    details.update(cause=_finding_cause(s), poses=findings)
    raise InconsistentPoseError(" ".join(f.message for f in s.findings), s.findings, details)


def _finding_cause(s: consistency.Screening) -> str:
    """The cause most of the findings share (the worst one's on a tie)."""
    causes = [FINDING_CAUSES[f.cause] for f in sorted(s.findings, key=lambda f: -f.sigma)]
    return max(causes, key=causes.count) if causes else "vibration"


def _after(s: consistency.Screening, pose_ids: Sequence[str], first: str) -> set[str]:
    """The poses captured from ``first`` on (the screening's capture order)."""
    order = [str(pose_ids[i]) for i in s.order]
    return set(order[order.index(first):])
