"""Input validation shared by every estimator and factor.

Everything user-facing passes through :func:`validate_pairs` (or the smaller
helpers), which returns float64 copies in the internal layout and raises a
``ValueError`` of the form "Expected ..., got ..." on bad input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import linalg as la
from .exceptions import DegenerateGeometryError

# Relative tolerances. Symmetry: a covariance computed in floating point (e.g.
# J V J^T) is symmetric to a few ulps of its largest entry; 1e-8 leaves room
# for user-side round-off while catching transposition mistakes.
SYMMETRY_RTOL = 1e-8
# Positive semidefiniteness: principal minors may be negative by round-off,
# of the order of eps times the matrix scale to the minor's power.
PSD_RTOL = 1e-10
# A summed covariance V0' + V0 is treated as singular when its condition
# number exceeds ~1e13 (between 1.1e12 and 1e13: the test is
# det / (c2 tr) <= SINGULAR_RTOL, see _linalg.relative_min_eigenvalue), beyond
# which its inverse (accurate to ~eps * cond) keeps fewer than 2 digits.
SINGULAR_RTOL = 1e-13


def shape_of(a) -> str:
    """The shape of ``a`` as text, e.g. "(4, 2)", for "Expected ..., got ..." messages."""
    return str(tuple(np.shape(a)))


def as_points(x, name: str, n: int | None = None) -> np.ndarray:
    """Validate an (N, 3) array of finite points; returns a float64 copy."""
    return np.ascontiguousarray(points_rows(x, name, n).T)


def points_rows(x, name: str, n: int | None = None, out: np.ndarray | None = None) -> np.ndarray:
    """:func:`as_points` in the internal layout: a (3, N) float64 copy (one
    blockwise transposing copy of the input, then one finiteness pass), into
    ``out`` (3, N) when given."""
    return _finite_rows(_point_array(x, name, n), name, out)


def _point_array(x, name: str, n: int | None = None) -> np.ndarray:
    """``x`` as a float64 (N, 3) array (no copy where it is one), with the
    messages for anything else."""
    if x is None:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape (N, 3), got None")
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape (N, 3), got {type(x).__name__}") from exc
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"Expected `{name}` to have shape (N, 3), got {shape_of(a)}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"Expected `{name}` to have shape ({n}, 3) to match `r`, got {shape_of(a)}")
    return a


def _finite_rows(a: np.ndarray, name: str, out: np.ndarray | None = None) -> np.ndarray:
    """The (N, 3) array ``a`` transposed into (3, N) (``out`` when given),
    checked finite."""
    P = la.transposed(a, out)
    if not np.isfinite(P).all():
        i = int(np.argmin(np.isfinite(P).all(axis=0)))
        raise ValueError(f"Expected finite values in `{name}`, got {a[i].tolist()} at index {i}")
    return P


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
    # one blockwise pass to contiguous component rows
    la.transposed(a, C)
    np.copyto(S[:3], C[0::4])  # xx, yy, zz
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
    with np.errstate(invalid="ignore"):
        ok &= half_asym <= top
        la.ldl_pivots_into(S, C[:4])
        ok &= np.minimum(np.minimum(C[1], C[2]), S[0]) > 0.0
    if not ok.all():
        rest = np.flatnonzero(~ok)
        _covariance_exact(a[rest], name, rest + offset)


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
    if not ok.all():
        rest = np.flatnonzero(~ok)
        ok[rest] = la.relative_min_eigenvalue(Vs[:, rest]) > SINGULAR_RTOL
    return ok


@dataclass(frozen=True)
class PairData:
    """Validated point pairs in the internal layout.

    r, rp : (3, N) points before and after the rotation (r' = R r).
    V, Vp : (6, N) their covariances (V0[r_a], V0[r'_a]) in sym6 layout.
    """

    r: np.ndarray
    rp: np.ndarray
    V: np.ndarray
    Vp: np.ndarray

    @property
    def n(self) -> int:
        return self.r.shape[1]


def validate_pairs(r, r_prime, cov, cov_prime, *, min_points: int = 3, check_geometry: bool = True) -> PairData:
    """Validate the common inputs of every estimator.

    Raises
    ------
    ValueError
        On wrong shapes, fewer than ``min_points`` pairs, non-finite values,
        covariances that are not symmetric positive semidefinite, or a pair whose
        summed covariance V0[r] + V0[r'] is singular.
    DegenerateGeometryError
        When all points lie on one line through the origin.
    """
    a = _point_array(r, "r")
    n = a.shape[0]
    # The four stacks in one (18, N) allocation: numpy backs arrays of 4 MB
    # and more with transparent huge pages where the OS offers them (Linux),
    # one page fault per 2 MB instead of 512; at N = 1e5 the fresh pages of
    # four separate stacks cost ~3 ms, as much as their checks.
    out = np.empty((18, n))
    r = _finite_rows(a, "r", out[0:3])
    rp = points_rows(r_prime, "r_prime", n, out=out[3:6])
    if n < min_points:
        raise ValueError(f"Expected at least {min_points} point pairs, got {n}")
    # one block-sized buffer for both sides' component rows and the sum's test
    # (a fresh (10, N) one costs its page faults: ~2 ms at N = 1e5)
    parts = la.blocks(n, _BLOCK)
    scratch = np.empty((10, parts[0].stop))
    V = as_covariances(cov, "cov", n, scratch, out=out[6:12])
    Vp = as_covariances(cov_prime, "cov_prime", n, scratch, out=out[12:18])
    # The covariance of r' - R r is V0' + R V0 R^T; it must be invertible. Its
    # determinant depends on R only through the orientation of V0, so checking
    # the two parts' combined rank here (at R = I, and by the trace-scaled
    # determinant) catches the practical cases: both sides noise-free, or both
    # singular along the same direction.
    for sl in parts:
        start, stop = sl.start, sl.stop
        Vs = scratch[:6, : stop - start]
        with np.errstate(over="ignore"):
            np.add(V[:, start:stop], Vp[:, start:stop], out=Vs)
        if not np.isfinite(Vs).all():
            i = int(np.argmin(np.isfinite(Vs).all(axis=0))) + start
            raise ValueError(
                f"Expected covariances whose sum cov[a] + cov_prime[a] is finite, got an overflow at index {i}"
            )
        bad = ~_regular(Vs, scratch[6:, : stop - start])
        if bad.any():
            i = int(np.argmax(bad))
            ev = np.linalg.eigvalsh(la.from_sym6(Vs[:, i : i + 1])[0])
            raise ValueError(
                "Expected the summed covariance cov[a] + cov_prime[a] of every pair to be positive definite "
                f"(condition number below ~1e13), got a singular one at index {i + start} (eigenvalues "
                f"{np.array2string(ev, precision=3)}); at most one side of a pair may be noise-free"
            )
    data = PairData(r, rp, V, Vp)
    if check_geometry:
        check_observable(data)
    return data


# A rotation about a line is unobservable when all points lie on it. Test: the
# second singular value of the stacked points P = (r, r') below 1e-10 of the
# first (singular values carry an absolute error ~eps * s_max, so 1e-10 is
# far above round-off): points on one line to 1e-10 relative.
COLLINEAR_RTOL = 1e-10


def check_not_collinear(P: np.ndarray, centred: bool = False, name: str | None = None) -> None:
    """Raise DegenerateGeometryError when the (3, M) points P lie on one line
    (through the origin, or through their centroid when ``centred``).
    ``name`` (e.g. "`r`") is the side the points come from, for the message.

    The 3x3 scatter P P^T screens cheaply; only when it is nearly rank one
    (its eigenvalues carry errors ~eps s_max^2, so they cannot resolve ratios
    below ~1e-8 of the singular values) is the SVD of P computed."""
    if P.size:
        # the screen below from the scatter itself, without the two passes
        # for max |P|, where its trace can neither over- nor underflow
        # (entries between ~1e-100 and ~1e100, as the scaled test's)
        G = la.gram(P, P)
        tr = float(G[0, 0] + G[1, 1] + G[2, 2])
        if 1e-200 < tr < 1e200:
            (xx, xy, xz), (_, yy, yz), (_, _, zz) = (G / tr).tolist()
            if xx * yy - xy * xy + xx * zz - xz * xz + yy * zz - yz * yz > 3e-10:
                return
    m = max(float(P.max()), -float(P.min())) if P.size else 0.0
    if m > 0:
        # a relative test: P P^T / m^2, from the scatter of P itself where that
        # cannot over- or underflow (no scaled copy of P), else of P / m
        if 1e-100 < m < 1e100:
            G = la.gram(P, P) / (m * m)
            P_scaled = None
        else:
            P_scaled = P / m
            G = la.gram(P_scaled, P_scaled)
        # lambda_2 / lambda_3 >= c2 / (3 tr^2) (c2: the sum of the principal
        # 2x2 minors, <= 3 lambda_2 lambda_3; lambda_3 <= tr): a screen
        # without eigh, whose round-off (~eps) is far below its threshold
        (xx, xy, xz), (_, yy, yz), (_, _, zz) = G.tolist()
        tr = xx + yy + zz
        c2 = xx * yy - xy * xy + xx * zz - xz * xz + yy * zz - yz * yz
        if tr > 0 and c2 > 3e-10 * tr * tr:
            return
        w, U = np.linalg.eigh(G)
        if w[-1] > 0 and w[1] > 1e-10 * w[-1]:
            return
        P = P / m if P_scaled is None else P_scaled
    U, sv, _ = np.linalg.svd(P, full_matrices=False)
    if sv[0] > 0 and sv[1] > COLLINEAR_RTOL * sv[0]:
        return
    points = "All points" if name is None else f"All points of {name}"
    if not sv[0] > 0:
        where = "coincide" if centred else "are at the origin"
        raise DegenerateGeometryError(f"{points} {where}: the rotation is unobservable", axis=None)
    axis = U[:, 0]
    where = "one line" if centred else "one line through the origin"
    raise DegenerateGeometryError(
        f"{points} lie on {where}, along the axis {np.array2string(axis, precision=6)}: "
        "the rotation about that axis is unobservable. Add points off that line.",
        axis=axis,
    )


def check_sides_not_collinear(r: np.ndarray, rp: np.ndarray, centred: bool = False) -> None:
    """Each side's (3, N) points must not lie on one line (through the origin,
    or through their centroid when ``centred``).

    If the points of one side lie on a line along u, the residuals
    r'_a - R r_a do not change when R is followed (u in the frame of r) or
    preceded (u in the frame of r') by a rotation about that line: only the
    orientation of the covariances, not the data, would then pick the angle
    about it (the information matrix is singular at the true values). Testing
    the two sides stacked together misses this whenever R moves the line, as
    r on u and r' on R u span a plane. The axis reported is that of the first
    collinear side, in its own frame."""
    check_not_collinear(r, centred, "`r`")
    check_not_collinear(rp, centred, "`r_prime`")


def check_observable(data: PairData) -> None:
    check_sides_not_collinear(data.r, data.rp)


def as_rotation_matrix(R, name: str = "R") -> np.ndarray:
    """Accept a 3x3 rotation matrix, a gtsam.Rot3, or a unit quaternion
    (w, x, y, z); returns a float64 3x3 matrix."""
    if hasattr(R, "matrix") and callable(R.matrix):
        R = R.matrix()
    a = np.array(R, dtype=np.float64)
    if a.shape == (4,):
        from .rotation import quat_to_matrix

        nq = np.linalg.norm(a)
        if not np.isfinite(nq) or abs(nq - 1.0) > 1e-6:
            raise ValueError(f"Expected `{name}` as a unit quaternion (w, x, y, z), got norm {nq:.6g}")
        return quat_to_matrix(a)
    if a.shape != (3, 3):
        raise ValueError(f"Expected `{name}` to be a 3x3 rotation matrix, a gtsam.Rot3 or a quaternion, got shape {shape_of(a)}")
    if not np.isfinite(a).all():
        raise ValueError(f"Expected finite values in `{name}`, got {a.tolist()}")
    err = np.abs(a.T @ a - np.eye(3)).max()
    if err > 1e-6 or np.linalg.det(a) < 0:
        raise ValueError(
            f"Expected `{name}` to be a proper rotation matrix (R^T R = I, det R = +1), got "
            f"|R^T R - I| = {err:.3g}, det = {np.linalg.det(a):.6g}"
        )
    return a
