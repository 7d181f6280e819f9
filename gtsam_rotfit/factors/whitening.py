"""Whitened point-pair residuals with an R-dependent covariance, and their
exact Jacobians, in structure-of-arrays layout.

Every factor of :mod:`gtsam_rotfit.factors.rotation` and
:mod:`gtsam_rotfit.factors.pose` has an unwhitened residual e_a (3-vector)
whose covariance Sigma_a depends on the rotation(s). GTSAM wants a residual
z_a whose squared norm is the Mahalanobis distance; we use the inverse
Cholesky factor,

==========  ===============================================================
Sigma_a     L_a L_a^T, covariance of e_a (eq. 14 in its rotation form,
            V0[r'_a] + R V0[r_a] R^T, docs/derivations.md section 1)
M_a         L_a^-1 (lower triangular)
z_a         M_a e_a, so |z_a|^2 = e_a^T Sigma_a^-1 e_a (the pair's 2 J_a,
            eq. 18)
dz_a        M_a de_a - Phi(M_a dSigma_a M_a^T) z_a
Phi(Y)      lower triangle of Y with its diagonal halved
==========  ===============================================================

The dz formula: Sigma = L L^T gives M dSigma M^T = X + X^T with
X = M dL lower triangular, so X = Phi(M dSigma M^T) and
d(M) = -M dL M = -X M. Keeping the second term (the derivative of the weight)
is what makes the Gauss-Newton fixed point the exact ML estimate.

Lower-triangular 3x3 stacks are stored as (6, N) with components
``(00, 11, 22, 10, 20, 21)``; symmetric ones as in :mod:`gtsam_rotfit.core.linalg`
``(xx, yy, zz, xy, xz, yz)``.
"""

from __future__ import annotations

import math

import numpy as np

from ..core import linalg as la
from ..core.rotation import skew
from ..estimators.cost import SingularCovarianceError

try:  # the optional compiled normal equations of the compressed rows (setup.py)
    from . import _fastnormal
except ImportError:  # pragma: no cover - depends on the install
    _fastnormal = None

# whether compiled_normal_sums computes (set False to force the numpy blocks)
COMPILED = _fastnormal is not None

# Sigma_a is treated as singular when a Cholesky pivot squared falls below
# this fraction of trace/3: its condition number would exceed ~1e13, beyond
# which the weights have no correct digits (the rule of SINGULAR_RTOL in
# core.covariance_checks, which validation and estimators.cost apply).
PIVOT_RTOL = 1e-13


def cholesky_inverse(S: np.ndarray, offset: int = 0, arena=la.FRESH) -> np.ndarray:
    """M = L^-1 for S = L L^T, per point.

    Parameters
    ----------
    S : ndarray, shape (6, N)
        Symmetric positive definite stack.

    Returns
    -------
    M : ndarray, shape (6, N)
        Lower-triangular inverse Cholesky factors, components (00, 11, 22, 10, 20, 21).

    offset : int
        Index of the first pair of S among all pairs (for the message, when
        S is a block of them).
    arena : core.linalg.Arena, optional
        Where M and the scratch rows come from (default: fresh arrays).

    Raises
    ------
    SingularCovarianceError
        If some S is not numerically positive definite.
    """
    s00, s11, s22, s01, s02, s12 = S
    M = arena.take(*S.shape)
    m00, m11, m22, m10, m20, m21 = M  # first l00, l11, l22, l10, l20, l21, then M = L^-1
    scale, p1, p2, l10, l20 = arena.take(5, S.shape[1])
    with np.errstate(invalid="ignore", divide="ignore"):
        np.add(s00, s11, out=scale)
        scale += s22
        np.multiply(scale, PIVOT_RTOL, out=scale)
        scale /= 3.0
        np.sqrt(s00, out=m00)
        np.divide(s01, m00, out=m10)
        np.divide(s02, m00, out=m20)
        np.multiply(m10, m10, out=p1)
        np.subtract(s11, p1, out=p1)
        np.sqrt(p1, out=m11)
        np.multiply(m20, m10, out=m21)
        np.subtract(s12, m21, out=m21)
        m21 /= m11
        np.multiply(m20, m20, out=p2)
        np.subtract(s22, p2, out=p2)
        np.multiply(m21, m21, out=l10)
        p2 -= l10
        np.sqrt(p2, out=m22)
        bad = ~((s00 > scale) & (p1 > scale) & (p2 > scale))
    if bad.any():
        i = int(np.argmax(bad)) + offset
        raise SingularCovarianceError(
            "Expected the covariance of every residual to be positive definite at the current "
            f"estimate, got a singular one at pair index {i} (both sides of that pair are singular "
            "along the same direction)"
        )
    # M = L^-1: m_ii = 1 / l_ii, m10 = -l10 m00 m11, m21 = -l21 m11 m22,
    # m20 = -(m21 l10 + m22 l20) m00 (l10, l20, l21 read before overwritten)
    np.divide(1.0, M[:3], out=M[:3])
    np.copyto(l10, m10)
    np.copyto(l20, m20)
    m21 *= m11
    m21 *= m22
    np.negative(m21, out=m21)
    np.multiply(l10, m00, out=m10)
    m10 *= m11
    np.negative(m10, out=m10)
    np.multiply(m21, l10, out=m20)
    l20 *= m22
    m20 += l20
    m20 *= m00
    np.negative(m20, out=m20)
    return M


