"""Many problems at once: :func:`~gtsam_rotfit.pose_ml` on a stack of B
independent pose problems.

``pose_ml(r, r_prime, cov, cov_prime)`` with points (B, N, 3) and
covariances (B, N, 3, 3) or one (3, 3) matrix returns one
:class:`~gtsam_rotfit.core.batch_results.PoseBatch` whose row b is the
single call on problem b, to round-off.

How the work is shared (as :mod:`.batch` for the rotation): the Newton
iteration of :mod:`.pose` runs on every problem at once in the batched
layout of :mod:`.batch_kernels` ((k, B, N) arrays), each problem with its
own state (the Hessian reused for a chord step, the previous step, the
standard deviation) and its own stopping test, until it converges (it then
leaves the working set). What runs here is the common case: an exact
Hessian that is positive definite and full steps that are either trusted or
decrease J. A problem that leaves it (an indefinite Hessian, a step J does
not accept at once, a pair singular on the way, no convergence within
``max_iter``, an information numerically singular at the estimate) is
solved by the single-problem estimator with all its safeguards (the
Gauss-Newton fallback, the line search, the second start), so its row is
that call's result exactly.

Bad input raises ``ValueError`` naming the first bad problem; a problem
whose points of one side lie on one line is marked ``failed`` (the single
call raises DegenerateGeometryError for it), as is one whose summed
covariance is singular at the estimate; the others are solved.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..core import linalg as la
from ..core.batch_results import PoseBatch
from ..core.batch_validation import BatchData, collinearity_screen, rotation_stack, validate_batch
from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError
from ..core.rotation import expmap
from ..core.validation import SINGULAR_RTOL, check_sides_not_collinear
from . import batch_kernels as bk
from .cost import INFO_RTOL
from .roundoff import STATIONARITY_TOL
from .safeguarded_newton import CHORD_STEP, QUARTER_TURN, TRUST_FRACTION

__all__ = ["pose_ml_batch"]

_FULL = la.FULL_INDEX
_CHUNK_PAIRS = 1 << 15  # pairs per chunk of problems (as .batch)


class _Terms:
    """J_red, t(R) and the per-pair terms of :func:`.pose.pose_terms` for
    the problems of a (sub)batch at rotations R (B, 3, 3); ``ok`` (B,): every
    pair's summed covariance passes the validation's condition test there."""

    def __init__(self, d: BatchData, R: np.ndarray):
        self.s = bk.rotate(R, d.r)
        self.U = bk.apply(bk.congruences(R), d.V)
        W, rel = la.inv_checked(d.Vp + self.U)
        self.W = W
        self.ok = (rel > SINGULAR_RTOL).all(axis=1)
        dd = d.rp - self.s
        W_sum = W.sum(axis=2)[_FULL].transpose(2, 0, 1)  # (B, 3, 3) H_tt = sum_a W_a
        self.ok &= np.isfinite(W_sum).all(axis=(1, 2))
        W_sum[~self.ok] = np.eye(3)
        self.W_sum = W_sum
        b = bk.gram(W, dd)[:, _FULL, np.arange(3)].sum(axis=2)  # sum_a W_a d_a
        self.t = np.linalg.solve(W_sum, b[:, :, None])[:, :, 0]  # t(R)
        self.e = dd - self.t.T[:, :, None]
        tmp = np.empty(dd.shape[1:])
        self.p = la.matvec_into(W, self.e, np.empty_like(dd), tmp)
        self.J = 0.5 * bk.dots(self.p, self.e)  # eq. (7) with t = t(R)
        self.ok &= np.isfinite(self.J)

    def take(self, keep) -> "_Terms":
        out = object.__new__(_Terms)
        for name in ("s", "U", "W", "e", "p"):
            setattr(out, name, getattr(self, name)[:, keep])
        for name in ("ok", "W_sum", "t", "J"):
            setattr(out, name, getattr(self, name)[keep])
        return out


def _gradient(T: _Terms):
    """(g (B, 3), G (B, 3, 3), v): :func:`.pose.gradient` per problem."""
    v = la.matvec_into(T.U, T.p, np.empty_like(T.p), np.empty(T.p.shape[1:]))
    v += T.s
    G = bk.gram(T.p, v)
    return bk.cross_sums(G), G, v


def _skew_times(x: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Per problem sum_n [x_n]x S_n (B, 3, 3) (:func:`.pose._skew_times`)."""
    T = bk.gram(x, S)[:, :, _FULL]  # T[b, c, k, j] = sum_n x_c S_kj
    return -np.einsum("ikc,bckj->bij", la.LEVI_CIVITA, T)


