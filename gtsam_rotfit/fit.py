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
   while they do not raise the error: LM's stopping rule is on the cost
   decrease, which has no digits left below ~1e-7 standard deviations of
   the estimate (cost ~ N, change ~ step^2 / 2); the Gauss-Newton step, from
   the gradient, does;
5. check stationarity: the remaining Gauss-Newton step, measured in
   standard deviations of the estimate, sqrt(delta^T H delta), must be below
   ``STATIONARITY_TOL``; otherwise ``converged=False`` and a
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
from scipy.stats import chi2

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

__all__ = ["fit_rotation", "fit_pose", "default_lm_params", "STATIONARITY_TOL", "centre_pose_data",
           "pose_from_centred"]

# The estimate counts as converged when the remaining Gauss-Newton step is
# below this many standard deviations of the estimate (sqrt(delta^T H delta)):
# far below any statistical meaning, far above the round-off floor of the
# gradient (~1e-16 sqrt(N) standard deviations).
STATIONARITY_TOL = 1e-6
# Polish until the step is below this (it then changes nothing measurable).
_POLISH_TOL = 1e-10
_MAX_POLISH = 20  # plain LS needs 1-2; IRLS (robust kernels) converges only linearly
# Pairs whose squared Mahalanobis distance exceeds this quantile of
# chi-square(3) are reported as outliers by the robust-kernel option.
_KERNEL_INLIER_PROBABILITY = 0.99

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


def roundoff_floor(problem, x) -> float:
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
    gfg = graph.linearize(values)
    try:
        delta = _gaussian_optimize(gfg)
    except RuntimeError:  # indeterminate system: no step, not stationary
        return float("inf"), None
    g0 = gfg.gradientAtZero()
    return float(np.sqrt(max(-g0.dot(delta), 0.0))) + 0.0, delta  # + 0.0: no "-0"


def _polish(graph, values, trust: float = 0.0):
    """Gauss-Newton steps from the LM result while they do not raise the error
    (steps below ``trust`` standard deviations are taken regardless)."""
    s, delta = stationarity(graph, values)
    steps = 0
    while np.isfinite(s) and s > _POLISH_TOL and steps < _MAX_POLISH:
        cand = values.retract(delta)
        J0, J1 = graph.error(values), graph.error(cand)
        # accept a decrease, or a change at round-off level (J is a sum of
        # positive terms, each correct to a few ulps)
        if not (J1 <= J0 + 1e-13 * abs(J0) or s <= trust):
            break
        values, steps = cand, steps + 1
        s, delta = stationarity(graph, values)
    return values, s, steps


# For points far from the origin the error J cannot resolve a Gauss-Newton
# step of s standard deviations (its decrease s^2 / 2) below
# ~sqrt(2 |z| |dz|), with |dz| the whitened round-off of the residuals
# (roundoff_floor; e.g. 3e7 m from the origin with 0.6 m noise: ~1e-3 sd),
# so the polish would stop at the LM result. Below this many standard
# deviations the step is taken without that test: the quadratic model is
# exact there to ~1e-3 of the relative noise, and nothing measurable can get
# worse. Used for rotations far from the origin and for the centred pose
# (where low noise shows the same); elsewhere the polish is unchanged.
_FAR_POLISH_TRUST = 1e-3


def _optimize(graph, initial_value, lm, trust: float = 0.0):
    opt = gtsam.LevenbergMarquardtOptimizer(graph, _values(initial_value), lm)
    values = opt.optimize()
    iters = int(opt.iterations())
    if iters >= lm.getMaxIterations():  # respect the iteration budget: no polish
        s, _ = stationarity(graph, values)
        return values, iters, s, 0
    values, s, steps = _polish(graph, values, trust)
    return values, iters, s, steps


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


def _marginal(graph, values):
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

    def pair_factors(self, loss):
        d = self.data
        return [
            self.pair_cls._from_data(
                _KEY, PairData(d.r[:, a : a + 1], d.rp[:, a : a + 1], d.V[:, a : a + 1], d.Vp[:, a : a + 1]), loss
            )
            for a in range(d.n)
        ]