def lower_matvec(M: np.ndarray, v: np.ndarray, arena=la.FRESH) -> np.ndarray:
    """M v for lower-triangular M (6, N) and v (3, N) (or (..., 3, N))."""
    return _lower_matvec_into(M, v, arena.take(*v.shape))


def phi_congruence_matvec(M: np.ndarray, S: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Phi(M S M^T) z per point, for lower-triangular M (6, N), symmetric S
    (..., 6, N) and z (3, N); returns (..., 3, N).

    Written out from A = M S, Y_ij = (row i of A) . (row j of M); only the
    lower triangle of Y is needed.
    """
    m00, m11, m22, m10, m20, m21 = M
    s00, s11, s22, s01, s02, s12 = (S[..., k, :] for k in range(6))
    a00 = m00 * s00
    a10 = m10 * s00 + m11 * s01
    a11 = m10 * s01 + m11 * s11
    a20 = m20 * s00 + m21 * s01 + m22 * s02
    a21 = m20 * s01 + m21 * s11 + m22 * s12
    a22 = m20 * s02 + m21 * s12 + m22 * s22
    y00 = a00 * m00
    y10 = a10 * m00
    y11 = a10 * m10 + a11 * m11
    y20 = a20 * m00
    y21 = a20 * m10 + a21 * m11
    y22 = a20 * m20 + a21 * m21 + a22 * m22
    z0, z1, z2 = z
    return np.stack(
        [0.5 * y00 * z0, y10 * z0 + 0.5 * y11 * z1, y20 * z0 + y21 * z1 + 0.5 * y22 * z2], axis=-2
    )


def commutator_left(U: np.ndarray) -> np.ndarray:
    """dSigma/dw_k = [e_k]x U - U [e_k]x for k = 0, 1, 2 (the change of
    U = R V0 R^T under R -> Exp(w) R), for a symmetric stack U (6, N).

    Returns
    -------
    D : ndarray, shape (3, 6, N)
    """
    xx, yy, zz, xy, xz, yz = U
    zero = np.zeros_like(xx)
    return np.stack(
        [
            np.stack([zero, -2.0 * yz, 2.0 * yz, -xz, xy, yy - zz]),
            np.stack([2.0 * xz, zero, -2.0 * xz, yz, zz - xx, -xy]),
            np.stack([-2.0 * xy, 2.0 * xy, zero, xx - yy, -yz, xz]),
        ]
    )


# The 6x6 maps U -> 2 Sym([E_i]x U) of the unit vectors E_i, (3, 36).
_COMMUTATOR_BASIS = np.stack([2.0 * la.left_multiply_matrix(skew(e)) for e in np.eye(3)]).reshape(3, 36)


def commutator_right(U: np.ndarray, R: np.ndarray, arena=la.FRESH) -> np.ndarray:
    """dSigma/dd_j for the right (GTSAM) increment R -> R Exp(d), where the
    left increment is w = R d: sum_k D_k R_kj = [R_j]x U - U [R_j]x with R_j
    the j-th column of R (the commutator is linear in the skew matrix), i.e.
    2 Sym([R_j]x U): the three 6x6 maps stacked, one (18, 6) @ (6, N)
    product. The maps are linear in R_j: sum_i R_ij 2 Sym([E_i]x U), one
    (3, 3) @ (3, 36) product. Returns (3, 6, N)."""
    C = (R.T @ _COMMUTATOR_BASIS).reshape(18, 6)
    return la.apply(C, U, arena.take(18, U.shape[1])).reshape(3, 6, -1)  # (la.apply: no threaded BLAS)


# -[E_j]x for the unit vectors E_j, (3, 3, 3): s x R_j = R (r x E_j) = -R [E_j]x r
_MINUS_SKEW_BASIS = -np.stack([skew(e) for e in np.eye(3)])


def cross_columns_matrix(R: np.ndarray) -> np.ndarray:
    """The (9, 3) map r -> (s x R_0, s x R_1, s x R_2) with s = R r (the
    columns of [s]x R = R [r]x, which is de/domega of R -> R Exp(omega)):
    one (9, 3) @ (3, N) product for the (3, 3, N) stack."""
    return (R @ _MINUS_SKEW_BASIS).reshape(9, 3)


# compiled_normal_sums leaves to the numpy blocks: rotations whose
# orthonormality defect max |R^T R - I| exceeds this (its Jacobian's
# relative error is of the order of the defect; products of GTSAM's
# exponentials stay within a few eps per product, and the 1e-6 that
# as_rotation_matrix admits from callers takes the numpy path) ...
_ORTHONORMAL_TOL = 1e-10
# ... and pairs whose pivots are below this many times PIVOT_RTOL tr / 3
# (the pivots' round-off, ~eps tr, is ~1e3 below the threshold's 1e-13 tr)
_PIVOT_MARGIN = 2.0


def compiled_normal_sums(data, R: np.ndarray, t: np.ndarray | None, sqrt_w: np.ndarray | None, jacobian: bool):
    """(|z|^2, J^T J, J^T z) of all whitened residuals of ``data`` (PairData)
    at R (and t: the pose model r' = R r + t, tangent (omega, v); None: the
    rotation model, tangent omega), pair weights sqrt_w^2, in one compiled
    pass (factors/_fastnormal.c: :func:`whiten` on the models' terms, per
    pair); H and g are None without ``jacobian``. None, for the numpy blocks
    to compute, where the pass is not installed or switched off (COMPILED);
    where R is not orthonormal to _ORTHONORMAL_TOL (the pass's Jacobian
    uses [R r]x R = R [r]x, exact only for a rotation; the numpy terms do
    not); or where a pair's pivot is within a factor _PIVOT_MARGIN of
    :func:`cholesky_inverse`'s threshold (the two computations of Sigma
    round differently, by ~eps tr Sigma, so only the numpy blocks decide
    there, and raise, naming the pair)."""
    if not COMPILED or np.abs(R.T @ R - np.eye(3)).max() > _ORTHONORMAL_TOL:
        return None
    P = 3 if t is None else 6
    H, g = np.empty((P, P)), np.empty(P)
    arrays = [np.require(x, np.float64, ("C", "A")) for x in (data.r, data.rp, data.V, data.Vp, R)]
    tv = np.zeros(3) if t is None else np.require(t, np.float64, ("C", "A"))
    w = np.empty(0) if sqrt_w is None else np.require(sqrt_w, np.float64, ("C", "A"))
    zz, bad = _fastnormal.normal_sums(*arrays, tv, w, t is not None, jacobian, H, g, _PIVOT_MARGIN * PIVOT_RTOL)
    if bad >= 0:
        return None
    return (zz, H, g) if jacobian else (zz, None, None)


def compiled_between_sums(data, Ri: np.ndarray, ti: np.ndarray, Rj: np.ndarray, tj: np.ndarray,
                          sqrt_w: np.ndarray | None, jacobian: bool):
    """(|z|^2, J^T J, J^T z) of the between factor's whitened residuals
    (PairData ``data``: the landmarks in frame i as r, in frame j as rp) at
    the poses (Ri, ti), (Rj, tj), tangent (omega_i, v_i, omega_j, v_j), pair
    weights sqrt_w^2, in one compiled pass (factors/_fastnormal.c
    between_sums: the terms of pose.py's BetweenPairsModel.whitened, per
    pair); H and g are None without ``jacobian``. None, for the numpy blocks
    to compute, as :func:`compiled_normal_sums`: where the pass is not
    installed or switched off (COMPILED), where Ri or Rj is not orthonormal
    to _ORTHONORMAL_TOL (the compressed rows drop the translation gauge's
    directions, null only for rotations), or where a pair's pivot is within
    a factor _PIVOT_MARGIN of :func:`cholesky_inverse`'s threshold (the
    numpy blocks then decide, and raise naming the pair)."""
    if not COMPILED or max(np.abs(R.T @ R - np.eye(3)).max() for R in (Ri, Rj)) > _ORTHONORMAL_TOL:
        return None
    H, g = np.empty((12, 12)), np.empty(12)
    arrays = [np.require(x, np.float64, ("C", "A")) for x in (data.r, data.rp, data.V, data.Vp, Ri, ti, Rj, tj)]
    w = np.empty(0) if sqrt_w is None else np.require(sqrt_w, np.float64, ("C", "A"))
    zz, bad = _fastnormal.between_sums(*arrays, w, jacobian, H, g, _PIVOT_MARGIN * PIVOT_RTOL)
    if bad >= 0:
        return None
    return (zz, H, g) if jacobian else (zz, None, None)


def rotated_residuals(data, R: np.ndarray, sl: slice, arena=la.FRESH):
    """The terms of one rotation shared by the one-key factors, for the
    pairs ``sl`` of ``data`` (PairData): (r, s, U, Sigma, e) with s = R r,
    U = R V0 R^T, Sigma = V0' + U (eq. 14, rotation form) and e = r' - s
    (eq. 13, rotation form), from ``arena`` when given (its block started
    here)."""
    arena.block()
    r = data.r[:, sl]
    B = r.shape[1]
    s = la.apply(R, r, arena.take(3, B))
    U = la.apply(la.congruence_matrix(R), data.V[:, sl], arena.take(6, B))
    Sigma = np.add(data.Vp[:, sl], U, out=arena.take(6, B))
    e = np.subtract(data.rp[:, sl], s, out=arena.take(3, B))
    return r, s, U, Sigma, e


def whiten(e: np.ndarray, Sigma: np.ndarray, e_D_x: np.ndarray | None, Sigma_D_x: np.ndarray | None,
           offset: int = 0, arena=la.FRESH):
    """Whitened residuals and their exact Jacobians.

    Parameters
    ----------
    e : ndarray, shape (3, N)
        Unwhitened residuals.
    Sigma : ndarray, shape (6, N)
        Their covariances.
    e_D_x : ndarray, shape (P, 3, N) or None
        de/dx_p for the P tangent coordinates x of the factor's keys.
    Sigma_D_x : ndarray, shape (Q, 6, N) or None
        dSigma/dx_p for the first Q <= P coordinates (the others do not move
        Sigma, e.g. translations).
    offset : int
        Index of the first pair among all pairs (messages; for blocks).
    arena : core.linalg.Arena, optional
        Where the outputs and scratch come from (default: fresh arrays; with
        an arena they are valid until its next block).

    Returns
    -------
    z : ndarray, shape (3, N)
    z_D_x : ndarray, shape (P, 3, N) or None
    """
    M = cholesky_inverse(Sigma, offset, arena)
    z = lower_matvec(M, e, arena)
    if e_D_x is None:
        return z, None
    z_D_x = _lower_matvec_into(M, e_D_x, arena.take(*e_D_x.shape))
    if Sigma_D_x is not None:
        _subtract_phi_congruence_matvec(M, Sigma_D_x, z, z_D_x[: Sigma_D_x.shape[0]], arena)
    return z, z_D_x


def _lower_matvec_into(M: np.ndarray, v: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = M v for lower-triangular M (6, N) and v (..., 3, N), without
    temporaries of v's size (as :func:`lower_matvec`)."""
    m00, m11, m22, m10, m20, m21 = M
    v0, v1, v2 = v[..., 0, :], v[..., 1, :], v[..., 2, :]
    o0, o1, o2 = out[..., 0, :], out[..., 1, :], out[..., 2, :]
    np.multiply(m00, v0, out=o0)
    np.multiply(m10, v0, out=o1)
    o1 += m11 * v1
    np.multiply(m20, v0, out=o2)
    o2 += m21 * v1
    o2 += m22 * v2
    return out


