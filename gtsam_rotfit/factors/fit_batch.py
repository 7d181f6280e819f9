""":func:`~gtsam_rotfit.fit_rotation` on B problems at once: GTSAM
Levenberg-Marquardt on one graph of B ``gtsam.Rot3`` keys.

The pipeline of the single fit (:mod:`.fit`), with the work shared:

1. validation per problem (:func:`~gtsam_rotfit.core.batch_validation.validate_batch`:
   bad input raises naming the problem; points on one line through the
   origin mark that problem failed);
2. the start: the given rotations, or the batched FNS estimates
   (:func:`~gtsam_rotfit.fns` on the stack);
3. from the FNS optimum (no ``initial``) LM only verifies: one batched
   evaluation of every problem's set factor there, and the problems whose
   Gauss-Newton step is below the tolerance are done with 0 iterations;
4. the others in graphs of up to 256 problems: problem b's set factor (compressed rows) on key
   b, all factors sharing one evaluator (:class:`.batch_rows.SharedRowsFactor`),
   and GTSAM's Levenberg-Marquardt on it. The graph is block-diagonal, so
   its steps are each problem's own; LM's damping and stopping rule are the
   joint graph's (its iteration count, reported for every problem in it, is
   the joint run's, and may differ from the single fit's);
5. the Gauss-Newton polish, the stationarity test with the round-off floor
   (:func:`.batch_rows.roundoff_floor_batch`) and the marginal covariance
   (H^-1 from the last linearization, as :func:`.lm.marginal_covariance`
   computes it) batched per problem in numpy, from the same rows.

A problem that leaves this common case is solved by the single fit
(``fit_rotation_from_data`` of :mod:`.fit`) with all its safeguards, so its row is
that call's result exactly: points far from the origin (the polish's trust
region), a Cholesky that the single fit would replace by QR at the start, an
LM run that raises or uses its whole budget, a floor the batched formula
does not cover, a failed stationarity test, an ill-conditioned information
(whose message names the poorly determined axis), a covariance that needs
the SVD of the Jacobian. The other rows equal the single fit's to round-off
(both end at the Gauss-Newton fixed point, to its round-off floor); their
messages differ only in the iteration and polish counts.
"""

from __future__ import annotations

import warnings

import gtsam
import numpy as np

from ..core.batch_results import RotationBatch, matrices_to_quats
from ..core.batch_validation import rotation_stack, validate_batch
from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError
from ..estimators import batch_kernels as bk
from ..estimators.roundoff import FLOOR_FACTOR
from .batch_rows import BatchRows, SharedRowsFactor, roundoff_floor_batch
from .lm import POLISH_TOL, STATIONARITY_TOL, _HESSIAN_RTOL, _MAX_POLISH, lm_params

__all__ = ["fit_rotation_batch"]

# Problems per joint graph: LM's cost per problem grows again in larger
# graphs (GTSAM's own work on the graph), and one damping for fewer
# problems lets each converge at its own pace; benchmarks/bench_batch.py
# ("fit_rotation svd0") times it.
_GRAPH_PROBLEMS = 256


def _starts(data, degenerate, initial):
    """R0 (B, 3, 3) and the problems to leave to the single fit (its start failed)."""
    B = data.b
    single = np.zeros(B, dtype=bool)
    if initial is None:
        from ..estimators.batch import solve_validated_batch
        from ..estimators.fns import fns_from_data

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # a start only; LM decides
            # (fns_from_data's defaults, as the single fit's start)
            res = solve_validated_batch(data, degenerate, None, 1e-10, 100, "fns", lambda pairs, R0: fns_from_data(pairs))
        single |= res.failed
        R0 = np.where(single[:, None, None], np.eye(3), res.R)
        return R0, single
    return rotation_stack(initial, B, "None or"), single


class _State:
    """The batched fit's per-problem fields."""

    def __init__(self, B):
        self.rot = [None] * B                 # gtsam.Rot3 of each problem
        self.rows = np.zeros((B, 4))
        self.A = np.zeros((B, 4, 3))
        self.floor = np.zeros(B)
        self.iters = np.zeros(B, dtype=int)
        self.steps = np.zeros(B, dtype=int)

    def set_rows(self, idx, rows, A):
        self.rows[idx], self.A[idx] = rows, A

    def step_size(self, idx):
        """sqrt(delta^T H delta) = |d| of the compressed rows."""
        d = self.rows[idx, :3]
        return np.sqrt(np.einsum("bi,bi->b", d, d))

    def cost(self, idx):
        return 0.5 * np.einsum("bi,bi->b", self.rows[idx], self.rows[idx])

    def delta(self, idx):
        """The Gauss-Newton step: [[A], [0]] delta = -[d; rho] in least squares."""
        return -np.linalg.solve(self.A[idx, :3], self.rows[idx, :3, None])[:, :, 0]

    def matrices(self, idx):
        return np.stack([self.rot[b].matrix() for b in idx]) if len(idx) else np.zeros((0, 3, 3))


