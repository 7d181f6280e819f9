r"""The consensus options of the fits: ``robust="ransac"`` and ``"gnc-tls"``
started from the consensus, and the tests that decide whether a robust fit is
trusted (``converged``).

Pipeline (for :func:`~gtsam_rotfit.fit_rotation`, :func:`~gtsam_rotfit.fit_pose`,
:func:`~gtsam_rotfit.fit_similarity`; in the fit's own well-conditioned frame):

1. :func:`gtsam_rotfit.estimators.consensus.consensus`: minimal-sample
   hypotheses refined with the covariances, MSAC scoring on the exact
   Mahalanobis distances, then the numpy exact ML (FNS, the exact-ML pose, the
   exact-ML similarity) on the consensus, re-classified until stable;
2. ``"gnc-tls"``: GNC-TLS on all pairs from that ML estimate (not from the ML
   over all pairs, outliers included, from which it can graduate into a
   wrong basin); of the two (GNC's result, the consensus) the smaller
   truncated cost sum_a min(d_a^2, c^2) is kept, so GNC never ends worse, in
   the cost both minimize, than the consensus it started from;
3. GTSAM Levenberg-Marquardt verifies the ML on the inliers (stationarity,
   Marginals covariance), as for the plain fit;
4. the tests, each of which sets ``converged=False`` with its reason:

   * support: fewer inliers than the least m at which the kept pairs'
     chi-square test (:func:`~gtsam_rotfit.factors.robust.kept_chi_square_range`,
     alpha = 1e-3) rejects a chance consensus, i.e. m pairs that a wrong
     model happens to fit, their d_a^2 spread over [0, c^2] (mean c^2 / 2
     instead of ~2.9): the smallest m with m (c^2 / 2) (3m - dim) / (3m) above
     the test's upper bound (12 pairs for the rotation, 13 for the pose and
     the similarity at c^2 = chi-square(3) 0.99). Below it a wrong set
     passes the test;
   * a second consensus: the best consensus among the pairs outside the
     inliers (searched with hypotheses enough to find one of
     ``second_ratio`` times the support at ``confidence``), refitted and
     re-classified there; reported when its support is at least
     ``second_ratio`` of the first's and at least the minimum support (two
     motions in the data, e.g. a passing car: the first may be the wrong one);
   * the kept pairs' chi-square outside its range (a wrong self-consistent set
     fitted as the covariances do not say, or misstated covariances);
   * the inlier set not stable after ``max_rounds`` ML fits.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import gtsam
import numpy as np

from ..core import linalg as la
from ..core.exceptions import ConvergenceWarning, RotfitError
from ..core.results import RobustDiagnostics
from ..core.rotation import logmap
from ..core.validation import PairData, check_sides_not_collinear
from ..estimators.consensus import RansacParams, consensus_pair
from ..estimators.hypotheses import MODELS
from ..estimators.cost import far_from_origin
from .lm import FAR_POLISH_TRUST, LM, graph_of, optimize
from .robust import GncTlsParams, gnc_tls, kept_chi_square_range

# The first GNC control parameter from the consensus (gnc_tls's mu0): weight 1
# up to d^2 = c^2 / 2, 0 beyond 2 c^2.
GNC_MU0 = 1.0

__all__ = ["RansacParams", "min_support", "solve_consensus", "fit_consensus"]


@functools.lru_cache(maxsize=64)
def min_support(dim: int, c2: float) -> int:
    """The least support m whose kept-pairs chi-square test (alpha = 1e-3)
    rejects a chance consensus: the smallest m with
    m (c2 / 2) (3m - dim) / (3m) > the test's upper bound (module docstring)."""
    m = max(1, dim // 3)
    while True:
        lo, hi, dof = kept_chi_square_range(m, dim, c2)
        if dof > 0 and 0.5 * c2 * dof / 3.0 > hi:
            return m
        m += 1


def model_of(problem) -> str:
    """'rotation', 'pose' or 'similarity' for a fit's problem."""
    return {3: "rotation", 6: "pose", 7: "similarity"}[problem.dim]


def state_of(model: str, R, t, s):
    """The gtsam state of (R, t, s), r' = s R r + t."""
    if model == "rotation":
        return gtsam.Rot3(np.asarray(R, float))
    if model == "pose":
        return gtsam.Pose3(gtsam.Rot3(np.asarray(R, float)), np.asarray(t, float))
    return gtsam.Similarity3(gtsam.Rot3(np.asarray(R, float)), np.asarray(t, float) / s, float(s))


def params_of(model: str, x):
    """(R, t, s) of a gtsam state (Rot3, Pose3 or Similarity3 S r = s (R r + t_g))."""
    if model == "rotation":
        return x.matrix(), np.zeros(3), 1.0
    if model == "pose":
        return x.rotation().matrix(), np.asarray(x.translation(), float), 1.0
    s = float(x.scale())
    return x.rotation().matrix(), s * np.asarray(x.translation(), float), s


def _subset(data: PairData, mask) -> PairData:
    return PairData(data.r[:, mask], data.rp[:, mask], data.V[:, mask], data.Vp[:, mask])


def numpy_refit(model: str, data: PairData):
    """mask, start -> the numpy exact ML (R, t, s) on those pairs, or None
    where they cannot determine it."""
    from ..estimators.fns import fns_from_data
    from ..estimators.pose import centre_pose_data, solve_centred
    from ..estimators.similarity import similarity_ml_from_data

    def refit(mask, start):
        sub = _subset(data, mask)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                if model == "rotation":
                    return np.array(fns_from_data(sub).R), np.zeros(3), 1.0
                if model == "pose":
                    centred, c, cp = centre_pose_data(sub)
                    check_sides_not_collinear(centred.r, centred.rp, centred=True)
                    R, tc, _ = solve_centred(centred)
                    return R, tc + cp - R @ c, 1.0
                est = similarity_ml_from_data(sub)
                return np.array(est.R), np.array(est.t), est.s
        except (ValueError, RotfitError, np.linalg.LinAlgError):
            return None

    return refit


def _arrays(data: PairData):
    return data.r.T, data.rp.T, la.from_sym6(data.V), la.from_sym6(data.Vp)


def _angle_deg(Ra, Rb) -> float:
    return float(np.degrees(np.linalg.norm(logmap(np.asarray(Ra) @ np.asarray(Rb).T))))


def solve_consensus(problem, mode, lm_params, min_pairs: int, rng, extra_state=None):
    """The consensus options for one of the fits' problems (a
    :class:`.problem.FitProblem`); returns (inlier problem, start state, at_optimum,
    inliers, diagnostics without the final LM, notes).

    ``mode``: a RansacParams or a GncTlsParams. ``extra_state``: one more
    hypothesis (the caller's ``initial``)."""
    model = model_of(problem)
    dim, m_sample = MODELS[model]
    if isinstance(mode, GncTlsParams):
        rp_ = RansacParams(inlier_probability=mode.inlier_probability)
    else:
        rp_ = mode
    rng = np.random.default_rng(0) if rng is None else rng
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"Expected `rng` to be a numpy.random.Generator (np.random.default_rng(seed)), "
                        f"got {type(rng).__name__}")
    data = problem.data
    n = data.n
    r, rp, V, Vp = _arrays(data)
    refit = numpy_refit(model, data)
    extra = [params_of(model, extra_state)] if extra_state is not None else []
    c2 = rp_.c2
    c2_out = mode.c2 if isinstance(mode, GncTlsParams) else c2
    m_min = min_support(dim, c2_out)

    def least_second(support):  # the smallest second consensus that is reported
        return max(m_min, int(np.ceil(rp_.second_ratio * support)))

    cons, sec, hyps, swaps = consensus_pair(r, rp, V, Vp, model, refit, rp_, rng, least_second, extra=extra)
    if cons is None:
        raise ValueError(f"Expected at least {m_sample} pairs for the consensus, got {n}")
    notes = [f"ransac: {hyps} hypotheses, {cons.support} of {n} pairs in the consensus after "
             f"{cons.rounds} ML fits" + ("" if cons.stable else " (not stable)")
             + (f" (from the search outside the first consensus, which it outnumbers: {swaps}x)" if swaps else "")]
    mask, (R, t, s) = cons.inliers, (cons.R, cons.t, cons.s)
    state, at_opt, option, start = state_of(model, R, t, s), cons.rounds > 0 and cons.stable, "ransac", "consensus"
    if isinstance(mode, GncTlsParams):
        option = "gnc-tls"
        trust = FAR_POLISH_TRUST if problem.translation or far_from_origin(data) else 0.0
        lm = LM(lm_params, graph_of([problem.base]), state)

        def solve(w, x, at_optimum=False):
            g = graph_of([problem.base.with_weights(w)])
            vals = optimize(g, x, lm, problem.floor_of(w), trust, at_optimum)[0]
            return problem.get(vals)

        res = gnc_tls(solve, problem.distances, state, n, mode, min_pairs, mu0=GNC_MU0)
        tls_gnc = float(np.minimum(problem.distances(res.state), c2_out).sum())
        tls_cons = float(np.minimum(problem.distances(state), c2_out).sum())
        if res.converged and np.count_nonzero(res.inliers) >= min_pairs and tls_gnc <= tls_cons:
            mask, state, at_opt, start = res.inliers, res.state, res.final_solved, "gnc-tls from the consensus"
            notes.append(res.message)
        else:
            start = "consensus (gnc-tls from it ended at a larger truncated cost or did not settle)"
            notes.append(f"{res.message}; kept the consensus: truncated cost {tls_cons:.4g} against gnc's "
                         f"{tls_gnc:.4g}")
    support = int(np.count_nonzero(mask))
    reasons, failed = [], []
    if isinstance(mode, GncTlsParams) and not res.converged:
        reasons.append(f"{res.message} (the consensus is returned)")
        failed.append("gnc")
    if support < m_min:
        reasons.append(f"support too small to test the model: {support} of {n} pairs, fewer than {m_min} (the least "
                       f"support whose chi-square can reject a chance consensus for {dim} parameters)")
        failed.append("support")
    # the second consensus, disjoint from the consensus' inliers
    need = least_second(cons.support)
    second_support, second_mask, second_angle = 0, None, float("nan")
    if sec is not None:
        second_mask = sec.inliers & ~mask
        second_support = int(np.count_nonzero(second_mask))
        second_angle = _angle_deg(sec.R, params_of(model, state)[0])
        if second_support >= need:
            reasons.append(f"a second, disjoint consensus of {second_support} pairs ({second_support / n:.0%} of "
                           f"{n}) fits another model ({second_angle:.3g} deg apart) beside the {support} "
                           f"({support / n:.0%}) reported: two motions in the data?")
            failed.append("second")
    if not cons.stable and start == "consensus":
        reasons.append(f"the consensus did not settle in {rp_.max_rounds} ML fits")
        failed.append("unstable")
    d2 = problem.distances(state)
    chi = float(np.sum(d2[mask]))
    alpha = rp_.kept_chi2_alpha
    lo, hi, dof = kept_chi_square_range(support, dim, c2_out, 1e-3 if alpha is None else alpha)
    if dof > 0 and not lo <= chi <= hi:
        why = (f"the kept pairs do not fit as their covariances say: 2J over the {support} inliers is {chi:.4g} "
               f"(2J / dof = {chi / dof:.3g}), outside [{lo:.4g}, {hi:.4g}]")
        if alpha is None:
            notes.append(why + " (not tested: kept_chi2_alpha=None)")
        else:
            reasons.append(why)
            failed.append("chi2")
    diag = RobustDiagnostics(option=option, pairs=n, support=support, min_support=m_min, threshold=c2_out,
                             hypotheses=hyps, rounds=cons.rounds, stable=cons.stable, kept_chi2=chi,
                             kept_range=(lo, hi), second_support=second_support, second_inliers=second_mask,
                             second_angle=second_angle, start=start, reasons=tuple(reasons),
                             failed=tuple(failed))
    notes.extend(reasons)
    return mask, state, at_opt, diag, notes


def fit_consensus(problem, mode, lm_params, min_pairs: int, rng, extra_state, plain_solve):
    """:func:`solve_consensus`, then ``plain_solve`` (the fits' LM verifying,
    stationarity and Marginals) on the inliers. Returns (its solution,
    converged, message, inliers, method, diagnostics); warns when not
    converged."""
    mask, state, at_opt, diag, notes = solve_consensus(problem, mode, lm_params, min_pairs, rng, extra_state)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported below, with the robust tests
        sol = plain_solve(problem.subset(mask), state, None, lm_params, min_pairs, at_optimum=at_opt)
    if not sol.converged:  # the final LM (stationarity)
        diag = dataclasses.replace(diag, reasons=diag.reasons + ("the ML fit on the inliers is not stationary",),
                                   failed=diag.failed + ("stationary",))
    converged = sol.converged and not diag.reasons
    message = "; ".join([sol.message] + notes)
    if not converged:
        warnings.warn(f"{message}; the result may be inaccurate", ConvergenceWarning, stacklevel=5)
    method = "gtsam-lm+gnc-tls" if isinstance(mode, GncTlsParams) else "gtsam-lm+ransac"
    return sol, converged, message, mask, method, diag
