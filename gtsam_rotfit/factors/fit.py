"""Rotation and pose from point pairs by GTSAM Levenberg-Marquardt on the
factors of this package, with marginal covariances.

The pipeline of :func:`fit_rotation` and :func:`fit_pose`:

1. validate the input as the estimators do;
2. start from the numpy ML estimate: FNS (rotation) or the exact-ML pose
   (:func:`~gtsam_rotfit.pose_ml`, on the centred points);
3. build the graph (one set factor; N per-pair factors with a robust kernel;
   or GNC-TLS over the set factor, see :mod:`gtsam_rotfit.factors.robust`);
4. from that numpy optimum, without a robust option, LM only verifies: one
   linearization there, and when its Gauss-Newton step is already below
   the tolerance of step 5 the start is the result (0 iterations). Else
   (a given start, a robust option, or a start LM improves on) run
   GTSAM's Levenberg-Marquardt and, if it stopped by its own
   tolerance (not at ``maxIterations``), a few Gauss-Newton "polish" steps
   while they do not raise the error beyond its round-off: LM's stopping
   rule is on the cost decrease, which has no digits left below ~1e-7
   standard deviations of the estimate (cost ~ N, change ~ step^2 / 2); the
   Gauss-Newton step, from the gradient, does -- down to the round-off
   floor of the data (:func:`roundoff_floor`), where the polish stops and
   says so;
5. check stationarity: the remaining Gauss-Newton step, measured in
   standard deviations of the estimate, sqrt(delta^T H delta), must be below
   ``STATIONARITY_TOL`` or, where float64 cannot do better, the round-off
   floor; otherwise ``converged=False`` and a
   :class:`~gtsam_rotfit.core.exceptions.ConvergenceWarning`;
6. covariance from ``gtsam.Marginals`` at the estimate (computed from the
   last linearization there, H^-1, which is what Marginals computes for
   one variable, when that is well-conditioned).

Note on the covariance: GTSAM linearizes the whitened residual
z_a = L_a(R)^-1 e_a exactly, so its information H = sum J_a^T J_a contains the
derivative of the weight times the residual, a term of relative size
O(|e_a| / |r_a|) with random sign that the Fisher information of the KCR bound
(:func:`gtsam_rotfit.kcr_bound`) does not have. The two covariances agree to
first order in the noise; both match the Monte Carlo spread of the estimates
(see the tests, and ``docs/derivations.md``, section 8).

Steps 4-6 (LM, polish, stationarity, Marginals) are in
:mod:`gtsam_rotfit.factors.lm`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.stats import chi2

from ..core.exceptions import ConvergenceWarning
from ..core.results import PoseEstimate, RotationEstimate
from ..core.rotation import matrix_to_quat, skew
from ..core.validation import PairData, as_rotation_matrix, check_sides_not_collinear, validate_pairs
from ..estimators.cost import far_from_origin
from ..estimators.pose import centre_pose_data
from ..estimators.roundoff import FLOOR_FACTOR, step_floor_from
from .lm import (
    LM, _FAR_POLISH_TRUST, _KEY, _POLISH_TOL, STATIONARITY_TOL,
    _graph, _lm_params, _marginal, _optimize, default_lm_params, linear_error, roundoff_floor, stationarity,
)
from .pose import PosePointPairFactor, PosePointSetFactor
from .robust import _KEPT_CHI2_ALPHA, GncTlsParams, kept_chi_square_range
from .robust_fit import RansacParams, fit_consensus
from .rotation import PointPairFactor, PointSetFactor
from . import whitening

# (default_lm_params, roundoff_floor, stationarity and STATIONARITY_TOL live in
# .lm; they are named here too, where the fits' callers have found them)
__all__ = ["fit_rotation", "fit_pose", "default_lm_params", "kept_chi_square_range", "roundoff_floor",
           "stationarity", "STATIONARITY_TOL", "centre_pose_data", "pose_from_centred"]

# Pairs whose squared Mahalanobis distance exceeds this quantile of
# chi-square(3) are reported as outliers by the robust-kernel option.
_KERNEL_INLIER_PROBABILITY = 0.99


def _robust_mode(robust):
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


# Pairs from which fit_rotation / fit_pose use the compressed set factor
# when its sums come from the numpy blocks: its rows cost ~40 us more to form
# (a 3x3 / 6x6 eigenvalue test, Cholesky and solve) and save GTSAM's work on
# 3N rows; with the compiled sums (whitening.COMPILED) they are the cheaper
# at every N. Measured, one linearization and Gauss-Newton solve at a new
# state (Rot3 / Pose3; full, compressed with numpy sums, compressed with
# compiled sums; us): N = 10: 109, 160, 49 / 118, 173, 55; 121: 124, 173, 62 /
# 142, 187, 65; 1000: 256, 302, 123 / 344, 381, 139; 3000: 1120, 634, 275 /
# 818, 744, 304; 1e4: 3505, 1837, 843 / 3287, 2240, 958.
_COMPRESS_MIN_PAIRS = 2048


def _compressed(n: int) -> bool:
    """Whether the fits use the compressed set factor for n pairs."""
    return whitening.COMPILED or n >= _COMPRESS_MIN_PAIRS


class _Problem:
    """What differs between rotation and pose estimation."""

    def __init__(self, data: PairData, pose: bool):
        self.data = data
        self.pose = pose
        self.dim = 6 if pose else 3  # parameters of the estimate (tangent dimension)
        self.set_cls = PosePointSetFactor if pose else PointSetFactor
        self.pair_cls = PosePointPairFactor if pose else PointPairFactor
        # compressed rows (the same error, steps and marginals as the 3N
        # whitened rows; GTSAM copies and eliminates dim + 1 rows) where they
        # are the cheaper (_compressed)
        self.base = self.set_cls._from_data(_KEY, data, compressed=_compressed(data.n))

    def get(self, values):
        return values.atPose3(_KEY) if self.pose else values.atRot3(_KEY)

    def subset(self, mask) -> "_Problem":
        d = self.data  # the pairs ``mask``, same frame
        return _Problem(PairData(d.r[:, mask], d.rp[:, mask], d.V[:, mask], d.Vp[:, mask]), self.pose)

    def distances(self, x) -> np.ndarray:
        return 2.0 * self.base.pair_errors(x)

    def floor_of(self, weights=None):
        """values -> :func:`roundoff_floor` at that estimate (weights: an
        array, or a callable of the estimate for robust kernels)."""

        def f(values):
            x = self.get(values)
            w = weights(x) if callable(weights) else weights
            if self.pose:
                return roundoff_floor(self.data, x.rotation().matrix(), np.asarray(x.translation()), w)
            return roundoff_floor(self.data, x.matrix(), None, w)

        return f

    def pair_factors(self, loss):
        d = self.data
        return [
            self.pair_cls._from_data(_KEY, d.pairs(slice(a, a + 1)), loss)
            for a in range(d.n)
        ]


def _kernel_weights(kernel, problem: _Problem):
    """estimate -> the M-estimator's IRLS weight of each pair at its
    Mahalanobis distance (one Python call per pair, as the per-pair factors)."""

    def w(x):
        d = np.sqrt(problem.distances(x))
        return np.array([kernel.weight(float(v)) for v in d]) if hasattr(kernel, "weight") else None

    return w


@dataclass(frozen=True)
class _Solution:
    """What :func:`_solve` found: the state (gtsam.Rot3 or gtsam.Pose3) and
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


