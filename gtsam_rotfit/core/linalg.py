"""Vectorized small linear algebra in structure-of-arrays layout.

A stack of N symmetric 3x3 matrices is stored as an array ``S`` of shape
(6, N) with components ``(xx, yy, zz, xy, xz, yz)``; a stack of N vectors as
shape (3, N). Every operation is a handful of element-wise operations on
contiguous length-N rows, which is an order of magnitude faster in numpy than
``np.linalg.inv`` or ``matmul`` on (N, 3, 3) stacks (measured: 0.05 ms per
element-wise op vs 40 ms for ``inv`` at N = 1e5).
"""

from __future__ import annotations

import numpy as np

# (row, col) of each of the 6 stored components
SYM_INDEX = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
# full 3x3 index -> component
FULL_INDEX = np.array([[0, 3, 4], [3, 1, 5], [4, 5, 2]])


def to_sym6(cov: np.ndarray) -> np.ndarray:
    """(N, 3, 3) symmetric -> (6, N); symmetrizes by averaging."""
    c = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return np.ascontiguousarray(
        np.stack([c[:, i, j] for i, j in SYM_INDEX], axis=0)
    )


def from_sym6(S: np.ndarray) -> np.ndarray:
    """(6, N) -> (N, 3, 3)."""
    return np.moveaxis(S[FULL_INDEX], -1, 0)


def det(S: np.ndarray) -> np.ndarray:
    xx, yy, zz, xy, xz, yz = S
    return xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)


def ldl(S: np.ndarray):
    """LDL^T factorization S = L D L^T of each symmetric matrix (L unit lower
    triangular), without pivoting; returns (d1, d2, d3, l21, l31, l32).

    For positive definite S this is backward stable (Cholesky), so the
    pivots, their product det S and the inverse built from them are accurate
    to ~eps * cond(S) relative; the cofactor formulas lose ~eps * cond(S)^2
    when two eigenvalues are small (e.g. a covariance 1e4 times longer along a
    ray than across it: cond 1e8, cofactor det with no correct digit).
    Zero pivots (singular S) give inf/nan, which callers treat as singular."""
    xx, yy, zz, xy, xz, yz = S
    with np.errstate(divide="ignore", invalid="ignore"):
        l21 = xy / xx
        l31 = xz / xx
        d2 = yy - l21 * xy
        t = yz - l31 * xy  # l32 * d2
        l32 = t / d2
        d3 = zz - l31 * xz - l32 * t
    return xx, d2, d3, l21, l31, l32


