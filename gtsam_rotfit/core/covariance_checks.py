"""The covariance tests of input validation (:mod:`.validation`): each
(N, 3, 3) stack symmetric positive semidefinite, and each pair's summed
covariance V0 + V0' regular; fast-accept tests in numpy blocks, the exact
tests for the pairs they do not accept. core/_fastcheck.c implements the
fast tests (:func:`_fast_accept`, :func:`_regular_fast`) operation for
operation."""

from __future__ import annotations

import numpy as np

from . import linalg as la


def shape_of(a) -> str:
    """The shape of ``a`` as text, e.g. "(4, 2)", for "Expected ..., got ..." messages."""
    return str(tuple(np.shape(a)))

# Relative tolerances. Symmetry: a covariance computed in floating point (e.g.
# J V J^T) is symmetric to a few ulps of its largest entry; 1e-8 leaves room
# for user-side round-off while catching transposition mistakes.
SYMMETRY_RTOL = 1e-8
# Positive semidefiniteness: principal minors may be negative by round-off,
# of the order of eps times the matrix scale to the minor's power.
PSD_RTOL = 1e-10
# A summed covariance V0' + V0 is treated as singular when its condition
# number exceeds ~1e13 (between 1.1e12 and 1e13: the test is
# det / (c2 tr) <= SINGULAR_RTOL, see core.linalg.relative_min_eigenvalue), beyond
# which its inverse (accurate to ~eps * cond) keeps fewer than 2 digits.
SINGULAR_RTOL = 1e-13


def as_covariances(c, name: str, n: int, scratch: np.ndarray | None = None,
                   out: np.ndarray | None = None) -> np.ndarray:
    """Validate (N, 3, 3) or (3, 3) symmetric PSD covariances; returns (6, N)
    (written into ``out`` when given).

    Works on the nine component rows (no (N, 3, 3) temporaries), in place
    in them, in blocks of _BLOCK pairs that stay in cache (``scratch``: an
    optional (>= 9, >= the first block's length) buffer for them), so that validation
    costs about one pass over the input even at N = 1e5; a shared (3, 3)
    matrix is validated once.
    """
    if c is None:  # np.asarray(None, float) is a 0-d NaN: say None, not "got ()"
        raise ValueError(f"Expected `{name}` to be a numeric array of shape ({n}, 3, 3) or (3, 3), got None")
    try:
        a = np.asarray(c, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"Expected `{name}` to be a numeric array of shape ({n}, 3, 3) or (3, 3), got {type(c).__name__}"
        ) from exc
    shared = a.shape == (3, 3)
    if shared:
        a = a[None]
    elif a.shape != (n, 3, 3):
        raise ValueError(f"Expected `{name}` to have shape ({n}, 3, 3) or (3, 3), got {shape_of(a)}")
    m = a.shape[0]
    S = np.empty((6, m)) if out is None or shared else out
    flat = a.reshape(-1, 9)
    parts = la.blocks(m, _BLOCK)
    B = parts[0].stop
    C = scratch[:9, :B] if scratch is not None and scratch.shape[1] >= B else np.empty((9, B))
    for sl in parts:
        _covariance_block(flat[sl], S[:, sl], C[:, : sl.stop - sl.start], name, sl.start)
    if shared:
        if out is None:
            return np.repeat(S, n, axis=1)
        np.copyto(out, S)
        return out
    return S


# Pairs per block of the covariance checks: the block's nine component rows
# and its temporaries stay in the CPU caches (one pass over the input).
_BLOCK = 8192


