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
"""

from __future__ import annotations

from dataclasses import dataclass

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
