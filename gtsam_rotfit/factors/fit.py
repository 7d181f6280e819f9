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

Steps 3-6 are :func:`.problem.solve` over the :class:`RigidProblem` of the
pairs (the graph, stationarity and covariance there; LM and its polish in
:mod:`.lm`).
"""

from __future__ import annotations

import warnings

import gtsam
import numpy as np

from ..core.exceptions import ConvergenceWarning
from ..core.results import PoseEstimate, RotationEstimate
from ..core.rotation import matrix_to_quat, skew
from ..core.validation import PairData, as_rotation_matrix, check_sides_not_collinear, validate_pairs
from ..estimators.pose import centre_pose_data
from .lm import KEY, STATIONARITY_TOL, default_lm_params, lm_params, roundoff_floor, stationarity
from .pose import PosePointPairFactor, PosePointSetFactor
from .problem import consensus_mode, robust_mode, solve
from .rotation import PointPairFactor, PointSetFactor
from . import whitening

# (default_lm_params, stationarity and STATIONARITY_TOL are lm's; named here
# too, where the fits' callers find them)
__all__ = ["fit_rotation", "fit_pose", "RigidProblem", "default_lm_params", "stationarity", "STATIONARITY_TOL",
           "centroid_pose", "pose_from_centred"]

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


class RigidProblem:
    """The rotation (gtsam.Rot3) or pose (gtsam.Pose3) problem of the pairs,
    as :class:`.problem.FitProblem` declares."""

    def __init__(self, data: PairData, pose: bool):
        self.data = data
        self.translation = pose
        self.dim = 6 if pose else 3  # parameters of the estimate (tangent dimension)
        self.set_cls = PosePointSetFactor if pose else PointSetFactor
        self.pair_cls = PosePointPairFactor if pose else PointPairFactor
        # compressed rows (the same error, steps and marginals as the 3N
        # whitened rows; GTSAM copies and eliminates dim + 1 rows) where they
        # are the cheaper (_compressed)
        self.base = self.set_cls._from_data(KEY, data, compressed=_compressed(data.n))

    def get(self, values):
        return values.atPose3(KEY) if self.translation else values.atRot3(KEY)

    def rotation(self, state) -> np.ndarray:
        return state.rotation().matrix() if self.translation else state.matrix()

    def distances(self, x) -> np.ndarray:
        return 2.0 * self.base.pair_errors(x)

    def subset(self, mask) -> "RigidProblem":
        return RigidProblem(self.data.pairs(mask), self.translation)

    def floor_of(self, weights=None):
        """values -> :func:`roundoff_floor` at that estimate (weights: an
        array, or a callable of the estimate for robust kernels)."""

        def f(values):
            x = self.get(values)
            w = weights(x) if callable(weights) else weights
            if self.translation:
                return roundoff_floor(self.data, x.rotation().matrix(), np.asarray(x.translation()), w)
            return roundoff_floor(self.data, x.matrix(), None, w)

        return f

    def pair_factors(self, loss):
        d = self.data
        return [
            self.pair_cls._from_data(KEY, d.pairs(slice(a, a + 1)), loss)
            for a in range(d.n)
        ]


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
        None: plain ML. ``'ransac'`` / :class:`~gtsam_rotfit.RansacParams`: a consensus of minimal
        samples (2 pairs; 3 for a pose) scored by Mahalanobis distance, the exact ML on it,
        re-classified until stable. ``'gnc-tls'`` / :class:`~gtsam_rotfit.GncTlsParams`: graduated
        non-convexity with a truncated least-squares loss on the set factor, started from that
        consensus (the ML estimate from the pairs it keeps). Both are ``converged=False`` when the
        support is too small to test the model, a second disjoint consensus of comparable size
        exists, or the kept pairs' chi-square is inconsistent (:mod:`.robust_fit`). A gtsam mEstimator kernel (e.g. ``mEstimator.Cauchy.Create(3.0)``, on
        the Mahalanobis distance): N per-pair factors with it (slower; needs a start in the basin).
        Past its breakdown point the answer is flagged (``converged=False``): the kept pairs must fit
        as their covariances say (:func:`kept_chi_square_range`) and leave more dof than parameters.
    params : gtsam.LevenbergMarquardtParams, optional
        LM's settings (iteration limit, tolerances, damping); default :func:`default_lm_params`.
    initial : array-like, shape (3, 3), gtsam.Rot3 or array-like, shape (4,), optional
        Start of LM: rotation matrix, ``gtsam.Rot3`` or unit quaternion (w, x, y, z). Default: the
        FNS estimate, which LM then only verifies (0 iterations) unless a robust option is on. For
        the consensus options: one more hypothesis (e.g. a prediction).
    rng : numpy.random.Generator, optional
        The consensus options' samples; default ``np.random.default_rng(0)`` (deterministic).

    Returns
    -------
    RotationEstimate
        ``R`` (3, 3) rotation; ``q`` (4,) its quaternion (w, x, y, z), w >= 0; ``cost`` the minimized
        J (GNC: over the inliers; kernel: the robust cost); ``iterations`` LM's (summed over GNC
        rounds); ``converged`` (a stationary point; GNC settled); ``method`` ``"gtsam-lm"``
        (``"+gnc-tls"``, ``"+robust"``); ``covariance`` (3, 3) from ``gtsam.Marginals`` in the Rot3
        right tangent, rad^2; ``message`` what the solver did; ``inliers`` (N,) bool or None;
        ``diagnostics`` (:class:`~gtsam_rotfit.RobustDiagnostics`) for the consensus options.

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
    lm = lm_params(params)
    robust_mode(robust)  # fail fast on a bad argument
    if initial is None and consensus_mode(robust):
        R0 = np.eye(3)  # (not used: the consensus finds its own start)
    elif initial is None:
        from ..estimators.fns import fns_from_data

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # a start only; LM decides
            R0 = np.array(fns_from_data(data).R)
    else:
        R0 = as_rotation_matrix(initial, "initial")
    problem = RigidProblem(data, pose=False)
    # from the FNS optimum LM only verifies (one linearization) unless a robust option is on
    sol = solve(problem, gtsam.Rot3(R0), robust, lm, min_pairs=3, at_optimum=initial is None, rng=rng,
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
    (tests/factors/test_georeferenced.py checks Ad against a numerical derivative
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
        Points before and after the motion, r' = R r + t; N >= 3, not all on one line.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Absolute covariances of r and r' (one (3, 3): the same for every pair).
    robust : None, 'ransac', 'gnc-tls', RansacParams, GncTlsParams or gtsam.noiseModel.mEstimator.Base
        None: plain ML; ``'ransac'`` / :class:`~gtsam_rotfit.RansacParams`: a consensus of 3-pair
        samples, the exact ML on it; ``'gnc-tls'`` / :class:`~gtsam_rotfit.GncTlsParams`: GNC with a
        truncated least-squares loss on the set factor from that consensus; an mEstimator kernel
        (on the Mahalanobis distance): N per-pair factors with it. Flags as :func:`fit_rotation`.
    params : gtsam.LevenbergMarquardtParams, optional
        LM's settings (iteration limit, tolerances, damping); default :func:`default_lm_params`.
    initial : gtsam.Pose3 or array-like, shape (4, 4), optional
        Start of LM, [[R, t], [0, 1]] in the caller's frame. Default: the numpy exact-ML pose.
        For the consensus options: one more hypothesis (e.g. a prediction).
    rng : numpy.random.Generator, optional
        The consensus options' samples; default ``np.random.default_rng(0)`` (deterministic).

    Returns
    -------
    PoseEstimate
        ``R`` (3, 3) rotation; ``t`` (3,) translation (the points' units); ``cost`` the minimized
        cost (2 cost ~ chi-square(3N - 6)); ``iterations`` LM's (0 when it only verified the numpy
        optimum; summed over GNC rounds); ``converged`` (a stationary point; GNC settled);
        ``method`` ``"gtsam-lm"`` (``"+gnc-tls"``, ``"+robust"``); ``covariance`` (6, 6) in the Pose3
        tangent (omega, v), T_hat = T Exp(xi), caller's frame; ``message`` what the solver did;
        ``inliers`` (N,) bool or None; ``diagnostics`` (:class:`~gtsam_rotfit.RobustDiagnostics`)
        for the consensus options. Properties ``q``, ``pose3``, ``matrix`` (4, 4), ``rotvec``.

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
    lm = lm_params(params)
    robust_mode(robust)
    if initial is None and consensus_mode(robust):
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
    problem = RigidProblem(centred, pose=True)
    sol = solve(problem, gtsam.Pose3(gtsam.Rot3(R0), t0), robust, lm, min_pairs=3, at_optimum=initial is None,
                rng=rng, extra=initial is not None)
    T = sol.state
    R, t, C = pose_from_centred(T.rotation().matrix(), np.asarray(T.translation()), sol.covariance, c, cp)
    return PoseEstimate(R=R, t=t, cost=sol.cost, iterations=sol.iterations, converged=sol.converged,
                        method=sol.method, covariance=C, message=sol.message, inliers=sol.inliers,
                        diagnostics=sol.diagnostics)
