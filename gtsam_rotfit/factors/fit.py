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
from .robust import _KEPT_CHI2_ALPHA, GncTlsParams, chi2_quantile, gnc_tls, kept_chi_square_range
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
        raise ValueError(f"Expected `robust` to be None, 'gnc-tls', a GncTlsParams or a gtsam mEstimator, got {robust!r}")
    if isinstance(robust, GncTlsParams):
        return robust
    if isinstance(robust, (gtsam.noiseModel.mEstimator.Base, gtsam.noiseModel.Robust)):
        return robust
    raise TypeError(
        "Expected `robust` to be None, 'gnc-tls', a GncTlsParams or a gtsam.noiseModel.mEstimator kernel, "
        f"got {type(robust).__name__}"
    )


# Pairs from which fit_rotation / fit_pose use the compressed set factor
# when its sums come from the numpy blocks: forming its rows has a fixed cost
# per linearization (a 3x3 / 6x6 eigenvalue test, Cholesky and solve) and
# saves GTSAM's work on 3N rows, which pays from about two thousand pairs on;
# with the compiled sums (whitening.COMPILED) the compressed rows are the
# cheaper at every N (per linearization and solve at a new state;
# benchmarks/bench_factors.py times the fits).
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


def _solve(problem: _Problem, x0, robust, lm, min_pairs: int, at_optimum: bool = False) -> _Solution:
    """Build the graph for ``robust``, run LM (and GNC), check stationarity and
    compute the marginal covariance. ``at_optimum``: x0 is the numpy ML
    estimate (fns, pose_ml), which LM then only verifies unless a robust
    option is on (:func:`.lm._optimize`)."""
    return _solve_with(problem, x0, robust, LM(lm, _graph([problem.base]), x0), min_pairs, at_optimum)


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
    elif isinstance(mode, GncTlsParams):
        total = [0]

        def solve(w, x, at_opt=False):
            g = _graph([problem.base.with_weights(w)])
            vals, it, _, _, _, _ = _optimize(g, x, lm, problem.floor_of(w), trust, at_opt)
            total[0] += it
            return problem.get(vals)

        x_ls = solve(np.ones(problem.data.n), x0, at_optimum)
        res = gnc_tls(solve, problem.distances, x_ls, problem.data.n, mode, min_pairs)
        w_in = res.inliers.astype(float)
        graph = _graph([problem.base.with_weights(w_in)])
        # res.state already solves these weights (gnc_tls's last solve, unless
        # it had too few pairs): LM only verifies it then
        values, iters, s, steps, floor, gfg = _optimize(graph, res.state, lm, problem.floor_of(w_in), trust,
                                                        res.final_solved)
        iters += total[0]
        converged = res.converged
        inliers = res.inliers
        notes.append(res.message)
        method = "gtsam-lm+gnc-tls"
    else:
        graph = _graph(problem.pair_factors(mode))
        values, iters, s, steps, floor, gfg = _optimize(graph, x0, lm, problem.floor_of(_kernel_weights(mode, problem)),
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


def fit_rotation(r, r_prime, cov, cov_prime, *, robust=None, params=None, initial=None) -> RotationEstimate:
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
    robust : None, 'gnc-tls', GncTlsParams or gtsam.noiseModel.mEstimator.Base
        None: plain ML. ``'gnc-tls'`` or a :class:`~gtsam_rotfit.GncTlsParams`: graduated
        non-convexity with a truncated least-squares loss on the set factor (the ML estimate from
        the pairs it keeps). A gtsam mEstimator kernel (e.g. ``mEstimator.Cauchy.Create(3.0)``, on
        the Mahalanobis distance): N per-pair factors with it (slower; needs a start in the basin).
        Past its breakdown point the answer is flagged (``converged=False``): the kept pairs must fit
        as their covariances say (:func:`kept_chi_square_range`) and leave more dof than parameters.
    params : gtsam.LevenbergMarquardtParams, optional
        LM's settings (iteration limit, tolerances, damping); default :func:`default_lm_params`.
    initial : array-like, shape (3, 3), gtsam.Rot3 or array-like, shape (4,), optional
        Start of LM: rotation matrix, ``gtsam.Rot3`` or unit quaternion (w, x, y, z). Default: the
        FNS estimate, which LM then only verifies (0 iterations) unless a robust option is on.

    Returns
    -------
    RotationEstimate
        ``R`` (3, 3) rotation; ``q`` (4,) its quaternion (w, x, y, z), w >= 0; ``cost`` the minimized
        J (GNC: over the inliers; kernel: the robust cost); ``iterations`` LM's (summed over GNC
        rounds); ``converged`` (a stationary point; GNC settled); ``method`` ``"gtsam-lm"``
        (``"+gnc-tls"``, ``"+robust"``); ``covariance`` (3, 3) from ``gtsam.Marginals`` in the Rot3
        right tangent, rad^2; ``message`` what the solver did; ``inliers`` (N,) bool or None.

    Raises
    ------
    ValueError
        Bad input (shapes, non-finite values, covariances not symmetric PSD, fewer than 3 pairs,
        a bad ``robust``, ``params`` or ``initial``).
    DegenerateGeometryError
        All points of a side on one line through the origin.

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
    if initial is None:
        from ..estimators.fns import fns_from_data

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # a start only; LM decides
            R0 = np.array(fns_from_data(data).R)
    else:
        R0 = as_rotation_matrix(initial, "initial")
    problem = _Problem(data, pose=False)
    # from the FNS optimum LM only verifies (one linearization) unless a robust option is on
    sol = _solve(problem, gtsam.Rot3(R0), robust, lm, min_pairs=3, at_optimum=initial is None)
    R, msg = sol.state.matrix(), sol.message
    from ..estimators.iteration import rotation_note

    note = rotation_note(data, R)  # names a poorly determined axis and its cause
    if note:
        msg = f"{msg}; {note}"
    return RotationEstimate(R=R, q=matrix_to_quat(R), cost=sol.cost, iterations=sol.iterations,
                            converged=sol.converged, method=sol.method, covariance=sol.covariance, message=msg,
                            inliers=sol.inliers)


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


