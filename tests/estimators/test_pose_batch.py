"""pose_ml on stacks (estimators.pose_batch): row b of a batched call is the
single call on problem b, to round-off (iterations, convergence and message
exactly); problems that leave the common case take the single-problem
estimator and equal it bit for bit; bad input names its problem; a
degenerate problem is marked failed and the others are solved."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.core.batch_results import PoseBatch
from gtsam_rotfit.core.rotation import expmap, logmap
from gtsam_rotfit.estimators import pose_batch
from helpers import make_problem

single = pose_batch._single

EPS = np.finfo(float).eps


def stack(rng, B, n, offset=5.0):
    """B problems with a translation each (r' = R r + t) and points ~offset from the origin."""
    ps = [make_problem(rng, n=n) for _ in range(B)]
    r, rp, V, Vp, R = (np.stack([p[k] for p in ps]) for k in ("r", "rp", "V", "Vp", "R"))
    shift = rng.normal(size=(B, 1, 3)) * offset
    t = rng.normal(size=(B, 1, 3))
    return r + shift, rp + np.einsum("bij,bkj->bki", R, shift) + t, V, Vp


def assert_rows_match(batch, loop, r, rp):
    """Row b against the single call. Both evaluate the same sums over the N
    pairs in different orders (relative error <= N eps each) at the same
    fixed point of the centred problem: the rotation moves by ~N eps times
    the square root of the condition number of the information (the Newton
    step's sensitivity), the 6x6 covariance by N eps times its condition
    number, J by N eps relative; t = t_c + c' - R c carries the rotation's
    error times the lever arm |c| plus the centred translation's, N eps
    sqrt(cond) times the points' scale. A safety factor of 64 on each."""
    for b, e in enumerate(loop):
        n = r.shape[1]
        assert batch.converged[b] == e.converged and batch.iterations[b] == e.iterations
        assert batch.message[b] == e.message
        w = np.linalg.eigvalsh(e.covariance)
        cond = w[-1] / w[0]
        dR = np.linalg.norm(logmap(batch.R[b].T @ e.R))
        assert dR <= 64 * n * EPS * np.sqrt(cond)
        scale = np.abs(rp[b]).max() + np.abs(r[b]).max()
        c = np.linalg.norm(r[b].mean(axis=0))
        assert np.abs(batch.t[b] - e.t).max() <= dR * c + 64 * n * EPS * np.sqrt(cond) * scale
        assert abs(batch.cost[b] - e.cost) <= 64 * n * EPS * e.cost
        assert np.abs(batch.covariance[b] - e.covariance).max() <= 64 * n * EPS * cond * w[-1]


@pytest.mark.parametrize("n", [6, 40])
def test_pose_batch_rows_equal_single_calls(n):
    rng = np.random.default_rng(n)
    r, rp, V, Vp = stack(rng, 12, n)
    res = gr.pose_ml(r, rp, V, Vp)
    assert isinstance(res, PoseBatch) and len(res) == 12
    assert res.R.shape == (12, 3, 3) and res.t.shape == (12, 3) and res.covariance.shape == (12, 6, 6)
    assert res.q.shape == (12, 4) and res.converged.all() and not res.failed.any()
    loop = [gr.pose_ml(r[b], rp[b], V[b], Vp[b]) for b in range(12)]
    assert_rows_match(res, loop, r, rp)
    e = res[3]
    assert isinstance(e, gr.PoseEstimate) and e.method == "pose-ml" and np.array_equal(e.t, res.t[3])


def test_pose_batch_shared_covariance_and_given_starts():
    rng = np.random.default_rng(2)
    r, rp, _, _ = stack(rng, 5, 10)
    C = np.diag([1e-4, 2e-4, 5e-4])
    R0 = np.stack([expmap(rng.normal(size=3) * 0.05) for _ in range(5)])
    res = gr.pose_ml(r, rp, C, C, initial=R0)
    loop = [gr.pose_ml(r[b], rp[b], C, C, initial=R0[b]) for b in range(5)]
    assert_rows_match(res, loop, r, rp)
    assert res.message[0].startswith("Newton from given:")
    with pytest.raises(ValueError, match=r"Expected `initial` for a batch to be None, 'svd' or a \(5, 3, 3\) stack"):
        gr.pose_ml(r, rp, C, C, initial="fns")


def test_pose_batch_hard_problems_take_the_single_path_bitwise(monkeypatch):
    """A start half a turn away (an indefinite Hessian: the Gauss-Newton
    fallback and the line search) and max_iter=2 (no convergence: the second
    start) leave the batched iteration: those rows are the single call's
    result bit for bit."""
    rng = np.random.default_rng(4)
    r, rp, V, Vp = stack(rng, 4, 12)
    R0 = np.stack([gr.pose_ml(r[b], rp[b], V[b], Vp[b]).R for b in range(4)])
    R0[1] = expmap(np.array([0.0, 0.0, 3.0])) @ R0[1]
    taken = []
    monkeypatch.setattr(pose_batch, "_single", lambda f, data, b, *a: taken.append(b) or single(f, data, b, *a))
    res = gr.pose_ml(r, rp, V, Vp, initial=R0)
    assert taken == [1]
    e = gr.pose_ml(r[1], rp[1], V[1], Vp[1], initial=R0[1])
    for name in ("R", "t", "covariance"):
        assert np.array_equal(getattr(res, name)[1], getattr(e, name))
    assert res.cost[1] == e.cost and res.iterations[1] == e.iterations and res.message[1] == e.message
    warnings.simplefilter("ignore", gr.ConvergenceWarning)
    with pytest.warns(gr.ConvergenceWarning, match="pose-ml: "):
        few = gr.pose_ml(r, rp, V, Vp, max_iter=1)
    for b in range(4):
        e = gr.pose_ml(r[b], rp[b], V[b], Vp[b], max_iter=1)
        assert np.array_equal(few.R[b], e.R) and np.array_equal(few.t[b], e.t)
        assert few.converged[b] == e.converged and few.message[b] == e.message


def test_pose_batch_degenerate_problem_is_marked_failed_others_solved():
    rng = np.random.default_rng(7)
    r, rp, V, Vp = stack(rng, 4, 8)
    line = np.outer(np.linspace(1, 2, 8), [1.0, 2.0, 3.0]) + [4.0, 0.0, 0.0]  # a line off the origin
    r[2], rp[2] = line, line + 1.0
    with pytest.warns(gr.ConvergenceWarning, match="1 of 4 problems did not converge"):
        res = gr.pose_ml(r, rp, V, Vp)
    assert res.failed.tolist() == [False, False, True, False]
    assert np.isnan(res.R[2]).all() and np.isnan(res.t[2]).all()
    assert "DegenerateGeometryError" in res.message[2] and "one line" in res.message[2]
    with pytest.raises(gr.DegenerateGeometryError):
        gr.pose_ml(r[2], rp[2], V[2], Vp[2])
    with pytest.raises(ValueError, match="problem 2, which failed"):
        res[2]
    for b in (0, 1, 3):
        assert np.linalg.norm(logmap(res.R[b].T @ gr.pose_ml(r[b], rp[b], V[b], Vp[b]).R)) < 1e-12


def test_pose_batch_invalid_input_names_the_problem():
    rng = np.random.default_rng(6)
    r, rp, V, Vp = stack(rng, 5, 8)
    rp[4, 0, 2] = np.inf
    with pytest.raises(ValueError, match=r"problem 4: Expected finite values in `r_prime`"):
        gr.pose_ml(r, rp, V, Vp)
    with pytest.raises(ValueError, match=r"Expected `tol` "):
        gr.pose_ml(r, rp, V, Vp, tol=-1.0)
