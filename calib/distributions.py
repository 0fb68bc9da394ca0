"""The distributions the calibrator's tests and bounds use — χ², normal, binomial, F,
Student's t — from scipy.special's incomplete gamma and beta functions.

scipy.stats gives the same numbers, but importing it costs every ``rig`` process about
half a second before it does anything; these are its formulas, with its names
(``chi2.isf(q, dof)`` …), so a module swaps one import line for the other.
"""

from __future__ import annotations

import numpy as np


def _special():
    """scipy.special, imported when first used (by the functions below): importing it
    costs every ``rig`` process that never uses it about a third of a second."""
    from scipy import special

    return special


class _Chi2:
    """χ² with ``dof`` degrees of freedom: P(X > x) = Q(dof/2, x/2)."""

    @staticmethod
    def sf(x, dof):
        return _special().gammaincc(np.asarray(dof) / 2.0, np.maximum(x, 0.0) / 2.0)

    @staticmethod
    def cdf(x, dof):
        return _special().gammainc(np.asarray(dof) / 2.0, np.maximum(x, 0.0) / 2.0)

    @staticmethod
    def logsf(x, dof):
        cdf = _Chi2.cdf(x, dof)
        with np.errstate(divide="ignore"):  # −inf far in the tail, as scipy.stats gives
            # near the centre log1p keeps the digits that log(1 − cdf) would lose
            return np.where(cdf < 0.5, np.log1p(-cdf), np.log(_Chi2.sf(x, dof)))

    @staticmethod
    def isf(q, dof):
        return 2.0 * _special().gammainccinv(np.asarray(dof) / 2.0, q)

    @staticmethod
    def ppf(p, dof):
        return 2.0 * _special().gammaincinv(np.asarray(dof) / 2.0, p)


class _Norm:
    """The standard normal distribution."""

    @staticmethod
    def cdf(x):
        return _special().ndtr(x)

    @staticmethod
    def sf(x):
        return _special().ndtr(-np.asarray(x))

    @staticmethod
    def ppf(p):
        return _special().ndtri(p)

    @staticmethod
    def isf(q):
        return -_special().ndtri(q)


class _Binom:
    """The binomial distribution of ``n`` trials of probability ``p``."""

    @staticmethod
    def cdf(k, n, p):
        k = np.clip(np.floor(k), -1, n)  # bdtr is defined for 0 ≤ k ≤ n
        return np.where(k < 0, 0.0, _special().bdtr(np.maximum(k, 0), n, p))


class _F:
    """Fisher's F with ``d1`` and ``d2`` degrees of freedom."""

    @staticmethod
    def sf(x, d1, d2):
        return _special().fdtrc(d1, d2, np.maximum(x, 0.0))


class _T:
    """Student's t with ``dof`` degrees of freedom."""

    @staticmethod
    def isf(q, dof):
        return -_special().stdtrit(dof, q)  # symmetric: the upper q-quantile is −(lower)


chi2 = _Chi2()
norm = _Norm()
binom = _Binom()
f = _F()
t = _T()
