"""Graduated non-convexity with a truncated least-squares loss (GNC-TLS) for
the set factors.

GTSAM's own ``GncLMOptimizer`` needs ``clone()`` of every factor, which a
Python ``CustomFactor`` does not provide, so the outer loop is done here; each
inner weighted problem is still solved by GTSAM's Levenberg-Marquardt.

Symbols (equation numbers here are those of Yang et al. 2020, not of the
rotation paper):

==========  ===============================================================
d_a^2       |z_a|^2, the squared Mahalanobis distance of pair a (2 J_a)
c^2         the inlier threshold on d_a^2; by default the ``inlier_probability``
            quantile of chi-square with 3 degrees of freedom (an inlier's d_a^2
            is chi-square(3) at the true pose)
mu          the GNC control parameter: the TLS surrogate is convex as
            mu -> 0 and equals TLS as mu -> infinity
w_a         1 if d^2 <= mu/(mu+1) c^2; 0 if d^2 >= (mu+1)/mu c^2; else
            c/d sqrt(mu (mu+1)) - mu                      (Yang eq. 14)
mu_0        c^2 / (2 max_a d_a^2 - c^2) at the least-squares start (Yang Remark 5)
==========  ===============================================================

References
----------
H. Yang, P. Antonante, V. Tzoumas, L. Carlone, "Graduated non-convexity for
robust spatial perception: from non-minimal solvers to global outlier
rejection", IEEE Robotics and Automation Letters 5(2), 2020.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from ..core.quantiles import chi2_cdf as _chi2_cdf, chi2_quantile, gamma_quantile as _gamma_quantile

__all__ = ["GncTlsParams", "gnc_tls", "tls_weights", "kept_chi_square_range", "chi2_quantile"]


@dataclass(frozen=True)
class GncTlsParams:
    """Settings of :func:`gnc_tls`.

    Attributes
    ----------
    inlier_probability : float
        The threshold c^2 is this quantile of chi-square(3); default 0.99 (as
        GTSAM's ``GncParams``), so about 1% of true inliers are rejected.
    threshold : float or None
        c^2 itself (a squared Mahalanobis distance); overrides
        ``inlier_probability`` when given.
    mu_step : float
        mu <- mu_step * mu after every inner solve; 1.4 as in the paper.
    max_iterations : int
        Maximum number of outer (GNC) iterations.
    weights_tol : float
        Stop when every weight is within this of 0 or 1.
    relative_cost_tol : float
        Or when the weighted cost sum_a w_a d_a^2 changes by less than this
        fraction between outer iterations.
    """

    inlier_probability: float = 0.99
    threshold: float | None = None
    mu_step: float = 1.4
    max_iterations: int = 100
    weights_tol: float = 1e-4
    relative_cost_tol: float = 1e-7

    def __post_init__(self):
        if not 0.0 < self.inlier_probability < 1.0:
            raise ValueError(f"Expected `inlier_probability` in (0, 1), got {self.inlier_probability!r}")
        if self.threshold is not None and not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"Expected `threshold` > 0, got {self.threshold!r}")
        if not (np.isfinite(self.mu_step) and self.mu_step > 1.0):
            raise ValueError(f"Expected `mu_step` > 1, got {self.mu_step!r}")
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError(f"Expected `max_iterations` to be a positive integer, got {self.max_iterations!r}")

    @property
    def c2(self) -> float:
        """The threshold c^2 on the squared Mahalanobis distance."""
        if self.threshold is not None:
            return float(self.threshold)
        return float(chi2_quantile(self.inlier_probability, 3))


def tls_weights(d2: np.ndarray, mu: float, c2: float) -> np.ndarray:
    """The GNC-TLS weights of Yang et al. eq. (14) for squared distances d2 (N,)."""
    lower = mu / (mu + 1.0) * c2
    upper = (mu + 1.0) / mu * c2
    with np.errstate(divide="ignore"):
        mid = np.sqrt(c2 * mu * (mu + 1.0) / d2) - mu
    return np.where(d2 <= lower, 1.0, np.where(d2 >= upper, 0.0, mid))


@dataclass(frozen=True)
class GncResult:
    """``final_solved``: ``state`` solves ``solve`` with exactly the binary
    weights of ``inliers`` (so a caller need not solve that problem again)."""

    state: object
    weights: np.ndarray
    inliers: np.ndarray
    iterations: int
    converged: bool
    message: str
    final_solved: bool = False


def gnc_tls(solve: Callable, distances: Callable, state, n: int, params: GncTlsParams, min_inliers: int,
            mu0: float | None = None) -> GncResult:
    """Run GNC-TLS from a least-squares solution ``state`` (or, with ``mu0``,
    from a robust start such as a consensus).

    Parameters
    ----------
    solve : callable (weights (N,), start) -> state
        Minimizes sum_a w_a d_a^2(state) from ``start``.
    distances : callable state -> (N,)
        The squared Mahalanobis distances d_a^2.
    state
        The (all weights one) least-squares estimate.
    n : int
        Number of pairs.
    params : GncTlsParams
    min_inliers : int
        Fewer surviving pairs than this cannot determine the state.
    mu0 : float, optional
        The first mu; default Yang et al.'s Remark 5 (the surrogate convex
        over every residual at ``state``), right for a least-squares start.
        From a start already in the inliers' basin that mu is ~c^2 / (2
        max d^2), ~1e-6 with gross outliers, where every weight is below
        ``weights_tol``: such a start takes mu0 = 1 (weight 1 up to d^2 =
        c^2 / 2, 0 beyond 2 c^2).

    Returns
    -------
    GncResult
        The final state is re-solved with the binary weights (inliers 1,
        outliers 0), so it is the exact ML estimate from the pairs judged
        inliers.
    """
    c2 = params.c2
    d2 = distances(state)
    d2max = float(d2.max())
    if 2.0 * d2max <= c2:  # all pairs are inliers at the start
        w = np.ones(n)
        return GncResult(state, w, np.ones(n, bool), 0, True, "gnc-tls: all pairs within the threshold at the start",
                         final_solved=True)
    mu = c2 / (2.0 * d2max - c2) if mu0 is None else float(mu0)  # Yang et al., Remark 5
    w = np.ones(n)
    prev_cost = float(np.dot(w, d2))
    converged = False
    reason = f"no convergence in {params.max_iterations} iterations"
    it = 0
    solved_with = None  # the weights of the last solve
    for it in range(1, int(params.max_iterations) + 1):
        w = tls_weights(d2, mu, c2)  # Yang et al., eq. (14)
        if int(np.count_nonzero(w > 0.0)) < min_inliers:
            reason = f"fewer than {min_inliers} pairs left with non-zero weight at iteration {it}"
            break
        state = solve(w, state)
        solved_with = w
        d2 = distances(state)
        cost = float(np.dot(w, d2))
        if np.all(np.minimum(w, 1.0 - w) <= params.weights_tol):
            converged, reason = True, f"weights binary after {it} iterations"
            break
        if abs(cost - prev_cost) <= params.relative_cost_tol * max(prev_cost, 1e-300):
            converged, reason = True, f"weighted cost converged after {it} iterations"
            break
        prev_cost = cost
        mu *= params.mu_step
    inliers = w > 0.5
    final_solved = False
    if np.count_nonzero(inliers) >= min_inliers:
        binary = inliers.astype(float)
        # (when the weights came out exactly binary the loop's last solve was
        # this problem: no second solve of it)
        if not (solved_with is not None and np.array_equal(solved_with, binary)):
            state = solve(binary, state)
        final_solved = True
    else:
        converged = False
    return GncResult(state, w, inliers, it, converged,
                     f"gnc-tls: {reason}; {int(np.count_nonzero(~inliers))} of {n} pairs judged outliers "
                     f"(threshold d^2 > {c2:.4g})", final_solved)


# Two-sided probability of the kept pairs' chi-square test of the
# robust-kernel option (a clean fit is flagged with this probability).
_KEPT_CHI2_ALPHA = 1e-3


def kept_chi_square_range(m: int, dim: int, c2: float, alpha: float = _KEPT_CHI2_ALPHA):
    """The range of 2J over the m pairs a robust fit kept, under the model.

    A kept pair is one with squared Mahalanobis distance d_a^2 <= c2. If the
    estimate is right and the covariances are the true ones, d_a^2 of an
    inlier is chi-square(3), so a kept pair's is chi-square(3) truncated at
    c2, with (x f_k(x) = k f_{k+2}(x), F_k the chi-square(k) CDF)

        mean = 3 F_5(c2) / F_3(c2),   E[d^4] = 15 F_7(c2) / F_3(c2);

    the sum over m kept pairs, fitted with ``dim`` parameters, has m x these
    moments times (3m - dim) / 3m (the dof the fit removes). It is
    approximated by the gamma distribution with that mean and variance
    (exact for the untruncated chi-square), whose alpha/2 and 1 - alpha/2
    quantiles are returned. Past an M-estimator's breakdown point the kept
    pairs are the ones a wrong estimate happens to fit -- d^2 spread over
    [0, c2], mean ~c2 / 2 instead of ~2.9 -- so 2J of the kept pairs leaves
    this range. Returns (lo, hi, dof); (nan, nan, dof) when dof <= 0.
    """
    dof = 3 * m - dim
    if dof <= 0:
        return float("nan"), float("nan"), dof
    F3, F5, F7 = _chi2_cdf(c2, 3), _chi2_cdf(c2, 5), _chi2_cdf(c2, 7)
    mean1 = 3.0 * F5 / F3
    var1 = 15.0 * F7 / F3 - mean1**2
    shrink = dof / (3.0 * m)
    mean, var = m * mean1 * shrink, m * var1 * shrink
    shape, scale = mean**2 / var, var / mean
    lo, hi = _gamma_quantile(np.array([0.5 * alpha, 1.0 - 0.5 * alpha]), shape, scale)
    return float(lo), float(hi), dof
