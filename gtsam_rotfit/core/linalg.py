"""Vectorized small linear algebra in structure-of-arrays layout.

A stack of N symmetric 3x3 matrices is stored as an array ``S`` of shape
(6, N) with components ``(xx, yy, zz, xy, xz, yz)``; a stack of N vectors as
shape (3, N). Every operation is a handful of element-wise operations on
contiguous length-N rows, which is an order of magnitude faster in numpy than
``np.linalg.inv`` or ``matmul`` on (N, 3, 3) stacks (those loop over the
N small matrices in LAPACK/BLAS calls).
"""

from __future__ import annotations

import contextlib
import threading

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


def _inv_from_ldl(d1, d2, d3, l21, l31, l32) -> np.ndarray:
    """S^-1 (6, N) from the LDL^T factors of :func:`ldl` (call under the
    caller's np.errstate)."""
    a = l21 * l32 - l31  # L^-1 = [[1, 0, 0], [-l21, 1, 0], [a, -l32, 1]]
    i1, i2, i3 = 1.0 / d1, 1.0 / d2, 1.0 / d3
    a3, l32_3 = a * i3, l32 * i3
    return np.stack([
        i1 + l21 * l21 * i2 + a * a3,  # xx
        i2 + l32 * l32_3,  # yy
        i3,  # zz
        -l21 * i2 - a * l32_3,  # xy
        a3,  # xz
        -l32_3,  # yz
    ])


def inv(S: np.ndarray):
    """Inverse of each symmetric positive definite matrix, from its LDL^T
    factors (:func:`ldl`): S^-1 = sum_k m_k m_k^T / d_k with m_k the rows of
    L^-1. Accurate to ~eps * cond(S) relative, where cofactors lose
    ~eps * cond(S)^2 (11% error at cond 1e8 with two small eigenvalues).
    Returns (Sinv (6, N), det (N,)); singular S gives non-finite entries."""
    d1, d2, d3, l21, l31, l32 = ldl(S)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        W = _inv_from_ldl(d1, d2, d3, l21, l31, l32)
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


_SYM_WEIGHTS = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])  # off-diagonal entries count twice


def quad_sum(S: np.ndarray, v: np.ndarray) -> float:
    """sum_a v_a^T S_a v_a (row-wise einsum: no threaded BLAS dot); where
    v v^T overflows (v huge where S is tiny), as sum_a v_a . (S_a v_a)."""
    with np.errstate(over="ignore", invalid="ignore"):
        q = float(_SYM_WEIGHTS @ np.einsum("kn,kn->k", S, outer6(v)))
    return q if np.isfinite(q) else dot_sum(v, matvec(S, v))