def _floors(data, st, idx, single):
    """The round-off floors at the problems ``idx`` (marks those it cannot
    evaluate for the single fit); returns J_slack."""
    sub = data.take(idx)
    fl, slack, ok = roundoff_floor_batch(sub.r, sub.rp, sub.V, sub.Vp, st.matrices(idx))
    st.floor[idx] = fl
    single[idx[~ok]] = True
    return slack


def _lm(shared, st, idx, lm, single):
    """GTSAM's LM on the joint graph of the problems ``idx``; marks them for
    the single fit where it raises or uses its whole budget."""
    keys = [gtsam.symbol("x", i) for i in range(len(idx))]
    sub = BatchRows([shared.problems[b] for b in idx])
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, b in enumerate(idx):
        graph.add(SharedRowsFactor(sub, keys, i))
        values.insert(keys[i], st.rot[b])
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
        out = opt.optimize()
        iters = int(opt.iterations())
    except (RuntimeError, ValueError, ArithmeticError):
        single[idx] = True
        return
    if iters >= lm.getMaxIterations():
        single[idx] = True
        return
    for i, b in enumerate(idx):
        st.rot[b] = out.atRot3(keys[i])
    st.iters[idx] = iters


def _evaluate(shared, st, idx, single):
    """Rows with Jacobians at the current rotations of ``idx``; returns the
    problems that could be evaluated (the others are marked single)."""
    try:
        rows, A, _, own = shared.rows(st.matrices(idx), True, idx)
    except (ValueError, ArithmeticError):
        single[idx] = True
        return idx[:0]
    st.set_rows(idx, rows, A)
    return idx


def _polish(shared, data, st, idx, single):
    """The Gauss-Newton polish of :func:`.lm._polish` (trust 0) on ``idx``."""
    idx = _evaluate(shared, st, idx, single)
    if not idx.size:
        return
    slack = _floors(data, st, idx, single)
    J0 = st.cost(idx)
    active = st.step_size(idx) > np.maximum(POLISH_TOL, FLOOR_FACTOR * st.floor[idx])
    for _ in range(_MAX_POLISH):
        sel = idx[active]
        if not sel.size:
            break
        deltas = st.delta(sel)
        cand = [st.rot[b].retract(dl) for b, dl in zip(sel, deltas)]
        R = np.stack([c.matrix() for c in cand])
        try:
            rows, A, _, _ = shared.rows(R, True, sel)
        except (ValueError, ArithmeticError):
            single[sel] = True  # (the single fit judges such a candidate by its error alone)
            active[active] = False
            continue
        J1 = 0.5 * np.einsum("bi,bi->b", rows, rows)
        j0 = J0[active]
        accept = J1 <= j0 + np.maximum(FLOOR_FACTOR * slack[active], 1e-13 * np.abs(j0))
        for i in np.flatnonzero(accept):
            st.rot[sel[i]] = cand[i]
        st.set_rows(sel[accept], rows[accept], A[accept])
        st.steps[sel[accept]] += 1
        pos = np.flatnonzero(active)
        J0[pos[accept]] = J1[accept]
        still = np.zeros(idx.size, dtype=bool)
        still[pos[accept]] = True
        s = st.step_size(idx)
        active = still & (s > np.maximum(POLISH_TOL, FLOOR_FACTOR * st.floor[idx]))


def _finish(data, st, idx, single):
    """Stationarity, covariance and the note test on ``idx``: (C, converged
    message parts) for those that stay batched (the rest marked single)."""
    s = st.step_size(idx)
    J = st.cost(idx)
    tol = np.maximum(STATIONARITY_TOL, FLOOR_FACTOR * st.floor[idx])
    ok = (s <= tol) & np.isfinite(J)
    A = st.A[idx, :3]
    H = A.transpose(0, 2, 1) @ A
    w, U = np.linalg.eigh(H)
    ok &= np.isfinite(w).all(axis=1) & (w[:, 0] > _HESSIAN_RTOL * w[:, -1])
    sub = data.take(idx)
    # a pair singular at R, an ill-conditioned information (rotation_note's): the single fit
    _, _, fine = bk.finish(sub.r, sub.rp, sub.V, sub.Vp, st.matrices(idx), 0.0, safeguard=False)
    ok &= fine
    with np.errstate(divide="ignore", invalid="ignore"):
        C = (U / w[:, None, :]) @ U.transpose(0, 2, 1)
    C = 0.5 * (C + C.transpose(0, 2, 1))
    single[idx[~ok]] = True
    return C, s, J, ok


