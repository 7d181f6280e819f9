"""The batched estimators (estimators.batch): row b of a batched call is the
single-problem call on problem b, to round-off; bad input names its problem;
a problem that cannot be solved is marked failed and the others are solved."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.core.batch_validation import group_by_size
from gtsam_rotfit.core.rotation import logmap
from helpers import make_problem

EPS = np.finfo(float).eps


def stack(rng, B, n):
    ps = [make_problem(rng, n=n) for _ in range(B)]
    return tuple(np.stack([p[k] for p in ps]) for k in ("r", "rp", "V", "Vp", "R"))


def _residual_scale(R, r, rp, V, Vp):
    """sum_a |p_a| (|r'_a| + |R r_a|), p_a = (V0' + R V0 R^T)^-1 e_a: J's
    sensitivity to the round-off of its residuals."""
    e = rp - r @ R.T
    p = np.linalg.solve(Vp + R @ V @ R.T, e[..., None])[..., 0]
    return float(np.sum(np.linalg.norm(p, axis=1) * (np.linalg.norm(rp, axis=1) + np.linalg.norm(r, axis=1))))


def assert_rows_match(batch, loop, args):
    """Row b against the single call. The two evaluate the same sums over the
    N pairs in different orders (each with relative error <= N eps), at the
    same fixed point: the rotation moves by at most ~N eps times the square
    root of the information's condition number (the Newton step's
    sensitivity), the covariance by N eps times its condition number, and J
    by the round-off of its residuals e = r' - R r, eps (|r'| + |R r|) per
    component, weighted by |p| = |W e|. A safety factor of 64 on each."""
    assert len(batch) == len(loop)
    for b, e in enumerate(loop):
        n = args(b)[0].shape[0]
        assert batch.converged[b] == e.converged and batch.iterations[b] == e.iterations
        assert batch.message[b] == e.message
        if e.covariance is not None:
            w = np.linalg.eigvalsh(e.covariance)
            cond = w[-1] / w[0]
            assert np.linalg.norm(logmap(batch.R[b].T @ e.R)) <= 64 * n * EPS * np.sqrt(cond)
            assert np.abs(batch.covariance[b] - e.covariance).max() <= 64 * n * EPS * cond * w[-1]
        else:
            assert np.abs(batch.R[b] - e.R).max() <= 64 * n * EPS
        assert abs(batch.cost[b] - e.cost) <= 64 * (n * EPS * e.cost + EPS * _residual_scale(e.R, *args(b)))
        # q from R by Shepperd's method: |dq| <= 2 |dR| (its pivot s >= 1)
        assert np.abs(batch.q[b] - e.q).max() <= 2 * np.abs(batch.R[b] - e.R).max() + 4 * EPS


@pytest.mark.parametrize("name", ["fns", "renormalization"])
@pytest.mark.parametrize("n", [4, 25])
def test_batch_rows_equal_single_calls(name, n):
    rng = np.random.default_rng(n)
    r, rp, V, Vp, _ = stack(rng, 12, n)
    f = getattr(gr, name)
    res = f(r, rp, V, Vp)
    assert isinstance(res, gr.core.batch_results.RotationBatch)
    assert res.R.shape == (12, 3, 3) and res.q.shape == (12, 4) and res.covariance.shape == (12, 3, 3)
    assert res.converged.all() and not res.failed.any()
    assert_rows_match(res, [f(r[b], rp[b], V[b], Vp[b]) for b in range(12)], lambda b: (r[b], rp[b], V[b], Vp[b]))


def test_batch_svd_and_kcr_equal_single_calls():
    rng = np.random.default_rng(3)
    r, rp, V, Vp, R = stack(rng, 9, 15)
    s = gr.svd_rotation(r, rp, V, Vp)
    s0 = gr.svd_rotation(r, rp)
    for b in range(9):
        e = gr.svd_rotation(r[b], rp[b], V[b], Vp[b])
        assert np.abs(s.R[b] - e.R).max() <= 64 * EPS
        assert s0.cost[b] == pytest.approx(gr.svd_rotation(r[b], rp[b]).cost, rel=64 * 15 * EPS * 1e3)
        assert s.cost[b] == pytest.approx(e.cost, rel=1e-12)
    k = gr.kcr_bound(r, rp, V, Vp, R)
    assert k.covariance.shape == (9, 3, 3) and k.rms.shape == (9,)
    for b in range(9):
        e = gr.kcr_bound(r[b], rp[b], V[b], Vp[b], R[b])
        w = np.linalg.eigvalsh(e.covariance)
        assert np.abs(k.covariance[b] - e.covariance).max() <= 64 * 15 * EPS * w[-1] ** 2 / w[0]
        assert k.rms[b] == pytest.approx(e.rms, rel=1e-12)


def test_batch_shared_covariance_and_indexing():
    rng = np.random.default_rng(5)
    r, rp, _, _, _ = stack(rng, 6, 10)
    C = np.diag([1e-4, 2e-4, 5e-4])
    res = gr.fns(r, rp, C, C)
    e = res[2]
    assert isinstance(e, gr.RotationEstimate)
    single = gr.fns(r[2], rp[2], C, C)
    assert np.linalg.norm(logmap(e.R.T @ single.R)) < 1e-12
    assert len(list(res)) == 6


def test_batch_invalid_input_names_the_problem():
    rng = np.random.default_rng(6)
    r, rp, V, Vp, _ = stack(rng, 5, 8)
    r[3, 2, 1] = np.nan
    with pytest.raises(ValueError, match=r"problem 3: Expected finite values in `r`"):
        gr.fns(r, rp, V, Vp)
    r[3, 2, 1] = 0.0
    V[1, 4] = -V[1, 4]
    with pytest.raises(ValueError, match=r"problem 1: Expected `cov`"):
        gr.fns(r, rp, V, Vp)
    with pytest.raises(ValueError, match=r"Expected `r_prime` to have shape \(5, 8, 3\)"):
        gr.fns(r, rp[:4], V, Vp)
    with pytest.raises(ValueError, match=r"Expected `cov` to have shape \(5, 8, 3, 3\) or \(3, 3\)"):
        gr.fns(r, rp, V[:, 0], Vp)


def test_batch_degenerate_problem_is_marked_failed_others_solved():
    rng = np.random.default_rng(7)
    r, rp, V, Vp, _ = stack(rng, 4, 8)
    line = np.outer(np.linspace(1, 2, 8), [1.0, 2.0, 3.0])
    r[1], rp[1] = line, line
    with pytest.warns(gr.ConvergenceWarning, match="1 of 4 problems did not converge"):
        res = gr.fns(r, rp, V, Vp)
    assert res.failed.tolist() == [False, True, False, False]
    assert not res.converged[1] and np.isnan(res.R[1]).all()
    assert "DegenerateGeometryError" in res.message[1] and "one line" in res.message[1]
    with pytest.raises(ValueError, match="problem 1, which failed"):
        res[1]
    for b in (0, 2, 3):
        assert res.converged[b]
        assert np.linalg.norm(logmap(res.R[b].T @ gr.fns(r[b], rp[b], V[b], Vp[b]).R)) < 1e-12


def test_batch_hard_problem_takes_the_single_path_bitwise():
    """Points far from the origin take the single-problem estimator (its
    second SVD start and the information's square root): that row is the
    single call's result bit for bit; max_iter=2 sends every problem there."""
    rng = np.random.default_rng(8)
    r, rp, V, Vp, _ = stack(rng, 3, 10)
    shift = np.array([1e4, 2e4, 3e4])
    r[0] += shift
    rp[0] += np.einsum("ij,j->i", make_problem(rng, n=10)["R"], shift)
    warnings.simplefilter("ignore", gr.ConvergenceWarning)
    res = gr.fns(r, rp, V, Vp)
    e = gr.fns(r[0], rp[0], V[0], Vp[0])
    assert np.array_equal(res.R[0], e.R) and np.array_equal(res.q[0], e.q) and np.array_equal(res.covariance[0], e.covariance)
    assert res.message[0] == e.message and res.cost[0] == e.cost and res.iterations[0] == e.iterations
    with pytest.warns(gr.ConvergenceWarning):
        few = gr.renormalization(r, rp, V, Vp, max_iter=2)
    for b in range(3):
        e = gr.renormalization(r[b], rp[b], V[b], Vp[b], max_iter=2)
        assert np.array_equal(few.R[b], e.R) and few.converged[b] == e.converged and few.message[b] == e.message


def test_group_by_size_regroups_ragged_problems():
    rng = np.random.default_rng(9)
    ps = [make_problem(rng, n=n) for n in (5, 9, 5, 12, 9)]
    problems = [(p["r"], p["rp"], p["V"], p["Vp"]) for p in ps]
    problems[2] = problems[2][:2] + (np.eye(3) * 1e-4, np.eye(3) * 1e-4)  # shared covariances are broadcast
    groups = group_by_size(problems)
    assert [g[0].tolist() for g in groups] == [[0, 2], [1, 4], [3]]
    for idx, arrays in groups:
        res = gr.fns(*arrays)
        for j, i in enumerate(idx):
            assert np.linalg.norm(logmap(res.R[j].T @ gr.fns(*problems[i]).R)) < 1e-12
