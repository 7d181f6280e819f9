"""Input validation shared by every estimator and factor.

Everything user-facing passes through :func:`validate_pairs` (or the smaller
helpers), which returns float64 copies in the internal layout and raises a
``ValueError`` of the form "Expected ..., got ..." on bad input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import linalg as la
from .covariance_checks import (  # noqa: F401 (SINGULAR_RTOL and shape_of: this module's interface too)
    _BLOCK,
    SINGULAR_RTOL,
    SYMMETRY_RTOL,
    _check_sums,
    _covariance_exact,
    as_covariances,
    shape_of,
)
from .exceptions import DegenerateGeometryError

try:  # the optional compiled pass (setup.py; absent where no C compiler built it)
    from . import _fastcheck
except ImportError:  # pragma: no cover - depends on the install
    _fastcheck = None

# validate_pairs runs its fast-accept tests in one compiled pass
# (core/_fastcheck.c) where that is installed. The numpy tests cost ~20
# passes over the (9, N) component rows, the collinearity screen two more,
# and ~80 us of fixed costs; the compiled pass reads each pair once and sums
# the scatters on the way, several times faster at every N
# (benchmarks/bench_pose.py prints validation's share of fns).
FUSED = _fastcheck is not None  # whether the compiled pass is installed (set False to force numpy)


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

    def pairs(self, sl: slice) -> "PairData":
        """The pairs ``sl`` (views, no copy)."""
        return PairData(self.r[:, sl], self.rp[:, sl], self.V[:, sl], self.Vp[:, sl])


def validate_pairs(r, r_prime, cov, cov_prime, *, min_points: int = 3, check_geometry: bool = True) -> PairData:
    """Validate the common inputs of every estimator.

    Where the compiled pass is installed (FUSED), the fast-accept tests run
    in one pass over the pairs (core/_fastcheck.c), and only
    the pairs it flags take the exact numpy tests; the result, and the error
    raised for bad input, are those of the numpy tests.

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
    # four separate stacks cost as much as their checks.
    out = np.empty((18, n))
    fused = _fused_inputs(a, r_prime, cov, cov_prime, n) if FUSED and _at_least(n, min_points) else None
    scatter = np.empty((2, 6))  # the compiled pass's sum r r^T and sum r' r'^T (sym6)
    if fused is None or not _validate_fused(*fused, out, scatter):
        _validate_numpy(a, r_prime, cov, cov_prime, min_points, out)
        scatter = None
    data = PairData(out[0:3], out[3:6], out[6:12], out[12:18])
    if check_geometry:
        check_observable(data, None if scatter is None else la.from_sym6(scatter.T))
    return data


def _at_least(n: int, min_points) -> bool:
    """n >= max(1, min_points) for an integer min_points (else False: the
    numpy path then raises what it raises for it, in its order)."""
    return isinstance(min_points, (int, np.integer)) and n >= max(1, int(min_points))


def _validate_numpy(a, r_prime, cov, cov_prime, min_points: int, out: np.ndarray) -> None:
    """validate_pairs' tests in numpy, into ``out`` (18, N)."""
    n = a.shape[0]
    _finite_rows(a, "r", out[0:3])
    points_rows(r_prime, "r_prime", n, out=out[3:6])
    if n < min_points or n == 0:
        raise ValueError(f"Expected at least {max(min_points, 1)} point pairs, got {n}")
    # one block-sized buffer for both sides' component rows and the sum's test
    # (a fresh (10, N) one costs its page faults)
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
        _check_sums(Vs, scratch[6:, : stop - start], start)


def _fused_inputs(a, r_prime, cov, cov_prime, n: int):
    """(r, r', cov, cov') as aligned C-ordered float64 arrays for the
    compiled pass, or None unless the other three are numpy arrays of real
    numbers (whose conversion can neither fail nor warn) of the shapes it
    takes: anything else takes the numpy path, which converts and words any
    error in its own order."""
    others = (r_prime, cov, cov_prime)
    if not all(isinstance(x, np.ndarray) and x.dtype.kind in "fiub" for x in others):
        return None
    b, C, Cp = others
    if b.shape != (n, 3) or C.shape not in ((n, 3, 3), (3, 3)) or Cp.shape not in ((n, 3, 3), (3, 3)):
        return None
    return tuple(np.require(x, np.float64, ("C", "A")) for x in (a, b, C, Cp))


