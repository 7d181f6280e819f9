"""The solver of the fits: what it needs from a problem (:class:`FitProblem`)
and what it does with one (:func:`solve`).

:func:`solve` builds the graph for the robust option (the problem's set
factor; its per-pair factors with a kernel; the consensus options of
:mod:`.robust_fit`, which end in the plain fit on their inliers),
runs LM and its polish (:mod:`.lm`), checks stationarity against
``STATIONARITY_TOL`` or the round-off floor of the data, and computes the
marginal covariance. A problem is one unknown (gtsam.Rot3, gtsam.Pose3 or
gtsam.Similarity3 at :data:`.lm.KEY`) and the pairs that determine it; the
rotation and pose problems are in :mod:`.fit`, the similarity problem in
:mod:`.fit_similarity`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable, Protocol

import gtsam
import numpy as np

from ..core.exceptions import ConvergenceWarning
from ..core.validation import PairData
from ..estimators.cost import far_from_origin
from ..estimators.roundoff import FLOOR_FACTOR, step_floor_from
from .lm import (
    FAR_POLISH_TRUST, LM, POLISH_TOL, STATIONARITY_TOL, graph_of, linear_error, marginal_covariance, optimize,
)
from .robust import _KEPT_CHI2_ALPHA, GncTlsParams, chi2_quantile, kept_chi_square_range
from .robust_fit import RansacParams, fit_consensus

__all__ = ["FitProblem", "Solution", "solve", "robust_mode", "consensus_mode"]


class FitProblem(Protocol):
    """What :func:`solve` needs from a problem.

    Attributes
    ----------
    data : PairData
        The pairs (in the frame the problem is solved in).
    dim : int
        Parameters of the unknown (tangent dimension): 3, 6 or 7; the
        robust kernels' kept-pairs chi-square range counts them.
    translation : bool
        Whether the unknown has a translation (pose, similarity). Those are
        solved about the centroids, where the polish trusts steps below
        ``FAR_POLISH_TRUST`` standard deviations (as for data far from the
        origin), and the round-off floor of the step counts the
        translation's columns.
    base : gtsam.NonlinearFactor
        The set factor of all pairs; ``base.with_weights(w)`` the same with
        per-pair weights (GNC-TLS).
    """

    data: PairData
    dim: int
    translation: bool
    base: object

    def get(self, values: gtsam.Values):
        """The unknown in ``values``."""

    def rotation(self, state) -> np.ndarray:
        """The rotation matrix (3, 3) of the unknown ``state``."""

    def distances(self, state) -> np.ndarray:
        """Squared Mahalanobis distances (N,) of the pairs at ``state``."""

    def floor_of(self, weights=None) -> Callable:
        """values -> :func:`.lm.roundoff_floor` at that estimate (weights: an
        array, or a callable of the estimate for robust kernels)."""

    def pair_factors(self, loss) -> list:
        """One factor per pair with the robust kernel ``loss``."""

    def subset(self, mask) -> "FitProblem":
        """The same problem on the pairs ``mask`` (same frame): the consensus
        options' fit on their inliers."""


# Pairs whose squared Mahalanobis distance exceeds this quantile of
# chi-square(3) are reported as outliers by the robust-kernel option.
_KERNEL_INLIER_PROBABILITY = 0.99


def robust_mode(robust):
    """The robust option: None, a RansacParams, a GncTlsParams or a gtsam kernel (validated)."""
    if robust is None:
        return None
    if isinstance(robust, str):
        if robust.lower() in ("gnc-tls", "gnc", "tls"):
            return GncTlsParams()
        if robust.lower() == "ransac":
            return RansacParams()
        raise ValueError(f"Expected `robust` to be {_ROBUST_KINDS}, got {robust!r}")
    if isinstance(robust, (GncTlsParams, RansacParams)):
        return robust
    if isinstance(robust, (gtsam.noiseModel.mEstimator.Base, gtsam.noiseModel.Robust)):
        return robust
    raise TypeError(f"Expected `robust` to be {_ROBUST_KINDS}, got {type(robust).__name__}")


_ROBUST_KINDS = "None, 'ransac', 'gnc-tls', a RansacParams, a GncTlsParams or a gtsam.noiseModel.mEstimator kernel"


def consensus_mode(robust) -> bool:
    """Whether ``robust`` is a consensus option (``"ransac"``, ``"gnc-tls"``):
    those find their own start and need no fit over all pairs."""
    return isinstance(robust_mode(robust), (RansacParams, GncTlsParams))


def _kernel_weights(kernel, problem: FitProblem):
    """estimate -> the M-estimator's IRLS weight of each pair at its
    Mahalanobis distance (one Python call per pair, as the per-pair factors)."""

    def w(x):
        d = np.sqrt(problem.distances(x))
        return np.array([kernel.weight(float(v)) for v in d]) if hasattr(kernel, "weight") else None

    return w


@dataclass(frozen=True)
class Solution:
    """What :func:`solve` found: the state (gtsam.Rot3 or gtsam.Pose3) and
    the fields of the estimate."""

    state: object
    cost: float
    iterations: int
    converged: bool
    covariance: np.ndarray | None
    message: str
    inliers: np.ndarray | None
    method: str
    diagnostics: object = None


