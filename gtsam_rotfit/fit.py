"""Rotation and pose from point pairs by GTSAM Levenberg-Marquardt on the
factors of this package, with marginal covariances.

The pipeline of :func:`fit_rotation` and :func:`fit_pose`:

1. validate the input as the estimators do;
2. start from FNS (for a pose: FNS on the centred points, t from the
   centroids -- the paper's shortcut, which is not optimal under
   inhomogeneous noise but a good start);
3. build the graph (one set factor; N per-pair factors with a robust kernel;
   or GNC-TLS over the set factor, see :mod:`gtsam_rotfit.robust`);
4. run GTSAM's Levenberg-Marquardt and, if it stopped by its own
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
   :class:`~gtsam_rotfit.exceptions.ConvergenceWarning`;
6. covariance from ``gtsam.Marginals`` at the estimate.

Note on the covariance: GTSAM linearizes the whitened residual
z_a = L_a(R)^-1 e_a exactly, so its information H = sum J_a^T J_a contains the
derivative of the weight times the residual, a term of relative size
O(|e_a| / |r_a|) with random sign that the Fisher information of the KCR bound
(:func:`gtsam_rotfit.kcr_bound`) does not have. The two covariances agree to
first order in the noise; both match the Monte Carlo spread of the estimates
(see the tests).
"""

from __future__ import annotations

import warnings

import gtsam
import numpy as np
from scipy.stats import chi2, gamma

from . import _linalg as la
from ._cost import far_from_origin
from ._validation import PairData, as_rotation_matrix, check_sides_not_collinear, validate_pairs
from .exceptions import ConvergenceWarning, DegenerateGeometryError
from .factors import PointPairFactor, PointSetFactor
from .pose_estimate import PoseEstimate
from .pose_factors import PosePointPairFactor, PosePointSetFactor
from ._rotation import matrix_to_quat, skew
from .result import RotationEstimate
from .robust import GncTlsParams, gnc_tls

__all__ = ["fit_rotation", "fit_pose", "default_lm_params", "kept_chi_square_range", "roundoff_floor",
           "STATIONARITY_TOL", "centre_pose_data", "pose_from_centred"]

# The estimate counts as converged when the remaining Gauss-Newton step is
# below this many standard deviations of the estimate (sqrt(delta^T H delta)),
# far below any statistical meaning -- or below the round-off floor of the
# step where that is larger (:func:`roundoff_floor`: ~eps |r| / sigma, i.e.
# 1e-7 standard deviations already for coordinates 1e8 times the noise sd).
STATIONARITY_TOL = 1e-6
# Polish until the step is below this (it then changes nothing measurable),
# or below the round-off floor, whichever is larger.
_POLISH_TOL = 1e-10
_MAX_POLISH = 20  # plain LS needs 1-2; IRLS (robust kernels) converges only linearly
# The floor is an RMS value; the step's round-off is a sum of many terms, so
# nearly Gaussian: 10 RMS is never exceeded in practice (and covers the unit
# constants of the first-order model).
_FLOOR_FACTOR = 10.0
# Pairs whose squared Mahalanobis distance exceeds this quantile of
# chi-square(3) are reported as outliers by the robust-kernel option.
_KERNEL_INLIER_PROBABILITY = 0.99
# Two-sided probability of the kept pairs' chi-square test of the
# robust-kernel option (a clean fit is flagged with this probability).
_KEPT_CHI2_ALPHA = 1e-3

_KEY = gtsam.symbol("x", 0)
def default_lm_params() -> gtsam.LevenbergMarquardtParams:
    """Levenberg-Marquardt settings used when ``params`` is None.

    Relative error tolerance 1e-10 (GTSAM's default 1e-5 stops ~1e-3
    standard deviations early), absolute tolerance 0 (J is in chi-square
    units, so no absolute scale is meaningful), 100 iterations.
    """
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(0.0)
    p.setMaxIterations(100)
    return p


def _lm_params(params):
    if params is None:
        return default_lm_params()
    if not isinstance(params, gtsam.LevenbergMarquardtParams):
        raise TypeError(f"Expected `params` to be None or a gtsam.LevenbergMarquardtParams, got {type(params).__name__}")
    return params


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