def _hessian(T: _Terms, G: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The exact Hessian of J_red per problem (:func:`.pose.hessian`)."""
    p, U = T.p, T.U
    C = np.empty((3, 3) + p.shape[1:])
    Ucol = [(U[0], U[3], U[4]), (U[3], U[1], U[5]), (U[4], U[5], U[2])]  # Ucol[k][i] = U_ik
    for j in range(3):
        j1, j2 = (j + 1) % 3, (j + 2) % 3
        for i in range(3):
            np.multiply(Ucol[j2][i], p[j1], out=C[i, j])
            C[i, j] -= Ucol[j1][i] * p[j2]
    C[0, 1] -= v[2]
    C[0, 2] += v[1]
    C[1, 0] += v[2]
    C[1, 2] -= v[0]
    C[2, 0] -= v[1]
    C[2, 1] += v[0]
    P = np.einsum("ikbn,kjbn->ijbn", T.W[_FULL], C)  # P = W C = dp/dw
    with np.errstate(over="ignore", invalid="ignore"):
        H = bk.gram(C[0], P[0]) + bk.gram(C[1], P[1]) + bk.gram(C[2], P[2])  # sum C^T W C
        H -= 0.5 * (G + G.transpose(0, 2, 1))
        H += np.trace(G, axis1=1, axis2=2)[:, None, None] * np.eye(3)
        H -= bk.skew_from_gram(bk.gram(la.outer6(p, np.empty_like(U)), U))  # - sum [p]x^T U [p]x
        H_tw = -P.sum(axis=3).transpose(2, 0, 1)
        H -= H_tw.transpose(0, 2, 1) @ np.linalg.solve(T.W_sum, H_tw)  # Schur complement
    return 0.5 * (H + H.transpose(0, 2, 1))


def _positive_definite(H: np.ndarray) -> np.ndarray:
    """(B,) whether numpy's Cholesky accepts each matrix (as the single path asks it)."""
    finite = np.isfinite(H).all(axis=(1, 2))
    Hs = np.where(finite[:, None, None], H, np.eye(3))
    try:
        np.linalg.cholesky(Hs)
        return finite
    except np.linalg.LinAlgError:
        ok = finite.copy()
        for b in np.flatnonzero(finite):
            try:
                np.linalg.cholesky(Hs[b])
            except np.linalg.LinAlgError:
                ok[b] = False
        return ok


def _iterate(d: BatchData, R0: np.ndarray, tol: float, max_iter: int):
    """The Newton iteration of :class:`.pose._PoseNewton` on B problems.

    Returns (R, iterations, info, done): done where the common case
    converged (info: the stop's note, "" or the round-off floor's); the
    others are for the single-problem estimator."""
    B = d.b
    R_out = np.full((B, 3, 3), np.nan)
    iters = np.zeros(B, dtype=int)
    info = [""] * B
    done = np.zeros(B, dtype=bool)
    idx = np.arange(B)
    R = R0.copy()
    dcur = d  # the problems idx of d
    T = _Terms(d, R)
    reuse = np.zeros(B, dtype=bool)
    exact = np.zeros(B, dtype=bool)
    prev = np.full(B, np.inf)
    H_inv = np.zeros((B, 3, 3))
    sd = np.full(B, np.nan)
    for it in range(1, max_iter + 1):
        good = T.ok.copy()
        g, G, v = _gradient(T)
        fresh = ~reuse
        f = np.flatnonzero(fresh & good)
        if f.size:
            H = _hessian(T.take(f), G[f], v[:, f])
            pd = _positive_definite(H)  # not: the Gauss-Newton fallback, the single path's
            good[f[~pd]] = False
            exact[f] = pd
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                Hi = np.linalg.inv(np.where(pd[:, None, None], H, np.eye(3)))
            H_inv[f] = Hi
            sd[f] = np.sqrt(np.trace(Hi, axis1=1, axis2=2))
        w = -(H_inv @ g[:, :, None])[:, :, 0]
        good &= np.isfinite(w).all(axis=1) & np.isfinite(sd)
        step = np.linalg.norm(w, axis=1)
        trusted = step < TRUST_FRACTION * sd
        floor = fresh & exact & trusted & (step > 0.5 * prev) & (step < STATIONARITY_TOL * sd)
        stop = good & ((step < tol) | floor)
        for j in np.flatnonzero(stop):
            b = idx[j]
            R_out[b], iters[b], done[b] = R[j], it, True
            if not step[j] < tol:
                info[b] = f"at the round-off floor (remaining step {step[j]:.2g} rad, {step[j] / sd[j]:.2g} sd)"
        move = good & ~stop
        if not move.all():
            idx, R, T, reuse, exact, prev, H_inv, sd = (idx[move], R[move], T.take(move), reuse[move], exact[move],
                                                        prev[move], H_inv[move], sd[move])
            w, step, trusted = w[move], step[move], trusted[move]
            if not idx.size:
                break
            dcur = d.take(idx)
        alpha = np.minimum(1.0, QUARTER_TURN / step)
        R_new = expmap(alpha[:, None] * w) @ R
        T_new = _Terms(dcur, R_new)
        # an untrusted step that does not decrease J: the line search is the single path's
        accept = trusted | (T_new.J <= T.J + 1e-13 * np.abs(T.J))
        full = alpha == 1.0
        reuse = full & exact & (step <= CHORD_STEP) & (step <= 0.1 * prev)
        prev = np.where(full, step, np.inf)
        if not accept.all():
            idx, T_new, R_new = idx[accept], T_new.take(accept), R_new[accept]
            reuse, exact, prev, H_inv, sd = reuse[accept], exact[accept], prev[accept], H_inv[accept], sd[accept]
            if not idx.size:
                break
            dcur = d.take(idx)
        R, T = R_new, T_new
    return R_out, iters, info, done


def _covariances(d: BatchData, R: np.ndarray, c: np.ndarray):
    """(t_c (B, 3), J (B,), covariance (B, 6, 6), ok (B,)) at the estimates
    R, as :func:`.pose._covariance` (c (B, 3) the centroids of r); not ok: a
    pair singular at R, or an information that is not finite or numerically
    singular (for the single path: its note, or its error)."""
    T = _Terms(d, R)
    m = T.s + 0.5 * T.e  # the midpoint estimate of R X_a
    B = d.b
    F = np.empty((B, 6, 6))
    with np.errstate(over="ignore", invalid="ignore"):
        F[:, :3, :3] = bk.skew_from_gram(bk.gram(la.outer6(m, np.empty_like(T.W)), T.W))
        F_wt = _skew_times(m, T.W)
    F[:, :3, 3:] = F_wt
    F[:, 3:, :3] = F_wt.transpose(0, 2, 1)
    F[:, 3:, 3:] = T.W_sum
    ok = T.ok & np.isfinite(F).all(axis=(1, 2))
    F[~ok] = np.eye(6)
    F_tt_inv = np.linalg.inv(F[:, 3:, 3:])
    Gm = F_tt_inv @ F[:, 3:, :3]
    S = F[:, :3, :3] - F[:, :3, 3:] @ Gm
    w_S, U_S = np.linalg.eigh(0.5 * (S + S.transpose(0, 2, 1)))
    ok &= w_S[:, 0] > INFO_RTOL * w_S[:, -1]
    w_S = np.where(ok[:, None], w_S, 1.0)
    C_ww = (U_S / w_S[:, None, :]) @ U_S.transpose(0, 2, 1)
    C_tw = -Gm @ C_ww
    C_tt = F_tt_inv + Gm @ C_ww @ Gm.transpose(0, 2, 1)
    cov = np.concatenate([np.concatenate([C_ww, C_tw.transpose(0, 2, 1)], axis=2),
                          np.concatenate([C_tw, C_tt], axis=2)], axis=1)
    A = np.zeros((B, 6, 6))  # (w, tau) -> (omega, v): omega = R^T w, v = R^T tau + [c]x omega
    Rt = R.transpose(0, 2, 1)
    A[:, :3, :3] = Rt
    A[:, 3:, 3:] = Rt
    A[:, 3:, :3] = _skews(c) @ Rt
    cov = A @ cov @ A.transpose(0, 2, 1)
    return T.t, T.J, 0.5 * (cov + cov.transpose(0, 2, 1)), ok


def _skews(x: np.ndarray) -> np.ndarray:
    """[x_b]x (B, 3, 3) of vectors (B, 3)."""
    Z = np.zeros(x.shape[0])
    return np.stack([np.stack([Z, -x[:, 2], x[:, 1]], 1), np.stack([x[:, 2], Z, -x[:, 0]], 1),
                     np.stack([-x[:, 1], x[:, 0], Z], 1)], 1)


def _collinear(r: np.ndarray, rp: np.ndarray) -> dict:
    """{index: DegenerateGeometryError} of the problems whose centred points
    (3, B, N) of one side lie on one line (the single call's test where the
    scatter's screen does not accept)."""
    def scatter(x):
        return np.matmul(x.transpose(1, 0, 2), x.transpose(1, 2, 0))

    out = {}
    for b in np.flatnonzero(~(collinearity_screen(scatter(r)) & collinearity_screen(scatter(rp)))):
        try:
            check_sides_not_collinear(np.ascontiguousarray(r[:, b]), np.ascontiguousarray(rp[:, b]), centred=True)
        except DegenerateGeometryError as exc:
            out[int(b)] = exc
    return out


def _starts(centred: BatchData, initial):
    """(R0 (B, 3, 3), how): the SVD starts on the centred points, or a given stack."""
    if initial is None or (isinstance(initial, str) and initial == "svd"):
        return bk.svd_starts(centred.r, centred.rp), "svd"
    return rotation_stack(initial, centred.b, "None, 'svd' or"), "given"


def _single(single, data: BatchData, b: int, R0, tol, max_iter):
    """``single`` (:func:`.pose.pose_ml_from_data`) on validated problem b
    (its own start unless R0 is given)."""
    return single(data.problem(b), R0, tol, max_iter)


def pose_ml_batch(r, r_prime, cov, cov_prime, *, initial, tol: float, max_iter: int, single) -> PoseBatch:
    """:func:`~gtsam_rotfit.pose_ml` on B problems: r, r_prime (B, N, 3),
    cov, cov_prime (B, N, 3, 3) or (3, 3); ``initial`` None/'svd' or a
    (B, 3, 3) stack of rotations; ``tol``, ``max_iter`` checked by the
    caller; ``single(pairs, initial, tol, max_iter)`` the single-problem
    estimator on validated pairs, for the problems the batched iteration
    leaves. See the module docstring."""
    data, _ = validate_batch(r, r_prime, cov, cov_prime, check_geometry=False)
    B = data.b
    c, cp = data.r.mean(axis=2), data.rp.mean(axis=2)  # (3, B)
    centred = BatchData(data.r - c[:, :, None], data.rp - cp[:, :, None], data.V, data.Vp)
    degenerate = _collinear(centred.r, centred.rp)
    R0, how = _starts(centred, initial)
    R = np.full((B, 3, 3), np.nan)
    t = np.full((B, 3), np.nan)
    J = np.full(B, np.nan)
    C = np.full((B, 6, 6), np.nan)
    iters = np.zeros(B, dtype=int)
    converged = np.zeros(B, dtype=bool)
    failed = np.zeros(B, dtype=bool)
    messages = [""] * B
    todo = np.ones(B, dtype=bool)
    todo[list(degenerate)] = False
    size = max(1, _CHUNK_PAIRS // max(data.n, 1))
    for a in range(0, B, size):
        sel = np.flatnonzero(todo[a:a + size]) + a
        if not sel.size:
            continue
        sub = centred.take(sel)
        R_it, it, info, ok = _iterate(sub, R0[sel], tol, max_iter)
        g = np.flatnonzero(ok)
        if not g.size:
            continue
        tc, Jg, Cg, fine = _covariances(sub.take(g), R_it[g], c[:, sel[g]].T)
        k = np.flatnonzero(fine)
        j = g[k]
        b = sel[j]
        R[b], J[b], C[b], iters[b], converged[b], todo[b] = R_it[j], Jg[k], Cg[k], it[j], True, False
        t[b] = tc[k] + cp[:, b].T - (R_it[j] @ c[:, b].T[:, :, None])[:, :, 0]  # t = t_c + c' - R c
        for jj, bb in zip(j.tolist(), b.tolist()):
            messages[bb] = f"Newton from {how}: converged in {it[jj]} iterations" + (f" ({info[jj]})" if info[jj] else "")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # one warning for the batch, below
        for b in np.flatnonzero(todo):
            try:
                est = _single(single, data, b, None if how == "svd" else R0[b], tol, max_iter)
            except (ValueError, DegenerateGeometryError) as exc:
                failed[b], messages[b] = True, f"{type(exc).__name__}: {exc}"
                continue
            R[b], t[b], J[b], iters[b], converged[b], messages[b] = (est.R, est.t, est.cost, est.iterations,
                                                                     est.converged, est.message)
            if est.covariance is not None:
                C[b] = est.covariance
    for b, exc in degenerate.items():
        failed[b], messages[b] = True, f"DegenerateGeometryError: {exc}"
    bad = np.flatnonzero(~converged)
    if bad.size:
        warnings.warn(f"pose-ml: {bad.size} of {B} problems did not converge ({int(failed.sum())} failed), "
                      f"first {bad[:10].tolist()}; see `converged`, `failed` and `message`",
                      ConvergenceWarning, stacklevel=3)
    return PoseBatch(R=R, t=t, cost=J, iterations=iters, converged=converged, method="pose-ml", covariance=C,
                     message=tuple(messages), failed=failed)
