"""Input validation of a stack of B independent problems (the batched estimators).

A batch is B problems of N point pairs each: points (B, N, 3), covariances
(B, N, 3, 3) or one (3, 3) matrix shared by every pair of every problem. The
tests are those of :func:`.validation.validate_pairs` on each problem: where
the compiled pass is installed they run in one pass over all B N pairs, and
only the problems with a flagged pair go through ``validate_pairs`` itself,
whose error is raised with the problem's index. The validated arrays are the
single-problem path's, bit for bit (the same pass writes them).

Problems of different sizes: :func:`group_by_size` groups a list of them into
stacks of equal N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .covariance_checks import SINGULAR_RTOL, SYMMETRY_RTOL, shape_of
from .exceptions import DegenerateGeometryError
from .validation import FUSED, PairData, as_rotation_matrix, check_sides_not_collinear, validate_pairs

try:  # the optional compiled pass (as .validation)
    from . import _fastcheck
except ImportError:  # pragma: no cover - depends on the install
    _fastcheck = None

__all__ = ["BatchData", "validate_batch", "batch_points", "group_by_size", "problem_error", "collinearity_screen",
           "rotation_stack"]


@dataclass(frozen=True)
class BatchData:
    """Validated point pairs of B problems in the batched layout.

    r, rp : (3, B, N) points before and after the rotation.
    V, Vp : (6, B, N) their covariances in sym6 layout (:mod:`.linalg`).

    (The single-problem layout (k, N) with the problems' pairs side by side:
    the element-wise kernels of :mod:`.linalg` run on all B N pairs at once.)
    """

    r: np.ndarray
    rp: np.ndarray
    V: np.ndarray
    Vp: np.ndarray

    @property
    def b(self) -> int:
        return self.r.shape[1]

    @property
    def n(self) -> int:
        return self.r.shape[2]

    def problem(self, b: int) -> PairData:
        """Problem ``b`` as the single-problem PairData (copies in one (18, N)
        stack, as validate_pairs makes them)."""
        out = np.concatenate([self.r[:, b], self.rp[:, b], self.V[:, b], self.Vp[:, b]])
        return PairData(out[0:3], out[3:6], out[6:12], out[12:18])

    def take(self, idx) -> "BatchData":
        """The problems ``idx`` (an index array or slice)."""
        return BatchData(self.r[:, idx], self.rp[:, idx], self.V[:, idx], self.Vp[:, idx])


def problem_error(b: int, exc: Exception) -> ValueError:
    """The ValueError for bad input in problem ``b`` (its index first)."""
    return ValueError(f"problem {b}: {exc}")


def batch_points(x, name: str, shape: tuple | None = None) -> np.ndarray:
    """``x`` as a float64 (B, N, 3) array (B >= 1), with the messages for anything else."""
    if x is None:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape (B, N, 3), got None")
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape (B, N, 3), got {type(x).__name__}") from exc
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1:
        raise ValueError(f"Expected `{name}` to have shape (B, N, 3) with B >= 1, got {shape_of(a)}")
    if shape is not None and a.shape != shape:
        raise ValueError(f"Expected `{name}` to have shape {shape} to match `r`, got {shape_of(a)}")
    return a


def _batch_covariances(c, name: str, B: int, n: int) -> np.ndarray:
    if c is None:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape ({B}, {n}, 3, 3) or (3, 3), got None")
    try:
        a = np.asarray(c, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"Expected `{name}` to be a numeric array of shape ({B}, {n}, 3, 3) or (3, 3), got {type(c).__name__}"
        ) from exc
    if a.shape not in ((B, n, 3, 3), (3, 3)):
        raise ValueError(f"Expected `{name}` to have shape ({B}, {n}, 3, 3) or (3, 3), got {shape_of(a)}")
    return a


def _one(a: np.ndarray, b: int) -> np.ndarray:
    """Problem b's covariances (a shared (3, 3) matrix as it is)."""
    return a if a.ndim == 2 else a[b]


# The collinearity screen of validation.check_not_collinear, per problem from
# its scatter: a problem that it does not accept takes the exact test.
_SCREEN = 3e-10


def collinearity_screen(G: np.ndarray) -> np.ndarray:
    """(B,) whether each (3, 3) scatter passes check_not_collinear's screen
    (the others need the exact test)."""
    tr = G[:, 0, 0] + G[:, 1, 1] + G[:, 2, 2]
    ok = (tr > 1e-200) & (tr < 1e200)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        H = G / tr[:, None, None]
        c2 = (H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] * H[:, 0, 1] + H[:, 0, 0] * H[:, 2, 2] - H[:, 0, 2] * H[:, 0, 2]
              + H[:, 1, 1] * H[:, 2, 2] - H[:, 1, 2] * H[:, 1, 2])
    return ok & (c2 > _SCREEN)


def check_batch_geometry(r: np.ndarray, rp: np.ndarray) -> dict:
    """The collinearity test of every problem ((3, B, N) sides): returns
    {index: DegenerateGeometryError} for the problems whose points of one
    side lie on a line through the origin."""
    failures = {}
    def scatter(x):
        return np.matmul(x.transpose(1, 0, 2), x.transpose(1, 2, 0))

    ok = collinearity_screen(scatter(r)) & collinearity_screen(scatter(rp))
    for b in np.flatnonzero(~ok):
        try:
            check_sides_not_collinear(np.ascontiguousarray(r[:, b]), np.ascontiguousarray(rp[:, b]))
        except DegenerateGeometryError as exc:
            failures[int(b)] = exc
    return failures