def cross_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_a (a_a x b_a) -> (3,), from the 3x3 Gram matrix sum_a a_a b_a^T."""
    G = gram(a, b)
    return np.array([G[1, 2] - G[2, 1], G[2, 0] - G[0, 2], G[0, 1] - G[1, 0]])


def dot_sum(a: np.ndarray, b: np.ndarray) -> float:
    """sum_a a_a . b_a for (3, N) stacks."""
    return float(np.einsum("in,in->", a, b))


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


# --------------------------------------------------------------------------
# Kernels with preallocated outputs and Gram-matrix sums: fewer passes over
# the stacks and no (N,)-sized temporaries (at large N their page faults cost
# more than the arithmetic).

#: The Levi-Civita symbol eps_ijk: ([x]x)_ij = -eps_ijk x_k.
LEVI_CIVITA = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    LEVI_CIVITA[_i, _j, _k], LEVI_CIVITA[_j, _i, _k] = 1.0, -1.0


def _skew_congruence_map() -> np.ndarray:
    """The (9, 36) matrix taking G[p, q] = sum_a (x_a x_a^T)_p S_a,q (sym6 x
    sym6) to sum_a [x_a]x^T S_a [x_a]x (3 x 3, raveled): that sum is linear
    in the Gram matrix G ([x]x^T S [x]x)_ij = eps_aic eps_bjd x_c x_d S_ab)."""
    K = np.empty((9, 36))
    for k in range(36):
        G = np.zeros(36)
        G[k] = 1.0
        T = G.reshape(6, 6)[FULL_INDEX][:, :, FULL_INDEX]  # T[c, d, a, b] = sum x_c x_d S_ab
        K[:, k] = np.einsum("aic,bjd,cdab->ij", LEVI_CIVITA, LEVI_CIVITA, T).ravel()
    return K


_SKEW_CONGRUENCE = _skew_congruence_map()


def outer6(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """x x^T per point in sym6 order, (3, N) -> (6, N) (into ``out`` if given)."""
    out = np.empty((6, x.shape[1])) if out is None else out
    for k, (i, j) in enumerate(SYM_INDEX):
        np.multiply(x[i], x[j], out=out[k])
    return out


def skew_congruence_sum(p: np.ndarray, S: np.ndarray, scratch: np.ndarray | None = None) -> np.ndarray:
    """sum_a [p_a]x S_a [p_a]x^T -> (3, 3), from the Gram matrix of the six
    products p_i p_j with the six components of S (one matrix product;
    ``scratch``: an optional (6, N) buffer for the products); where that
    overflows, by dot products in the order that does not."""
    with np.errstate(over="ignore", invalid="ignore"):
        F = skew_congruence_from_gram(gram(outer6(p, scratch), S))
    return F if np.isfinite(F).all() else _skew_congruence_sum_dots(p, S)


def _skew_congruence_sum_dots(p: np.ndarray, S: np.ndarray) -> np.ndarray:
    """sum_a [p_a]x S_a [p_a]x^T by dot products of [p]x S entries: the order of
    the products that stays finite when p is huge where S is tiny (a pair of
    covariance 1e-300 I: p ~ 1e298, p p^T overflows)."""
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


def skew_congruence_from_gram(G: np.ndarray) -> np.ndarray:
    """sum_a [x_a]x^T S_a [x_a]x (3, 3) from G = sum_a outer6(x_a) S_a^T (6, 6)."""
    return (_SKEW_CONGRUENCE @ G.ravel()).reshape(3, 3)


def inv_checked(S: np.ndarray):
    """:func:`inv` and :func:`relative_min_eigenvalue` from one LDL^T
    factorization: returns (Sinv (6, N), rel (N,)) with rel = det / (c2 tr),
    computed from the pivots scaled by 1 / tr (scale-free); where that
    under- or overflows (entries beyond ~1e100 or below ~1e-100) rel is
    recomputed by :func:`relative_min_eigenvalue`."""
    xx, yy, zz, xy, xz, yz = S
    d1, d2, d3, l21, l31, l32 = ldl(S)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
        W = _inv_from_ldl(d1, d2, d3, l21, l31, l32)
        inv_tr = 1.0 / (xx + yy + zz)
        # c2 / tr^2, the leading minor xx yy - xy^2 = d1 d2 from the factorization
        c2 = (d1 * d2 + (xx * zz - xz * xz) + (yy * zz - yz * yz)) * inv_tr * inv_tr
        rel = (d1 * inv_tr) * (d2 * inv_tr) * (d3 * inv_tr) / c2
    redo = ~np.isfinite(rel) | ~(c2 > 0.0)
    if redo.any():
        rel[redo] = relative_min_eigenvalue(S[:, redo])
    return W, rel


def ldl_pivots_into(S: np.ndarray, out: np.ndarray) -> None:
    """The LDL^T pivots d2, d3 of each symmetric S (6, N) into out[1], out[2]
    (d1 is S[0]), with out[0], out[3] as scratch; as :func:`ldl` without
    temporaries."""
    xx, yy, zz, xy, xz, yz = S
    l21, d2, d3, t = out[0], out[1], out[2], out[3]
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(xy, xx, out=l21)
        np.multiply(l21, xy, out=d2)
        np.subtract(yy, d2, out=d2)  # d2 = yy - xy^2 / xx
        np.multiply(l21, xz, out=t)
        np.subtract(yz, t, out=t)  # t = yz - xy xz / xx = l32 d2
        np.divide(xz, xx, out=l21)  # l31
        l21 *= xz
        np.subtract(zz, l21, out=d3)
        np.divide(t, d2, out=l21)  # l32 (before the product: t^2 overflows for entries ~1e154)
        l21 *= t
        d3 -= l21  # d3 = zz - l31 xz - l32 t


def inv_into(S: np.ndarray, W: np.ndarray, tmp: np.ndarray) -> bool:
    """W = S^-1 (as :func:`inv`, from the LDL^T factors) written into W (6, N)
    with ``tmp`` (6, N) as scratch. Returns whether every S is positive
    definite (all pivots positive); where not, W holds inf/nan there and the
    caller decides (e.g. by :func:`relative_min_eigenvalue`)."""
    xx, yy, zz, xy, xz, yz = S
    l21, l31, d2, t, l32, d3 = tmp
    W0, W1, W2, W3, W4, W5 = W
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
        np.multiply(l32, t, out=W0)
        d3 -= W0
        positive = bool(min(xx.min(), d2.min(), d3.min()) > 0.0) if xx.size else True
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
    return positive


def matvec_into(S: np.ndarray, x: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> np.ndarray:
    """out = S x per point (S (6, N), x (3, N)), ``tmp`` one (N,) scratch row."""
    xx, yy, zz, xy, xz, yz = S
    for row, (a, b, c) in zip(out, ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))):
        np.multiply(a, x[0], out=row)
        np.multiply(b, x[1], out=tmp)
        row += tmp
        np.multiply(c, x[2], out=tmp)
        row += tmp
    return out


def transposed(a: np.ndarray, out: np.ndarray | None = None, block: int = 2048) -> np.ndarray:
    """(N, k) -> contiguous (k, N) copy, through blocks of ``block`` rows that
    stay in cache (3x faster than one numpy transposing copy at N = 1e5)."""
    n, k = a.shape
    out = np.empty((k, n)) if out is None else out
    for s in range(0, n, block):
        np.copyto(out[:, s:s + block], a[s:s + block].T)
    return out


# OpenBLAS runs a matrix product on several threads once m n k exceeds
# 65536 x 4, and a dot product beyond 10000 elements; on a shared 2-core
# machine waking those threads costs more than the product (several times
# the single-threaded time of a 3N-element dot product). Products over the N pairs therefore run in column blocks
# below that size (single-threaded, in cache, the same result to round-off)
# and dot products by einsum (no BLAS).
_BLAS_MNK = 200_000


def blocks(n: int, size: int) -> list[slice]:
    """Slices of ``range(n)`` for processing N pairs in cache-sized blocks of
    about ``size``: one block up to 2 ``size`` (a second, small block costs
    more in per-call overhead than the cache saves), else equal blocks."""
    k = 1 if n <= 2 * size else -(-n // size)
    b = max(-(-n // k), 1)
    return [slice(a, min(a + b, n)) for a in range(0, n, b)]


def apply(K: np.ndarray, S: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """K S for a small K (k, m) and a stack S (m, N), blockwise."""
    out = np.empty((K.shape[0], S.shape[1])) if out is None else out
    b = max(256, _BLAS_MNK // (K.shape[0] * K.shape[1]))
    for i in range(0, S.shape[1], b):
        np.matmul(K, S[:, i:i + b], out=out[:, i:i + b])
    return out


def gram(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A B^T = sum_a A[:, a] B[:, a]^T for stacks A (k, N), B (m, N), blockwise."""
    n = A.shape[1]
    b = max(256, _BLAS_MNK // (A.shape[0] * B.shape[0]))
    if n <= b:
        return A @ B.T
    G = A[:, :b] @ B[:, :b].T
    for i in range(b, n, b):
        G += A[:, i:i + b] @ B[:, i:i + b].T
    return G


def dot(a: np.ndarray, b: np.ndarray) -> float:
    """sum of a * b over all entries (einsum: no threaded BLAS dot)."""
    return float(np.einsum("i,i->", np.ravel(a), np.ravel(b)))


class Arena:
    """Scratch memory reused by the blocks of repeated evaluations (a
    factor's linearizations): :meth:`take` hands out views of one buffer,
    in order, and :meth:`block` starts a block (the previous block's views
    are dead then). The buffer takes the largest block's size after the
    first evaluation, and from the second on nothing is allocated: fresh
    arrays of a few hundred kB each cost their page faults on every call
    once the process's heap is trimmed between calls, more than the
    arithmetic.

    An evaluation takes the arena by :meth:`lease` (``with arena.lease() as
    a``); a nested or concurrent lease of the same arena (the same factor in
    two graphs linearized at once) gets :data:`FRESH` instead, whose arrays
    are fresh, so no two evaluations share its buffer."""

    def __init__(self):
        self._buf = np.empty(0)
        self._used = 0
        self._high = 0
        self._busy = False
        self._lock = threading.Lock()

    def __reduce__(self):
        # scratch, not state: a pickled arena is a new empty one
        return Arena, ()

    @contextlib.contextmanager
    def lease(self):
        """This arena for one evaluation, or FRESH while it is leased."""
        with self._lock:
            mine = not self._busy
            self._busy = True
        if not mine:
            yield FRESH
            return
        try:
            self._used = 0
            yield self
        finally:
            self._high = max(self._high, self._used)
            self._used = 0
            if self._high > self._buf.size:
                self._buf = np.empty(self._high)
            with self._lock:
                self._busy = False

    def block(self) -> None:
        """Start a block: earlier views may be overwritten from here on. (The
        buffer grows only between evaluations: within one, the blocks' fresh
        arrays recycle each other's memory, and a factor linearized once, as
        fit_pose's verification, allocates nothing more than before.)"""
        self._high = max(self._high, self._used)
        self._used = 0

    def take(self, *shape: int) -> np.ndarray:
        """An uninitialized float64 array of ``shape`` (a view of the buffer
        while it has room, else a fresh one)."""
        size = 1
        for k in shape:
            size *= k
        start = self._used
        self._used += size
        if self._used > self._buf.size:
            return np.empty(shape)
        return self._buf[start:self._used].reshape(shape)


class _Fresh:
    """The arena interface with fresh arrays (no reuse)."""

    def block(self) -> None:
        pass

    def take(self, *shape: int) -> np.ndarray:
        return np.empty(shape)


FRESH = _Fresh()
