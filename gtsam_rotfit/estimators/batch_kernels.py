"""The kernels of the batched estimators: the plain FNS and renormalization
iterations and the final checks of :func:`.iteration.run`, on B problems at
once.

Layout: B problems' (k, N) arrays side by side, one (k, B, N) array, so that
the element-wise kernels of :mod:`..core.linalg` run on all B N pairs at
once; the per-problem sums are batched matrix products over the N axis
(:func:`gram`) and the per-problem 6x6 maps of eq. (14) (B, 6, 6) stacks
(:func:`apply`).

What runs here is the common case: a plain iteration that converges, at a
point where the rotation-form gradient vanishes (FNS) and the information is
well conditioned. Every problem that leaves it (singular weights, a cost
increase, no convergence within ``max_iter``, a failed stationarity test, an
ill-conditioned information, points far from the origin) is flagged, and the
caller solves it by the single-problem estimator, safeguards and all.
"""

from __future__ import annotations

import numpy as np

from ..core import linalg as la
from ..core.validation import SINGULAR_RTOL
from .cost import _POOR_AXIS_RATIO, INFO_RTOL
from .quaternion_form import _L_OF_GRAM, _M_OF_GRAM, _N_OF_GRAM, _PAIRS, _REANCHOR, _T_MINUS, _T_PLUS, _X_OF_Q

__all__ = ["gram", "apply", "lin", "dots", "rotate", "congruences", "quats_to_matrices", "svd_starts", "far_from_origin",
           "fns_iterate", "renormalization_iterate", "finish"]

_ROWS = np.array([i for i, _ in la.SYM_INDEX])
_COLS = np.array([j for _, j in la.SYM_INDEX])