def _validate_fused(a, b, C, Cp, out: np.ndarray, scatter: np.ndarray) -> bool:
    """The compiled pass (core/_fastcheck.c: numpy's fast tests, operation
    for operation) into ``out`` and ``scatter`` (2, 6), then the exact tests
    of the pairs it flags, in the numpy path's order (each block's
    covariances, then their sums), which raise as that path does. False
    where a point is not finite: the numpy path then words that error."""
    n = a.shape[0]
    flags = np.empty(n, np.uint8)
    if not _fastcheck.accept_pairs(a, b, C, Cp, out, flags, scatter, 0.5 * SYMMETRY_RTOL, SINGULAR_RTOL):
        return True
    if (flags & 1).any():
        return False
    inner = [sl.start for sl in la.blocks(n, _BLOCK)][1:]  # where the numpy path's blocks begin

    def flagged(bit):
        """The pairs flagged ``bit``, block by block (the numpy path's order)."""
        rest = np.flatnonzero(flags & bit)
        return [sub for sub in np.split(rest, np.searchsorted(rest, inner)) if sub.size]

    for bit, c, name in ((2, C, "cov"), (4, Cp, "cov_prime")):
        subs = flagged(bit)
        if subs and c.ndim == 2:  # one matrix for all pairs: tested once, as the numpy path does
            _covariance_exact(c.reshape(1, 9), name, np.zeros(1, dtype=int))
            continue
        for sub in subs:
            _covariance_exact(c.reshape(-1, 9)[sub], name, sub)
    for sub in flagged(8):
        with np.errstate(over="ignore"):
            Vs = out[6:12, sub] + out[12:18, sub]
        _check_sums(Vs, np.empty((4, sub.size)), sub)
    return True


# A rotation about a line is unobservable when all points lie on it. Test: the
# second singular value of the stacked points P = (r, r') below 1e-10 of the
# first (singular values carry an absolute error ~eps * s_max, so 1e-10 is
# far above round-off): points on one line to 1e-10 relative.
COLLINEAR_RTOL = 1e-10


def check_not_collinear(P: np.ndarray, centred: bool = False, name: str | None = None,
                        scatter: np.ndarray | None = None) -> None:
    """Raise DegenerateGeometryError when the (3, M) points P lie on one line
    (through the origin, or through their centroid when ``centred``).
    ``name`` (e.g. "`r`") is the side the points come from, for the message;
    ``scatter``: P P^T where already summed (the compiled validation pass).

    The 3x3 scatter P P^T screens cheaply; only when it is nearly rank one
    (its eigenvalues carry errors ~eps s_max^2, so they cannot resolve ratios
    below ~1e-8 of the singular values) is the SVD of P computed."""
    if P.size:
        # the screen below from the scatter itself, without the two passes
        # for max |P|, where its trace can neither over- nor underflow
        # (entries between ~1e-100 and ~1e100, as the scaled test's); its
        # threshold is ~1e3 times the round-off of any summation order
        G = la.gram(P, P) if scatter is None else scatter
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


def check_sides_not_collinear(r: np.ndarray, rp: np.ndarray, centred: bool = False,
                              scatters: np.ndarray | None = None) -> None:
    """Each side's (3, N) points must not lie on one line (through the origin,
    or through their centroid when ``centred``).

    If the points of one side lie on a line along u, the residuals
    r'_a - R r_a do not change when R is followed (u in the frame of r) or
    preceded (u in the frame of r') by a rotation about that line: only the
    orientation of the covariances, not the data, would then pick the angle
    about it (the information matrix is singular at the true values). Testing
    the two sides stacked together misses this whenever R moves the line, as
    r on u and r' on R u span a plane. The axis reported is that of the first
    collinear side, in its own frame. ``scatters``: (2, 3, 3), r r^T and
    r' r'^T summed already (the compiled validation pass), or None."""
    G, Gp = (None, None) if scatters is None else scatters
    check_not_collinear(r, centred, "`r`", G)
    check_not_collinear(rp, centred, "`r_prime`", Gp)


def check_observable(data: PairData, scatters: np.ndarray | None = None) -> None:
    check_sides_not_collinear(data.r, data.rp, scatters=scatters)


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