def _subtract_phi_congruence_matvec(M: np.ndarray, S: np.ndarray, z: np.ndarray, out: np.ndarray,
                                    arena=la.FRESH) -> None:
    """out -= Phi(M S M^T) z per point (as :func:`phi_congruence_matvec`, for
    S (Q, 6, N) and out (Q, 3, N)).

    Row i of Phi(Y) z is sum_{j<i} Y_ij z_j + Y_ii z_i / 2 = v_i^T S M_i^T,
    with M_i the rows of M and v_i = sum_{j<i} z_j M_j + z_i M_i / 2: a
    bilinear form of S whose six coefficients per row, P (3, 6, N), do not
    depend on the direction q; then one contraction over the six components
    for all Q directions (fewer passes over the data than the row-by-row
    products of A = M S)."""
    m00, m11, m22, m10, m20, m21 = M
    z0, z1, z2 = z
    n = z.shape[1]
    P = arena.take(3, 6, n)  # sym6 coefficients (xx, yy, zz, xy, xz, yz) of each row
    P[0, 1:] = 0.0
    P[1, 2] = P[1, 4] = P[1, 5] = 0.0
    h1, h2 = 0.5 * z1, 0.5 * z2
    # row 0: v_0 = z0 M_0 / 2, M_0 = (m00, 0, 0)
    np.multiply(m00 * m00, 0.5 * z0, out=P[0, 0])
    # row 1: v_1 = z0 M_0 + z1 M_1 / 2, M_1 = (m10, m11, 0)
    x0 = z0 * m00
    x0 += h1 * m10
    x1 = h1 * m11
    np.multiply(x0, m10, out=P[1, 0])
    np.multiply(x1, m11, out=P[1, 1])
    np.multiply(x0, m11, out=P[1, 3])
    P[1, 3] += x1 * m10
    # row 2: v_2 = z0 M_0 + z1 M_1 + z2 M_2 / 2, M_2 = (m20, m21, m22)
    y0 = z0 * m00
    y0 += z1 * m10
    y0 += h2 * m20
    y1 = z1 * m11
    y1 += h2 * m21
    y2 = h2 * m22
    np.multiply(y0, m20, out=P[2, 0])
    np.multiply(y1, m21, out=P[2, 1])
    np.multiply(y2, m22, out=P[2, 2])
    np.multiply(y0, m21, out=P[2, 3])
    P[2, 3] += y1 * m20
    np.multiply(y0, m22, out=P[2, 4])
    P[2, 4] += y2 * m20
    np.multiply(y1, m22, out=P[2, 5])
    P[2, 5] += y2 * m21
    out -= np.einsum("qkn,ikn->qin", S, P, out=arena.take(*out.shape))


