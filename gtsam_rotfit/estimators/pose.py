r"""Exact maximum-likelihood rigid motion r' = R r + t in numpy (no GTSAM).

The cost (eq. 7 with a translation, the true points eliminated as in eq. 18)

.. math:: J(R, t) = \frac12 \sum_a e_a^T W_a e_a, \quad e_a = r'_a - R r_a - t,
          \quad W_a = (V_0[r'_a] + R V_0[r_a] R^T)^{-1},

is quadratic in t for a fixed R, with minimizer

.. math:: t(R) = \Big(\sum_a W_a\Big)^{-1} \sum_a W_a (r'_a - R r_a).

The estimator minimizes the reduced cost J_red(R) = J(R, t(R)) over SO(3) by
a safeguarded Newton iteration with its exact gradient and exact Hessian, so
that its fixed point is the exact ML pose and it converges quadratically.
Everything runs on the pairs centred on their centroids (c, c'), where the
cost is the same function of R (the translation absorbs the shift:
t = t_c + c' - R c) and far-from-origin coordinates lose no digits.

Symbols (as in :mod:`.cost`; left perturbation R -> Exp(w) R,
t held fixed unless said otherwise):

==========  ===============================================================
s_a         R r_a
U_a         R V0[r_a] R^T
Sigma_a     V0[r'_a] + U_a
d_a, e_a    r'_a - s_a,  d_a - t
p_a         W_a e_a
v_a         s_a + U_a p_a
C_a         [v_a]x - U_a [p_a]x           (dp_a = W_a C_a w)
g           sum_a p_a x v_a               (dJ/dw at fixed t)
H_ww        sum_a C_a^T W_a C_a - sym(sum_a p_a v_a^T) + (sum_a p_a . v_a) I
            - sum_a [p_a]x^T U_a [p_a]x   (d2J/dw2 at fixed t)
H_tw        -sum_a W_a C_a                (d2J/dt dw)
H_tt        sum_a W_a                     (d2J/dt2)
==========  ===============================================================

Derivation (second order in w, K = [w]x): e = e_0 + [s]x w - K^2 s / 2,
Sigma = Sigma_0 + (K U - U K) + (K^2 U - 2 K U K + U K^2) / 2, and
(Sigma_0 + D)^-1 = W - W D W + W D W D W - ...; collecting the terms of
second order in w gives (1/2) w^T H_ww w with the terms above ((K U - U K) p
= (U [p]x - [U p]x) w, p^T K^2 x = w^T (p x^T - (p . x) I) w).

The derivation in full: ``docs/derivations.md``, section 10.

Reduced cost: dJ/dt = -sum_a p_a vanishes at t = t(R), so by the envelope
theorem the gradient of J_red is g evaluated at t(R); its Hessian is the
Schur complement H_ww - H_tw^T H_tt^-1 H_tw (differentiate
g(w, t(w)) with dt/dw = -H_tt^-1 H_tw).

Covariance: the Fisher information of (w, tau) (t -> t + tau) is
sum_a D_a^T W_a D_a with D_a = ([m_a]x, -I) and m_a = (r'_a - t + R r_a) / 2,
the midpoint estimate of the true R X_a (as :func:`.cost.fisher_left`
for the rotation); it is inverted by blocks and mapped to GTSAM's Pose3
tangent xi = (omega, v), T -> T Exp(xi), of the caller's frame:
omega = R^T w, v = R^T tau + [c]x omega (t = t_c + c' - R c).

References
----------
H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D rotation from
space data with inhomogeneous noise distributions", IPSJ (Okayama Univ.).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..core import linalg as la
from ..core.exceptions import ConvergenceWarning
from ..core.results import PoseEstimate
from ..core.rotation import expmap, skew
from ..core.validation import SINGULAR_RTOL, PairData, as_rotation_matrix, check_sides_not_collinear, validate_pairs
from .cost import INFO_RTOL
from .iteration import check_params
from .roundoff import STATIONARITY_TOL
from . import safeguarded_newton as newton_loop
from .svd import svd_rotation_matrix

__all__ = ["pose_ml"]

# At the round-off floor the Newton step stops shrinking before reaching
# ``tol``; it then counts as converged when it is below STATIONARITY_TOL
# standard deviations of the estimate (the criterion of the GTSAM fits).
_REUSE_STEP = newton_loop.CHORD_STEP  # full Newton steps while the last one exceeded it, then chord steps

_FULL = la.FULL_INDEX


class _SingularPair(ValueError):
    """V0[r'_a] + R V0[r_a] R^T is singular for some pair at this rotation."""


class _Workspace:
    """(rows, N) buffers reused by every evaluation of one solve.

    The kernels below write into these with ``out=``: one allocation per
    solve instead of a few dozen (N,)-sized temporaries per evaluation, whose
    page faults cost more than the arithmetic at N = 1e5 (thousands of minor
    faults for one ``core.linalg.inv`` there).
    The Hessian's buffers alias those of the weights, which are dead by then.
    """

    def __init__(self, n: int):
        self.buf = np.empty((45, n))
        b = self.buf
        self.s, self.U, self.W, self.e, self.p, self.v, self.m = b[0:3], b[3:9], b[9:15], b[15:18], b[18:21], \
            b[21:24], b[24:27]
        self.outer = b[27:33]  # x x^T in sym6 order
        # scratch of the weights (dead after an evaluation) ...
        self.Sigma, self.tmp, self.d = b[33:39], b[39:45], b[27:30]
        # ... and of the Hessian: C (9 rows) and P = W C (9 rows), over outer/Sigma/tmp
        self.C = b[27:36].reshape(3, 3, n)
        self.P = b[36:45].reshape(3, 3, n)


def _inverse_into(S: np.ndarray, W: np.ndarray, tmp: np.ndarray) -> None:
    """W = S^-1 per pair (:func:`..core.linalg.inv_into`); raises _SingularPair
    where S is not positive definite (a pivot not positive). The
    validation's condition-number test (:func:`_raise_if_singular`) is
    applied once, at the estimate, by the caller."""
    if not la.inv_into(S, W, tmp):
        _raise_if_singular(S)


def _raise_if_singular(S: np.ndarray) -> None:
    """The validation's condition-number test (det / (c2 tr) on the
    trace-scaled matrices, :func:`..core.linalg.relative_min_eigenvalue`)."""
    ok = la.relative_min_eigenvalue(S) > SINGULAR_RTOL
    if not ok.all():
        i = int(np.argmin(ok))
        raise _SingularPair(
            f"Expected V0[r'_a] + R V0[r_a] R^T to be positive definite, got a singular one at index {i} "
            "for the current rotation (both sides of that pair are singular along the same direction)"
        )


def _skew_times(x: np.ndarray, S: np.ndarray) -> np.ndarray:
    """sum_n [x_n]x S_n (3, 3), from the Gram matrix of x with S."""
    T = la.gram(x, S)[:, _FULL]  # T[c, k, j] = sum_n x_c S_kj
    return -np.einsum("ikc,ckj->ij", la.LEVI_CIVITA, T)


@dataclass(frozen=True)
class PoseTerms:
    """J_red and t(R) at a rotation; the per-pair terms (s, U, W, e, p) live
    in the workspace and are valid until its next evaluation."""

    J: float
    t: np.ndarray  # (3,) t(R), centred frame
    W_sum: np.ndarray  # (3, 3) H_tt = sum_a W_a


def pose_terms(data: PairData, R: np.ndarray, ws: _Workspace) -> PoseTerms:
    """J_red(R) = J(R, t(R)) (centred frame), filling ws.s, U, W, e, p."""
    la.apply(R, data.r, ws.s)
    la.apply(la.congruence_matrix(R), data.V, ws.U)
    np.add(data.Vp, ws.U, out=ws.Sigma)
    _inverse_into(ws.Sigma, ws.W, ws.tmp)
    np.subtract(data.rp, ws.s, out=ws.d)
    W_sum = ws.W.sum(axis=1)[_FULL]
    G = la.gram(ws.W, ws.d)  # G[k, j] = sum_a W_k d_j
    b = G[_FULL, np.arange(3)].sum(axis=1)  # sum_a W_a d_a
    t = np.linalg.solve(W_sum, b)  # t(R)
    np.subtract(ws.d, t[:, None], out=ws.e)
    la.matvec_into(ws.W, ws.e, ws.p, ws.tmp[0])
    J = 0.5 * la.dot(ws.p, ws.e)  # eq. (7) with t = t(R)
    return PoseTerms(J, t, W_sum)


def gradient(ws: _Workspace):
    """(g, G): the gradient sum_a p_a x v_a of J_red (left tangent) and
    G = sum_a p_a v_a^T, with ws.v = s + U p."""
    la.matvec_into(ws.U, ws.p, ws.v, ws.tmp[0])
    ws.v += ws.s
    G = la.gram(ws.p, ws.v)
    return np.array([G[1, 2] - G[2, 1], G[2, 0] - G[0, 2], G[0, 1] - G[1, 0]]), G


def hessian(terms: PoseTerms, ws: _Workspace, G: np.ndarray) -> np.ndarray:
    """The exact Hessian of J_red (left tangent): the Schur complement
    H_ww - H_tw^T H_tt^-1 H_tw of the module docstring. Needs ws.v
    (:func:`gradient` first)."""
    p, v, C, P = ws.p, ws.v, ws.C, ws.P
    U = ws.U
    tmp = P[0, 0]
    # C = [v]x - U [p]x; column j of U [p]x is U (p x e_j) = U_:j1 p_j2 - U_:j2 p_j1
    Ucol = [(U[0], U[3], U[4]), (U[3], U[1], U[5]), (U[4], U[5], U[2])]  # Ucol[k][i] = U_ik
    for j in range(3):
        j1, j2 = (j + 1) % 3, (j + 2) % 3
        for i in range(3):
            np.multiply(Ucol[j2][i], p[j1], out=C[i, j])
            np.multiply(Ucol[j1][i], p[j2], out=tmp)
            C[i, j] -= tmp
    C[0, 1] -= v[2]
    C[0, 2] += v[1]
    C[1, 0] += v[2]
    C[1, 2] -= v[0]
    C[2, 0] -= v[1]
    C[2, 1] += v[0]
    np.einsum("ikn,kjn->ijn", ws.W[_FULL], C, out=P)  # P = W C = dp/dw
    H = la.gram(C[0], P[0]) + la.gram(C[1], P[1]) + la.gram(C[2], P[2])  # sum C^T W C
    H -= 0.5 * (G + G.T)  # - sym(sum p v^T)
    H += np.trace(G) * np.eye(3)  # + (sum p . v) I
    H -= la.skew_congruence_sum(p, U, ws.outer)  # - sum [p]x^T U [p]x
    H_tw = -P.sum(axis=2)
    H -= H_tw.T @ np.linalg.solve(terms.W_sum, H_tw)  # Schur complement
    return 0.5 * (H + H.T)


def fisher(terms: PoseTerms, ws: _Workspace, m: np.ndarray) -> np.ndarray:
    """sum_a D_a^T W_a D_a, D_a = ([m_a]x, -I): the 6x6 information of the
    left increments (w, tau) (uses ws.outer as scratch)."""
    F = np.empty((6, 6))
    F[:3, :3] = la.skew_congruence_sum(m, ws.W, ws.outer)
    F_wt = _skew_times(m, ws.W)  # -[m]x^T W = [m]x W
    F[:3, 3:] = F_wt
    F[3:, :3] = F_wt.T
    F[3:, 3:] = terms.W_sum
    return F


def _reduced(F: np.ndarray) -> np.ndarray:
    S = F[:3, :3] - F[:3, 3:] @ np.linalg.solve(F[3:, 3:], F[3:, :3])
    return 0.5 * (S + S.T)


class _PoseNewton:
    """J_red(R) as a :class:`.safeguarded_newton.NewtonProblem`: state R, the
    terms in the workspace ``ws``, left increments R -> Exp(w) R.

    The step: the exact Hessian (the Gauss-Newton information where it is
    not positive definite), reused for a chord step after a small full step
    that contracted well; converged, without taking the step, when it is
    below ``tol`` or, for an exact Newton step that no longer shrinks, below
    STATIONARITY_TOL standard deviations (the round-off floor)."""

    def __init__(self, data: PairData, tol: float, ws: _Workspace):
        self.data, self.tol, self.ws = data, tol, ws
        self.reuse = False  # whether the previous Hessian serves this iterate (a chord step)
        self.prev = np.inf
        self.fresh = self.exact = False
        self.H_inv, self.sd = None, np.nan

    def evaluate(self, R):
        return pose_terms(self.data, R, self.ws)

    def retract(self, R, w):
        return expmap(w) @ R

    def step(self, R, terms) -> newton_loop.Step:
        ws = self.ws
        g, G = gradient(ws)
        self.fresh = fresh = not self.reuse
        if fresh:
            H = hessian(terms, ws, G)
            try:
                np.linalg.cholesky(H)
                self.exact = True
            except np.linalg.LinAlgError:  # far from the optimum: Gauss-Newton information
                H, self.exact = _reduced(fisher(terms, ws, ws.s)), False
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                try:
                    self.H_inv = np.linalg.inv(H)
                except np.linalg.LinAlgError:
                    raise np.linalg.LinAlgError("the Hessian is singular") from None
                self.sd = float(np.sqrt(np.trace(self.H_inv)))  # the rotation's standard deviation (rad)
        sd = self.sd
        w = -self.H_inv @ g
        if not (np.isfinite(w).all() and np.isfinite(sd)):
            raise np.linalg.LinAlgError("the Hessian is numerically singular")
        step = float(np.linalg.norm(w))
        if step < self.tol:
            return newton_loop.Step(w, step, True, 1.0, stop=True, info="")
        trusted = step < newton_loop.TRUST_FRACTION * sd
        # An exact Newton step from this very iterate that no longer shrinks
        # (quadratic convergence would at least halve it) is round-off.
        if fresh and self.exact and trusted and step > 0.5 * self.prev and step < STATIONARITY_TOL * sd:
            return newton_loop.Step(w, step, True, 1.0, stop=True,
                           info=f"at the round-off floor (remaining step {step:.2g} rad, {step / sd:.2g} sd)")
        return newton_loop.Step(w, step, trusted, newton_loop.step_cap(step))

    def accepted(self, st: newton_loop.Step, alpha: float) -> None:
        # the next iterate reuses H only after a small full step that
        # contracted well (the chord iteration then keeps Newton's pace)
        step = st.size
        self.reuse = alpha == 1.0 and self.exact and step <= _REUSE_STEP and step <= 0.1 * self.prev
        self.prev = step if alpha == 1.0 else np.inf


def _newton(data: PairData, R: np.ndarray, tol: float, max_iter: int, ws: _Workspace):
    """Safeguarded Newton (:func:`.safeguarded_newton.minimize`) on J_red
    from R. Returns (R, terms, iterations, converged, note), ws holding the
    terms at R.

    Converged means that the Newton step at the returned R, the distance to
    the stationary point predicted from the exact gradient, is below
    ``tol``: R is returned without that last step (it changes nothing
    measurable), which saves one evaluation."""
    out = newton_loop.minimize(_PoseNewton(data, tol, ws), R, tol=tol, max_iter=max_iter)
    return out.x, out.terms, out.iterations, out.converged, out.info if out.converged else out.reason


def centre_pose_data(data: PairData) -> tuple[PairData, np.ndarray, np.ndarray]:
    """The pairs in a well-conditioned frame for the pose problem.

    Returns (centred data, c, c') with u_a = r_a - c, u'_a = r'_a - c' and c,
    c' the plain centroids. The pose cost depends on the origin only through
    the parameterization: r' = R r + t is u' = R u + t_c with
    t_c = R c + t - c' (mapped back by pose_ml itself and by
    :func:`gtsam_rotfit.factors.fit.pose_from_centred`), and the covariances
    do not move. Shared by :func:`pose_ml` and ``fit_pose``. Far from the origin (georeferenced data, |c| ~ 1e5..1e7 m for a
    cloud of metres) the information in GTSAM's tangent (omega, v) has a
    condition number ~ (|c| / spread)^2, beyond what GTSAM's Cholesky
    accepts; around the centroid it is ~ spread^2 in the units of the
    points. Subtracting c costs at most eps/2 |u_a| per coordinate, below the
    eps/2 |r_a| with which r_a itself is stored.
    """
    c = data.r.mean(axis=1, keepdims=True)
    cp = data.rp.mean(axis=1, keepdims=True)
    return PairData(data.r - c, data.rp - cp, data.V, data.Vp), c[:, 0], cp[:, 0]


def _initial_rotation(centred: PairData, initial):
    if initial is None or (isinstance(initial, str) and initial == "svd"):
        return _svd_start(centred), "svd"
    if isinstance(initial, str):
        if initial == "fns":
            return _fns_start(centred), "fns on centred points"
        raise ValueError(f"Expected `initial` to be None, 'svd', 'fns', a rotation or a pose, got {initial!r}")
    if hasattr(initial, "rotation") and callable(initial.rotation):  # gtsam.Pose3
        initial = initial.rotation()
    elif np.shape(initial) == (4, 4):
        initial = np.asarray(initial, dtype=float)[:3, :3]
    return as_rotation_matrix(initial, "initial"), "given"


def _svd_start(centred: PairData) -> np.ndarray:
    """The SVD estimate on the centred points (eq. 51-53)."""
    return svd_rotation_matrix(centred.r, centred.rp)


def _fns_start(centred: PairData) -> np.ndarray:
    """The paper's shortcut (FNS on the centred points) as a start."""
    from .fns import fns_from_data

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # a start only
        return np.array(fns_from_data(centred).R)


def _covariance(terms: PoseTerms, ws: _Workspace, R: np.ndarray, c: np.ndarray):
    """6x6 covariance in GTSAM's Pose3 tangent (omega, v) of the caller's
    frame from the Fisher information at the estimate (ws holding its
    terms); (None, note) when the rotation block is numerically singular."""
    m = ws.m
    np.multiply(ws.e, 0.5, out=m)
    m += ws.s  # (r' - t + R r) / 2 = s + e / 2, the midpoint estimate of R X_a
    F = fisher(terms, ws, m)
    if not np.isfinite(F).all():
        return None, "the information matrix is not finite; no covariance"
    F_tt_inv = np.linalg.inv(F[3:, 3:])
    G = F_tt_inv @ F[3:, :3]  # F_tt^-1 F_tw
    S = F[:3, :3] - F[:3, 3:] @ G  # information of w with the translation eliminated
    w_S, U_S = np.linalg.eigh(0.5 * (S + S.T))
    if not (w_S[0] > INFO_RTOL * w_S[-1]):
        return None, (
            f"the information matrix is numerically singular (eigenvalue ratio {max(w_S[0], 0.0) / w_S[-1]:.2g}): "
            f"the rotation about the axis {np.array2string(R.T @ U_S[:, 0], precision=6)} (body frame) is not "
            "determined in floating point; no covariance"
        )
    C_ww = (U_S / w_S) @ U_S.T
    C_tw = -G @ C_ww
    C_tt = F_tt_inv + G @ C_ww @ G.T
    cov = np.block([[C_ww, C_tw.T], [C_tw, C_tt]])
    A = np.zeros((6, 6))  # (w, tau) -> (omega, v): omega = R^T w, v = R^T tau + [c]x omega
    A[:3, :3] = R.T
    A[3:, 3:] = R.T
    A[3:, :3] = skew(c) @ R.T
    cov = A @ cov @ A.T
    return 0.5 * (cov + cov.T), ""


def pose_ml(r, r_prime, cov, cov_prime, *, initial=None, tol: float = 1e-10, max_iter: int = 100) -> PoseEstimate:
    r"""Maximum-likelihood rigid motion r' = R r + t under inhomogeneous
    anisotropic noise, in numpy.

    Minimizes

    .. math:: J = \frac12 \sum_a e_a^T (V_0[r'_a] + R V_0[r_a] R^T)^{-1} e_a, \qquad e_a = r'_a - R r_a - t,

    jointly in R and t (the same cost as :func:`~gtsam_rotfit.fit_pose`), by
    Newton's method on SO(3) with the translation eliminated in closed form.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3), or (B, N, 3) for B problems at once (a PoseBatch)
        Points before and after the motion, N >= 3, not all on one line.
    cov, cov_prime : array-like, shape (N, 3, 3), (B, N, 3, 3) or (3, 3)
        Covariances of r and r' (absolute units; one side may be zero).
    initial : None, 'svd', 'fns', rotation or pose, optional
        Start of the rotation. Default (None, 'svd'): the SVD estimate on the
        centred points. 'fns': FNS on the centred points (the paper's
        shortcut). A (3, 3) matrix, gtsam.Rot3, quaternion (w, x, y, z),
        4x4 matrix or gtsam.Pose3: its rotation (the translation is
        eliminated, so a given one is not needed).
    tol : float
        Stop when the Newton step is below ``tol`` radians (default 1e-10),
        or, at the round-off floor, below 1e-6 standard deviations.
    max_iter : int
        Maximum Newton iterations (default 100).

    Returns
    -------
    PoseEstimate
        ``method`` ``"pose-ml"``; ``covariance`` the 6x6 covariance in GTSAM's
        Pose3 tangent (omega, v), T_hat = T Exp(xi), from the Fisher
        information at the estimate (None, with ``converged=False``, if it is
        numerically singular).

    Raises
    ------
    ValueError
        Bad input (as :func:`~gtsam_rotfit.fns`), or a pair whose summed
        covariance becomes singular at the estimate.
    DegenerateGeometryError
        All points of one side on one line (any line: the motion is then
        unobservable).

    Warns
    -----
    ConvergenceWarning
        If the iteration did not reach a stationary point.
    """
    check_params(tol, max_iter)
    if np.ndim(r) == 3:  # B problems at once: a PoseBatch (estimators.pose_batch)
        from .pose_batch import pose_ml_batch
        return pose_ml_batch(r, r_prime, cov, cov_prime, initial=initial, tol=tol, max_iter=max_iter,
                             single=pose_ml_from_data)
    return pose_ml_from_data(validate_pairs(r, r_prime, cov, cov_prime, check_geometry=False), initial, tol, max_iter,
                             check_geometry=True)


def pose_ml_from_data(data: PairData, initial, tol: float, max_iter: int, check_geometry: bool = False):
    """:func:`pose_ml` on validated pairs (its collinearity test with ``check_geometry``)."""
    centred, c, cp = centre_pose_data(data)
    if check_geometry:
        check_sides_not_collinear(centred.r, centred.rp, centred=True)
    R0, how = _initial_rotation(centred, initial)
    try:
        return _solve(centred, c, cp, R0, how, tol, max_iter)
    except _SingularPair as exc:
        raise ValueError(str(exc)) from None


def solve_centred(centred: PairData, *, tol: float = 1e-10, max_iter: int = 100):
    """The exact ML pose of validated pairs already centred on their
    centroids (the collinearity check done): (R, t_c, converged) with
    r'_a - c' = R (r_a - c) + t_c. For :func:`gtsam_rotfit.fit_pose`'s start:
    the condition-number test of the summed covariances at the estimate is
    left to the factor, whose whitening
    (:func:`gtsam_rotfit.factors.whitening.cholesky_inverse`) tests every
    Sigma_a at that same rotation when GTSAM linearizes there. Raises
    ValueError where a pair's summed covariance is singular during the
    iteration."""
    try:
        est = _solve(centred, np.zeros(3), np.zeros(3), _svd_start(centred), "svd", tol, max_iter, covariance=False)
    except _SingularPair as exc:
        raise ValueError(str(exc)) from None
    return np.array(est.R), np.array(est.t), est.converged


def _solve(centred, c, cp, R0, how, tol, max_iter, covariance: bool = True) -> PoseEstimate:
    ws = _Workspace(centred.n)
    R, terms, iters, converged, why = _newton(centred, R0, tol, max_iter, ws)
    notes = [f"Newton from {how}: {'converged' if converged else 'did not converge'} in {iters} iterations"
             + (f" ({why})" if why else "")]
    if not converged and how != "fns on centred points":
        # second start from the paper's shortcut; the lower cost is kept
        R2, terms2, it2, conv2, why2 = _newton(centred, _fns_start(centred), tol, max_iter, ws)
        iters += it2
        notes.append(f"second start from fns on centred points: {'converged' if conv2 else 'did not converge'} "
                     f"in {it2} iterations" + (f" ({why2})" if why2 else ""))
        if conv2 and terms2.J <= terms.J * (1.0 + 1e-12):
            R, terms, converged = R2, terms2, True
        else:
            terms = pose_terms(centred, R, ws)  # ws back at the first result
    if covariance:  # at the estimate (solve_centred leaves this test to fit_pose's factor)
        _raise_if_singular(centred.Vp + la.apply(la.congruence_matrix(R), centred.V, np.empty(centred.V.shape)))
    cov, note = _covariance(terms, ws, R, c) if covariance else (None, "")
    if note:
        notes.append(note)
        converged = False
    message = "; ".join(notes)
    if not converged:
        warnings.warn(f"{message}; the result may be inaccurate", ConvergenceWarning, stacklevel=3)
    t = terms.t + cp - R @ c  # t = t_c + c' - R c
    return PoseEstimate(R=R, t=t, cost=terms.J, iterations=iters, converged=converged, method="pose-ml",
                        covariance=cov, message=message)
