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

Symbols (as in :mod:`gtsam_rotfit._cost`; left perturbation R -> Exp(w) R,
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

Reduced cost: dJ/dt = -sum_a p_a vanishes at t = t(R), so by the envelope
theorem the gradient of J_red is g evaluated at t(R); its Hessian is the
Schur complement H_ww - H_tw^T H_tt^-1 H_tw (differentiate
g(w, t(w)) with dt/dw = -H_tt^-1 H_tw).

Covariance: the Fisher information of (w, tau) (t -> t + tau) is
sum_a D_a^T W_a D_a with D_a = ([m_a]x, -I) and m_a = (r'_a - t + R r_a) / 2,
the midpoint estimate of the true R X_a (as :func:`gtsam_rotfit._cost.fisher_left`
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

from . import _linalg as la
from ._cost import INFO_RTOL
from ._fns import _check_params
from ._rotation import expmap, skew
from ._validation import SINGULAR_RTOL, PairData, as_rotation_matrix, check_sides_not_collinear, validate_pairs
from .exceptions import ConvergenceWarning
from .pose_estimate import PoseEstimate

__all__ = ["pose_ml"]

# Longest rotation tried in one step (rad), well inside the injectivity
# radius pi of Exp (see _newton._MAX_STEP for the failure this prevents).
_MAX_STEP = np.pi / 4
# Below this fraction of the rotation's standard deviation sqrt(tr H^-1) the
# quadratic model is exact to ~1e-3 relative while the decrease it predicts
# (< 1e-6 / 2) is below the round-off of J: the full step is taken without
# asking J to decrease (as _newton._TRUST_FRACTION).
_TRUST_FRACTION = 1e-3
# At the round-off floor the Newton step stops shrinking before reaching
# ``tol``; it then counts as converged when it is below this many standard
# deviations of the estimate (fit.STATIONARITY_TOL, the criterion of the
# GTSAM fits): far below any statistical meaning.
_FLOOR_SD = 1e-6
# Full-Newton phase: the exact Hessian is recomputed while the last step
# exceeded this (rad). Below it the Hessian of the previous iterate is reused
# (a chord step): H changes by O(|w|) relative per step of w (the geometry
# varies on the scale of a radian), so the chord iteration contracts by
# ~|w| < 1e-3 per step -- as fast as Newton's quadratic rate there, at half
# the cost of an iteration.
_REUSE_STEP = 1e-3

_FULL = la._FULL


# OpenBLAS runs a matrix product on several threads once m n k exceeds
# 65536 x 4 (and a dot product beyond 10000 elements); on a shared machine
# waking those threads costs more than the product (measured: pose_ml at
# N = 1e4 took 32 ms with 2 BLAS threads instead of 5 ms with one, all of it
# in one 3N-element dot product). The products over the N pairs therefore
# run in column blocks below that size: single-threaded, in cache, and the
# same result to round-off.
_BLAS_MNK = 200_000


def _apply(K: np.ndarray, S: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = K S for a small K (k, m) and a stack S (m, N), blockwise."""
    b = max(256, _BLAS_MNK // (K.shape[0] * K.shape[1]))
    for i in range(0, S.shape[1], b):
        np.matmul(K, S[:, i:i + b], out=out[:, i:i + b])
    return out


def _gram(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """sum_a A[:, a] B[:, a]^T = A B^T for stacks A (k, N), B (m, N), blockwise."""
    n = A.shape[1]
    b = max(256, _BLAS_MNK // (A.shape[0] * B.shape[0]))
    if n <= b:
        return A @ B.T
    G = A[:, :b] @ B[:, :b].T
    for i in range(b, n, b):
        G += A[:, i:i + b] @ B[:, i:i + b].T
    return G


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """sum of a * b over all entries (no threaded BLAS dot)."""
    return float(np.einsum("i,i->", a.ravel(), b.ravel()))
# Levi-Civita symbol: ([x]x)_ij = -eps_ijk x_k
_EPS = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_i, _j, _k], _EPS[_j, _i, _k] = 1.0, -1.0
_OUTER6 = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # sym6 order of x x^T


class _SingularPair(ValueError):
    """V0[r'_a] + R V0[r_a] R^T is singular for some pair at this rotation."""


class _Workspace:
    """(rows, N) buffers reused by every evaluation of one solve.

    The kernels below write into these with ``out=``: one allocation per
    solve instead of a few dozen (N,)-sized temporaries per evaluation, whose
    page faults cost more than the arithmetic at N = 1e5 (measured: 3000
    minor faults and 4 ms of system time for one ``_linalg.inv`` at 1e5).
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
    """W = S^-1 for each symmetric positive definite 3x3 (sym6 layout) from
    its LDL^T factors (as _linalg.inv, accurate to ~eps cond), written into W
    with ``tmp`` (6, N) as scratch; raises _SingularPair where S is not
    positive definite (a pivot not positive). The validation's
    condition-number test (:func:`_raise_if_singular`) is applied once, at
    the estimate, by the caller."""
    xx, yy, zz, xy, xz, yz = S
    l21, l31, d2, t, l32, d3 = tmp
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        np.divide(xy, xx, out=l21)
        np.divide(xz, xx, out=l31)
        np.multiply(l21, xy, out=d2)
        np.subtract(yy, d2, out=d2)
        np.multiply(l31, xy, out=t)
        np.subtract(yz, t, out=t)  # l32 d2
        np.divide(t, d2, out=l32)
        np.multiply(l31, xz, out=d3)
        np.subtract(zz, d3, out=d3)
        W0, W1, W2, W3, W4, W5 = W
        np.multiply(l32, t, out=W0)
        d3 -= W0
        # positive definite iff all pivots are positive (NaN: a zero pivot above)
        if not (min(xx.min(), d2.min(), d3.min()) > 0.0):
            _raise_if_singular(S)
        # L^-1 = [[1, 0, 0], [-l21, 1, 0], [a, -l32, 1]], S^-1 = sum_k m_k m_k^T / d_k
        a = l31
        np.multiply(l21, l32, out=W0)
        np.subtract(W0, l31, out=a)  # a = l21 l32 - l31
        np.divide(1.0, xx, out=W0)  # i1
        np.divide(1.0, d2, out=d2)  # i2
        np.divide(1.0, d3, out=W2)  # i3 = W_zz
        np.multiply(a, W2, out=W4)  # a i3 = W_xz
        np.multiply(l32, W2, out=t)  # l32 i3
        np.negative(t, out=W5)  # W_yz
        np.multiply(l32, t, out=W1)
        W1 += d2  # W_yy = i2 + l32^2 i3
        np.multiply(a, W4, out=d3)
        W0 += d3
        np.multiply(l21, d2, out=d3)  # l21 i2
        np.multiply(a, t, out=W3)
        W3 += d3
        np.negative(W3, out=W3)  # W_xy = -l21 i2 - a l32 i3
        d3 *= l21
        W0 += d3  # W_xx = i1 + l21^2 i2 + a^2 i3


def _raise_if_singular(S: np.ndarray) -> None:
    """The validation's scaled test (the unscaled product above under- or
    overflows beyond entries of ~1e-100 or ~1e100)."""
    ok = la.relative_min_eigenvalue(S) > SINGULAR_RTOL
    if not ok.all():
        i = int(np.argmin(ok))
        raise _SingularPair(
            f"Expected V0[r'_a] + R V0[r_a] R^T to be positive definite, got a singular one at index {i} "
            "for the current rotation (both sides of that pair are singular along the same direction)"
        )


def _matvec_into(S: np.ndarray, x: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    """out = S x per point (S sym6, x (3, N)); tmp one (N,) row."""
    xx, yy, zz, xy, xz, yz = S
    for row, (a, b, c) in zip(out, ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))):
        np.multiply(a, x[0], out=row)
        np.multiply(b, x[1], out=tmp)
        row += tmp
        np.multiply(c, x[2], out=tmp)
        row += tmp


def _outer_sum(x: np.ndarray, S: np.ndarray, ws: _Workspace) -> np.ndarray:
    """T[c, d, a, b] = sum_n x_c x_d S_ab (3, 3, 3, 3) by one matrix product
    of the six products x_c x_d with the six components of S."""
    o = ws.outer
    for k, (i, j) in enumerate(_OUTER6):
        np.multiply(x[i], x[j], out=o[k])
    G = _gram(o, S)  # (6, 6)
    return G[_FULL][:, :, _FULL]


def _skew_congruence(x: np.ndarray, S: np.ndarray, ws: _Workspace) -> np.ndarray:
    """sum_n [x_n]x^T S_n [x_n]x (3, 3); ([x]x)_ai = -eps_aic x_c."""
    return np.einsum("aic,bjd,cdab->ij", _EPS, _EPS, _outer_sum(x, S, ws))


def _skew_times(x: np.ndarray, S: np.ndarray) -> np.ndarray:
    """sum_n [x_n]x S_n (3, 3), by one matrix product."""
    T = _gram(x, S)[:, _FULL]  # T[c, k, j] = sum_n x_c S_kj
    return -np.einsum("ikc,ckj->ij", _EPS, T)


@dataclass(frozen=True)
class PoseTerms:
    """J_red and t(R) at a rotation; the per-pair terms (s, U, W, e, p) live
    in the workspace and are valid until its next evaluation."""

    J: float
    t: np.ndarray  # (3,) t(R), centred frame
    W_sum: np.ndarray  # (3, 3) H_tt = sum_a W_a


def pose_terms(data: PairData, R: np.ndarray, ws: _Workspace) -> PoseTerms:
    """J_red(R) = J(R, t(R)) (centred frame), filling ws.s, U, W, e, p."""
    _apply(R, data.r, ws.s)
    _apply(la.congruence_matrix(R), data.V, ws.U)
    np.add(data.Vp, ws.U, out=ws.Sigma)
    _inverse_into(ws.Sigma, ws.W, ws.tmp)
    np.subtract(data.rp, ws.s, out=ws.d)
    W_sum = ws.W.sum(axis=1)[_FULL]
    G = _gram(ws.W, ws.d)  # G[k, j] = sum_a W_k d_j
    b = G[_FULL, np.arange(3)].sum(axis=1)  # sum_a W_a d_a
    t = np.linalg.solve(W_sum, b)  # t(R)
    np.subtract(ws.d, t[:, None], out=ws.e)
    _matvec_into(ws.W, ws.e, ws.p, ws.tmp[0])
    J = 0.5 * _dot(ws.p, ws.e)  # eq. (7) with t = t(R)
    return PoseTerms(J, t, W_sum)


def gradient(ws: _Workspace):
    """(g, G): the gradient sum_a p_a x v_a of J_red (left tangent) and
    G = sum_a p_a v_a^T, with ws.v = s + U p."""
    _matvec_into(ws.U, ws.p, ws.v, ws.tmp[0])
    ws.v += ws.s
    G = _gram(ws.p, ws.v)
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
    H = _gram(C[0], P[0]) + _gram(C[1], P[1]) + _gram(C[2], P[2])  # sum C^T W C
    H -= 0.5 * (G + G.T)  # - sym(sum p v^T)
    H += np.trace(G) * np.eye(3)  # + (sum p . v) I
    H -= _skew_congruence(p, U, ws)  # - sum [p]x^T U [p]x
    H_tw = -P.sum(axis=2)
    H -= H_tw.T @ np.linalg.solve(terms.W_sum, H_tw)  # Schur complement
    return 0.5 * (H + H.T)


def fisher(terms: PoseTerms, ws: _Workspace, m: np.ndarray) -> np.ndarray:
    """sum_a D_a^T W_a D_a, D_a = ([m_a]x, -I): the 6x6 information of the
    left increments (w, tau) (uses ws.outer as scratch)."""
    F = np.empty((6, 6))
    F[:3, :3] = _skew_congruence(m, ws.W, ws)
    F_wt = _skew_times(m, ws.W)  # -[m]x^T W = [m]x W
    F[:3, 3:] = F_wt
    F[3:, :3] = F_wt.T
    F[3:, 3:] = terms.W_sum
    return F


def _reduced(F: np.ndarray) -> np.ndarray:
    S = F[:3, :3] - F[:3, 3:] @ np.linalg.solve(F[3:, 3:], F[3:, :3])
    return 0.5 * (S + S.T)


def _newton(data: PairData, R: np.ndarray, tol: float, max_iter: int, ws: _Workspace):
    """Safeguarded Newton on J_red from R. Returns (R, terms, iterations,
    converged, note), ws holding the terms at R. Safeguards as
    :mod:`gtsam_rotfit._newton`: line search on J, the Gauss-Newton
    information where H is not positive definite, at most _MAX_STEP per
    step, trusted steps below _TRUST_FRACTION sd.

    Converged means that the Newton step at the returned R, the distance to
    the stationary point predicted from the exact gradient, is below
    ``tol``: R is returned without that last step (it changes nothing
    measurable), which saves one evaluation."""
    terms = pose_terms(data, R, ws)
    reuse = False  # whether the previous Hessian serves this iterate (a chord step)
    prev = np.inf
    for it in range(1, max_iter + 1):
        g, G = gradient(ws)
        fresh = not reuse
        if fresh:
            H = hessian(terms, ws, G)
            try:
                np.linalg.cholesky(H)
                exact = True
            except np.linalg.LinAlgError:  # far from the optimum: Gauss-Newton information
                H, exact = _reduced(fisher(terms, ws, ws.s)), False
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                try:
                    H_inv = np.linalg.inv(H)
                except np.linalg.LinAlgError:
                    return R, terms, it, False, "the Hessian is singular"
                sd = float(np.sqrt(np.trace(H_inv)))  # the rotation's standard deviation (rad)
        w = -H_inv @ g
        if not (np.isfinite(w).all() and np.isfinite(sd)):
            return R, terms, it, False, "the Hessian is numerically singular"
        step = float(np.linalg.norm(w))
        if step < tol:
            return R, terms, it, True, ""
        trusted = step < _TRUST_FRACTION * sd
        # An exact Newton step from this very iterate that no longer shrinks
        # (quadratic convergence would at least halve it) is round-off.
        if fresh and exact and trusted and step > 0.5 * prev and step < _FLOOR_SD * sd:
            return R, terms, it, True, f"at the round-off floor (remaining step {step:.2g} rad, {step / sd:.2g} sd)"
        alpha = min(1.0, _MAX_STEP / step)
        J_old = terms.J
        while True:
            R_new = expmap(alpha * w) @ R
            terms = pose_terms(data, R_new, ws)
            # accept a decrease, or a change at round-off level near the optimum
            if trusted or terms.J <= J_old + 1e-13 * abs(J_old):
                break
            alpha *= 0.5
            if alpha * step < 1e-3 * tol:
                return R, pose_terms(data, R, ws), it, False, "J does not decrease along the Newton step"
        R = R_new
        # the next iterate reuses H only after a small full step that
        # contracted well (the chord iteration then keeps Newton's pace)
        reuse = alpha == 1.0 and exact and step <= _REUSE_STEP and step <= 0.1 * prev
        prev = step if alpha == 1.0 else np.inf
    return R, terms, max_iter, False, "maximum number of iterations reached"


def _centred(data: PairData):
    c = data.r.mean(axis=1)
    cp = data.rp.mean(axis=1)
    return PairData(data.r - c[:, None], data.rp - cp[:, None], data.V, data.Vp), c, cp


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
    """The SVD estimate on the centred points (as _svd._svd_R, eq. 51-53, with
    the blockwise product)."""
    U, _, Vt = np.linalg.svd(_gram(centred.rp, centred.r))  # eq. (51)-(52)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt  # eq. (53)


def _fns_start(centred: PairData) -> np.ndarray:
    """The paper's shortcut (FNS on the centred points) as a start."""
    from ._fns import fns_from_data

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
    r, r_prime : array-like, shape (N, 3)
        Points before and after the motion, N >= 3, not all on one line.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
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
    data = validate_pairs(r, r_prime, cov, cov_prime, check_geometry=False)
    _check_params(tol, max_iter)
    centred, c, cp = _centred(data)
    check_sides_not_collinear(centred.r, centred.rp, centred=True)
    R0, how = _initial_rotation(centred, initial)
    try:
        return _solve(centred, c, cp, R0, how, tol, max_iter)
    except _SingularPair as exc:
        raise ValueError(str(exc)) from None


def solve_centred(centred: PairData, *, tol: float = 1e-10, max_iter: int = 100):
    """The exact ML pose of validated pairs already centred on their
    centroids (the collinearity check done): (R, t_c, converged) with
    r'_a - c' = R (r_a - c) + t_c. For :func:`gtsam_rotfit.fit_pose`'s start."""
    est = _solve(centred, np.zeros(3), np.zeros(3), _svd_start(centred), "svd", tol, max_iter, covariance=False)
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
    _raise_if_singular(centred.Vp + _apply(la.congruence_matrix(R), centred.V, np.empty(centred.V.shape)))  # at the estimate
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