# ------------------------------------------------ one pair, dense 3x3
# (a Python callback per pair: fewer, larger numpy calls)

# [E_k]x for the unit vectors E_k, stacked (3, 3, 3)
SKEW_BASIS = np.array(
    [[[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
     [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],
     [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]]
)


def commutator_right_dense(R: np.ndarray, V: np.ndarray) -> np.ndarray:
    """dU/dd_j for U = R V R^T and R -> R Exp(d): R ([E_j]x V - V [E_j]x) R^T,
    stacked (3, 3, 3)."""
    KV = SKEW_BASIS @ V
    return R @ (KV + np.transpose(KV, (0, 2, 1))) @ R.T  # (K V)^T = -V K


_STRICT_LOWER = np.tril(np.ones((3, 3)), -1)


def _cholesky_inverse_3x3(S: np.ndarray) -> np.ndarray | None:
    """M = L^-1 for S = L L^T (3x3), in scalar arithmetic (numpy's linalg
    calls cost ~10 us each on a 3x3); None if S is not numerically PD."""
    (s00, s01, s02), (_, s11, s12), (_, _, s22) = S.tolist()
    floor = PIVOT_RTOL * (s00 + s11 + s22) / 3.0
    if not s00 > floor:
        return None
    l00 = math.sqrt(s00)
    l10, l20 = s01 / l00, s02 / l00
    p1 = s11 - l10 * l10
    if not p1 > floor:
        return None
    l11 = math.sqrt(p1)
    l21 = (s12 - l20 * l10) / l11
    p2 = s22 - l20 * l20 - l21 * l21
    if not p2 > floor:
        return None
    l22 = math.sqrt(p2)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 * m11
    m21 = -l21 * m11 * m22
    m20 = -(m21 * l10 + m22 * l20) * m00
    return np.array([[m00, 0.0, 0.0], [m10, m11, 0.0], [m20, m21, m22]])


def whiten_dense(e: np.ndarray, Sigma: np.ndarray, e_D_x: np.ndarray | None, Sigma_D_x: np.ndarray | None):
    """:func:`whiten` for one pair: e (3,), Sigma (3, 3), e_D_x (3, P),
    Sigma_D_x (Q, 3, 3) for the first Q coordinates. Returns z (3,) and
    z_D_x (3, P) or None."""
    M = _cholesky_inverse_3x3(Sigma)
    if M is None:
        raise SingularCovarianceError(
            "Expected the covariance of the residual to be positive definite at the current estimate, "
            "got a singular one (both sides of the pair are singular along the same direction)"
        )
    z = M @ e
    if e_D_x is None:
        return z, None
    z_D_x = M @ e_D_x
    if Sigma_D_x is not None:
        Y = M @ Sigma_D_x @ M.T  # (Q, 3, 3)
        # Phi(Y) z = (strict lower part of Y) z + diag(Y) z / 2
        phi_z = (Y * _STRICT_LOWER) @ z + 0.5 * np.diagonal(Y, axis1=1, axis2=2) * z
        z_D_x[:, : len(Sigma_D_x)] -= phi_z.T
    return z, z_D_x