def _solve(problem: _Problem, x0, robust, lm, min_pairs: int):
    """Returns (x, cost, iterations, converged, covariance, message, inliers, method)."""
    with _LinearSolver(lm, _cholesky_fails(_graph([problem.base]), x0)):
        return _solve_with(problem, x0, robust, lm, min_pairs)


def _solve_with(problem: _Problem, x0, robust, lm, min_pairs: int):
    # (the pose is solved around the centroids, where the same holds at low
    # noise: e.g. 1e-5 relative noise, LM stopping 5e-6 sd short)
    trust = _FAR_POLISH_TRUST if problem.pose or far_from_origin(problem.data) else 0.0
    mode = _robust_mode(robust)
    notes = []
    inliers = None
    if mode is None:
        graph = _graph([problem.base])
        values, iters, s, steps = _optimize(graph, x0, lm, trust)
        converged = True
        method = "gtsam-lm"
    elif isinstance(mode, GncTlsParams):
        total = [0]

        def solve(w, x):
            g = _graph([problem.base.with_weights(w)])
            vals, it, _, _ = _optimize(g, x, lm, trust)
            total[0] += it
            return problem.get(vals)

        x_ls = solve(np.ones(problem.data.n), x0)
        res = gnc_tls(solve, problem.distances, x_ls, problem.data.n, mode, min_pairs)
        graph = _graph([problem.base.with_weights(res.inliers.astype(float))])
        values, iters, s, steps = _optimize(graph, res.state, lm, trust)
        iters += total[0]
        converged = res.converged
        inliers = res.inliers
        notes.append(res.message)
        method = "gtsam-lm+gnc-tls"
    else:
        graph = _graph(problem.pair_factors(mode))
        values, iters, s, steps = _optimize(graph, x0, lm, trust)
        converged = True
        method = "gtsam-lm+robust"
        x = problem.get(values)
        inliers = problem.distances(x) <= chi2.ppf(_KERNEL_INLIER_PROBABILITY, 3)
        notes.append(
            f"robust kernel: {int(np.count_nonzero(~inliers))} of {problem.data.n} pairs beyond the "
            f"{_KERNEL_INLIER_PROBABILITY} chi-square(3) quantile reported as outliers"
        )
    # (for GNC, iters sums the inner solves and says nothing about the budget)
    hit_max = iters >= lm.getMaxIterations() and not isinstance(mode, GncTlsParams)
    notes.insert(0, f"LM: {iters} iterations{' (the maximum)' if hit_max else ''}, "
                    f"{steps} Gauss-Newton polish steps, remaining step {s:.2g} standard deviations")
    tol = max(STATIONARITY_TOL, roundoff_floor(problem, problem.get(values)))
    if not (s <= tol and np.isfinite(graph.error(values))):
        converged = False
        why = "the linearized system is indeterminate" if not np.isfinite(s) else (
            f"the Gauss-Newton step is {s:.3g} > {tol:.3g} standard deviations")
        notes.append(f"not stationary: {why}")
    cov, note = _marginal(graph, values)
    message = "; ".join(notes) + note
    if not converged:
        warnings.warn(f"{message}; the result may be inaccurate", ConvergenceWarning, stacklevel=3)
    return problem.get(values), graph.error(values), iters, converged, cov, message, inliers, method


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
        contaminated data may not be).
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
        If LM did not reach a stationary point, or GNC did not settle.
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
    rot, J, iters, conv, C, msg, inl, method = _solve(problem, gtsam.Rot3(R0), robust, lm, min_pairs=3)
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
    centroid + FNS start (:func:`centroid_pose`).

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
        R0, t0 = centroid_pose(centred.r.T, centred.rp.T, cov, cov_prime)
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
                                                    min_pairs=3)
    R, t, C = pose_from_centred(T.rotation().matrix(), np.asarray(T.translation()), C, c, cp)
    return PoseEstimate(R=R, t=t, cost=J, iterations=iters, converged=conv, method=method, covariance=C,
                        message=msg, inliers=inl)
