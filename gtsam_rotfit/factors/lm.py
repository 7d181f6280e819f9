"""GTSAM Levenberg-Marquardt as the fits of :mod:`gtsam_rotfit.factors.fit`
use it (steps 4-6 of their pipeline): default settings, the Gauss-Newton
polish down to the round-off floor of the data, the stationarity measure,
GTSAM's linear solves with a QR fallback, and the marginal covariance.
"""

from __future__ import annotations

import gtsam
import numpy as np

from ..core import linalg as la
from ..core.validation import PairData
from ..estimators.cost import far_from_origin

__all__ = ["default_lm_params", "roundoff_floor", "stationarity", "STATIONARITY_TOL"]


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
    gfg = graph.linearize(values)
    try:
        delta = _gaussian_optimize(gfg)
    except RuntimeError:  # indeterminate system: no step, not stationary
        return float("inf"), None
    g0 = gfg.gradientAtZero()
    return float(np.sqrt(max(-g0.dot(delta), 0.0))) + 0.0, delta  # + 0.0: no "-0"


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


def _roundoff_floor(data, R, t, weights):
    eps = np.finfo(float).eps
    R = np.asarray(R, dtype=float)
    r, rp = data.r.T, data.rp.T
    S = la.from_sym6(data.Vp) + np.einsum("ij,njk,lk->nil", R, la.from_sym6(data.V), R)
    s = r @ R.T
    e = rp - s if t is None else rp - s - np.asarray(t, dtype=float)
    Si = np.linalg.inv(S)
    p = np.einsum("nij,nj->ni", Si, e)
    lam_max = np.linalg.eigvalsh(S)[:, -1]
    nrm = np.linalg.norm
    t_size = 0.0 if t is None else float(nrm(t))
    c = eps * (nrm(r, axis=1) + nrm(rp, axis=1) + t_size + lam_max * nrm(p, axis=1))
    w = np.ones(data.n) if weights is None else np.asarray(weights, dtype=float)
    K = np.zeros((data.n, 3, 3))  # [R r_a]x = -d(R r_a)/dw for a left increment w (the sign does not matter)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -s[:, 2], s[:, 1], -s[:, 0]
    K -= np.swapaxes(K, 1, 2)
    D = K if t is None else np.concatenate([K, np.broadcast_to(-np.eye(3), K.shape)], axis=2)
    SiD = np.einsum("nij,njk->nik", Si, D)
    H = np.einsum("n,nji,njk->ik", w, D, SiD)
    G = np.einsum("n,nji,njk->ik", w**2 * c**2 / 3.0, SiD, SiD)
    floor = float(np.sqrt(max(np.trace(np.linalg.solve(H, G)), 0.0)))
    return floor, float(np.sum(w * nrm(p, axis=1) * c))


def _polish(graph, values, floor_of, trust: float = 0.0):
    """Gauss-Newton steps from the LM result while they do not raise the
    error beyond its round-off (steps below ``trust`` standard deviations are
    taken regardless), until the step is below _POLISH_TOL or the round-off
    floor. Returns (values, s, steps, floor)."""
    s, delta = stationarity(graph, values)
    floor, J_slack = floor_of(values)
    steps = 0
    while np.isfinite(s) and s > max(_POLISH_TOL, _FLOOR_FACTOR * floor) and steps < _MAX_POLISH:
        cand = values.retract(delta)
        J0, J1 = graph.error(values), graph.error(cand)
        # accept a decrease, or a change within the round-off of J (at least
        # a few ulps of each of its positive terms), or a step below `trust`
        if not (J1 <= J0 + max(_FLOOR_FACTOR * J_slack, 1e-13 * abs(J0)) or s <= trust):
            break
        values, steps = cand, steps + 1
        s, delta = stationarity(graph, values)
        floor, J_slack = floor_of(values)
    return values, s, steps, floor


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


def _optimize(graph, initial_value, lm, floor_of, trust: float = 0.0):
    opt = gtsam.LevenbergMarquardtOptimizer(graph, _values(initial_value), lm)
    values = opt.optimize()
    iters = int(opt.iterations())
    if iters >= lm.getMaxIterations():  # respect the iteration budget: no polish
        s, _ = stationarity(graph, values)
        return values, iters, s, 0, floor_of(values)[0]
    values, s, steps, floor = _polish(graph, values, floor_of, trust)
    return values, iters, s, steps, floor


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


