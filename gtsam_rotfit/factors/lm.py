"""GTSAM Levenberg-Marquardt as the fits of :mod:`gtsam_rotfit.factors.fit`
use it (steps 4-6 of their pipeline): default settings, the Gauss-Newton
polish down to the round-off floor of the data, the stationarity measure,
GTSAM's linear solves with a QR fallback, and the marginal covariance.
"""

from __future__ import annotations

import gtsam
import numpy as np

from ..estimators.roundoff import FLOOR_FACTOR, STATIONARITY_TOL, roundoff_floor

# The interface of the fits (factors.fit, factors.fit_similarity): the key of
# their one state, LM's settings and its run (LM, optimize), the graph, the
# stationarity measure and criterion, and the marginal covariance.
__all__ = ["KEY", "LM", "POLISH_TOL", "FAR_POLISH_TRUST", "STATIONARITY_TOL", "default_lm_params", "lm_params",
           "graph_of", "optimize", "stationarity", "roundoff_floor", "linear_error", "marginal_covariance"]


def linear_error(gfg, values) -> float:
    """The graph error at ``values``, the linearization point of ``gfg``:
    0.5 |b|^2 of the linear graph at zero (equal to the nonlinear error for
    unit noise models: the residuals are whitened by the factors), without
    another evaluation."""
    return float(gfg.error(values.zeroVectors()))


# Polish until the step is below this (it then changes nothing measurable),
# or below the round-off floor, whichever is larger.
POLISH_TOL = 1e-10
_MAX_POLISH = 20  # plain LS needs 1-2; IRLS (robust kernels) converges only linearly
KEY = gtsam.symbol("x", 0)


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


def lm_params(params):
    """``params``, or :func:`default_lm_params` when it is None (validated)."""
    if params is None:
        return default_lm_params()
    if not isinstance(params, gtsam.LevenbergMarquardtParams):
        raise TypeError(f"Expected `params` to be None or a gtsam.LevenbergMarquardtParams, got {type(params).__name__}")
    return params


def graph_of(factors) -> gtsam.NonlinearFactorGraph:
    """A graph of ``factors``."""
    g = gtsam.NonlinearFactorGraph()
    for f in factors:
        g.add(f)
    return g


def _values(value) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(KEY, value)
    return v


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


def _linear_error_is_exact(graph) -> bool:
    """Whether :func:`linear_error` equals the graph's error: every factor has
    a Gaussian noise model (whitening is then exact in the linearization); a
    robust kernel's linearization is reweighted, its error is not."""
    for i in range(graph.size()):
        f = graph.at(i)
        model = f.noiseModel() if hasattr(f, "noiseModel") else None
        if model is None or isinstance(model, gtsam.noiseModel.Robust):
            return False
    return True


def _covariance_of(gfg):
    """The marginal covariance of the one key from a linearization at the
    estimate, or None where the information is numerically singular.

    H^-1 with H = A^T A (what gtsam.Marginals computes for a graph of one
    variable, to round-off) where H's eigenvalue ratio is above
    _HESSIAN_RTOL: its smallest eigenvalue then keeps ~8 digits (H carries
    errors ~eps |H|). Below, H has lost the small singular values' digits
    (a rank-deficient A gives eigenvalues ~eps |H|, of either sign), and the
    SVD of the Jacobian A itself decides: (V diag(sigma^-2) V^T) where
    sigma_min / sigma_max > _JACOBIAN_RTOL, else None."""
    H, _ = gfg.hessian()
    w, U = np.linalg.eigh(H)
    if np.isfinite(w).all() and w[0] > _HESSIAN_RTOL * w[-1]:
        C = (U / w) @ U.T
        return 0.5 * (C + C.T)
    A, _ = gfg.jacobian()
    if not np.isfinite(A).all():
        return None
    _, sv, Vt = np.linalg.svd(A, full_matrices=False)
    if not (sv.size == A.shape[1] and sv[-1] > _JACOBIAN_RTOL * sv[0]):
        return None
    C = (Vt.T / sv**2) @ Vt
    return 0.5 * (C + C.T)


# _covariance_of inverts H = A^T A directly above this eigenvalue ratio
_HESSIAN_RTOL = 1e-8


