"""The as-left check's false fails near the limits (a benchmark, not a test).

    python -m rig.bench.as_left --probes 1000 --seed 0

Simulated good probes: each drawn by ``calib.synthetic.draw_probe_truth`` and left with a
calibration error of its own — an offset of each sensor's calibrated output, in a random
direction, sized so that its worst INC error over the validation poses is 90–100 % of the
INC limit and its worst error of any quantity (AZ, mostly) the same fraction of that
quantity's limit. Its verification (the default validation set, ``capture.
validation_samples_per_pose`` noisy samples a pose at the simulator's noise) must pass —
probes that fail it are not good and are left out; then its as-left window
(``procedures.write.AS_LEFT_SAMPLES`` noisy samples, the probe applying exactly what was
written) is judged by ``calib.as_left.judge`` at the validation pose nearest a limit: the
hardest place for it. Prints the false fails of N, beside what judging the same windows
against the bare limits (no noise allowance) would have failed.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import typer
from numpy.typing import NDArray
from scipy import optimize

from calib import as_left as asl
from calib import frames, qc
from calib.model import ProbeCoefficients, SensorCalibration
from calib.quantities import QUANTITIES
from calib.synthetic import ACC_COUNTS_PER_G, MAG_COUNTS_PER_UT, ProbeTruth, draw_probe_truth
from procedures.posesets import load_pose_set
from procedures.write import AS_LEFT_SAMPLES
from rig.config import CaptureConfig, LimitsConfig, SimProbeConfig

DIP_DEG, FIELD_UT = 60.0, 50.0
INC = [q.key for q in QUANTITIES].index("inc")


def _off_by(coefficients: ProbeCoefficients, acc_g: NDArray, mag_ut: NDArray) -> ProbeCoefficients:
    """The coefficients with every calibrated vector moved by these offsets."""
    def moved(s: SensorCalibration, d: NDArray) -> SensorCalibration:
        return SensorCalibration(s.matrix, s.bias - np.linalg.solve(s.matrix, d), s.unit)

    return dataclasses.replace(coefficients, accelerometer=moved(coefficients.accelerometer, acc_g),
                               magnetometer=moved(coefficients.magnetometer, mag_ut))


def _ratios(errors: qc.PoseErrors, limits: qc.Limits) -> NDArray[np.float64]:
    """(quantities, poses) each error over its limit (0 where not checked)."""
    out = []
    for q in QUANTITIES:
        err = np.asarray(getattr(errors, q.error_field), float)
        err = err / FIELD_UT if q.unit == "fraction" else err
        out.append(np.nan_to_num(np.abs(err)) / getattr(limits, q.limit_key))
    return np.array(out)


def _one_probe(
    rng: np.random.Generator, *, truth: ProbeTruth, ids: list[str], poses: NDArray[np.float64],
    limits: qc.Limits, noise: tuple[float, float], verify_n: int,
) -> tuple[NDArray[np.float64], asl.AsLeft] | None:
    """One probe left with its calibration error (see the module): its verification's
    ratios to the limits (quantities, poses) and its as-left result; None if its
    verification fails."""
    exact = truth.coefficients(DIP_DEG, FIELD_UT)
    acc0, mag0 = truth.raw(frames.gravity_vector(*poses.T),
                           frames.field_vector(*poses.T, DIP_DEG, FIELD_UT))
    rotations = frames.rotation_matrix(*poses.T)
    target = rng.uniform(0.9, 1.0)
    da, dm = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))

    def worst(s_a: float, s_m: float, rows: slice) -> float:
        off = _off_by(exact, s_a * da, s_m * dm)
        e = qc.pose_errors(off.accelerometer.apply(acc0), off.magnetometer.apply(mag0),
                           rotations, DIP_DEG, FIELD_UT, limits)
        return float(np.max(_ratios(e, limits)[rows])) - target

    everything = slice(None)
    s_a = optimize.brentq(worst, 0.0, 0.2, args=(0.0, slice(INC, INC + 1)))
    if worst(s_a, 0.0, everything) >= 0:  # the acc offset alone tops another limit
        s_a, s_m = optimize.brentq(worst, 0.0, s_a, args=(0.0, everything)), 0.0
    else:
        s_m = optimize.brentq(lambda s: worst(s_a, s, everything), 0.0, 20.0)
    written = _off_by(exact, s_a * da, s_m * dm)
    # the verification: the validation poses' windows, noisy
    acc_sigma, mag_sigma = noise
    acc = acc0[:, None, :] + rng.normal(0, acc_sigma, (len(poses), verify_n, 3))
    mag = mag0[:, None, :] + rng.normal(0, mag_sigma, (len(poses), verify_n, 3))
    ratios = _ratios(qc.pose_errors(written.accelerometer.apply(acc.mean(axis=1)),
                                    written.magnetometer.apply(mag.mean(axis=1)),
                                    rotations, DIP_DEG, FIELD_UT, limits), limits)
    if np.max(ratios) > 1.0:
        return None
    # the as-left window where the calibration is nearest a limit, the probe applying
    # exactly what was written to its own noisy counts
    k = int(np.argmax(np.max(ratios, axis=0)))
    a = acc0[k] + rng.normal(0, acc_sigma, (AS_LEFT_SAMPLES, 3))
    m = mag0[k] + rng.normal(0, mag_sigma, (AS_LEFT_SAMPLES, 3))
    result = asl.judge(written, [ids[k]], poses[k:k + 1],
                       [written.accelerometer.apply(a)], [written.magnetometer.apply(m)],
                       [a], [m], [np.full(AS_LEFT_SAMPLES, 25.0)], limits)
    return ratios, result


def run(
    probes: int = typer.Option(1000, help="Simulated good probes."),
    seed: int = typer.Option(0, help="Random seed."),
    as_json: bool = typer.Option(False, "--json", help="The figures as JSON."),
) -> None:
    rng = np.random.default_rng(seed)
    limits = qc.Limits(**dataclasses.asdict(LimitsConfig()))
    sim = SimProbeConfig()
    acc_sigma = sim.acc_noise_mg / 1000 * ACC_COUNTS_PER_G  # counts, per sample and axis
    mag_sigma = sim.mag_noise_ut * MAG_COUNTS_PER_UT
    verify_n = CaptureConfig().validation_samples_per_pose
    validation = load_pose_set("default", "validation")
    ids, poses = [pid for pid, _ in validation.poses], validation.as_array()
    good = not_verified = fails = bare_fails = 0
    worst_inc, worst_any = [], []
    while good < probes:
        outcome = _one_probe(rng, truth=draw_probe_truth(rng), ids=ids, poses=poses, limits=limits,
                             noise=(acc_sigma, mag_sigma), verify_n=verify_n)
        if outcome is None:
            not_verified += 1
            continue
        ratios, result = outcome
        good += 1
        worst_inc.append(float(np.max(ratios[INC])))
        worst_any.append(float(np.max(ratios)))
        fails += not result.passed
        bare_fails += bool(np.max(_ratios(result.errors, limits)) > 1.0)
    doc = {
        "good_probes": good, "failed_verification_left_out": not_verified,
        "as_left_samples": AS_LEFT_SAMPLES,
        "verified_worst_inc_fraction_of_limit": [round(min(worst_inc), 3),
                                                 round(max(worst_inc), 3)],
        "verified_worst_any_fraction_of_limit": [round(min(worst_any), 3),
                                                 round(max(worst_any), 3)],
        "as_left_false_fails": fails,
        "bare_limit_false_fails": bare_fails,
    }
    if as_json:
        print(json.dumps(doc))
        return
    print(f"{good} good probes (verification within every limit; {not_verified} that failed "
          "it left out), worst verified INC at "
          f"{doc['verified_worst_inc_fraction_of_limit'][0]:.0%}–"
          f"{doc['verified_worst_inc_fraction_of_limit'][1]:.0%} of its limit, worst of any "
          f"quantity at {doc['verified_worst_any_fraction_of_limit'][0]:.0%}–"
          f"{doc['verified_worst_any_fraction_of_limit'][1]:.0%}")
    print(f"as-left ({AS_LEFT_SAMPLES} samples at the pose nearest a limit): {fails} false "
          f"fails of {good}; against the bare limits the same windows: {bare_fails} of {good}")


if __name__ == "__main__":
    typer.run(run)
