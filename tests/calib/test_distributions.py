"""calib.distributions against scipy.stats, which it stands in for (the numbers, not the
import cost)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib import distributions as d


@pytest.fixture(scope="module")
def stats():
    """scipy.stats, imported where it is compared with, not by every worker's collection
    (0.6 s each)."""
    from scipy import stats

    return stats


dofs = st.integers(1, 40)
xs = st.floats(0.0, 300.0)
tails = st.floats(1e-12, 1 - 1e-9)


@given(xs, dofs)
def test_chi2_tails_are_scipys(stats, x, dof):
    np.testing.assert_allclose(d.chi2.sf(x, dof), stats.chi2.sf(x, dof), rtol=1e-10, atol=1e-300)
    np.testing.assert_allclose(d.chi2.cdf(x, dof), stats.chi2.cdf(x, dof), rtol=1e-10, atol=1e-300)
    np.testing.assert_allclose(d.chi2.logsf(x, dof), stats.chi2.logsf(x, dof), rtol=1e-9)


@given(tails, dofs)
def test_chi2_quantiles_are_scipys_and_invert_the_tails(stats, q, dof):
    np.testing.assert_allclose(d.chi2.isf(q, dof), stats.chi2.isf(q, dof), rtol=1e-9)
    np.testing.assert_allclose(d.chi2.ppf(q, dof), stats.chi2.ppf(q, dof), rtol=1e-9)
    np.testing.assert_allclose(d.chi2.sf(d.chi2.isf(q, dof), dof), q, rtol=1e-8)


def test_chi2_below_zero_and_far_in_the_tail(stats):
    assert d.chi2.sf(-1.0, 3) == 1.0 and d.chi2.cdf(-1.0, 3) == 0.0
    assert d.chi2.logsf(5000.0, 3) == stats.chi2.logsf(5000.0, 3) == -np.inf


@given(st.floats(-30, 30), tails)
def test_the_normal_is_scipys(stats, x, p):
    np.testing.assert_allclose(d.norm.sf(x), stats.norm.sf(x), rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(d.norm.cdf(x), stats.norm.cdf(x), rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(d.norm.ppf(p), stats.norm.ppf(p), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.norm.isf(p), stats.norm.isf(p), rtol=1e-12, atol=1e-12)
    arr = np.array([x, -x, 0.5 * x])
    np.testing.assert_allclose(d.norm.sf(arr), stats.norm.sf(arr), rtol=1e-12, atol=1e-300)


@given(st.integers(-3, 60), st.integers(1, 60), st.floats(1e-9, 1 - 1e-9))
def test_the_binomial_is_scipys(stats, k, n, p):
    np.testing.assert_allclose(d.binom.cdf(k, n, p), stats.binom.cdf(k, n, p), rtol=1e-9,
                               atol=1e-300)


@given(st.floats(0, 50), st.integers(1, 30), st.integers(1, 200))
def test_f_is_scipys(stats, x, d1, d2):
    np.testing.assert_allclose(d.f.sf(x, d1, d2), stats.f.sf(x, d1, d2), rtol=1e-9, atol=1e-300)


@given(st.floats(1e-9, 0.5), st.integers(1, 200))
def test_students_t_upper_quantiles_are_scipys(stats, q, dof):
    assert np.isclose(d.t.isf(q, dof), stats.t.isf(q, dof), rtol=1e-9, atol=1e-12)


def test_the_repeatability_bounds_constant_is_the_chi2_quantile_it_stands_for(stats):
    from calib import repeatability

    assert abs(repeatability._UPPER - stats.chi2.ppf(0.90, 1)) < 1e-14