def gram(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Per problem sum_a A_a B_a^T: (k, B, N), (m, B, N) -> (B, k, m)."""
    return np.matmul(A.transpose(1, 0, 2), B.transpose(1, 2, 0))


def apply(K: np.ndarray, S: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Per problem K_b S_b: K (B, m, k), S (k, B, N) -> (m, B, N)."""
    out = np.empty((K.shape[1],) + S.shape[1:]) if out is None else out
    np.matmul(K, S.transpose(1, 0, 2), out=out.transpose(1, 0, 2))
    return out


def lin(A: np.ndarray, K: np.ndarray) -> np.ndarray:
    """A @ K for a stack of rows A (B, i) and a constant K (i, j), in blocks
    of rows below OpenBLAS's threading threshold (:func:`..core.linalg.apply`)."""
    return la.apply(K.T, A.T).T


def dots(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per problem sum of a * b: (k, B, N) -> (B,)."""
    return np.einsum("kbn,kbn->b", a, b)


def cross_sums(G: np.ndarray) -> np.ndarray:
    """sum_a a_a x b_a (B, 3) from the Gram matrices G = sum_a a_a b_a^T (B, 3, 3)."""
    return np.stack([G[:, 1, 2] - G[:, 2, 1], G[:, 2, 0] - G[:, 0, 2], G[:, 0, 1] - G[:, 1, 0]], axis=1)


def congruences(A: np.ndarray) -> np.ndarray:
    """(B, 6, 6): per problem the map S -> A S A^T on sym6 stacks
    (:func:`..core.linalg.congruence_matrix` of each A (B, 3, 3)): the image
    of the basis E_kl = e_k e_l^T + e_l e_k^T (E_kk = e_k e_k^T) has the
    entry (i, j) A_ik A_jl + A_il A_jk (A_ik A_jk for k = l)."""
    I, J = _ROWS[:, None], _COLS[:, None]
    K, L = _ROWS[None, :], _COLS[None, :]
    return A[:, I, K] * A[:, J, L] + _OFF * (A[:, I, L] * A[:, J, K])


_OFF = (_ROWS != _COLS).astype(float)[None, None, :]


def skew_from_gram(G: np.ndarray) -> np.ndarray:
    """sum_a [x_a]x^T S_a [x_a]x per problem (B, 3, 3) from G (B, 6, 6)
    (:func:`..core.linalg.skew_congruence_from_gram`)."""
    return lin(G.reshape(-1, 36), _SKEW_MAP.T).reshape(-1, 3, 3)


_SKEW_MAP = np.stack([la.skew_congruence_from_gram(e.reshape(6, 6)).ravel() for e in np.eye(36)], axis=1)


def quats_to_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (B, 3, 3) of quaternions (B, 4), eq. (6), as
    :func:`..core.rotation.quat_to_matrix`."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q0, q1, q2, q3 = q.T
    return np.stack([
        np.stack([q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)], -1),
        np.stack([2 * (q2 * q1 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1)], -1),
        np.stack([2 * (q3 * q1 - q0 * q2), 2 * (q3 * q2 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3], -1),
    ], axis=1)


def project_to_rotations(M: np.ndarray) -> np.ndarray:
    """Nearest proper rotations (B, 3, 3) to M (B, 3, 3), as
    :func:`..core.rotation.project_to_rotation` (eq. 52-53)."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    return (U * np.stack([np.ones_like(d), np.ones_like(d), d], axis=1)[:, None, :]) @ Vt


def svd_starts(r: np.ndarray, rp: np.ndarray) -> np.ndarray:
    """The isotropic estimates (B, 3, 3) of (3, B, N) points, eq. (51)-(53)."""
    return project_to_rotations(gram(rp, r))


def rotate(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Per problem R_b x_b: R (B, 3, 3), x (3, B, N)."""
    return apply(R, x)


def far_from_origin(r: np.ndarray) -> np.ndarray:
    """(B,) :func:`.cost.far_from_origin` of each problem's points r (3, B, N)."""
    c = r.mean(axis=2, keepdims=True)
    dist2 = np.sum(c[:, :, 0] ** 2, axis=0)
    d = r - c
    spread2 = dots(d, d) / r.shape[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(dist2 > 0, spread2 / dist2, np.inf)
    return ratio < 1e-6


class _Frames:
    """The anchored pairs of :class:`.fns._Frame` for B problems: z (6, B, N),
    V0[s] (6, B, N), c c^T (6, B, N), with V0' (6, B, N) and the points."""

    def __init__(self, r, rp, V, Vp, R0):
        self.r, self.rp, self.V, self.Vp, self.R0 = r, rp, V, Vp, R0
        _, B, n = r.shape
        self.z = np.empty((6, B, n))
        self.Vs = np.empty((6, B, n))
        self.cc = np.empty((6, B, n))
        self.anchor(slice(None), R0)

    def anchor(self, sel, R0) -> None:
        """(Re-)anchor the problems ``sel`` at R0 (len(sel), 3, 3)."""
        self.R0[sel] = R0
        s = rotate(R0, self.r[:, sel])  # s = R0 r
        rp = self.rp[:, sel]
        self.z[:3, sel] = rp - s  # d = r' - s (eq. 16)
        c = rp + s
        self.z[3:, sel] = c
        self.Vs[:, sel] = apply(congruences(R0), self.V[:, sel])
        self.cc[:, sel] = la.outer6(c, np.empty((6,) + c.shape[1:]))

    def take(self, keep) -> None:
        for name in ("r", "rp", "V", "Vp", "z", "Vs", "cc"):
            setattr(self, name, getattr(self, name)[:, keep])
        self.R0 = self.R0[keep]


def _maps(q: np.ndarray):
    """Per problem the 6x6 maps of eq. (14) on V0' and V0[s] and the 3x6
    map z -> X_a q (:func:`.fns._maps`)."""
    qq = (q[:, :, None] * q[:, None, :]).reshape(-1, 16)
    Tp, Tm = lin(qq, _T_PLUS).reshape(-1, 6, 6), lin(qq, _T_MINUS).reshape(-1, 6, 6)
    return Tp + Tm, Tp - Tm, lin(q, _X_OF_Q).reshape(-1, 3, 6)


def _moments(f: _Frames, maps):
    """J (eq. 18), M (eq. 19) and L (eq. 31) of every problem, and (B,)
    whether they are finite (:func:`.fns._moments`; V_a(q) by eq. 14,
    W = V_a(q)^-1, p = W X_a q by eq. 25)."""
    CA, CB, X = maps
    B = CA.shape[0]
    Vq = apply(CA, f.Vp)
    Vq += apply(CB, f.Vs)
    W = np.empty_like(Vq)
    tmp = np.empty_like(Vq)
    la.inv_into(Vq, W, tmp)
    ok = np.isfinite(W).all(axis=(0, 2))
    Xq = apply(X, f.z)
    p = la.matvec_into(W, Xq, np.empty_like(Xq), tmp[0])
    J = 0.5 * dots(p, Xq)
    Wd = la.matvec_into(W, f.z[:3], Vq[:3], tmp[0])  # V_a(q) is dead once W is computed
    M = np.empty((B, 4, 4))
    M[:, 0, 0] = dots(Wd, f.z[:3])
    with np.errstate(over="ignore", invalid="ignore"):
        v = cross_sums(gram(Wd, f.z[3:]))
        M[:, 0, 1:] = v
        M[:, 1:, 0] = v
        M[:, 1:, 1:] = skew_from_gram(gram(f.cc, W))
        pp = la.outer6(p, tmp)
        Hp = gram(pp, f.Vp)  # Gram of p p^T with V0' and V0[s]
        Hs = gram(pp, f.Vs)
        L = lin(np.concatenate([Hp + Hs, Hp - Hs], axis=2).reshape(B, -1), _L_OF_GRAM.T).reshape(B, 4, 4)  # eq. (31)
    ok &= np.isfinite(M).all(axis=(1, 2)) & np.isfinite(L).all(axis=(1, 2)) & np.isfinite(J)
    return J, M, L, ok


def _eigh(A: np.ndarray, ok: np.ndarray):
    """eigh of the (B, 4, 4) stack, the identity where not ok (no LinAlgError for them)."""
    return np.linalg.eigh(np.where(ok[:, None, None], A, np.eye(A.shape[1])))


def fns_iterate(r, rp, V, Vp, R0, tol: float, max_iter: int):
    """Plain FNS (:func:`.fns.fns_iterations`) on B problems from R0 (B, 3, 3).

    Returns (R (B, 3, 3), iterations (B,), ok (B,)): ok where the iteration
    converged; the others (singular weights, overflow, a cost increase,
    ``max_iter``) are for the single-problem estimator."""
    B = r.shape[1]
    R_out = np.full((B, 3, 3), np.nan)
    iters = np.zeros(B, dtype=int)
    ok_out = np.zeros(B, dtype=bool)
    idx = np.arange(B)
    f = _Frames(r, rp, V, Vp, R0.copy())
    q = np.tile([1.0, 0.0, 0.0, 0.0], (B, 1))
    J_best = np.full(B, np.inf)
    for it in range(1, max_iter + 1):
        J, M, L, good = _moments(f, _maps(q))
        good &= ~(J > J_best * (1.0 + 1e-10) + 1e-300)  # cost increased: the safeguards decide
        J_best = J
        lam, U = _eigh(M - L, good)  # eq. (33)
        k = np.argmin(np.abs(lam), axis=1)
        q_new = U[np.arange(k.size), :, k]
        q_new[np.einsum("bi,bi->b", q_new, q) < 0] *= -1.0
        dq = np.linalg.norm(q_new - q, axis=1)
        q = q_new
        conv = good & (dq < tol)
        if conv.any():
            R_out[idx[conv]] = quats_to_matrices(q[conv]) @ f.R0[conv]
            iters[idx[conv]] = it
            ok_out[idx[conv]] = True
        keep = good & ~conv
        if not keep.all():
            idx, q, J_best = idx[keep], q[keep], J_best[keep]
            f.take(keep)
            if not idx.size:
                break
        far = np.linalg.norm(q[:, 1:], axis=1) > _REANCHOR
        if far.any():
            sel = np.flatnonzero(far)
            f.anchor(sel, quats_to_matrices(q[sel]) @ f.R0[sel])
            q[sel] = (1.0, 0.0, 0.0, 0.0)
    return R_out, iters, ok_out


def renormalization_iterate(r, rp, V, Vp, R0, tol: float, max_iter: int):
    """Plain renormalization (:func:`.renormalization.renormalization_iterations`)
    on B problems from W = I, c = 0 in the frames of R0 (B, 3, 3).

    Returns (R, iterations, ok) as :func:`fns_iterate` (ok: converged)."""
    _, B, n = r.shape
    R_out = np.full((B, 3, 3), np.nan)
    iters = np.zeros(B, dtype=int)
    ok_out = np.zeros(B, dtype=bool)
    idx = np.arange(B)
    s = rotate(R0, r)
    Vs = apply(congruences(R0), V)
    z = np.concatenate([rp - s, rp + s])
    Q = np.empty((len(_PAIRS), B, n))  # the products z_i z_j, fixed in the anchor's frame
    for k, (i, j) in enumerate(_PAIRS):
        np.multiply(z[i], z[j], out=Q[k])
    Vplus, Vminus = Vp + Vs, Vp - Vs
    VPM = np.concatenate([Vplus, Vminus])
    W = np.zeros((6, B, n))
    W[:3] = 1.0  # W_a = I
    c = np.zeros(B)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (B, 1))
    R0 = R0.copy()
    for it in range(1, max_iter + 1):
        Bk = idx.size
        M = lin(gram(Q, W).reshape(Bk, -1), _M_OF_GRAM.T).reshape(Bk, 4, 4)  # eq. (19)
        N = lin(gram(W, VPM).reshape(Bk, -1), _N_OF_GRAM.T).reshape(Bk, 4, 4)  # eq. (55)
        good = np.isfinite(M).all(axis=(1, 2)) & np.isfinite(N).all(axis=(1, 2))
        lam, U = _eigh(M - c[:, None, None] * N, good)  # eq. (56)
        q_new = U[:, :, 0]
        q_new[np.einsum("bi,bi->b", q_new, q) < 0] *= -1.0
        dq = np.linalg.norm(q_new - q, axis=1)
        q = q_new
        conv = np.zeros(Bk, dtype=bool)
        if it > 1:
            near = np.flatnonzero(good & (dq < tol))  # the eigenvalue test only where the step test passes
            scale = np.abs(np.linalg.eigvalsh(M[near])).max(axis=1)
            conv[near] = np.abs(lam[near, 0]) <= 1e-10 * scale
        if conv.any():
            R_out[idx[conv]] = quats_to_matrices(q[conv]) @ R0[conv]
            iters[idx[conv]] = it
            ok_out[idx[conv]] = True
        with np.errstate(divide="ignore", invalid="ignore"):
            c = c + lam[:, 0] / np.einsum("bi,bij,bj->b", q, N, q)  # eq. (57)
        # W = V_a(q)^-1 (eq. 14; quaternion_form.weights)
        qq = (q[:, :, None] * q[:, None, :]).reshape(-1, 16)
        Vq = apply(lin(qq, _T_PLUS).reshape(-1, 6, 6), Vplus)
        Vq += apply(lin(qq, _T_MINUS).reshape(-1, 6, 6), Vminus)
        W, _ = la.inv(Vq)
        good &= np.isfinite(W).all(axis=(0, 2)) & np.isfinite(c)
        keep = good & ~conv
        if not keep.all():
            idx, q, c, R0 = idx[keep], q[keep], c[keep], R0[keep]
            Q, VPM, W, Vplus, Vminus = Q[:, keep], VPM[:, keep], W[:, keep], Vplus[:, keep], Vminus[:, keep]
            if not idx.size:
                break
    return R_out, iters, ok_out


def finish(r, rp, V, Vp, R: np.ndarray, tol: float, safeguard: bool):
    """The checks of :func:`.iteration.run` after a converged plain iteration,
    on B problems at their end points R (B, 3, 3): J, the left gradient and
    the Fisher information (:func:`.cost.cost_summary`), the stationarity
    test (``safeguard``: FNS), the covariance in the Rot3 right tangent
    (:func:`.cost.right_covariance`).

    Returns (J (B,), covariance (B, 3, 3), ok (B,)); not ok: a pair singular
    at R, a non-finite or ill-conditioned information (whose message
    :func:`.iteration.poorly_determined_note` words), or a failed
    stationarity test: for the single-problem estimator."""
    s = rotate(R, r)
    U = apply(congruences(R), V)
    Sigma = Vp + U
    W, rel = la.inv_checked(Sigma)
    ok = (rel > SINGULAR_RTOL).all(axis=1)
    e = rp - s
    tmp = np.empty(e.shape[1:])
    p = la.matvec_into(W, e, np.empty_like(e), tmp)
    J = 0.5 * dots(p, e)
    v = la.matvec_into(U, p, np.empty_like(e), tmp)  # v = s + U p
    v += s
    g = cross_sums(gram(p, v))
    m = 0.5 * (rp + s)
    with np.errstate(over="ignore", invalid="ignore"):
        F = skew_from_gram(gram(la.outer6(m, np.empty_like(W)), W))
    ok &= np.isfinite(F).all(axis=(1, 2)) & np.isfinite(J)
    F = np.where(ok[:, None, None], F, np.eye(3))
    w, UF = np.linalg.eigh(F)
    ok &= w[:, 0] > INFO_RTOL * w[:, 2]
    # an ill-conditioned information gets a note (iteration.poorly_determined_note)
    ok &= np.maximum(w[:, 0], 0.0) / w[:, 2] * _POOR_AXIS_RATIO**2 >= 1.0
    if safeguard:
        Fs = np.where(ok[:, None, None], F, np.eye(3))
        step = np.linalg.norm(np.linalg.solve(Fs, g[:, :, None])[:, :, 0], axis=1)
        ok &= step < 100.0 * tol + 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        C = R.transpose(0, 2, 1) @ ((UF / w[:, None, :]) @ UF.transpose(0, 2, 1)) @ R
    C = 0.5 * (C + C.transpose(0, 2, 1))
    C[~ok] = np.nan
    return J, C, ok