def _covariance_block(a: np.ndarray, S: np.ndarray, C: np.ndarray, name: str, offset: int) -> None:
    """:func:`as_covariances` on the (B, 9) rows ``a`` of pairs offset..:
    their sym6 form into S (6, B), with C (9, B) as scratch; messages name
    the pair's index among all pairs.

    A fast test accepts the usual pairs in ~20 array operations: finite,
    symmetric to SYMMETRY_RTOL relative to the largest diagonal entry (which,
    for a PSD matrix, is its largest entry: a stricter test than the exact
    one's), and all LDL^T pivots positive. Non-finite entries cannot pass it:
    they make the largest diagonal entry non-finite or the asymmetry NaN or
    infinite. The other pairs (singular covariances such as a noise-free
    side, and all bad ones) take the exact tests of :func:`_covariance_exact`,
    which decide and word the error as if every pair had taken them."""
    ok = _fast_accept(a, S, C)
    if not ok.all():
        rest = np.flatnonzero(~ok)
        _covariance_exact(a[rest], name, rest + offset)


def _fast_accept(a: np.ndarray, S: np.ndarray, C: np.ndarray) -> np.ndarray:
    """:func:`_covariance_block`'s fast test of the (B, 9) rows ``a``: their
    sym6 form into S (6, B) (C (9, B) scratch); returns which are accepted
    (core/_fastcheck.c's cov_accept is the same test, operation for
    operation)."""
    # one blockwise pass to contiguous component rows
    la.transposed(a, C)
    np.copyto(S[:3], C[0::4])  # xx, yy, zz
    # (non-finite entries make NaNs here silently: the exact tests word them)
    with np.errstate(invalid="ignore"):
        C *= 0.5  # halves first: (u + l) / 2 and u - l overflow for entries near the float maximum
        for k, (u, l) in enumerate(((1, 3), (2, 6), (5, 7))):  # (xy, yx), (xz, zx), (yz, zy)
            np.add(C[u], C[l], out=S[3 + k])
            C[u] -= C[l]  # half the asymmetry
        half_asym, top = C[1], C[0]
        np.abs(C[1:3], out=C[1:3])
        np.abs(C[5], out=C[5])
        np.maximum(C[1], C[2], out=half_asym)
        np.maximum(half_asym, C[5], out=half_asym)
        np.maximum(S[0], S[1], out=top)
        np.maximum(top, S[2], out=top)
        ok = np.isfinite(top)
        np.maximum(top, np.finfo(float).tiny, out=top)
        top *= 0.5 * SYMMETRY_RTOL
        ok &= half_asym <= top
        la.ldl_pivots_into(S, C[:4])
        ok &= np.minimum(np.minimum(C[1], C[2]), S[0]) > 0.0
    return ok


def _covariance_exact(a: np.ndarray, name: str, index: np.ndarray) -> None:
    """The exact tests of :func:`_covariance_block` on the (K, 9) rows ``a``
    of the pairs ``index``: finite, symmetric to SYMMETRY_RTOL of the largest
    entry, positive semidefinite up to PSD_RTOL (by principal minors where
    a pivot is not positive); raises for the first failing pair (the first
    non-finite one, else the first asymmetric one, else the first that is not
    PSD)."""
    C = la.transposed(a)
    if not np.isfinite(C).all():
        i = int(np.argmin(np.isfinite(C).all(axis=0)))
        raise ValueError(f"Expected finite values in `{name}`, got non-finite entries at index {index[i]}")
    S = np.empty((6, C.shape[1]))
    np.copyto(S[:3], C[[0, 4, 8]])
    half_asym = C[[1, 2, 5]]  # (xy, xz, yz); C[3], C[6], C[7] are (yx, zx, zy)
    for k, (u, l) in enumerate(((1, 3), (2, 6), (5, 7))):
        C[l] *= 0.5
        np.multiply(C[u], 0.5, out=S[3 + k])
        S[3 + k] += C[l]
        half_asym[k] *= 0.5
        half_asym[k] -= C[l]
    np.abs(half_asym, out=half_asym)
    asym = 2.0 * half_asym.max(axis=0)
    scale = np.abs(S).max(axis=0)
    bad = asym > SYMMETRY_RTOL * np.maximum(scale, np.finfo(float).tiny)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"Expected `{name}` to hold symmetric matrices, got an asymmetric one at index {index[i]} "
            f"(max |C - C^T| = {asym[i]:.3g}, max |C| = {scale[i]:.3g})"
        )
    # PSD. Fast accept: all LDL^T pivots positive -- such a matrix is positive
    # definite up to the factorization's backward error (~eps max|S|), far
    # inside the principal-minor test below; the others (singular ones such as
    # a noise-free side, and any not positive definite) take that exact test.
    w = np.empty((4, S.shape[1]))
    la.ldl_pivots_into(S, w)
    with np.errstate(invalid="ignore"):
        ok = np.minimum(np.minimum(w[1], w[2]), S[0]) > 0.0
    if not ok.all():
        rest = np.flatnonzero(~ok)
        Sr = S[:, rest]
        # minors of S / max|S|, which are O(1): those of S itself under- or
        # overflow beyond entries of ~1e-100 or ~1e100 (as s^3)
        d1, d2, d3 = la.min_principal_minors(Sr / np.maximum(scale[rest], np.finfo(float).tiny))
        ok[rest] = (d1 >= -PSD_RTOL) & (d2 >= -PSD_RTOL) & (d3 >= -PSD_RTOL)
    if not ok.all():
        i = int(np.argmin(ok))
        ev = np.linalg.eigvalsh(la.from_sym6(S[:, i : i + 1])[0])
        raise ValueError(
            f"Expected `{name}` to hold positive semidefinite matrices, got one with eigenvalues "
            f"{np.array2string(ev, precision=3)} at index {index[i]}"
        )


