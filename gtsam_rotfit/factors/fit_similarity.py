"""The maximum-likelihood similarity r' = s R r + t by GTSAM
Levenberg-Marquardt on :class:`~.similarity.SimilarityPointSetFactor`:
:func:`fit_similarity`, the similarity problem of :func:`.problem.solve`
(beside the rotation and pose fits of :mod:`.fit`), and the centred, scaled
frame it is solved in.
"""

from __future__ import annotations

import warnings

import gtsam
import numpy as np

from ..core import linalg as la
from ..core.exceptions import ConvergenceWarning
from ..core.results import SimilarityEstimate
from ..core.rotation import skew
from ..core.validation import PairData
from ..estimators.similarity import similarity_ml_from_data
from ..estimators.similarity_cost import validate_similarity_pairs
from .lm import KEY, lm_params, roundoff_floor
from .problem import consensus_mode, robust_mode, solve
from .similarity import SimilarityPointPairFactor, SimilarityPointSetFactor, _as_similarity

__all__ = ["fit_similarity", "SimilarityProblem"]


class _Centred:
    """fit_similarity works on (r - c) / L and (r' - c') / L' (as similarity_ml):
    GTSAM then linearizes a well-scaled problem whatever the user's origin
    (Earth-centred data would couple rotation and translation ~(|c| / L)^2).

    With S_n the similarity of the normalized points, S r = L' S_n((r - c) / L) + c',
    so s = s_n L' / L, R equal, t = L' t_n + c' - s R c; and to first order
    u = L u_n + [c]x omega - lambda c (omega, lambda equal), from
    dt = s R u and dt_n = s_n R u_n."""

    def __init__(self, data: PairData):
        self.c = data.r.mean(axis=1)
        self.cp = data.rp.mean(axis=1)
        x, xp = data.r - self.c[:, None], data.rp - self.cp[:, None]
        self.L = float(np.sqrt(la.dot_sum(x, x) / data.n))
        self.Lp = float(np.sqrt(la.dot_sum(xp, xp) / data.n))
        self.data = PairData(x / self.L, xp / self.Lp, data.V / self.L**2, data.Vp / self.Lp**2)

    def to_normalized(self, R, tg, s) -> gtsam.Similarity3:
        sn = s * self.L / self.Lp
        t_n = (s * (R @ self.c) + s * tg - self.cp) / self.Lp
        return gtsam.Similarity3(gtsam.Rot3(R), t_n / sn, sn)

    def from_normalized(self, S: gtsam.Similarity3, C):
        R = S.rotation().matrix()
        sn = float(S.scale())
        s = sn * self.Lp / self.L
        t = self.Lp * sn * np.asarray(S.translation()) + self.cp - s * (R @ self.c)
        if C is not None:
            M = np.eye(7)
            M[3:6, :3] = skew(self.c)
            M[3:6, 3:6] *= self.L
            M[3:6, 6] = -self.c
            C = M @ np.asarray(C) @ M.T
            C = 0.5 * (C + C.T)
        return R, s, t, C


class SimilarityProblem:
    """The similarity (gtsam.Similarity3) problem of the normalized pairs, as
    :class:`.problem.FitProblem` declares: a translation (solved about the
    centroids), 7 parameters."""

    translation = True
    dim = 7

    def __init__(self, data: PairData):
        self.data = data
        self.base = SimilarityPointSetFactor._from_data(KEY, data)

    def get(self, values):
        return values.atSimilarity3(KEY)

    def rotation(self, state) -> np.ndarray:
        return state.rotation().matrix()

    def floor_of(self, weights=None):
        """values -> :func:`.lm.roundoff_floor` at that estimate: the similarity's
        residual r' - s R r - t is the pose residual of the points s r (with
        covariances s^2 V0[r]); the floor leaves out the scale's column of
        the Jacobian, a tolerance, not a result."""

        def f(values):
            S = self.get(values)
            s = float(S.scale())
            w = weights(S) if callable(weights) else weights
            d = self.data
            scaled = PairData(s * d.r, d.rp, (s * s) * d.V, d.Vp)
            return roundoff_floor(scaled, S.rotation().matrix(), s * np.asarray(S.translation()), w)

        return f

    def distances(self, x) -> np.ndarray:
        return 2.0 * self.base.pair_errors(x)

    def subset(self, mask) -> "SimilarityProblem":
        return SimilarityProblem(self.data.pairs(mask))

    def pair_factors(self, loss):
        d = self.data
        return [
            SimilarityPointPairFactor._from_data(
                KEY, d.pairs(slice(a, a + 1)), loss
            )
            for a in range(d.n)
        ]


