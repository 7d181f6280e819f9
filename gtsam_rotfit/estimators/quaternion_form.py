"""The quaternion form of the ML problem (eq. 13-19), in a moving frame.

To stay away from q0 = 0 (180 degrees, where V_a of eq. 14 loses rank), the
estimators solve for the residual rotation relative to an anchor R0: with
s_a = R0 r_a and V0[s_a] = R0 V0[r_a] R0^T the model is r'_a = R_d s_a and
R = R_d R0, with R_d near the identity (q0 near 1).

Symbols, as in the paper (``docs/derivations.md``, sections 1 and 3):

===========  ================================================================
d_a          r'_a - s_a                 (first column of X_a, eq. 16)
c_a          r'_a + s_a                 (X_a = (d_a, [c_a]x), eq. 16)
Vplus_a      V0[r'_a] + V0[s_a]
Vminus_a     V0[r'_a] - V0[s_a]
V_a(q)       eq. (14)
W_a          V_a^-1
M            sum_a X_a^T W_a X_a        (eq. 19)
J            (1/2) q^T M q              (eq. 18)
===========  ================================================================

Also here, as Gram-matrix maps shared by the single-problem and the batched
iterations: L of eq. (31) (FNS, :func:`_L_matrix`, ``_L_OF_GRAM``), the map
z -> X_a q (``_X_OF_Q``), and renormalization's M (eq. 19) and N (eq. 54-55)
on the Gram matrices of the pairs' products (``_M_OF_GRAM``, ``_N_OF_GRAM``).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from ..core import linalg as la
from ..core.rotation import skew
from ..core.validation import PairData


@dataclass(frozen=True)
class Anchored:
    R0: np.ndarray
    d: np.ndarray  # (3, N)
    c: np.ndarray  # (3, N)
    Vplus: np.ndarray  # (6, N)
    Vminus: np.ndarray  # (6, N)


def anchor(data: PairData, R0: np.ndarray) -> Anchored:
    s = la.apply(R0, data.r)
    Vs = la.apply(la.congruence_matrix(R0), data.V)
    return Anchored(R0, data.rp - s, data.rp + s, data.Vp + Vs, data.Vp - Vs)


def V_of_q(a: Anchored, q: np.ndarray) -> np.ndarray:
    """V_a(q) of eq. (14) for every pair, (6, N):
    q0^2 Vplus - 2 q0 S[[q_l]x Vminus] + [q_l]x Vplus [q_l]x^T.
    The coefficients are the same for every pair, so each term is one
    (6, 6) @ (6, N) product."""
    T_plus, T_minus = V_maps(q)
    out = la.apply(T_plus, a.Vplus)
    out += la.apply(T_minus, a.Vminus)
    return out


def V_maps(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 6x6 maps of :func:`V_of_q` on Vplus and Vminus, from the quaternion
    by two small products (they are quadratic in q). On V0' and V0[s]
    themselves the maps are their sum and difference."""
    qq = np.outer(q, q).ravel()
    return (qq @ _T_PLUS).reshape(6, 6), (qq @ _T_MINUS).reshape(6, 6)


def _probe_V_maps():
    """The maps of :func:`V_of_q` are quadratic in q: (16, 36) each, row
    (a, b) the coefficient of q_a q_b (T_plus = q0^2 I + the congruence by
    [q_l]x, bilinear in q_l; T_minus = -2 q0 S[[q_l]x .], one q0 q_k term
    split over (0, k) and (k, 0))."""
    E = [skew(e) for e in np.eye(3)]
    Tp, Tm = np.zeros((4, 4, 6, 6)), np.zeros((4, 4, 6, 6))
    Tp[0, 0] = np.eye(6)
    for i in range(3):
        for j in range(3):
            Tp[1 + i, 1 + j] = la.congruence_matrix(E[i], E[j])
        Tm[0, 1 + i] = Tm[1 + i, 0] = -la.left_multiply_matrix(E[i])
    return Tp.reshape(16, 36), Tm.reshape(16, 36)


_T_PLUS, _T_MINUS = _probe_V_maps()


def weights(a: Anchored, q: np.ndarray) -> np.ndarray:
    """W_a = V_a(q)^-1, (6, N)."""
    W, _ = la.inv(V_of_q(a, q))
    if not np.all(np.isfinite(W)):
        i = int(np.argmax(~np.isfinite(W).all(axis=0)))
        raise FloatingPointError(f"V_a(q) is singular for pair {i}")
    return W


def moment(a: Anchored, W: np.ndarray) -> np.ndarray:
    """M = sum_a X_a^T W_a X_a (eq. 19) with X_a = (d_a, [c_a]x):
    M_00 = sum d^T W d, M_0l = sum (W d) x c, M_ll = sum [c]x^T W [c]x."""
    Wd = la.matvec(W, a.d)
    M = np.empty((4, 4))
    M[0, 0] = la.dot_sum(Wd, a.d)
    M[0, 1:] = M[1:, 0] = la.cross_sum(Wd, a.c)
    M[1:, 1:] = la.skew_congruence_sum(a.c, W)  # [c]x^T W [c]x = [c]x W [c]x^T
    return M


def moment_unweighted(a: Anchored) -> np.ndarray:
    """M0 = sum_a X_a^T X_a (eq. 34)."""
    n = a.d.shape[1]
    I = np.zeros((6, n))
    I[:3] = 1.0
    return moment(a, I)


