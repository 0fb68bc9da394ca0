"""calib.gauge: repeatability pooled within poses, and %GRR against a tolerance."""

import numpy as np
import pytest

from calib import gauge


def test_the_pooled_repeatability_ignores_the_differences_between_poses():
    rng = np.random.default_rng(5)
    sigma = 0.004
    # 400 repetitions at 12 poses, each pose with its own bias (the part-to-part spread
    # is not the gauge's)
    values = rng.normal(0, 0.05, 12)[None, :] + rng.normal(0, sigma, (400, 12))
    r = gauge.repeatability(values)
    assert r.dof == 12 * 399
    assert r.sigma == pytest.approx(sigma, rel=0.03)


def test_exact_on_a_known_case():
    values = np.array([[1.0, 10.0], [3.0, 14.0], [np.nan, 12.0]])
    # pose 1: 1, 3 (ss 2, dof 1); pose 2: 10, 14, 12 (ss 8, dof 2)
    r = gauge.repeatability(values)
    assert r.dof == 3
    assert r.sigma == pytest.approx(np.sqrt(10.0 / 3.0))
    assert r.mean_range == pytest.approx((2.0 + 4.0) / 2)


def test_nothing_repeated_measures_nothing():
    r = gauge.repeatability([[1.0, np.nan], [np.nan, 2.0]])
    assert np.isnan(r.sigma) and r.dof == 0


def test_grr_is_six_sigma_over_the_tolerance_band():
    assert gauge.grr_percent(0.002, 0.2) == pytest.approx(6.0)
    assert gauge.grr_percent(0.002, 0.0) is None


def test_aiag_categories_of_a_grr():
    assert [gauge.category(v) for v in (3.0, 10.0, 10.01, 30.0, 30.5, None)] == [
        "acceptable", "acceptable", "conditionally acceptable", "conditionally acceptable",
        "unacceptable", None]
    assert gauge.worst_category(["acceptable", None, "conditionally acceptable"]) == (
        "conditionally acceptable")
    assert gauge.worst_category([None]) is None


def test_distinct_categories_from_the_parts_spread_against_the_gauges():
    rng = np.random.default_rng(11)
    sigma, parts = 0.004, 0.02
    # 200 repetitions at 40 poses: the pose means' spread is the parts' (σ/√200 is small)
    values = rng.normal(0, parts, 40)[None, :] + rng.normal(0, sigma, (200, 40))
    r = gauge.repeatability(values)
    assert gauge.part_sigma(values, r.sigma) == pytest.approx(parts, rel=0.25)
    assert gauge.distinct_categories(values, r.sigma) in range(5, 10)  # ⌊1.41 · 5⌋ = 7
    # poses that do not differ: one category, the parts' spread all noise
    flat = rng.normal(0, sigma, (5, 12))
    assert gauge.distinct_categories(flat, gauge.repeatability(flat).sigma) <= 2
    exact = np.array([[0.0, 1.0], [0.0, 1.0]])  # no repeat spread: nothing to divide by
    assert gauge.distinct_categories(exact, 0.0) is None
