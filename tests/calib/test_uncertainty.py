import dataclasses

import numpy as np
import pytest

from calib import bench, frames, qc, uncertainty
from calib.fit import fit
from calib.model import ProbeCoefficients
from calib.synthetic import draw_probe_truth

DIP, FIELD = 58.0, 52.0
SETTINGS = bench.BenchSettings(stand_repeatability_deg=0.003)
REPEAT = SETTINGS.stand_repeatability_deg


# the decision rules without the "too uncertain" rule (tested on its own): the bench's
# noise (0.2 mg per pose) puts U near a 4:1 ratio to ±0.1°, tighter limits beyond it
LIMITS = qc.Limits(max_u_fraction=0.0)


def _validate(c, truth, poses, rng, limits=None, offsets=(0.0, 0.0)):
    acc, mag, _ = bench.capture(truth, poses, SETTINGS, rng, *offsets)
    n = len(poses)
    return qc.check(
        c, poses, acc, mag, limits or LIMITS,
        acc_sigma_counts=np.full((n, 3), SETTINGS.acc_sigma_counts),
        mag_sigma_counts=np.full((n, 3), SETTINGS.mag_sigma_counts),
        stand_repeatability_deg=REPEAT,
        exceedance=False,
    )


def test_expanded_uncertainty_is_honest(rng, poses):
    # over many probes the verification errors divided by their standard uncertainty
    # (U / 2) look like unit normal deviates: the fit's covariance, the validation noise
    # and the stand's repeatability together are what the errors are made of
    z = {"inc": [], "az": [], "dip": []}
    validation = bench.random_poses(rng, 16)
    validation = validation[np.abs(validation[:, 1]) < 75]
    for _ in range(25):
        truth = draw_probe_truth(rng)
        acc, mag, _ = bench.capture(truth, poses, SETTINGS, rng)
        c = fit(poses, acc, mag, **bench.fit_options(SETTINGS, len(poses)))
        r = _validate(c, truth, validation, rng)
        u = r.expanded_uncertainty / 2.0
        z["inc"].append(r.errors.inc_err_deg / u[:, 0])
        z["az"].append(r.errors.az_err_deg / u[:, 2])
        z["dip"].append(r.errors.dip_err_deg / u[:, 5])
        assert r.uncertainty_sources == (
            "the fit's covariance", "the validation captures' noise", "the stand's repeatability"
        )
    for name, values in z.items():
        v = np.concatenate(values)
        assert 0.8 < np.std(v) < 1.25, name