def _solve(problem: _Problem, x0, robust, lm, min_pairs: int, at_optimum: bool = False, rng=None,
           extra: bool = False) -> _Solution:
    """Build the graph for ``robust``, run LM (and GNC), check stationarity and
    compute the marginal covariance. ``at_optimum``: x0 is the numpy ML
    estimate (fns, pose_ml), which LM then only verifies unless a robust
    option is on (:func:`.lm._optimize`). Consensus options: ``rng``; x0 one more hypothesis if ``extra``."""
    mode = _robust_mode(robust)
    if isinstance(mode, (RansacParams, GncTlsParams)):
        return _solve_consensus(problem, x0 if extra else None, mode, lm, min_pairs, rng)
    return _solve_with(problem, x0, robust, LM(lm, _graph([problem.base]), x0), min_pairs, at_optimum)


def _consensus_mode(robust) -> bool:  # (they need no all-pairs start)
    return isinstance(_robust_mode(robust), (RansacParams, GncTlsParams))


def _solve_consensus(problem, x_extra, mode, lm, min_pairs: int, rng) -> _Solution:
    """The consensus options (:func:`.robust_fit.fit_consensus`), the plain
    fit on the inliers."""
    sol, converged, message, mask, method, diag = fit_consensus(problem, mode, lm, min_pairs, rng, x_extra, _solve)
    return _Solution(sol.state, sol.cost, sol.iterations, converged, sol.covariance, message, mask, method, diag)


