"""Many problems at once: the estimators on a stack of B independent problems.

:func:`~gtsam_rotfit.fns`, :func:`~gtsam_rotfit.renormalization`,
:func:`~gtsam_rotfit.svd_rotation` and :func:`~gtsam_rotfit.kcr_bound`
accept a leading batch axis, as ``scipy.spatial.transform.Rotation``
accepts stacks: points (B, N, 3), covariances (B, N, 3, 3) or one (3, 3)
matrix for every pair of every problem (a covariance per problem, (B, 3, 3),
is ``np.broadcast_to(C[:, None], (B, N, 3, 3))``: a 3-d covariance would be
ambiguous with (N, 3, 3) when B = N). They return one
:class:`~gtsam_rotfit.core.batch_results.RotationBatch` whose row b is the
single-problem call on problem b, to round-off.

How the work is shared: the plain iteration of every problem runs in
batched kernels (:mod:`.batch_kernels`), each problem until it converges
(the converged ones leave the working set); the final checks of the
single-problem estimator (stationarity, conditioning, singular pairs) run
batched too. A problem that leaves that common case is solved by the
single-problem estimator with all its safeguards (Newton, second start), so
its row is that call's result exactly.

Bad input (shapes, non-finite values, covariances that are not PSD, a
singular summed covariance) raises ``ValueError`` naming the first bad
problem ("problem 7: Expected ..."), as the single call raises for it. A
problem that is well formed but cannot be solved (its points on one line
through the origin, a summed covariance singular at the estimate) is marked
``failed`` with its message, and the others are solved. Non-convergence is
``converged=False`` with the single call's message, and one
:class:`~gtsam_rotfit.ConvergenceWarning` for the batch.

Problems of different sizes: :func:`~gtsam_rotfit.core.batch_validation.group_by_size`.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..core import linalg as la
from ..core.batch_results import RotationBatch, matrices_to_quats
from ..core.batch_validation import BatchData, batch_points, check_batch_geometry, rotation_stack, validate_batch
from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError
from ..core.results import KCRBound
from ..core.validation import SINGULAR_RTOL, as_rotation_matrix
from . import batch_kernels as bk

__all__ = ["solve_batch", "solve_validated_batch", "svd_rotation_batch", "kcr_bound_batch"]

# Pairs per chunk of problems: the chunk's ~40 (B, k, N) arrays stay within
# a few tens of MB however large the batch.
_CHUNK_PAIRS = 1 << 15


def _chunks(B: int, n: int) -> list:
    size = max(1, _CHUNK_PAIRS // max(n, 1))
    return [slice(a, min(a + size, B)) for a in range(0, B, size)]


def _starts(data: BatchData, initial) -> np.ndarray:
    """R0 (B, 3, 3): the SVD starts, or a given rotation stack (B, 3, 3)."""
    if initial is None or (isinstance(initial, str) and initial == "svd"):
        return bk.svd_starts(data.r, data.rp)
    return rotation_stack(initial, data.b, "None, 'svd' or")


def solve_validated_batch(data: BatchData, degenerate: dict, initial, tol, max_iter, method: str, single) -> RotationBatch:
    """:func:`solve_batch` on validated problems (``data``, ``degenerate`` from
    :func:`~gtsam_rotfit.core.batch_validation.validate_batch`): the batched
    kernels on every problem, ``single(pairs, R0_or_None)`` on those they leave."""
    B = data.b
    R = np.full((B, 3, 3), np.nan)
    C = np.full((B, 3, 3), np.nan)
    J = np.full(B, np.nan)
    iters = np.zeros(B, dtype=int)
    converged = np.zeros(B, dtype=bool)
    failed = np.zeros(B, dtype=bool)
    messages = [""] * B
    exact = {}  # the single-problem path's quaternions, as it returned them
    R0 = _starts(data, initial)
    todo = np.ones(B, dtype=bool)
    todo[list(degenerate)] = False
    # points far from the origin: the SVD start's second candidate and the
    # information's square root (cost.information_eigh) are the single-problem path's
    rest = todo & bk.far_from_origin(data.r)
    iterate = bk.fns_iterate if method == "fns" else bk.renormalization_iterate
    for sl in _chunks(B, data.n):
        sel = np.flatnonzero(todo[sl] & ~rest[sl]) + sl.start
        if not sel.size:
            continue
        sub = data.take(sel)
        R_it, it, ok = iterate(sub.r, sub.rp, sub.V, sub.Vp, R0[sel], tol, max_iter)
        good = np.flatnonzero(ok)
        if good.size:
            g = sel[good]
            s2 = sub.take(good)
            Jg, Cg, fine = bk.finish(s2.r, s2.rp, s2.V, s2.Vp, R_it[good], tol, safeguard=method == "fns")
            done = g[fine]
            R[done], C[done], J[done], iters[done] = R_it[good][fine], Cg[fine], Jg[fine], it[good][fine]
            converged[done] = True
            for b in done:
                messages[b] = f"{method}: converged after {iters[b]} iterations"
            todo[done] = False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # one warning for the batch, below
        for b in np.flatnonzero(todo):
            try:
                est = single(data.problem(b), None if initial is None or isinstance(initial, str) else R0[b])
            except (ValueError, DegenerateGeometryError) as exc:  # singular at the estimate: that problem fails
                failed[b], messages[b] = True, f"{type(exc).__name__}: {exc}"
                continue
            R[b], J[b], iters[b], converged[b], messages[b] = est.R, est.cost, est.iterations, est.converged, est.message
            exact[b] = est.q
            if est.covariance is not None:
                C[b] = est.covariance
    for b, exc in degenerate.items():
        failed[b], messages[b] = True, f"DegenerateGeometryError: {exc}"
    _warn(converged, failed, method)
    q = matrices_to_quats(R)
    for b, qb in exact.items():
        q[b] = qb
    return RotationBatch(R=R, q=q, cost=J, iterations=iters, converged=converged, method=method,
                         covariance=C, message=tuple(messages), failed=failed)


def _warn(converged, failed, method: str) -> None:
    bad = np.flatnonzero(~converged)
    if bad.size:
        nf = int(failed.sum())
        warnings.warn(f"{method}: {bad.size} of {converged.size} problems did not converge ({nf} failed), "
                      f"first {bad[:10].tolist()}; see `converged`, `failed` and `message`",
                      ConvergenceWarning, stacklevel=4)


def solve_batch(method: str, r, r_prime, cov, cov_prime, *, initial, tol: float, max_iter: int,
                single) -> RotationBatch:
    """``method`` ("fns" or "renormalization") on B problems: r, r_prime
    (B, N, 3), cov, cov_prime (B, N, 3, 3) or (3, 3); ``initial`` None/'svd'
    or a (B, 3, 3) stack; ``tol``, ``max_iter`` checked by the caller.
    ``single(pairs, R0)``: the single-problem estimator on validated pairs
    from R0 (None: its default start), for the problems the batched kernels
    leave. See the module docstring."""
    data, degenerate = validate_batch(r, r_prime, cov, cov_prime)
    return solve_validated_batch(data, degenerate, initial, tol, max_iter, method, single)


def _costs(data: BatchData, R: np.ndarray) -> np.ndarray:
    """J (B,) of every problem at R (B, 3, 3); NaN where a pair is singular there."""
    out = np.empty(data.b)
    for sl in _chunks(data.b, data.n):
        sub = data.take(sl)
        Sigma = sub.Vp + bk.apply(bk.congruences(R[sl]), sub.V)
        W, rel = la.inv_checked(Sigma)
        e = sub.rp - bk.rotate(R[sl], sub.r)
        J = 0.5 * bk.dots(la.matvec(W, e), e)
        J[~(rel > SINGULAR_RTOL).all(axis=1)] = np.nan
        out[sl] = J
    return out


def svd_rotation_batch(r, r_prime, cov=None, cov_prime=None) -> RotationBatch:
    """:func:`~gtsam_rotfit.svd_rotation` on B problems: r, r_prime (B, N, 3);
    with covariances ((B, N, 3, 3) or (3, 3)) its cost is J (eq. 7), else
    0.5 sum |e|^2. A problem with collinear points is marked failed."""
    if (cov is None) != (cov_prime is None):
        raise ValueError("Expected both `cov` and `cov_prime` or neither, got only one")
    if cov is not None:
        data, degenerate = validate_batch(r, r_prime, cov, cov_prime)
        pr, prp = data.r, data.rp
    else:
        a = batch_points(r, "r")
        bp = batch_points(r_prime, "r_prime", a.shape)
        if a.shape[1] < 3:
            raise ValueError(f"Expected at least 3 point pairs per problem, got {a.shape[1]}")
        fin = np.isfinite(a).all(axis=(1, 2)) & np.isfinite(bp).all(axis=(1, 2))
        if not fin.all():
            b = int(np.argmin(fin))
            name = "r" if not np.isfinite(a[b]).all() else "r_prime"
            raise ValueError(f"problem {b}: Expected finite values in `{name}`, got a non-finite value")
        pr, prp = np.ascontiguousarray(a.transpose(2, 0, 1)), np.ascontiguousarray(bp.transpose(2, 0, 1))
        degenerate = check_batch_geometry(pr, prp)
    R = bk.svd_starts(pr, prp)
    if cov is not None:
        J = _costs(data, R)
    else:
        e = prp - bk.rotate(R, pr)
        J = 0.5 * bk.dots(e, e)
    failed = np.zeros(R.shape[0], dtype=bool)
    messages = [""] * R.shape[0]
    for b, exc in degenerate.items():
        failed[b], messages[b] = True, f"DegenerateGeometryError: {exc}"
        R[b], J[b] = np.nan, np.nan
    return RotationBatch(R=R, q=matrices_to_quats(R), cost=J, iterations=np.zeros(R.shape[0], int),
                         converged=~failed, method="svd", covariance=None, message=tuple(messages), failed=failed)


def kcr_bound_batch(r, r_prime, cov, cov_prime, R, single) -> KCRBound:
    """:func:`~gtsam_rotfit.kcr_bound` on B problems at rotations R (B, 3, 3)
    or one (3, 3): a KCRBound whose ``rms`` and ``rms_angle`` are (B,) and
    ``covariance`` (B, 3, 3). A problem whose information is singular
    raises DegenerateGeometryError naming it (the bound does not exist).
    ``single``: :func:`~gtsam_rotfit.kcr_bound`, for the problems the
    batched checks do not accept (its answer, or its error with the index)."""

    data, _ = validate_batch(r, r_prime, cov, cov_prime, check_geometry=False)
    Ra = np.asarray(R.matrix() if hasattr(R, "matrix") else R, dtype=float)
    if Ra.shape in ((3, 3), (4,)):
        Ra = np.broadcast_to(as_rotation_matrix(Ra), (data.b, 3, 3))
    elif Ra.shape == (data.b, 3, 3):
        for b in range(data.b):
            try:
                as_rotation_matrix(Ra[b])
            except ValueError as exc:
                raise ValueError(f"problem {b}: {exc}") from None
    else:
        raise ValueError(f"Expected `R` to be a (3, 3) rotation or a ({data.b}, 3, 3) stack, got shape {Ra.shape}")
    Ra = np.ascontiguousarray(Ra)
    C = np.empty((data.b, 3, 3))
    for sl in _chunks(data.b, data.n):
        sub = data.take(sl)
        _, Cs, ok = bk.finish(sub.r, sub.rp, sub.V, sub.Vp, Ra[sl], 1.0, safeguard=False)
        C[sl] = Cs
        for j in np.flatnonzero(~ok):  # singular pairs or information: the single call's answer or error
            b = sl.start + int(j)
            try:
                C[b] = single(data.r[:, b].T, data.rp[:, b].T, la.from_sym6(data.V[:, b]),
                                 la.from_sym6(data.Vp[:, b]), Ra[b]).covariance
            except ValueError as exc:
                raise ValueError(f"problem {b}: {exc}") from None
            except DegenerateGeometryError as exc:
                raise DegenerateGeometryError(f"problem {b}: {exc}", axis=exc.axis) from None
    tr = np.trace(C, axis1=1, axis2=2)
    C.setflags(write=False)
    return KCRBound(rms=np.sqrt(tr / 4.0), covariance=C, rms_angle=np.sqrt(tr))