def _polish(graph, values, floor_of, trust: float = 0.0):
    """Gauss-Newton steps from the LM result while they do not raise the
    error beyond its round-off (steps below ``trust`` standard deviations are
    taken regardless), until the step is below POLISH_TOL or the round-off
    floor (evaluated once, at the LM result). Returns (values, s, steps,
    floor, gfg), gfg the linearization at the returned values."""
    s, delta, gfg = _stationarity(graph, values)
    floor, J_slack = floor_of(values)
    steps = 0
    # Gaussian noise models: J from the linearizations, which the next step
    # needs if the candidate is accepted (one evaluation of the factors per
    # step, not two); robust kernels: J from the graph (its linearization is
    # reweighted)
    exact = _linear_error_is_exact(graph)
    J0 = linear_error(gfg, values) if exact else None
    while np.isfinite(s) and s > max(POLISH_TOL, FLOOR_FACTOR * floor) and steps < _MAX_POLISH:
        cand = values.retract(delta)
        lin = None
        if exact:
            try:
                lin = _stationarity(graph, cand)
            except (RuntimeError, ValueError, ArithmeticError):
                lin = None  # (e.g. a non-finite Jacobian there) judged by its error alone, as below
        J0 = graph.error(values) if J0 is None else J0  # (the accepted candidate's J from the last step)
        J1 = linear_error(lin[2], cand) if lin is not None else graph.error(cand)
        # accept a decrease, or a change within the round-off of J (at least
        # a few ulps of each of its positive terms), or a step below `trust`
        if not (J1 <= J0 + max(FLOOR_FACTOR * J_slack, 1e-13 * abs(J0)) or s <= trust):
            break
        values, steps, J0 = cand, steps + 1, J1
        s, delta, gfg = lin if lin is not None else _stationarity(graph, values)
        # (the floor is not re-evaluated: the polish moves LM's converged
        # result by a tiny fraction of a standard deviation, which changes
        # the floor by as little, relatively)
    return values, s, steps, floor, gfg


# For points far from the origin the error J cannot resolve a Gauss-Newton
# step of s standard deviations (its decrease s^2 / 2) below
# ~sqrt(2 |z| |dz|), with |dz| the whitened round-off of the residuals
# (estimators.roundoff.residual_roundoff_bound; e.g. 3e7 m from the origin with 0.6 m noise: ~1e-3 sd),
# so the polish would stop at the LM result. Below this many standard
# deviations the step is taken without that test: the quadratic model is
# exact there to ~1e-3 of the relative noise, and nothing measurable can get
# worse. Used for rotations far from the origin and for the centred pose
# (where low noise shows the same); elsewhere the polish is unchanged.
FAR_POLISH_TRUST = 1e-3


class LM:
    """GTSAM's Levenberg-Marquardt for one fit: its parameters, with the
    multifrontal QR solver for the LM runs where GTSAM's Cholesky rejects the
    linearized system at the fit's start (see _gaussian_optimize). That
    check takes a linearization; it is done at the first LM run, so a fit
    that LM only verifies needs none."""

    def __init__(self, params: gtsam.LevenbergMarquardtParams, graph, x0):
        self.params = params
        self._graph, self._x0 = graph, x0
        self._qr = None

    def run(self, graph, x):
        """LM from ``x``: (values, iterations)."""
        if self._qr is None:
            self._qr = _cholesky_fails(self._graph, self._x0)
        with _LinearSolver(self.params, self._qr):
            opt = gtsam.LevenbergMarquardtOptimizer(graph, _values(x), self.params)
            values = opt.optimize()
            return values, int(opt.iterations())


def optimize(graph, initial_value, lm: LM, floor_of, trust: float = 0.0, at_optimum: bool = False):
    """LM (and the polish) from ``initial_value``. Returns (values,
    iterations, s, polish steps, floor, gfg), gfg a linearization at the
    returned values (None when LM used its whole budget).

    With ``at_optimum`` (the start is an ML estimate already: fns, pose_ml,
    or an LM result of the same graph) LM only verifies it: one
    linearization there, and when its Gauss-Newton step is below
    STATIONARITY_TOL or the round-off floor, the start is the result with 0
    iterations; otherwise LM runs from it as from any start."""
    if at_optimum:
        values = _values(initial_value)
        s, _, gfg = _stationarity(graph, values)
        # (the round-off floor only matters above STATIONARITY_TOL: not
        # evaluated below it, and reported as 0 there)
        floor = 0.0 if s <= STATIONARITY_TOL else floor_of(values)[0]
        if s <= max(STATIONARITY_TOL, FLOOR_FACTOR * floor):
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


def marginal_covariance(graph, values, gfg=None):
    """The marginal covariance of the key at ``values`` and a note, from
    ``gfg`` (a linearization at ``values``; one is made when not given) by
    :func:`_covariance_of`. (gtsam.Marginals is not asked: for one key it is
    H^-1 by Cholesky, which succeeds on a rank-deficient H whose round-off
    eigenvalues came out positive, and returns that noise inverted.)"""
    if gfg is None:
        try:
            gfg = graph.linearize(values)
        except RuntimeError as exc:
            return None, f"; no covariance: {_gtsam_failure(exc)}"
    C = _covariance_of(gfg)
    if C is None:
        return None, ("; no covariance: the information matrix is numerically singular (the Jacobian's "
                      f"smallest singular value is at most {_JACOBIAN_RTOL:g} of its largest)")
    return C, ""