def _solve_with(problem: _Problem, x0, robust, lm: LM, min_pairs: int, at_optimum: bool):
    # (the pose is solved around the centroids, where the same holds at low
    # noise: e.g. 1e-5 relative noise, LM stopping 5e-6 sd short)
    trust = _FAR_POLISH_TRUST if problem.pose or far_from_origin(problem.data) else 0.0
    mode = _robust_mode(robust)
    robust_kernel = mode is not None and not isinstance(mode, GncTlsParams)
    notes = []
    inliers = None
    if mode is None:
        graph = _graph([problem.base])
        values, iters, s, steps, floor, gfg = _optimize(graph, x0, lm, problem.floor_of(), trust, at_optimum)
        converged = True
        method = "gtsam-lm"
    else:
        graph = _graph(problem.pair_factors(mode))
        values, iters, s, steps, floor, gfg = _optimize(graph, x0, lm, problem.floor_of(_kernel_weights(mode, problem)),
                                                        trust)
        converged = True
        method = "gtsam-lm+robust"
        x = problem.get(values)
        c2 = chi2.ppf(_KERNEL_INLIER_PROBABILITY, 3)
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
    # (for GNC, iters sums the inner solves and says nothing about the budget)
    hit_max = iters >= lm.params.getMaxIterations() and not isinstance(mode, GncTlsParams)
    floor_tol = FLOOR_FACTOR * floor
    at_floor = np.isfinite(s) and _POLISH_TOL < s <= floor_tol
    notes.insert(0, f"LM: {iters} iterations{' (the maximum)' if hit_max else ''}, "
                    f"{steps} Gauss-Newton polish steps, remaining step {s:.2g} standard deviations"
                    + (f" (at the round-off floor {floor_tol:.2g} of these data: stopped there)" if at_floor else ""))
    # (the rule of FNS's Newton stop, estimators.roundoff.step_floor, from the
    # floor already evaluated with this fit's weights)
    R_est = problem.get(values).rotation() if problem.pose else problem.get(values)
    tol = max(STATIONARITY_TOL, step_floor_from(problem.data, R_est.matrix(), floor, problem.pose))
    # (the linearization at the estimate has the error already, for the set
    # factor's unit noise model; a robust kernel's cost is not 0.5 |b|^2)
    J = linear_error(gfg, values) if gfg is not None and not robust_kernel else graph.error(values)
    if not (s <= tol and np.isfinite(J)):
        converged = False
        why = "the linearized system is indeterminate" if not np.isfinite(s) else (
            f"the Gauss-Newton step is {s:.3g} > {tol:.3g} standard deviations"
            + (" (the round-off floor of these data)" if floor_tol > STATIONARITY_TOL else ""))
        notes.append(f"not stationary: {why}")
    cov, note = _marginal(graph, values, gfg)
    message = "; ".join(notes) + note
    if not converged:
        warnings.warn(f"{message}; the result may be inaccurate", ConvergenceWarning, stacklevel=3)
    return _Solution(problem.get(values), J, iters, converged, cov, message, inliers, method)