def validate_batch(r, r_prime, cov, cov_prime, *, check_geometry: bool = True, min_points: int = 3):
    """Validate the inputs of a batched estimator.

    Parameters
    ----------
    r, r_prime : array-like, shape (B, N, 3)
    cov, cov_prime : array-like, shape (B, N, 3, 3) or (3, 3)

    Returns
    -------
    data : BatchData
    degenerate : dict
        {problem index: DegenerateGeometryError} for the problems whose
        points lie on one line through the origin (empty without
        ``check_geometry``): the estimators report these problems as
        failed and solve the others.

    Raises
    ------
    ValueError
        Bad input (shapes, fewer than ``min_points`` pairs, non-finite values,
        covariances not symmetric PSD, a singular summed covariance), with
        the index of the first bad problem: "problem b: Expected ..., got ...".
    """
    a = batch_points(r, "r")
    B, n, _ = a.shape
    bp = batch_points(r_prime, "r_prime", a.shape)
    C = _batch_covariances(cov, "cov", B, n)
    Cp = _batch_covariances(cov_prime, "cov_prime", B, n)
    if n < max(min_points, 1):
        raise ValueError(f"Expected at least {max(min_points, 1)} point pairs per problem, got {n}")
    if FUSED:
        out = _fused(a, bp, C, Cp)
    else:
        out = np.empty((18, B, n))
        for b in range(B):
            out[:, b] = _checked(a, bp, C, Cp, b, min_points)
    data = BatchData(out[0:3], out[3:6], out[6:12], out[12:18])
    degenerate = check_batch_geometry(data.r, data.rp) if check_geometry else {}
    return data, degenerate


def _checked(a, bp, C, Cp, b: int, min_points: int) -> np.ndarray:
    """validate_pairs on problem b (no geometry test): its (18, N) stacks,
    or its error with the index."""
    try:
        d = validate_pairs(a[b], bp[b], _one(C, b), _one(Cp, b), min_points=min_points, check_geometry=False)
    except ValueError as exc:
        raise problem_error(b, exc) from None
    return np.concatenate([d.r, d.rp, d.V, d.Vp])


def _fused(a, bp, C, Cp) -> np.ndarray:
    """The compiled pass over all B N pairs; the problems with a flagged
    pair through validate_pairs (which raises as it does for one problem).
    Returns (18, B, N)."""
    B, n, _ = a.shape
    m = B * n
    # (B, N, ...) -> (B N, ...); a shared (3, 3) covariance stays one matrix
    flat = [np.require(x if x.ndim == 2 else x.reshape(m, *x.shape[2:]), np.float64, ("C", "A"))
            for x in (a, bp, C, Cp)]
    out = np.empty((18, m))
    flags = np.empty(m, np.uint8)
    scatter = np.empty(12)
    _fastcheck.accept_pairs(*flat, out, flags, scatter, 0.5 * SYMMETRY_RTOL, SINGULAR_RTOL)
    res = out.reshape(18, B, n)
    for b in np.unique(np.flatnonzero(flags) // n):
        res[:, b] = _checked(a, bp, C, Cp, int(b), 3)
    return res


def group_by_size(problems) -> list:
    """Group a list of problems of different sizes into stacks of equal N,
    for the batched estimators.

    Parameters
    ----------
    problems : sequence of tuples (r, r_prime, cov, cov_prime)
        r, r_prime (N_i, 3); cov, cov_prime (N_i, 3, 3) or (3, 3).

    Returns
    -------
    list of (indices, (r, r_prime, cov, cov_prime))
        One entry per distinct N (in order of first appearance): the
        positions of its problems in ``problems`` and their stacked arrays
        (B_k, N, 3) and (B_k, N, 3, 3) (shared (3, 3) covariances broadcast).
        ``fns(*arrays)[j]`` is then the result of ``problems[indices[j]]``.
    """
    groups: dict = {}
    for i, p in enumerate(problems):
        if len(p) != 4:
            raise ValueError(f"Expected each problem as (r, r_prime, cov, cov_prime), got {len(p)} items at index {i}")
        r = np.asarray(p[0], dtype=float)
        if r.ndim != 2 or r.shape[1] != 3:
            raise ValueError(f"Expected `r` of problem {i} to have shape (N, 3), got {shape_of(r)}")
        groups.setdefault(r.shape[0], []).append(i)
    out = []
    for n, idx in groups.items():
        def stack(k, shape):
            return np.stack([np.broadcast_to(np.asarray(problems[i][k], dtype=float), shape) for i in idx])
        out.append((np.array(idx), (stack(0, (n, 3)), stack(1, (n, 3)), stack(2, (n, 3, 3)), stack(3, (n, 3, 3)))))
    return out


def rotation_stack(initial, B: int, accepted: str) -> np.ndarray:
    """A given stack of B start rotations as a float64 (B, 3, 3) copy, each
    checked as :func:`.validation.as_rotation_matrix` checks one (the error
    names the problem); ``accepted`` names what else the caller takes
    (e.g. ``"None or"``), for the message of a wrong shape."""
    a = None if isinstance(initial, str) else np.asarray(initial, dtype=float)
    if a is None or a.shape != (B, 3, 3):
        got = initial if isinstance(initial, str) else np.shape(initial)
        raise ValueError(f"Expected `initial` for a batch to be {accepted} a ({B}, 3, 3) stack of rotations, "
                         f"got {got!r}")
    for b in range(B):
        try:
            as_rotation_matrix(a[b], "initial")
        except ValueError as exc:
            raise ValueError(f"problem {b}: {exc}") from None
    return a.copy()
