"""Pieces of the ``fit`` reports shared by the rotation, pose and similarity runs."""

from __future__ import annotations

import math


def chi_square_check(two_j: float, dof: int) -> tuple[float, str]:
    """The chi-square consistency check of an ML fit: 2J ~ chi-square(dof)
    when the covariances are right (dof = 3N minus the parameters).

    Returns the upper-tail p-value (nan when dof <= 0) and a verdict in words.
    """
    from scipy.stats import chi2

    p = float(chi2.sf(two_j, dof)) if dof > 0 else float("nan")
    if not math.isfinite(p):
        verdict = "undetermined"
    elif p < 0.01:
        verdict = "too large: the covariances are too small for the residuals, or there are outliers"
    elif p > 0.99:
        verdict = "too small: the covariances are larger than the residuals suggest"
    else:
        verdict = "consistent with the covariances"
    return p, verdict


def fit_fields(est, two_j: float, dof: int, p: float, verdict: str) -> dict:
    """The fields that close every ``fit`` report (cost, its chi-square check,
    iterations, convergence), in the order the reports print them."""
    return {
        "cost_J": est.cost,
        "two_J": two_j,
        "dof": dof,
        "p_value": p,
        "chi2_check": verdict,
        "iterations": est.iterations,
        "converged": est.converged,
        "message": est.message,
    }