def fit_rotation(r, r_prime, cov, cov_prime, *, robust=None, params=None, initial=None, rng=None) -> RotationEstimate:
    r"""Maximum-likelihood rotation by GTSAM Levenberg-Marquardt, with its
    marginal covariance.

    Minimizes

    .. math:: J(R) = \frac12 \sum_a (r'_a - R r_a)^T (V_0[r'_a] + R V_0[r_a] R^T)^{-1} (r'_a - R r_a)

    (eq. 7/18) with :class:`~gtsam_rotfit.PointSetFactor`, starting from
    :func:`~gtsam_rotfit.fns`. Without outliers the result equals FNS.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        Points before and after the rotation, r' = R r, N >= 3.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Absolute covariances of r and r'.
    robust : None, 'ransac', 'gnc-tls', RansacParams, GncTlsParams or gtsam.noiseModel.mEstimator.Base
        None: plain ML. ``'ransac'`` or a :class:`~gtsam_rotfit.RansacParams`:
        consensus of minimal samples (2 pairs; 3 for a pose or similarity)
        scored by Mahalanobis distance, the exact ML on it, re-classified
        until stable. ``'gnc-tls'`` or a :class:`~gtsam_rotfit.GncTlsParams`:
        graduated non-convexity (truncated least squares) on the set factor
        from that consensus; the ML from the pairs it keeps. Both are
        ``converged=False`` when the support is too small to test the model,
        a second disjoint consensus of comparable size exists, or the kept
        pairs' chi-square is inconsistent (:mod:`.robust_fit`).
        A gtsam mEstimator kernel (e.g. ``mEstimator.Cauchy.Create(3.0)``,
        acting on the Mahalanobis distance): N per-pair factors with that
        kernel (about 25x slower; needs a start in the basin, which FNS on
        contaminated data may not be). Past the kernel's breakdown point
        its answer is flagged (``converged=False``): the pairs it keeps must
        fit as their covariances say (:func:`kept_chi_square_range`) and
        leave more dof than parameters.
    params : gtsam.LevenbergMarquardtParams, optional
        Default :func:`default_lm_params`.
    initial : (3, 3) array, gtsam.Rot3 or quaternion (w, x, y, z), optional
        Start; default the FNS estimate. For the consensus options: one more
        hypothesis (e.g. a prediction).
    rng : numpy.random.Generator, optional
        The consensus options' samples; default ``np.random.default_rng(0)``
        (deterministic).

    Returns
    -------
    RotationEstimate
        ``method`` is ``"gtsam-lm"`` (``"+gnc-tls"``, ``"+robust"``);
        ``covariance`` the 3x3 ``gtsam.Marginals`` covariance in the Rot3
        right tangent; ``cost`` the minimized graph error (for GNC and RANSAC:
        J over the inliers; for a kernel: the robust cost); ``inliers`` for
        the robust options; ``diagnostics`` (:class:`~gtsam_rotfit.RobustDiagnostics`)
        for the consensus options.

    Raises
    ------
    ValueError, DegenerateGeometryError
        Bad input, as :func:`~gtsam_rotfit.fns`.

    Warns
    -----
    ConvergenceWarning
        If LM did not reach a stationary point (within ``STATIONARITY_TOL``
        or the round-off floor of the data, :func:`roundoff_floor`), GNC did
        not settle, or a robust kernel's kept pairs are inconsistent with
        the covariances.
    """
    data = validate_pairs(r, r_prime, cov, cov_prime)  # includes the collinearity check
    lm = _lm_params(params)
    _robust_mode(robust)  # fail fast on a bad argument
    if initial is None and _consensus_mode(robust):
        R0 = np.eye(3)  # (not used: the consensus finds its own start)
    elif initial is None:
        from ..estimators.fns import fns_from_data

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # a start only; LM decides
            R0 = np.array(fns_from_data(data).R)
    else:
        R0 = as_rotation_matrix(initial, "initial")
    problem = _Problem(data, pose=False)
    # from the FNS optimum LM only verifies (one linearization) unless a robust option is on
    sol = _solve(problem, gtsam.Rot3(R0), robust, lm, min_pairs=3, at_optimum=initial is None, rng=rng,
                 extra=initial is not None)
    R, msg = sol.state.matrix(), sol.message
    from ..estimators.iteration import rotation_note

    note = rotation_note(data, R)  # names a poorly determined axis and its cause
    if note:
        msg = f"{msg}; {note}"
    return RotationEstimate(R=R, q=matrix_to_quat(R), cost=sol.cost, iterations=sol.iterations,
                            converged=sol.converged, method=sol.method, covariance=sol.covariance, message=msg,
                            inliers=sol.inliers, diagnostics=sol.diagnostics)


