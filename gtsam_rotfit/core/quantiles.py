"""The chi-square and gamma quantiles and distribution function the fits use,
from scipy.special: scipy.stats' chi2 and gamma compute these same
expressions, so the numbers are the same bit for bit, and importing
scipy.stats costs most of a second."""

from __future__ import annotations

from scipy.special import chdtr, gammaincinv

__all__ = ["chi2_quantile", "chi2_cdf", "gamma_quantile"]


def chi2_quantile(q, dof):
    """The q-quantile of chi-square(dof): scipy.stats.chi2.ppf(q, dof)."""
    return 2.0 * gammaincinv(0.5 * dof, q)


def chi2_cdf(x, dof):
    """scipy.stats.chi2.cdf(x, dof)."""
    return chdtr(dof, x)


def gamma_quantile(q, shape, scale):
    """scipy.stats.gamma.ppf(q, shape, scale=scale)."""
    return gammaincinv(shape, q) * scale