def fit_rotation_batch(r, r_prime, cov, cov_prime, *, single_fit, params=None, initial=None) -> RotationBatch:
    """:func:`~gtsam_rotfit.fit_rotation` (``robust=None``) on B problems at once.

    Parameters
    ----------
    r, r_prime : array-like, shape (B, N, 3)
        Points of each problem before and after its rotation, N >= 3.
    cov, cov_prime : array-like, shape (B, N, 3, 3) or (3, 3)
        Absolute covariances of r and r' (one (3, 3): every pair of every problem).
    params : gtsam.LevenbergMarquardtParams, optional
        LM's settings for the joint graph; default :func:`~gtsam_rotfit.factors.lm.default_lm_params`.
    initial : array-like, shape (B, 3, 3), optional
        Starts of LM (rotation matrices). Default: the FNS estimates, which LM then only verifies.
    single_fit : callable
        ``single_fit(pairs, lm, R0_or_None)``: the single fit on validated pairs
        (:func:`.fit.fit_rotation_from_data`), for the problems that leave the common case.

    Returns
    -------
    RotationBatch
        Row b equals ``fit_rotation`` on problem b to round-off (``R``, ``q``, ``cost``,
        ``covariance``, ``converged``); ``iterations`` of the problems solved in the joint graph
        are its LM run's, and their ``message`` counts those; ``failed`` marks problems whose
        points lie on one line through the origin, or which the single fit rejects, with why.

    Raises
    ------
    ValueError
        Bad input in some problem, naming it ("problem b: Expected ..."); a bad ``params`` or ``initial``.

    Warns
    -----
    ConvergenceWarning
        Once for the batch if some problem did not converge (see ``converged`` and ``message``).
    """
    data, degenerate = validate_batch(r, r_prime, cov, cov_prime)
    lm = lm_params(params)
    B = data.b
    R0, single = _starts(data, degenerate, initial)
    failed = np.zeros(B, dtype=bool)
    failed[list(degenerate)] = True
    single &= ~failed
    single |= bk.far_from_origin(data.r) & ~failed  # the polish's trust region: the single fit
    st = _State(B)
    for b in range(B):
        st.rot[b] = gtsam.Rot3(R0[b])
    shared = BatchRows([data.problem(b) for b in range(B)])
    idx = np.flatnonzero(~single & ~failed)
    idx = _evaluate(shared, st, idx, single)
    verified = np.zeros(B, dtype=bool)
    if initial is None and idx.size:
        # LM only verifies the FNS optimum (lm.optimize's at_optimum)
        s = st.step_size(idx)
        over = idx[s > STATIONARITY_TOL]
        if over.size:
            _floors(data, st, over, single)
        done = idx[st.step_size(idx) <= np.maximum(STATIONARITY_TOL, FLOOR_FACTOR * st.floor[idx])]
        verified[done] = True
    # the start must not need the single fit's QR solver (its Cholesky test): a well-conditioned J^T J
    run = idx[~verified[idx] & ~single[idx]]
    if run.size:
        _, _, _, own = shared.rows(st.matrices(run), True, run)
        single[run[own]] = True
        run = run[~own]
    if run.size:
        for part in np.array_split(run, -(-run.size // _GRAPH_PROBLEMS)):
            _lm(shared, st, part, lm, single)
        run = run[~single[run]]
        _polish(shared, data, st, run, single)
    done = np.flatnonzero(~single & ~failed)
    out_R = np.full((B, 3, 3), np.nan)
    out_C = np.full((B, 3, 3), np.nan)
    cost = np.full(B, np.nan)
    conv = np.zeros(B, dtype=bool)
    messages = [""] * B
    exact_q = {}
    if done.size:
        C, s, J, ok = _finish(data, st, done, single)
        for i, b in enumerate(done):
            if not ok[i]:
                continue
            ft = FLOOR_FACTOR * st.floor[b]
            at_floor = POLISH_TOL < s[i] <= ft
            messages[b] = (f"LM: {st.iters[b]} iterations, {st.steps[b]} Gauss-Newton polish steps, remaining step "
                           f"{s[i]:.2g} standard deviations"
                           + (f" (at the round-off floor {ft:.2g} of these data: stopped there)" if at_floor else ""))
            out_R[b], out_C[b], cost[b], conv[b] = st.rot[b].matrix(), C[i], J[i], True
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # one warning for the batch, below
        for b in np.flatnonzero(single & ~failed):
            try:
                est = single_fit(shared.problems[b], lm, None if initial is None else R0[b])
            except (ValueError, DegenerateGeometryError) as exc:
                failed[b], messages[b] = True, f"{type(exc).__name__}: {exc}"
                continue
            out_R[b], cost[b], st.iters[b], conv[b], messages[b] = (est.R, est.cost, est.iterations, est.converged,
                                                                   est.message)
            exact_q[b] = est.q
            if est.covariance is not None:
                out_C[b] = est.covariance
    for b, exc in degenerate.items():
        messages[b] = f"DegenerateGeometryError: {exc}"
    iters = np.where(failed, 0, st.iters)
    bad = np.flatnonzero(~conv)
    if bad.size:
        warnings.warn(f"gtsam-lm: {bad.size} of {B} problems did not converge ({int(failed.sum())} failed), first "
                      f"{bad[:10].tolist()}; see `converged`, `failed` and `message`", ConvergenceWarning, stacklevel=3)
    q = matrices_to_quats(out_R)
    for b, qb in exact_q.items():
        q[b] = qb
    return RotationBatch(R=out_R, q=q, cost=cost, iterations=iters, converged=conv, method="gtsam-lm",
                         covariance=out_C, message=tuple(messages), failed=failed)