def centroid_pose(r, r_prime, cov, cov_prime):
    """The paper's shortcut: FNS on centred points, t = c' - R c.

    Not optimal under inhomogeneous noise (centring correlates the points
    and the centroids' covariances are ignored), but a good start. Returns
    (R, t).
    """
    from ..estimators.fns import fns

    r = np.asarray(r, dtype=float)
    rp = np.asarray(r_prime, dtype=float)
    c, cp = r.mean(axis=0), rp.mean(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        R = np.array(fns(r - c, rp - cp, cov, cov_prime).R)
    return R, cp - R @ c


def pose_to_centred(R: np.ndarray, t: np.ndarray, c: np.ndarray, cp: np.ndarray) -> np.ndarray:
    """t_c = R c + t - c' of the pose (R, t) in the centred frame."""
    return R @ c + t - cp


def pose_from_centred(R: np.ndarray, t_c: np.ndarray, cov_c, c: np.ndarray, cp: np.ndarray):
    r"""(R, t, covariance) in the caller's frame from the centred solution.

    T = A_{c'} T_c A_c^{-1} with A_c the translation by c, so t = t_c + c' - R c,
    and for every tangent vector xi_c (exactly, not only to first order)

    .. math:: A_{c'} T_c \mathrm{Exp}(\xi_c) A_c^{-1} = T \mathrm{Exp}(\mathrm{Ad}_{A_c} \xi_c),
              \qquad \mathrm{Ad}_{A_c} = \begin{pmatrix} I & 0 \\ [c]_\times & I \end{pmatrix}

    (GTSAM's Pose3 adjoint [[R, 0], [[t]x R, R]] at R = I, t = c): omega is
    unchanged and v = v_c + c x omega_c. The cost is the same function of the
    motion in both frames, so the Gauss-Newton information maps as
    Ad^-T H_c Ad^-1 and the covariance (omega, v) as Ad C_c Ad^T, exactly
    (tests/test_georeferenced.py checks Ad against a numerical derivative
    and C against GTSAM's Marginals in the caller's frame where those are
    well-conditioned, and against Monte Carlo). The centre c' of r' does not
    enter.
    """
    t = t_c + cp - R @ c
    if cov_c is None:
        return R, t, None
    Ad = np.eye(6)
    Ad[3:, :3] = skew(c)
    C = Ad @ np.asarray(cov_c) @ Ad.T
    return R, t, 0.5 * (C + C.T)


def fit_pose(r, r_prime, cov, cov_prime, *, robust=None, params=None, initial=None, rng=None) -> PoseEstimate:
    r"""Maximum-likelihood rigid motion r' = R r + t by GTSAM
    Levenberg-Marquardt, with its 6x6 marginal covariance.

    Minimizes

    .. math:: \frac12 \sum_a e_a^T (V_0[r'_a] + R V_0[r_a] R^T)^{-1} e_a, \qquad e_a = r'_a - R r_a - t,

    jointly in R and t with :class:`~gtsam_rotfit.PosePointSetFactor`, from the
    numpy exact-ML pose (:func:`~gtsam_rotfit.pose_ml`, on the same centred
    pairs), which LM then only verifies (one linearization, 0 iterations)
    unless a robust option is on.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        N >= 3 pairs, not all on one line.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
    robust, params, rng
        As :func:`fit_rotation`.
    initial : gtsam.Pose3 or 4x4 array, optional
        Start (for the consensus options: one more hypothesis).

    Returns
    -------
    PoseEstimate
        ``covariance`` in GTSAM's Pose3 tangent (omega, v), in the caller's
        frame.

    Notes
    -----
    The motion is solved around the centroids of both sides
    (:func:`centre_pose_data`) and mapped back exactly
    (:func:`pose_from_centred`), so georeferenced coordinates (1e5..1e7 m
    from the origin) are as well-conditioned as centred ones.
    """
    data = validate_pairs(r, r_prime, cov, cov_prime, check_geometry=False)
    # solved around the centroids (centre_pose_data), reported in the caller's frame
    centred, c, cp = centre_pose_data(data)
    # a pose is unobservable when the points are collinear (any line)
    check_sides_not_collinear(centred.r, centred.rp, centred=True)
    lm = _lm_params(params)
    _robust_mode(robust)
    if initial is None and _consensus_mode(robust):
        R0, t0 = np.eye(3), np.zeros(3)  # (not used: the consensus finds its own start)
    elif initial is None:
        # the exact ML pose in numpy on the same validated, centred pairs
        from ..estimators.pose import solve_centred

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # a start only; LM decides
            R0, t0, _ = solve_centred(centred)
    elif isinstance(initial, gtsam.Pose3):
        R0, t0 = initial.rotation().matrix(), pose_to_centred(initial.rotation().matrix(),
                                                               np.asarray(initial.translation(), float), c, cp)
    else:
        a = np.asarray(initial, dtype=float)
        if a.shape != (4, 4):
            raise ValueError(f"Expected `initial` to be a gtsam.Pose3 or a 4x4 matrix, got shape {a.shape}")
        R0 = as_rotation_matrix(a[:3, :3], "initial")
        t0 = pose_to_centred(R0, a[:3, 3], c, cp)
    problem = _Problem(centred, pose=True)
    sol = _solve(problem, gtsam.Pose3(gtsam.Rot3(R0), t0), robust, lm, min_pairs=3, at_optimum=initial is None,
                 rng=rng, extra=initial is not None)
    T = sol.state
    R, t, C = pose_from_centred(T.rotation().matrix(), np.asarray(T.translation()), sol.covariance, c, cp)
    return PoseEstimate(R=R, t=t, cost=sol.cost, iterations=sol.iterations, converged=sol.converged,
                        method=sol.method, covariance=C, message=sol.message, inliers=sol.inliers,
                        diagnostics=sol.diagnostics)