def relative_min_eigenvalue(S: np.ndarray) -> np.ndarray:
    """det S / (c2 tr S) per matrix, c2 the sum of the principal 2x2 minors.

    For positive definite S with eigenvalues l1 <= l2 <= l3 this lies in
    [1 / (9 cond), 1 / cond] (det / c2 is within a factor 3 below l1, tr S
    within a factor 3 above l3), so comparing it with a tolerance is a
    condition-number test. det comes from the LDL^T pivots (accurate; see
    :func:`ldl`); c2 >= l2 l3 has only eps * l3 / l2 relative error. Not
    positive (or nan) for singular and indefinite S. Computed on S / tr S
    (the ratio is scale-free; det of S itself under- or overflows beyond
    entries of ~1e-100 or ~1e100)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        S = S / (S[0] + S[1] + S[2])
        xx, yy, zz, xy, xz, yz = S
        d1, d2, d3, *_ = ldl(S)
        c2 = (xx * yy - xy * xy) + (xx * zz - xz * xz) + (yy * zz - yz * yz)
        return (d1 * d2 * d3) / (c2 * (xx + yy + zz))


def inv(S: np.ndarray):
    """Inverse of each symmetric positive definite matrix, from its LDL^T
    factors (:func:`ldl`): S^-1 = sum_k m_k m_k^T / d_k with m_k the rows of
    L^-1. Accurate to ~eps * cond(S) relative, where cofactors lose
    ~eps * cond(S)^2 (11% error at cond 1e8 with two small eigenvalues).
    Returns (Sinv (6, N), det (N,)); singular S gives non-finite entries."""
    d1, d2, d3, l21, l31, l32 = ldl(S)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a = l21 * l32 - l31  # L^-1 = [[1, 0, 0], [-l21, 1, 0], [a, -l32, 1]]
        i1, i2, i3 = 1.0 / d1, 1.0 / d2, 1.0 / d3
        a3, l32_3 = a * i3, l32 * i3
        W = np.stack([
            i1 + l21 * l21 * i2 + a * a3,  # xx
            i2 + l32 * l32_3,  # yy
            i3,  # zz
            -l21 * i2 - a * l32_3,  # xy
            a3,  # xz
            -l32_3,  # yz
        ])
        return W, d1 * d2 * d3


def matvec(S: np.ndarray, v: np.ndarray) -> np.ndarray:
    """S v for each point: S (6, N), v (3, N) -> (3, N)."""
    xx, yy, zz, xy, xz, yz = S
    x, y, z = v
    out = np.empty(v.shape)
    for row, (a, b, c) in zip(out, ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))):
        np.multiply(a, x, out=row)
        row += b * y
        row += c * z
    return out


def quad(S: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v^T S v for each point -> (N,)."""
    xx, yy, zz, xy, xz, yz = S
    x, y, z = v
    return xx * x * x + yy * y * y + zz * z * z + 2.0 * (xy * x * y + xz * x * z + yz * y * z)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for (3, N) stacks (also broadcasts a (3, 1) constant)."""
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def skew_congruence_sum(p: np.ndarray, S: np.ndarray) -> np.ndarray:
    """sum_a [p_a]x S_a [p_a]x^T -> (3, 3), by dot products (no (6, N) temporaries)."""
    xx, yy, zz, xy, xz, yz = S
    a, b, c = p
    t00 = b * xz - c * xy
    t01 = b * yz - c * yy
    t02 = b * zz - c * yz
    t10 = c * xx - a * xz
    t11 = c * xy - a * yz
    t12 = c * xz - a * zz
    t20 = a * xy - b * xx
    t21 = a * yy - b * xy
    r00 = b @ t02 - c @ t01
    r11 = c @ t10 - a @ t12
    r22 = a @ t21 - b @ t20
    r01 = c @ t00 - a @ t02
    r02 = a @ t01 - b @ t00
    r12 = a @ t11 - b @ t10
    return np.array([[r00, r01, r02], [r01, r11, r12], [r02, r12, r22]])


def quad_sum(S: np.ndarray, v: np.ndarray) -> float:
    """sum_a v_a^T S_a v_a, by dot products."""
    xx, yy, zz, xy, xz, yz = S
    x, y, z = v
    return float((xx * x) @ x + (yy * y) @ y + (zz * z) @ z + 2.0 * ((xy * x) @ y + (xz * x) @ z + (yz * y) @ z))


def cross_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_a (a_a x b_a) -> (3,), by dot products."""
    return np.array([a[1] @ b[2] - a[2] @ b[1], a[2] @ b[0] - a[0] @ b[2], a[0] @ b[1] - a[1] @ b[0]])


def dot_sum(a: np.ndarray, b: np.ndarray) -> float:
    """sum_a a_a . b_a for (3, N) stacks."""
    return float(a[0] @ b[0] + a[1] @ b[1] + a[2] @ b[2])


_BASIS = np.zeros((6, 3, 3))
for _k, (_i, _j) in enumerate(SYM_INDEX):
    _BASIS[_k, _i, _j] = _BASIS[_k, _j, _i] = 1.0
_ROWS = np.array([i for i, _ in SYM_INDEX])
_COLS = np.array([j for _, j in SYM_INDEX])


def _sym6_of_stack(F: np.ndarray) -> np.ndarray:
    """(6, 3, 3) images of the basis -> 6x6 matrix (columns), symmetrized."""
    return (0.5 * (F[:, _ROWS, _COLS] + F[:, _COLS, _ROWS])).T


def congruence_matrix(A: np.ndarray, B: np.ndarray | None = None) -> np.ndarray:
    """6x6 matrix of the map S -> Sym(A S B^T) on symmetric matrices
    (B = A by default: S -> A S A^T). With the same coefficients at every
    point, applying it costs one (6, 6) @ (6, N) product."""
    B = A if B is None else B
    return _sym6_of_stack(A @ _BASIS @ B.T)


def left_multiply_matrix(A: np.ndarray) -> np.ndarray:
    """6x6 matrix of S -> S[A S] = (A S + S A^T) / 2."""
    return _sym6_of_stack(A @ _BASIS)


def sum_full(S: np.ndarray) -> np.ndarray:
    """Sum over points of a (6, N) stack -> (3, 3)."""
    return S.sum(axis=1)[FULL_INDEX]


def min_principal_minors(S: np.ndarray):
    """Per point: the smallest diagonal entry, the smallest 2x2 principal minor
    and the determinant. A symmetric matrix is positive semidefinite iff all
    its principal minors are >= 0."""
    xx, yy, zz, xy, xz, yz = S
    d1 = np.minimum(np.minimum(xx, yy), zz)
    d2 = np.minimum(np.minimum(xx * yy - xy * xy, xx * zz - xz * xz), yy * zz - yz * yz)
    return d1, d2, det(S)
