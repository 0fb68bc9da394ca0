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