def solve(problem: FitProblem, x0, robust, lm, min_pairs: int, at_optimum: bool = False, rng=None,
          extra: bool = False) -> Solution:
    """Build the graph for ``robust``, run LM, check stationarity and
    compute the marginal covariance. ``at_optimum``: x0 is the numpy ML
    estimate (fns, pose_ml), which LM then only verifies unless a robust
    option is on (:func:`.lm.optimize`). The consensus options
    (:func:`.robust_fit.fit_consensus`) draw their samples from ``rng`` and
    take x0 as one more hypothesis if ``extra``."""
    mode = robust_mode(robust)
    if isinstance(mode, (RansacParams, GncTlsParams)):
        sol, converged, message, mask, method, diag = fit_consensus(problem, mode, lm, min_pairs, rng,
                                                                    x0 if extra else None, solve)
        return Solution(sol.state, sol.cost, sol.iterations, converged, sol.covariance, message, mask, method, diag)
    return _solve_with(problem, x0, robust, LM(lm, graph_of([problem.base]), x0), min_pairs, at_optimum)


def _solve_with(problem: FitProblem, x0, robust, lm: LM, min_pairs: int, at_optimum: bool):
    # (the pose is solved around the centroids, where the same holds at low
    # noise: e.g. 1e-5 relative noise, LM stopping 5e-6 sd short)
    trust = FAR_POLISH_TRUST if problem.translation or far_from_origin(problem.data) else 0.0
    mode = robust_mode(robust)
    robust_kernel = mode is not None
    notes = []
    inliers = None
    if mode is None:
        graph = graph_of([problem.base])
        values, iters, s, steps, floor, gfg = optimize(graph, x0, lm, problem.floor_of(), trust, at_optimum)
        converged = True
        method = "gtsam-lm"
    else:
        graph = graph_of(problem.pair_factors(mode))
        values, iters, s, steps, floor, gfg = optimize(graph, x0, lm, problem.floor_of(_kernel_weights(mode, problem)),
                                                        trust)
        converged = True
        method = "gtsam-lm+robust"
        x = problem.get(values)
        c2 = chi2_quantile(_KERNEL_INLIER_PROBABILITY, 3)
        d2 = problem.distances(x)
        inliers = d2 <= c2
        notes.append(
            f"robust kernel: {int(np.count_nonzero(~inliers))} of {problem.data.n} pairs beyond the "
            f"{_KERNEL_INLIER_PROBABILITY} chi-square(3) quantile reported as outliers"
        )
        # the kept pairs must fit as the covariances say (past the kernel's
        # breakdown point they do not: kept_chi_square_range)
        m = int(np.count_nonzero(inliers))
        dim = problem.dim
        lo, hi, dof = kept_chi_square_range(m, dim, c2)
        chi = float(np.sum(d2[inliers]))
        if dof <= dim:
            # the fit's dim parameters absorb as many of the 3m residual
            # components as are left to test them: a wrong estimate fits that
            # few pairs (chosen among the outliers) as well as a right one
            converged = False
            notes.append(
                f"only {m} pairs kept ({dof} dof for {dim} parameters), too few for their chi-square to confirm "
                "the estimate: past the kernel's breakdown point?"
            )
        elif not lo <= chi <= hi:
            converged = False
            notes.append(
                f"the kept pairs do not fit as their covariances say: 2J over the {m} kept pairs is {chi:.4g}, "
                f"outside [{lo:.4g}, {hi:.4g}] (the {1 - _KEPT_CHI2_ALPHA:g} range for {dof} dof of "
                f"chi-square(3) truncated at {c2:.3g} per pair): past the kernel's breakdown point, "
                "or misstated covariances"
            )
    hit_max = iters >= lm.params.getMaxIterations()
    floor_tol = FLOOR_FACTOR * floor
    at_floor = np.isfinite(s) and POLISH_TOL < s <= floor_tol
    notes.insert(0, f"LM: {iters} iterations{' (the maximum)' if hit_max else ''}, "
                    f"{steps} Gauss-Newton polish steps, remaining step {s:.2g} standard deviations"
                    + (f" (at the round-off floor {floor_tol:.2g} of these data: stopped there)" if at_floor else ""))
    # (the rule of FNS's Newton stop, estimators.roundoff.step_floor, from the
    # floor already evaluated with this fit's weights)
    R_est = problem.rotation(problem.get(values))
    tol = max(STATIONARITY_TOL, step_floor_from(problem.data, R_est, floor, problem.translation))
    # (the linearization at the estimate has the error already, for the set
    # factor's unit noise model; a robust kernel's cost is not 0.5 |b|^2)
    J = linear_error(gfg, values) if gfg is not None and not robust_kernel else graph.error(values)
    if not (s <= tol and np.isfinite(J)):
        converged = False
        why = "the linearized system is indeterminate" if not np.isfinite(s) else (
            f"the Gauss-Newton step is {s:.3g} > {tol:.3g} standard deviations"
            + (" (the round-off floor of these data)" if floor_tol > STATIONARITY_TOL else ""))
        notes.append(f"not stationary: {why}")
    cov, note = marginal_covariance(graph, values, gfg)
    message = "; ".join(notes) + note
    if not converged:
        warnings.warn(f"{message}; the result may be inaccurate", ConvergenceWarning, stacklevel=3)
    return Solution(problem.get(values), J, iters, converged, cov, message, inliers, method)
