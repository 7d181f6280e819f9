r"""Consensus (RANSAC) for point pairs with covariances: minimal-sample
hypotheses refined with the covariances, Mahalanobis scoring, then the exact
ML fit on the consensus, re-classified until the set is stable.

The models share one residual, e_a = r'_a - s R r_a - t:

==============  =====  ========  =============================================
model           dim    sample    hypotheses
==============  =====  ========  =============================================
``rotation``    3      2 pairs   Kabsch without centring (t = 0, s = 1)
``pose``        6      3 pairs   Kabsch / Umeyama without scale (s = 1)
``similarity``  7      3 pairs   Umeyama with scale
==============  =====  ========  =============================================

The sample is the smallest that fixes the model: two non-parallel vectors fix
a rotation (each pair gives 2 constraints on it); three non-collinear points
fix a rigid motion or a similarity (two points leave the rotation about their
line free). A smaller sample needs fewer hypotheses at a given inlier ratio w,
k = log(1 - p) / log(1 - w^m) for confidence p.

Symbols
-------
d_a^2       e_a^T (V0[r'_a] + s^2 R V0[r_a] R^T)^-1 e_a, the squared
            Mahalanobis distance: chi-square(3) for an inlier at the true
            model (the residual of one pair has 3 components, whatever the
            model)
c^2         the inlier threshold on d_a^2, the ``inlier_probability`` quantile
            of chi-square(3)
score       MSAC's truncated cost sum_a min(d_a^2, c^2) (Torr and Zisserman
            2000), smaller is better

The batched closed forms, refinement and distances are in :mod:`.hypotheses`.

References
----------
M. A. Fischler, R. C. Bolles, "Random sample consensus", Comm. ACM 24(6),
1981. P. H. S. Torr, A. Zisserman, "MLESAC: a new robust estimator with
application to estimating image geometry", CVIU 78(1), 2000.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["RansacParams", "Consensus", "required_hypotheses", "consensus", "consensus_pair", "reclassify", "search"]

from .hypotheses import MODELS, align_batch, mahalanobis2, mahalanobis2_stacked, refine_batch, sym6_stack


@dataclass(frozen=True)
class RansacParams:
    """Settings of the consensus option ``robust="ransac"``.

    Attributes
    ----------
    inlier_probability : float
        The threshold c^2 on d_a^2 is this quantile of chi-square(3); default
        0.99 (as :class:`~gtsam_rotfit.GncTlsParams`).
    threshold : float or None
        c^2 itself; overrides ``inlier_probability`` when given.
    confidence : float
        Probability that at least one all-inlier sample is drawn; the number of
        hypotheses is k = log(1 - confidence) / log(1 - w^m) at the inlier
        ratio w of the best hypothesis so far (an underestimate of the true
        ratio, so k errs high); default 0.999.
    max_hypotheses : int
        Upper bound on k; default 2000 (w^3 = 3.4e-3 at confidence 0.999:
        w = 0.15 for the pose).
    batch : int
        Hypotheses solved and scored at once; default 128.
    refine : int
        Gauss-Newton steps of each hypothesis on its own sample with the
        covariances; default 2 (isotropic Kabsch on stereo points is biased
        by the depth errors).
    max_rounds : int
        ML fits on the consensus, each followed by a re-classification of all
        pairs, until the set is stable; default 10.
    second_ratio : float
        A disjoint second consensus with at least this fraction of the
        first's support (and at least the minimum support) is reported as a
        second motion; default 0.5.
    kept_chi2_alpha : float or None
        Two-sided probability of the kept pairs' chi-square test
        (:func:`gtsam_rotfit.factors.robust.kept_chi_square_range`); default
        1e-3. None: the test is still evaluated and reported in the
        diagnostics but does not set ``converged=False`` (for data whose
        covariances are known to be only roughly right: on real stereo
        matches 2J / (3n - 6) is often 1.4-1.6).
    """

    inlier_probability: float = 0.99
    threshold: float | None = None
    confidence: float = 0.999
    max_hypotheses: int = 2000
    batch: int = 128
    refine: int = 2
    max_rounds: int = 10
    second_ratio: float = 0.5
    kept_chi2_alpha: float | None = 1e-3

    def __post_init__(self):
        for name in ("inlier_probability", "confidence"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ValueError(f"Expected `{name}` in (0, 1), got {v!r}")
        for name in ("max_hypotheses", "batch", "max_rounds"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"Expected `{name}` to be a positive integer, got {v!r}")
        if int(self.refine) != self.refine or self.refine < 0:
            raise ValueError(f"Expected `refine` to be a non-negative integer, got {self.refine!r}")
        if self.threshold is not None and not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"Expected `threshold` > 0, got {self.threshold!r}")
        if self.kept_chi2_alpha is not None and not 0.0 < self.kept_chi2_alpha < 1.0:
            raise ValueError(f"Expected `kept_chi2_alpha` in (0, 1) or None, got {self.kept_chi2_alpha!r}")
        if not 0.0 < self.second_ratio <= 1.0:
            raise ValueError(f"Expected `second_ratio` in (0, 1], got {self.second_ratio!r}")

    @property
    def c2(self) -> float:
        """The threshold c^2 on the squared Mahalanobis distance."""
        if self.threshold is not None:
            return float(self.threshold)
        from ..core.quantiles import chi2_quantile  # (scipy on first use: `import gtsam_rotfit` stays light)

        return float(chi2_quantile(self.inlier_probability, 3))


@dataclass(frozen=True, eq=False)
class Consensus:
    """What :func:`consensus` found (in the frame of its input).

    Attributes
    ----------
    R, t, s : ndarray (3, 3), ndarray (3,), float
        The model, r' = s R r + t, ML on ``inliers`` when ``rounds`` > 0.
    inliers : ndarray (N,) bool
        Pairs with d_a^2 <= c^2 at (R, t, s).
    d2 : ndarray (N,)
        d_a^2 at (R, t, s) (inf outside the pool searched).
    hypotheses : int
        Hypotheses drawn.
    rounds : int
        ML fits on the consensus.
    stable : bool
        The last ML fit classified exactly the pairs it was fitted on.
    """

    R: np.ndarray
    t: np.ndarray
    s: float
    inliers: np.ndarray
    d2: np.ndarray
    hypotheses: int
    rounds: int
    stable: bool

    @property
    def support(self) -> int:
        return int(np.count_nonzero(self.inliers))


def required_hypotheses(w: float, m: int, confidence: float, cap: int) -> int:
    """k = log(1 - confidence) / log(1 - w^m), in [1, cap]."""
    p = float(w) ** int(m)
    if p >= 1.0:
        return 1
    if p <= 0.0:
        return int(cap)
    k = np.log1p(-confidence) / np.log1p(-p)
    return int(min(cap, max(1, np.ceil(k))))


def search(r, rp, V, Vp, model: str, params: RansacParams, rng: np.random.Generator, *, pool=None,
           extra=(), min_ratio: float | None = None):
    """The best hypothesis (smallest MSAC score) over minimal samples.

    Parameters
    ----------
    r, rp : ndarray (N, 3)
    V, Vp : ndarray (N, 3, 3)
    model : 'rotation', 'pose' or 'similarity'
    params : RansacParams
    rng : numpy.random.Generator
    pool : ndarray (N,) bool, optional
        Sample and score only these pairs.
    extra : sequence of (R, t, s)
        More hypotheses (e.g. a predicted motion), scored with the first batch.
    min_ratio : float, optional
        Stop once a consensus of this inlier ratio (of the pool) would have
        been found with ``confidence`` (for a search of a consensus of known
        least size); the default uses the best ratio found so far.

    Returns
    -------
    (R, t, s), d2 (N,) of it (inf outside the pool), hypotheses drawn
    """
    dim, m = MODELS[model]
    c2 = params.c2
    idx = np.flatnonzero(pool) if pool is not None else np.arange(len(r))
    n = len(idx)
    full_d2 = np.full(len(r), np.inf)
    if n < m:
        return None, full_d2, 0
    rs, rps, Vs, Vps = r[idx], rp[idx], V[idx], Vp[idx]
    r3, rp3, V6, Vp6 = np.ascontiguousarray(rs.T), np.ascontiguousarray(rps.T), sym6_stack(Vs), sym6_stack(Vps)
    cap = int(params.max_hypotheses)
    budget = cap if min_ratio is None else required_hypotheses(min_ratio, m, params.confidence, cap)
    best, best_score, best_d2, total = None, np.inf, None, 0
    while total < budget:
        h = int(min(params.batch, budget - total))
        # m distinct pairs per hypothesis: the m smallest of n uniform keys
        sample = np.argpartition(rng.random((h, n)), m - 1, axis=1)[:, :m]
        R, t, s = align_batch(rs[sample], rps[sample], model)
        if params.refine:
            R, t, s = refine_batch(R, t, s, rs[sample], rps[sample], Vs[sample], Vps[sample], model, params.refine)
        if total == 0 and len(extra):
            R = np.concatenate([R, np.array([x[0] for x in extra], float)])
            t = np.concatenate([t, np.array([x[1] for x in extra], float)])
            s = np.concatenate([s, np.array([x[2] for x in extra], float)])
        d2 = mahalanobis2_stacked(R, t, s, r3, rp3, V6, Vp6)
        score = np.minimum(d2, c2).sum(axis=1)
        k = int(np.argmin(score))
        if score[k] < best_score:
            best_score, best, best_d2 = float(score[k]), (R[k], t[k], float(s[k])), d2[k]
        total += h
        if min_ratio is None:
            w = np.count_nonzero(best_d2 <= c2) / n
            budget = required_hypotheses(w, m, params.confidence, cap)
    full_d2[idx] = best_d2
    return best, full_d2, total


def consensus(r, rp, V, Vp, model: str, refit: Callable, params: RansacParams | None = None,
              rng: np.random.Generator | None = None, *, pool=None, extra=(),
              min_ratio: float | None = None) -> Consensus | None:
    """RANSAC, then the exact ML fit on the consensus, re-classified until stable.

    Parameters
    ----------
    r, rp : ndarray (N, 3)
        Points before and after, r' = s R r + t.
    V, Vp : ndarray (N, 3, 3)
        Their covariances.
    model : 'rotation', 'pose' or 'similarity'
    refit : callable (mask (N,) bool, (R, t, s)) -> (R, t, s) or None
        The exact ML model from the pairs ``mask`` (started at the given
        model); None when those pairs cannot determine it (degenerate).
    params : RansacParams, optional
    rng : numpy.random.Generator, optional
        Default ``np.random.default_rng(0)`` (deterministic).
    pool, extra, min_ratio
        As :func:`search`; with ``pool`` the re-classification stays inside it.

    Returns
    -------
    Consensus or None
        None when the pool has fewer pairs than a minimal sample.
    """
    params = RansacParams() if params is None else params
    rng = np.random.default_rng(0) if rng is None else rng
    best, d2, hyps = search(r, rp, V, Vp, model, params, rng, pool=pool, extra=extra, min_ratio=min_ratio)
    if best is None:
        return None
    out = reclassify(r, rp, V, Vp, model, refit, best, params, pool=pool, d2=d2)
    return Consensus(out.R, out.t, out.s, out.inliers, out.d2, hyps, out.rounds, out.stable)


def reclassify(r, rp, V, Vp, model: str, refit: Callable, start, params: RansacParams, *, pool=None,
               d2=None) -> Consensus:
    """From the model ``start`` = (R, t, s): the inliers (d_a^2 <= c^2), the
    exact ML on them (``refit``), re-classified until the set is stable (at
    most ``max_rounds`` fits); within ``pool`` if given. ``hypotheses`` of
    the result is 0."""
    _, m = MODELS[model]
    c2 = params.c2
    R, t, s = np.asarray(start[0], float), np.asarray(start[1], float), float(start[2])
    inside = np.ones(len(r), bool) if pool is None else np.asarray(pool, bool)
    if d2 is None:
        d2 = np.where(inside, mahalanobis2(R, t, r, rp, V, Vp, s), np.inf)
    mask = (d2 <= c2) & inside
    rounds, stable = 0, False
    while rounds < int(params.max_rounds) and np.count_nonzero(mask) >= m:
        sol = refit(mask, (R, t, s))
        if sol is None:
            break
        rounds += 1
        R, t, s = np.asarray(sol[0], float), np.asarray(sol[1], float), float(sol[2])
        d2 = np.where(inside, mahalanobis2(R, t, r, rp, V, Vp, s), np.inf)
        new = d2 <= c2
        if np.array_equal(new, mask):
            stable = True
            break
        mask = new
    return Consensus(R, t, s, mask, d2, 0, rounds, stable)


def consensus_pair(r, rp, V, Vp, model: str, refit: Callable, params: RansacParams, rng: np.random.Generator,
                   least_second: Callable, *, extra=(), max_swaps: int = 2):
    """The consensus and the best consensus disjoint from it.

    The second search runs on the pairs outside the first consensus, with
    hypotheses enough to find one of ``least_second(support)`` pairs at
    ``confidence``. Its model, re-classified over all pairs, replaces the
    first when its consensus is the larger (MSAC's truncated cost ranks the
    hypotheses, but between two stable consensus sets the support decides:
    the truncated cost prefers a set of poorly determined pairs -- distant
    stereo points, with large depth covariances, fit many motions -- when
    the covariances are understated); then the second search is repeated
    (at most ``max_swaps`` times).

    Returns
    -------
    first : Consensus or None
        None when there are fewer pairs than a minimal sample.
    second : Consensus or None
        Inside the pairs outside ``first`` (None when they are too few).
    hypotheses : int
        Drawn in all the searches.
    swaps : int
        How often the second search's model replaced the first.
    """
    first = consensus(r, rp, V, Vp, model, refit, params, rng, extra=extra)
    if first is None:
        return None, None, 0, 0
    hyps, swaps = first.hypotheses, 0
    while True:
        rest = ~first.inliers
        n_rest = int(np.count_nonzero(rest))
        need = int(least_second(first.support))
        if n_rest < max(need, MODELS[model][1]) or first.support == 0:
            return first, None, hyps, swaps
        second = consensus(r, rp, V, Vp, model, refit, params, rng, pool=rest, min_ratio=min(1.0, need / n_rest))
        if second is None:
            return first, None, hyps, swaps
        hyps += second.hypotheses
        if swaps >= max_swaps:
            return first, second, hyps, swaps
        alt = reclassify(r, rp, V, Vp, model, refit, (second.R, second.t, second.s), params)
        if alt.support <= first.support:
            return first, second, hyps, swaps
        first = Consensus(alt.R, alt.t, alt.s, alt.inliers, alt.d2, first.hypotheses, alt.rounds, alt.stable)
        swaps += 1