def fit_pose(r, r_prime, cov, cov_prime, *, robust=None, params=None, initial=None) -> PoseEstimate:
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
        Points before and after the motion, r' = R r + t; N >= 3, not all on one line.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Absolute covariances of r and r' (one (3, 3): the same for every pair).
    robust : None, 'gnc-tls', GncTlsParams or gtsam.noiseModel.mEstimator.Base
        None: plain ML; ``'gnc-tls'`` / :class:`~gtsam_rotfit.GncTlsParams`: GNC with a truncated
        least-squares loss on the set factor; an mEstimator kernel (on the Mahalanobis distance):
        N per-pair factors with it, flagged past its breakdown point (see :func:`fit_rotation`).
    params : gtsam.LevenbergMarquardtParams, optional
        LM's settings (iteration limit, tolerances, damping); default :func:`default_lm_params`.
    initial : gtsam.Pose3 or array-like, shape (4, 4), optional
        Start of LM, [[R, t], [0, 1]] in the caller's frame. Default: the numpy exact-ML pose.

    Returns
    -------
    PoseEstimate
        ``R`` (3, 3) rotation; ``t`` (3,) translation (the points' units); ``cost`` the minimized
        cost (2 cost ~ chi-square(3N - 6)); ``iterations`` LM's (0 when it only verified the numpy
        optimum; summed over GNC rounds); ``converged`` (a stationary point; GNC settled);
        ``method`` ``"gtsam-lm"`` (``"+gnc-tls"``, ``"+robust"``); ``covariance`` (6, 6) in the Pose3
        tangent (omega, v), T_hat = T Exp(xi), caller's frame; ``message`` what the solver did;
        ``inliers`` (N,) bool or None. Properties ``q``, ``pose3``, ``matrix`` (4, 4), ``rotvec``.

    Raises
    ------
    ValueError
        Bad input, as :func:`fit_rotation`.
    DegenerateGeometryError
        All points of a side on one line (a rotation about it is unobservable).

    Warns
    -----
    ConvergenceWarning
        No stationary point, GNC not settled, or a kernel's kept pairs inconsistent with the covariances.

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
    if initial is None:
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
    sol = _solve(problem, gtsam.Pose3(gtsam.Rot3(R0), t0), robust, lm, min_pairs=3, at_optimum=initial is None)
    T = sol.state
    R, t, C = pose_from_centred(T.rotation().matrix(), np.asarray(T.translation()), sol.covariance, c, cp)
    return PoseEstimate(R=R, t=t, cost=sol.cost, iterations=sol.iterations, converged=sol.converged,
                        method=sol.method, covariance=C, message=sol.message, inliers=sol.inliers)