def _graph(factors) -> gtsam.NonlinearFactorGraph:
    g = gtsam.NonlinearFactorGraph()
    for f in factors:
        g.add(f)
    return g


def _values(value) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(_KEY, value)
    return v


def _far_rotation_floor(problem, x) -> float:
    """The size, in standard deviations, below which the Gauss-Newton step of
    a rotation is round-off: each residual e_a = r'_a - R r_a is computed
    with an error <= 3 eps (|r_a| + |r'_a|) (3-term dot products), i.e. in
    whitened units <= that / sqrt(lambda_min(Sigma_a)); the step, the
    projection of the whitened residual onto the 3 columns of the Jacobian,
    moves by at most the norm of that error. It exceeds ``STATIONARITY_TOL``
    for points far from the origin with small noise (e.g. 1.7e8 from the
    origin with 1 cm noise: ~2e-5 sd), and is applied only there (0
    otherwise: near the origin the stopping rule is STATIONARITY_TOL's
    alone, and the pose is solved around the centroids)."""
    d = problem.data
    if problem.pose or not far_from_origin(d):
        return 0.0
    R = x.matrix()
    Sigma = d.Vp + la.congruence_matrix(R) @ d.V
    lam = np.linalg.eigvalsh(la.from_sym6(Sigma))[:, 0]
    mag = np.linalg.norm(d.r, axis=0) + np.linalg.norm(d.rp, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = 3.0 * np.finfo(float).eps * np.sqrt(np.sum(mag**2 / lam))
    return float(floor) if np.isfinite(floor) else 0.0


def _gaussian_optimize(gfg: gtsam.GaussianFactorGraph) -> gtsam.VectorValues:
    """The Gauss-Newton step by GTSAM's Cholesky, or, where that reports an
    indeterminate system, by QR on the Jacobian itself: the normal equations
    square its condition number, which for points far from the origin (the
    rotation about the direction of their centroid determined |c| / spread
    times worse than about the others) exceeds what Cholesky accepts long
    before the Jacobian loses its digits (relative error eps |c| / spread)."""
    try:
        return gfg.optimize()
    except RuntimeError:
        return gfg.optimize(gtsam.EliminateQR)


class _LinearSolver:
    """Use GTSAM's multifrontal QR in ``lm`` while active (restored after),
    when ``qr`` and the caller had left the default Cholesky."""

    def __init__(self, lm: gtsam.LevenbergMarquardtParams, qr: bool):
        self.lm = lm
        self.prev = lm.getLinearSolverType()
        self.active = qr and self.prev == "MULTIFRONTAL_CHOLESKY"

    def __enter__(self):
        if self.active:
            self.lm.setLinearSolverType("MULTIFRONTAL_QR")
        return self

    def __exit__(self, *exc):
        if self.active:
            self.lm.setLinearSolverType(self.prev)
        return False


def _cholesky_fails(graph, value) -> bool:
    """Whether GTSAM's Cholesky rejects the linearized system at ``value``."""
    try:
        graph.linearize(_values(value)).optimize()
    except RuntimeError:
        return True
    return False


def stationarity(graph, values) -> tuple[float, gtsam.VectorValues]:
    """The Gauss-Newton step delta at ``values`` and its size in standard
    deviations, sqrt(delta^T H delta) = sqrt(-g^T delta) (no cancellation)."""
    s, delta, _ = _stationarity(graph, values)
    return s, delta


def _stationarity(graph, values):
    """:func:`stationarity` and the linearized graph it came from."""
    gfg = graph.linearize(values)
    try:
        delta = _gaussian_optimize(gfg)
    except RuntimeError:  # indeterminate system: no step, not stationary
        return float("inf"), None, gfg
    g0 = gfg.gradientAtZero()
    return float(np.sqrt(max(-g0.dot(delta), 0.0))) + 0.0, delta, gfg  # + 0.0: no "-0"


def _covariance_of(gfg):
    """The marginal covariance of the one key from a linearization at the
    estimate: H^-1 with H = A^T A (what gtsam.Marginals computes for a graph
    of one variable, to round-off), or None where H is not safely positive
    definite (eigenvalue ratio below _JACOBIAN_RTOL^2: Marginals' own
    Cholesky, or the Jacobian's SVD, decides then)."""
    H, _ = gfg.hessian()
    w, U = np.linalg.eigh(H)
    if not (np.isfinite(w).all() and w[0] > _JACOBIAN_RTOL**2 * w[-1]):
        return None
    C = (U / w) @ U.T
    return 0.5 * (C + C.T)


def roundoff_floor(data: PairData, R: np.ndarray, t=None, weights=None) -> tuple[float, float]:
    """Round-off floors of the stationarity measure and of the cost.

    The Gauss-Newton step is computed from the whitened residuals
    z_a = L_a^-1 e_a, e_a = r'_a - R r_a - t (eq. 13), Sigma_a = L_a L_a^T =
    V0[r'_a] + R V0[r_a] R^T (eq. 14). In float64, by the standard model:

    - e_a carries an absolute error ~eps (|r_a| + |r'_a| + |t|) per component
      (a difference of numbers of that size; the data are only defined to
      that precision);
    - a backward-stable whitening or solve is exact for Sigma_a + dSigma_a
      with |dSigma_a| ~ eps lambda_max(Sigma_a), the same as an error
      eps lambda_max(Sigma_a) |p_a| in e_a, p_a = Sigma_a^-1 e_a.

    So e_a has an effective error of size c_a = eps (|r_a| + |r'_a| + |t| +
    lambda_max(Sigma_a) |p_a|). Taken independent between pairs, isotropic
    with covariance c_a^2 I / 3, it moves the gradient by
    dg = sum_a w_a D_a^T Sigma_a^-1 de_a (D_a = de_a/dx, w_a the pair's
    weight), and the stationarity measure sqrt(delta^T H delta) =
    sqrt(dg^T H^-1 dg) by

        floor^2 = E[dg^T H^-1 dg] = tr(H^-1 sum_a w_a^2 c_a^2 / 3 D_a^T Sigma_a^-2 D_a),

    H = sum_a w_a D_a^T Sigma_a^-1 D_a; invariant to the choice of tangent
    coordinates, so D_a = [[R r_a]x] (rotation) or [[R r_a]x, -I] (pose)
    serves for GTSAM's right tangent too. With coordinates much larger than
    the noise this is ~sqrt(dim / 3) eps |r| / sigma standard deviations,
    independent of N; with covariances spanning orders of magnitude it grows
    with their condition numbers through lambda_max |p_a|.

    The cost J = 1/2 sum_a w_a e_a^T Sigma_a^-1 e_a moves by at most
    sum_a w_a |p_a| c_a (first order; a bound, summed linearly).

    Parameters
    ----------
    data : PairData
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,), optional
        Translation (pose problems); None for a rotation.
    weights : ndarray, shape (N,), optional
        Per-pair weights (GNC inliers, robust-kernel weights); default 1.

    Returns
    -------
    (float, float)
        The RMS round-off of the stationarity measure (standard deviations)
        and the round-off bound of J (chi-square units); (0, 0) -- no floor
        claimed -- where they cannot be evaluated (a numerically singular
        Sigma_a or information), so that such an estimate is never accepted
        on the strength of an infinite floor.
    """
    try:
        with np.errstate(all="ignore"):
            floor, J_slack = _roundoff_floor(data, R, t, weights)
    except np.linalg.LinAlgError:
        return 0.0, 0.0
    if not (np.isfinite(floor) and np.isfinite(J_slack)):
        return 0.0, 0.0
    return floor, J_slack


def _lam_max(S: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of each symmetric 3x3 (6, N), closed form (the
    trigonometric solution of the characteristic cubic; accurate to ~1e-15
    relative for the largest eigenvalue, which is all the floor needs)."""
    xx, yy, zz, xy, xz, yz = S
    q = (xx + yy + zz) / 3.0
    a, b, c = xx - q, yy - q, zz - q
    p = np.sqrt((a * a + b * b + c * c + 2.0 * (xy * xy + xz * xz + yz * yz)) / 6.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = a * (b * c - yz * yz) - xy * (xy * c - yz * xz) + xz * (xy * yz - b * xz)
        cos3 = np.where(p > 0, np.clip(det / (2.0 * p**3), -1.0, 1.0), 0.0)
    return q + 2.0 * p * np.cos(np.arccos(cos3) / 3.0)


def _information(x: np.ndarray, S: np.ndarray, pose: bool) -> np.ndarray:
    """sum_a D_a^T S_a D_a with D_a = [[x_a]x] (rotation) or [[x_a]x, -I]
    (pose), for a symmetric stack S (6, N)."""
    F_ww = la.skew_congruence_sum(x, S)
    if not pose:
        return F_ww
    Sf = S[la._FULL]
    F_wt = np.stack([la.cross_sum(x, Sf[:, j]) for j in range(3)], axis=1)  # sum [x]x S
    return np.block([[F_ww, F_wt], [F_wt.T, S.sum(axis=1)[la._FULL]]])


def _roundoff_floor(data, R, t, weights):
    # structure-of-arrays form of the docstring's model (as fast as one
    # evaluation of the cost; the (N, 3, 3) form took 4x the whole pose
    # estimate at N = 1e4)
    eps = np.finfo(float).eps
    R = np.asarray(R, dtype=float)
    Sigma = data.Vp + la.congruence_matrix(R) @ data.V
    s = R @ data.r
    e = data.rp - s if t is None else data.rp - s - np.asarray(t, dtype=float)[:, None]
    W, _ = la.inv(Sigma)
    p = la.matvec(W, e)
    t_size = 0.0 if t is None else float(np.linalg.norm(t))
    norm = lambda v: np.sqrt(np.einsum("in,in->n", v, v))  # noqa: E731
    p_size = norm(p)
    c = eps * (norm(data.r) + norm(data.rp) + t_size + _lam_max(Sigma) * p_size)
    w = np.ones(data.n) if weights is None else np.asarray(weights, dtype=float)
    # D^T Sigma^-1 (c^2 / 3 I) Sigma^-1 D: the information with W^2 c^2 / 3 for W
    Wf = W[la._FULL]
    W2 = np.stack([np.einsum("kn,kn->n", Wf[i], Wf[:, j]) for i, j in la.SYM_INDEX])
    W2 *= w * w * c * c / 3.0
    H = _information(s, W * w, t is not None)
    G = _information(s, W2, t is not None)
    floor = float(np.sqrt(max(np.trace(np.linalg.solve(H, G)), 0.0)))
    return floor, float(np.sum(w * p_size * c))


def _polish(graph, values, floor_of, trust: float = 0.0):
    """Gauss-Newton steps from the LM result while they do not raise the
    error beyond its round-off (steps below ``trust`` standard deviations are
    taken regardless), until the step is below _POLISH_TOL or the round-off
    floor. Returns (values, s, steps, floor, gfg), gfg the linearization at
    the returned values."""
    s, delta, gfg = _stationarity(graph, values)
    floor, J_slack = floor_of(values)
    steps = 0
    J0 = None
    while np.isfinite(s) and s > max(_POLISH_TOL, _FLOOR_FACTOR * floor) and steps < _MAX_POLISH:
        cand = values.retract(delta)
        J0 = graph.error(values) if J0 is None else J0
        J1 = graph.error(cand)
        # accept a decrease, or a change within the round-off of J (at least
        # a few ulps of each of its positive terms), or a step below `trust`
        if not (J1 <= J0 + max(_FLOOR_FACTOR * J_slack, 1e-13 * abs(J0)) or s <= trust):
            break
        values, steps, J0 = cand, steps + 1, J1
        s, delta, gfg = _stationarity(graph, values)
        floor, J_slack = floor_of(values)
    return values, s, steps, floor, gfg


# For points far from the origin the error J cannot resolve a Gauss-Newton
# step of s standard deviations (its decrease s^2 / 2) below
# ~sqrt(2 |z| |dz|), with |dz| the whitened round-off of the residuals
# (_far_rotation_floor; e.g. 3e7 m from the origin with 0.6 m noise: ~1e-3 sd),
# so the polish would stop at the LM result. Below this many standard
# deviations the step is taken without that test: the quadratic model is
# exact there to ~1e-3 of the relative noise, and nothing measurable can get
# worse. Used for rotations far from the origin and for the centred pose
# (where low noise shows the same); elsewhere the polish is unchanged.
_FAR_POLISH_TRUST = 1e-3


def _optimize(graph, initial_value, lm, floor_of, trust: float = 0.0, at_optimum: bool = False):
    """LM (and the polish) from ``initial_value``. Returns (values, iterations,
    s, polish steps, floor, gfg), gfg the linearization at the returned
    values (None when LM used its whole budget).

    With ``at_optimum`` (the start is a numpy ML estimate: fns, pose_ml, or
    an LM result of the same graph) LM only verifies: one linearization
    there, and when its Gauss-Newton step is already below
    STATIONARITY_TOL, or the round-off floor, the start is returned with 0
    iterations; otherwise LM runs from it as from any start."""
    if at_optimum:
        values = _values(initial_value)
        s, _, gfg = _stationarity(graph, values)
        floor = floor_of(values)[0]
        if s <= max(STATIONARITY_TOL, _FLOOR_FACTOR * floor):
            return values, 0, s, 0, floor, gfg
    values, iters = lm.run(graph, initial_value)
    if iters >= lm.params.getMaxIterations():  # respect the iteration budget: no polish
        s, _ = stationarity(graph, values)
        return values, iters, s, 0, floor_of(values)[0], None
    values, s, steps, floor, gfg = _polish(graph, values, floor_of, trust)
    return values, iters, s, steps, floor, gfg


def _gtsam_failure(exc: Exception) -> str:
    """GTSAM's exception in the package's words: its text is multi-line and
    names the variable by its raw key, which means nothing to the caller."""
    text = str(exc)
    if "Indeterminate" in text or "ndeterminate" in text:
        return "the information matrix is numerically singular (GTSAM: indeterminate linear system)"
    first = next((line.strip() for line in text.splitlines() if line.strip()), type(exc).__name__)
    return f"GTSAM: {first[:200]}"


# With the covariance from the SVD of the Jacobian A (one key), the system
# is singular when sigma_min / sigma_max <= this: sigma_min then keeps fewer
# than ~2 digits (its absolute error is ~eps sigma_max).
_JACOBIAN_RTOL = 1e-13


def _marginal(graph, values, gfg=None):
    """The marginal covariance of the key at ``values`` and a note; from
    ``gfg`` (a linearization at ``values``) when given and well-conditioned,
    else by gtsam.Marginals (one more linearization)."""
    if gfg is not None:
        C = _covariance_of(gfg)
        if C is not None:
            return C, ""
    try:
        return gtsam.Marginals(graph, values).marginalCovariance(_KEY), ""
    except RuntimeError as exc:
        # GTSAM's Marginals factor the information (condition squared); the
        # Jacobian of the one key keeps the digits (see _gaussian_optimize)
        A, _ = graph.linearize(values).jacobian()
        _, sv, Vt = np.linalg.svd(A, full_matrices=False)
        if not (sv.size and sv[-1] > _JACOBIAN_RTOL * sv[0]):
            return None, f"; no covariance: {_gtsam_failure(exc)}"
        C = (Vt.T / sv**2) @ Vt
        return 0.5 * (C + C.T), ""


class _Problem:
    """What differs between rotation and pose estimation."""

    def __init__(self, data: PairData, pose: bool):
        self.data = data
        self.pose = pose
        self.set_cls = PosePointSetFactor if pose else PointSetFactor
        self.pair_cls = PosePointPairFactor if pose else PointPairFactor
        self.base = self.set_cls._from_data(_KEY, data)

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
            self.pair_cls._from_data(
                _KEY, PairData(d.r[:, a : a + 1], d.rp[:, a : a + 1], d.V[:, a : a + 1], d.Vp[:, a : a + 1]), loss
            )
            for a in range(d.n)
        ]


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
    F3, F5, F7 = chi2.cdf(c2, 3), chi2.cdf(c2, 5), chi2.cdf(c2, 7)
    mean1 = 3.0 * F5 / F3
    var1 = 15.0 * F7 / F3 - mean1**2
    shrink = dof / (3.0 * m)
    mean, var = m * mean1 * shrink, m * var1 * shrink
    shape, scale = mean**2 / var, var / mean
    lo, hi = gamma.ppf([0.5 * alpha, 1.0 - 0.5 * alpha], shape, scale=scale)
    return float(lo), float(hi), dof


def _kernel_weights(kernel, problem: _Problem):
    """estimate -> the M-estimator's IRLS weight of each pair at its
    Mahalanobis distance (one Python call per pair, as the per-pair factors)."""

    def w(x):
        d = np.sqrt(problem.distances(x))
        return np.array([kernel.weight(float(v)) for v in d]) if hasattr(kernel, "weight") else None

    return w


class _LM:
    """GTSAM's Levenberg-Marquardt for one fit: its parameters, with the
    multifrontal QR solver for the LM runs where GTSAM's Cholesky rejects the
    linearized system at the fit's start x0 (see _gaussian_optimize); that
    takes a linearization, done at the first LM run (a fit that LM only
    verifies needs none)."""

    def __init__(self, params: gtsam.LevenbergMarquardtParams, problem, x0):
        self.params = params
        self._problem, self._x0 = problem, x0
        self._qr = None

    def run(self, graph, x):
        if self._qr is None:
            self._qr = _cholesky_fails(_graph([self._problem.base]), self._x0)
        with _LinearSolver(self.params, self._qr):
            opt = gtsam.LevenbergMarquardtOptimizer(graph, _values(x), self.params)
            values = opt.optimize()
            return values, int(opt.iterations())


def _solve(problem: _Problem, x0, robust, lm, min_pairs: int, at_optimum: bool = False):
    """Returns (x, cost, iterations, converged, covariance, message, inliers, method).

    ``at_optimum``: x0 is the numpy ML estimate (fns, pose_ml), so that
    without a robust option LM only verifies it (:func:`_optimize`)."""
    return _solve_with(problem, x0, robust, _LM(lm, problem, x0), min_pairs, at_optimum)


def _solve_with(problem: _Problem, x0, robust, lm: _LM, min_pairs: int, at_optimum: bool = False):
    # (the pose is solved around the centroids, where the same holds at low
    # noise: e.g. 1e-5 relative noise, LM stopping 5e-6 sd short)
    trust = _FAR_POLISH_TRUST if problem.pose or far_from_origin(problem.data) else 0.0
    mode = _robust_mode(robust)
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
        # res.state is already LM's optimum for these weights (gnc_tls re-solves
        # with them last): LM only verifies it
        values, iters, s, steps, floor, gfg = _optimize(graph, res.state, lm, problem.floor_of(w_in), trust,
                                                        at_optimum=res.final_solved)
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
        dim = 6 if problem.pose else 3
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
    floor_tol = _FLOOR_FACTOR * floor
    at_floor = np.isfinite(s) and _POLISH_TOL < s <= floor_tol
    notes.insert(0, f"LM: {iters} iterations{' (the maximum)' if hit_max else ''}, "
                    f"{steps} Gauss-Newton polish steps, remaining step {s:.2g} standard deviations"
                    + (f" (at the round-off floor {floor_tol:.2g} of these data: stopped there)" if at_floor else ""))
    # (far from the origin the dense information may be too ill-conditioned
    # for roundoff_floor: _far_rotation_floor bounds the step's round-off there)
    tol = max(STATIONARITY_TOL, floor_tol, _far_rotation_floor(problem, problem.get(values)))
    J = graph.error(values)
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
    return problem.get(values), J, iters, converged, cov, message, inliers, method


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
        None: plain ML. ``'gnc-tls'`` or a :class:`~gtsam_rotfit.GncTlsParams`:
        graduated non-convexity with a truncated least-squares loss on the
        set factor; the result is the ML estimate from the pairs it keeps.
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
        Start; default the FNS estimate.

    Returns
    -------
    RotationEstimate
        ``method`` is ``"gtsam-lm"`` (``"+gnc-tls"``, ``"+robust"``);
        ``covariance`` the 3x3 ``gtsam.Marginals`` covariance in the Rot3
        right tangent; ``cost`` the minimized graph error (for GNC: J over the
        inliers; for a kernel: the robust cost); ``inliers`` for the robust
        options.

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
    if initial is None:
        from ._fns import fns_from_data

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # a start only; LM decides
            R0 = np.array(fns_from_data(data).R)
    else:
        R0 = as_rotation_matrix(initial, "initial")
    problem = _Problem(data, pose=False)
    # from the FNS optimum LM only verifies (one linearization) unless a robust option is on
    rot, J, iters, conv, C, msg, inl, method = _solve(problem, gtsam.Rot3(R0), robust, lm, min_pairs=3,
                                                      at_optimum=initial is None)
    R = rot.matrix()
    from ._fns import rotation_note

    note = rotation_note(data, R)  # names a poorly determined axis and its cause
    if note:
        msg = f"{msg}; {note}"
    return RotationEstimate(R=R, q=matrix_to_quat(R), cost=J, iterations=iters, converged=conv, method=method,
                            covariance=C, message=msg, inliers=inl)


def centroid_pose(r, r_prime, cov, cov_prime):
    """The paper's shortcut: FNS on centred points, t = c' - R c.

    Not optimal under inhomogeneous noise (centring correlates the points
    and the centroids' covariances are ignored), but a good start. Returns
    (R, t).
    """
    from ._fns import fns

    r = np.asarray(r, dtype=float)
    rp = np.asarray(r_prime, dtype=float)
    c, cp = r.mean(axis=0), rp.mean(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        R = np.array(fns(r - c, rp - cp, cov, cov_prime).R)
    return R, cp - R @ c


def centre_pose_data(data: PairData) -> tuple[PairData, np.ndarray, np.ndarray]:
    """The pairs in a well-conditioned frame for the pose problem.

    Returns (centred data, c, c') with u_a = r_a - c, u'_a = r'_a - c' and c,
    c' the plain centroids. The pose cost depends on the origin only through
    the parameterization: r' = R r + t is u' = R u + t_c with
    t_c = R c + t - c' (:func:`pose_from_centred`), and the covariances do not
    move. Far from the origin (georeferenced data, |c| ~ 1e5..1e7 m for a
    cloud of metres) the information in GTSAM's tangent (omega, v) has a
    condition number ~ (|c| / spread)^2, beyond what GTSAM's Cholesky
    accepts; around the centroid it is ~ spread^2 in the units of the
    points. Subtracting c costs at most eps/2 |u_a| per coordinate, below the
    eps/2 |r_a| with which r_a itself is stored.
    """
    c = data.r.mean(axis=1, keepdims=True)
    cp = data.rp.mean(axis=1, keepdims=True)
    return PairData(data.r - c, data.rp - cp, data.V, data.Vp), c[:, 0], cp[:, 0]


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
    numpy exact-ML pose (:func:`~gtsam_rotfit.pose_ml`), which LM then only
    verifies (one linearization) unless a robust option is on.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        N >= 3 pairs, not all on one line.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
    robust, params
        As :func:`fit_rotation`.
    initial : gtsam.Pose3 or 4x4 array, optional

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
    if initial is None:
        # the exact ML pose in numpy (pose_ml) on the same centred pairs
        from ._pose_ml import solve_centred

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
    T, J, iters, conv, C, msg, inl, method = _solve(problem, gtsam.Pose3(gtsam.Rot3(R0), t0), robust, lm,
                                                    min_pairs=3, at_optimum=initial is None)
    R, t, C = pose_from_centred(T.rotation().matrix(), np.asarray(T.translation()), C, c, cp)
    return PoseEstimate(R=R, t=t, cost=J, iterations=iters, converged=conv, method=method, covariance=C,
                        message=msg, inliers=inl)