def _regular(Vs: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per pair: V0 + V0' regular, det / (c2 tr) > SINGULAR_RTOL
    (:func:`..linalg.relative_min_eigenvalue`). Fast accept from the LDL^T
    pivots: det / tr^3 is a lower bound of det / (c2 tr) (c2 <= tr^2),
    computed scale-free as the product of d_k / tr; the others by the exact
    test. ``w``: a (4, N) scratch."""
    ok = _regular_fast(Vs, w)
    if not ok.all():
        rest = np.flatnonzero(~ok)
        ok[rest] = la.relative_min_eigenvalue(Vs[:, rest]) > SINGULAR_RTOL
    return ok


def _regular_fast(Vs: np.ndarray, w: np.ndarray) -> np.ndarray:
    """:func:`_regular`'s fast accept alone (core/_fastcheck.c's is the same
    test, operation for operation)."""
    la.ldl_pivots_into(Vs, w)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
        inv_tr = w[0]
        np.add(Vs[0], Vs[1], out=inv_tr)
        inv_tr += Vs[2]
        np.divide(1.0, inv_tr, out=inv_tr)
        prod = w[3]
        np.multiply(Vs[0], inv_tr, out=prod)
        w[1] *= inv_tr
        prod *= w[1]
        w[2] *= inv_tr
        prod *= w[2]
        ok = prod > SINGULAR_RTOL
    return ok


def _check_sums(Vs: np.ndarray, w: np.ndarray, index) -> None:
    """The summed covariances Vs (6, K) finite and regular (:func:`_regular`,
    ``w`` (4, K) scratch); raises for the first bad one, named by ``index``:
    the offset of the first (int), or each one's index among all pairs."""
    if not np.isfinite(Vs).all():
        i = int(np.argmin(np.isfinite(Vs).all(axis=0)))
        raise ValueError(
            "Expected covariances whose sum cov[a] + cov_prime[a] is finite, got an overflow at index "
            f"{_index(index, i)}"
        )
    bad = ~_regular(Vs, w)
    if bad.any():
        i = int(np.argmax(bad))
        ev = np.linalg.eigvalsh(la.from_sym6(Vs[:, i : i + 1])[0])
        raise ValueError(
            "Expected the summed covariance cov[a] + cov_prime[a] of every pair to be positive definite "
            f"(condition number below ~1e13), got a singular one at index {_index(index, i)} (eigenvalues "
            f"{np.array2string(ev, precision=3)}); at most one side of a pair may be noise-free"
        )


def _index(index, i: int) -> int:
    return index + i if isinstance(index, int) else int(index[i])