def fit_similarity(r, r_prime, cov, cov_prime, *, robust=None, params=None, initial=None,
                   rng=None) -> SimilarityEstimate:
    r"""Maximum-likelihood similarity r' = s R r + t by GTSAM
    Levenberg-Marquardt on :class:`SimilarityPointSetFactor`, with its 7x7
    marginal covariance.

    Minimizes

    .. math:: \frac12 \sum_a e_a^T (V_0[r'_a] + s^2 R V_0[r_a] R^T)^{-1} e_a, \qquad e_a = r'_a - s R r_a - t,

    starting from the numpy optimum :func:`~gtsam_rotfit.similarity_ml`
    (without outliers the result equals it). The points are centred and
    scaled internally, as in ``similarity_ml``.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        N >= 3 pairs; neither side's points all coincident or on one line.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Absolute covariances of r and r'.
    robust : None, 'ransac', 'gnc-tls', RansacParams, GncTlsParams or gtsam.noiseModel.mEstimator.Base
        None: plain ML; ``'ransac'`` / :class:`~gtsam_rotfit.RansacParams`: a consensus of 3-pair
        samples and the exact ML on it; ``'gnc-tls'`` / :class:`~gtsam_rotfit.GncTlsParams`: GNC with
        a truncated least-squares loss on the set factor from that consensus; an mEstimator kernel:
        N per-pair factors with it. Flags as :func:`~gtsam_rotfit.fit_rotation`.
    params : gtsam.LevenbergMarquardtParams, optional
        LM's settings; default :func:`gtsam_rotfit.factors.fit.default_lm_params`.
    initial : gtsam.Similarity3, SimilarityEstimate or 4x4 [[s R, t], [0, 1]], optional
        Start; default the ``similarity_ml`` estimate (consensus options: one more hypothesis).
    rng : numpy.random.Generator, optional
        The consensus options' samples; default ``np.random.default_rng(0)`` (deterministic).

    Returns
    -------
    SimilarityEstimate
        ``R`` (3, 3); ``s`` > 0; ``t`` (3,) in r' units; ``cost`` (2 cost ~ chi-square(3N - 7));
        ``iterations`` LM's; ``converged``; ``method`` ``"gtsam-lm"`` (``"+gnc-tls"``, ``"+robust"``);
        ``covariance`` (7, 7) from ``gtsam.Marginals`` in the Similarity3 tangent (omega, u, lambda);
        ``message``; ``inliers`` (N,) bool or None; ``diagnostics`` for the consensus options.

    Raises
    ------
    ValueError
        Bad input (shapes, non-finite values, covariances not symmetric PSD, fewer than 3 pairs).
    DegenerateGeometryError
        A side's points all coincident or on one line.

    Warns
    -----
    ConvergenceWarning
        If LM did not reach a stationary point, or GNC did not settle.
    """
    data = validate_similarity_pairs(r, r_prime, cov, cov_prime)
    lm = lm_params(params)
    robust_mode(robust)  # fail fast on a bad argument
    frame = _Centred(data)
    R0, tg0, s0 = np.eye(3), np.zeros(3), 1.0  # (unused by the consensus options: they find their start)
    if initial is None and not consensus_mode(robust):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # a start only; LM decides
            est = similarity_ml_from_data(data)
        R0, tg0, s0 = np.array(est.R), np.array(est.t) / est.s, est.s
    elif initial is not None:
        R0, tg0, s0 = _as_similarity(initial)
    problem = SimilarityProblem(frame.data)
    sol = solve(problem, frame.to_normalized(R0, tg0, s0), robust, lm, min_pairs=3, rng=rng,
                extra=initial is not None)
    R, s, t, C = frame.from_normalized(sol.state, sol.covariance)
    return SimilarityEstimate(R=R, s=s, t=t, cost=sol.cost, iterations=sol.iterations, converged=sol.converged,
                              method=sol.method, covariance=C, message=sol.message, inliers=sol.inliers,
                              diagnostics=sol.diagnostics)