def test_the_guarded_rule_needs_the_uncertainty_inside_the_limit(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag, _ = bench.capture(truth, poses, SETTINGS, rng)
    c = fit(poses, acc, mag, **bench.fit_options(SETTINGS, len(poses)))
    validation = poses[:8] + 7.0
    simple = _validate(c, truth, validation, np.random.default_rng(1))
    worst = simple.max_abs("inc_err_deg")
    u = simple.max_uncertainty("inc")
    assert 0 < u < 0.05 and simple.passed  # 0.2 mg of noise per pose is 0.011° of INC
    # a limit just above the worst error: the simple rule passes, the guarded one cannot
    tight = dataclasses.replace(LIMITS, inclination_deg=worst * 1.01)
    assert _validate(c, truth, validation, np.random.default_rng(1), tight).passed
    guarded = _validate(
        c, truth, validation, np.random.default_rng(1),
        dataclasses.replace(tight, decision="guarded"),
    )
    assert not guarded.passed
    assert any("INC error" in f and "(guarded decision)" in f for f in guarded.failures)
    doc = guarded.to_dict()
    assert doc["decision"] == "guarded" and doc["coverage_factor"] == 2.0
    assert doc["max_err_plus_u"]["inc"] == pytest.approx(guarded.max_with_uncertainty("inc"))
    assert doc["max_err_plus_u"]["inc"] > worst * 1.01
    with pytest.raises(ValueError, match="limit decision"):
        qc.Limits(decision="lenient")  # type: ignore[arg-type]


def test_verification_is_against_the_read_back_corrected_by_the_fit_s_offsets(rng, poses):
    truth = draw_probe_truth(rng)
    offsets = (0.5, 0.1)
    acc, mag, _ = bench.capture(truth, poses, SETTINGS, rng, *offsets)
    c = fit(poses, acc, mag, **bench.fit_options(SETTINGS, len(poses)))
    stand = c.fit["stand"]
    assert stand["azimuth_zero_deg"] == pytest.approx(0.5, abs=4 * stand["azimuth_zero_se_deg"])
    validation = bench.random_poses(rng, 20)
    r = _validate(c, truth, validation, np.random.default_rng(2), offsets=offsets)
    assert r.passed and r.max_abs("az_err_deg") < 0.15 and r.max_abs("inc_err_deg") < 0.05
    assert r.stand_offsets_deg == pytest.approx(
        (stand["azimuth_zero_deg"], stand["inclination_zero_deg"])
    )
    # without the correction the stand's own 0.5° would show as the probe's error
    fit_block = {k: v for k, v in c.fit.items() if k != "stand"}
    bare = dataclasses.replace(c, fit=fit_block)
    r = _validate(bare, truth, validation, np.random.default_rng(2), offsets=offsets)
    assert np.nanmedian(np.abs(r.errors.az_err_deg)) > 0.3


def test_exceedance_anywhere_in_orientation_space(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag, _ = bench.capture(truth, poses, SETTINGS, rng)
    c = fit(poses, acc, mag, **bench.fit_options(SETTINGS, len(poses)))
    a, m = c.accelerometer, c.magnetometer
    state = uncertainty.fit_state(a.matrix, a.bias, m.matrix, m.bias, c.reference.dip_deg,
                                  FIELD, c.fit)
    assert state.has_covariance
    grid = frames.orientation_grid(30.0, 10.0, 30.0)[::7]
    base = uncertainty.exceedance(state, {"inc": 1.0}, grid=grid, draws=500)["inc"]
    sigma = base["max_sigma_deg"]
    assert 0.001 < sigma < 0.02  # the INC error's standard uncertainty, at its worst
    near = uncertainty.exceedance(state, {"inc": 2.0 * sigma}, grid=grid, draws=2000)["inc"]
    far = uncertainty.exceedance(state, {"inc": 8.0 * sigma}, grid=grid, draws=2000)["inc"]
    # at 2σ of the worst orientation some draws exceed somewhere: estimated by Monte Carlo,
    # within the union bound; at 8σ none do and the bound is what is reported
    assert near["method"] == "monte carlo" and 0.05 < near["probability"] <= near["union_bound"]
    assert far["method"].startswith("union bound") and far["probability"] < 1e-8
    assert base["probability"] < 1e-100  # 0.1° limits are far beyond this fit's errors
    # a coefficients document without covariance (e.g. the paper method) has no such answer
    bare = uncertainty.fit_state(a.matrix, a.bias, m.matrix, m.bias, DIP, FIELD, {})
    assert not bare.has_covariance and uncertainty.exceedance(bare, {"inc": 0.1}) == {}


def test_check_reports_exceedance_and_survives_a_json_round_trip(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag, _ = bench.capture(truth, poses, SETTINGS, rng)
    c = fit(poses, acc, mag, **bench.fit_options(SETTINGS, len(poses)))
    back = ProbeCoefficients.from_json(c.to_json())
    v = bench.random_poses(rng, 6)
    va, vm, _ = bench.capture(truth, v, SETTINGS, rng)
    one = qc.check(c, v, va, vm).to_dict()
    two = qc.check(back, v, va, vm).to_dict()
    assert one == two
    assert set(one["exceedance"]) == {"inc", "tf", "az"}
    assert one["uncertainty_sources"] == ["the fit's covariance"]
    assert all(p["inc_u"] > 0 for p in one["poses"])


def test_the_budget_is_the_variance_and_a_large_u_leaves_the_probe_unjudged(rng, poses):
    truth = draw_probe_truth(rng)
    acc, mag, _ = bench.capture(truth, poses, SETTINGS, rng)
    c = fit(poses, acc, mag, **bench.fit_options(SETTINGS, len(poses)))
    validation = bench.random_poses(rng, 8)
    validation = validation[np.abs(validation[:, 1]) < 70]
    va, vm, _ = bench.capture(truth, validation, SETTINGS, rng)
    n = len(validation)
    sigma = {"acc_sigma_counts": np.full((n, 3), SETTINGS.acc_sigma_counts),
             "mag_sigma_counts": np.full((n, 3), SETTINGS.mag_sigma_counts)}
    a, m = c.accelerometer, c.magnetometer
    state = uncertainty.fit_state(a.matrix, a.bias, m.matrix, m.bias, c.reference.dip_deg,
                                  FIELD, c.fit)
    raw = np.hstack([va, vm])
    noise = np.hstack([sigma["acc_sigma_counts"], sigma["mag_sigma_counts"]])
    parts = uncertainty.uncertainty_budget(state, raw, validation, noise, REPEAT)
    assert set(parts) == {"fit", "validation", "stand"}
    np.testing.assert_allclose(
        sum(parts.values()),
        uncertainty.standard_uncertainty(state, raw, validation, noise, REPEAT) ** 2)
    loose = qc.check(c, validation, va, vm, qc.Limits(max_u_fraction=1.0), exceedance=False,
                     stand_repeatability_deg=REPEAT, **sigma)
    assert loose.verdict == "pass" and not loose.too_uncertain
    shares = loose.budget["inc"]["shares"]
    assert sum(shares.values()) == pytest.approx(1.0) and max(shares, key=shares.get) in parts
    # vibration the windows could not see, stated in the fit: U grows by its share and the
    # probe is not judged when U passes a quarter of the INC limit
    block = dict(c.fit)
    cov = block["covariance"]
    block["covariance"] = {**cov, "matrix": 9 * np.asarray(cov["matrix"]),
                           "parts": {"vibration": 8 * np.asarray(cov["matrix"])}}
    shaken = dataclasses.replace(c, fit=block)
    r = qc.check(shaken, validation, va, vm, qc.Limits(inclination_deg=0.05),
                 exceedance=False, stand_repeatability_deg=REPEAT, **sigma)
    assert r.verdict == "too uncertain" and not r.passed
    assert r.too_uncertain_causes[0] == "vibration"
    (sentence, *_) = r.too_uncertain_reasons()
    assert sentence.startswith("too uncertain to judge: the INC error's U (k = 2) is ")
    assert "above 0.25 of its ±0.05° limit" in sentence and "stop what shakes" in sentence
    doc = r.to_dict()
    assert doc["verdict"] == "too uncertain" and doc["u_over_limit"] > 0.25
    assert doc["too_uncertain"][0]["quantity"] == "inc"
    assert "vibration (noise slower than a capture window)" in doc["uncertainty_sources"]