def residual(a: Anchored, q: np.ndarray) -> np.ndarray:
    """X_a q = q0 d_a + c_a x q_l for every pair, (3, N) (minus e_a of eq. 13)."""
    return q[0] * a.d + la.cross(a.c, q[1:, None])


# Re-anchor when |q_l| = sin(Omega/2) exceeds sin(30 deg): residual rotation > 60 deg.
_REANCHOR = 0.5


def _L_matrix(a, W, p) -> np.ndarray:
    """L of eq. (31)."""
    L = np.empty((4, 4))
    L[0, 0] = la.quad_sum(a.Vplus, p)
    b = la.cross_sum(p, la.matvec(a.Vminus, p))
    L[0, 1:] = b
    L[1:, 0] = b
    L[1:, 1:] = la.skew_congruence_sum(p, a.Vplus)
    return L


def _probe_L() -> np.ndarray:
    """L of eq. (31) is quadratic in p and linear in (Vplus, Vminus): its
    16 x (6 x 12) matrix on the Gram matrix G[(i, j), q] = sum_a p_i p_j V_q
    (sym6 products of p; q over [Vplus; Vminus]), read off the one-point
    formula :func:`_L_matrix` by polarization."""
    K = np.zeros((16, 6, 12))

    def L1(p, q):
        V = np.zeros((12, 1))
        V[q] = 1.0
        return _L_matrix(SimpleNamespace(Vplus=V[:6], Vminus=V[6:]), None, p[:, None]).ravel()

    E = np.eye(3)
    for k, (i, j) in enumerate(la.SYM_INDEX):
        for q in range(12):
            K[:, k, q] = L1(E[i], q) if i == j else L1(E[i] + E[j], q) - L1(E[i], q) - L1(E[j], q)
    return K.reshape(16, -1)


_L_OF_GRAM = _probe_L()


# X(q) = [q0 I, -[q_l]x] (3x6), linear in q: (4, 18)
_X_OF_Q = np.concatenate([np.hstack([np.eye(3), np.zeros((3, 3))])[None]]
                         + [np.hstack([np.zeros((3, 3)), -skew(e)])[None] for e in np.eye(3)]).reshape(4, 18)


def _exterior(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """[A x B] for symmetric stacks (6, N) -> (6, N)."""
    F = la.FULL_INDEX
    out = []
    for i, j in la.SYM_INDEX:
        i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
        out.append(
            A[F[i1, j1]] * B[F[i2, j2]] - A[F[i1, j2]] * B[F[i2, j1]]
            - A[F[i2, j1]] * B[F[i1, j2]] + A[F[i2, j2]] * B[F[i1, j1]]
        )
    return np.stack(out)


def _N_matrix(a, W) -> np.ndarray:
    F = la.FULL_INDEX
    Vp, Vm = a.Vplus, a.Vminus
    n = (W[:3] * Vp[:3]).sum() + 2.0 * (W[3:] * Vp[3:]).sum()

    def B(i, j):  # (W Vminus)_ij per point
        return W[F[i, 0]] * Vm[F[0, j]] + W[F[i, 1]] * Vm[F[1, j]] + W[F[i, 2]] * Vm[F[2, j]]

    # -2 vec[A[B]] = (B23 - B32, B31 - B13, B12 - B21): N_0k = E[((W dr_-) x dr_+)_k]
    nvec = np.array([(B(1, 2) - B(2, 1)).sum(), (B(2, 0) - B(0, 2)).sum(), (B(0, 1) - B(1, 0)).sum()])
    N = np.empty((4, 4))
    N[0, 0] = n
    N[0, 1:] = N[1:, 0] = nvec
    N[1:, 1:] = la.sum_full(_exterior(W, Vp))
    return N


_PAIRS = [(i, j) for i in range(6) for j in range(i, 6)]  # the 21 products z_i z_j of z = (d, c)


def _probe_N() -> np.ndarray:
    """N of eq. (55) is bilinear in (W, [Vplus; Vminus]): its 16 x (6 x 12)
    matrix on the Gram matrix G[p, q] = sum_a W_p V_q, read off the one-point
    formula :func:`_N_matrix` with basis vectors."""
    K = np.zeros((16, 6, 12))
    for p in range(6):
        for q in range(12):
            W = np.zeros((6, 1))
            W[p] = 1.0
            V = np.zeros((12, 1))
            V[q] = 1.0
            K[:, p, q] = _N_matrix(SimpleNamespace(Vplus=V[:6], Vminus=V[6:]), W).ravel()
    return K.reshape(16, -1)


def _probe_M() -> np.ndarray:
    """M of eq. (19) is linear in W and in the products z_i z_j of
    z = (d, c): its 16 x (21 x 6) matrix on G[(i, j), k] = sum_a z_i z_j W_k,
    read off the one-point :func:`.quaternion_form.moment` by polarization."""
    K = np.zeros((16, len(_PAIRS), 6))

    def M1(z, k):
        W = np.zeros((6, 1))
        W[k] = 1.0
        return moment(SimpleNamespace(d=z[:3, None], c=z[3:, None]), W).ravel()

    E = np.eye(6)
    for m, (i, j) in enumerate(_PAIRS):
        for k in range(6):
            K[:, m, k] = M1(E[i], k) if i == j else M1(E[i] + E[j], k) - M1(E[i], k) - M1(E[j], k)
    return K.reshape(16, -1)


_N_OF_GRAM = _probe_N()
_M_OF_GRAM = _probe_M()
