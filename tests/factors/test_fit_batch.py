"""fit_rotation on stacks (factors.fit_batch): GTSAM LM on one graph of B
Rot3 keys whose set factors share one batched evaluator; row b equals the
single fit on problem b to round-off; bad input names its problem; a
degenerate problem is marked failed and the others are solved."""

from __future__ import annotations

import warnings

import gtsam
import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.core.batch_validation import validate_batch
from gtsam_rotfit.core.rotation import logmap
from gtsam_rotfit.estimators.roundoff import FLOOR_FACTOR, roundoff_floor
from gtsam_rotfit.factors.batch_rows import BatchRows, SharedRowsFactor, roundoff_floor_batch
from gtsam_rotfit.factors.lm import STATIONARITY_TOL
from gtsam_rotfit.factors.rotation import PointSetFactor
from helpers import cost_roundoff, make_hard_problem, make_problem, stationarity_floor

EPS = np.finfo(float).eps


def stack(ps):
    return tuple(np.stack([np.broadcast_to(p[k], np.shape(ps[0][k])) for p in ps]) for k in ("r", "rp", "V", "Vp", "R"))


def assert_rows_match(batch, loop, args):
    """Row b against the single fit. Both end at the Gauss-Newton fixed point
    of the same rows, each within its stationarity tolerance: the remaining
    step, in standard deviations (the H-norm), at most tol = max(STATIONARITY_TOL,
    FLOOR_FACTOR x the step's round-off floor, computed independently by
    helpers.stationarity_floor); so the two differ by at most 2 tol in that
    norm (C^-1 = H), J by (2 tol)^2 plus its evaluation round-off
    (helpers.cost_roundoff, FLOOR_FACTOR of it, as the polish admits). The
    covariance is H^-1 at the two estimates: its change is the round-off of
    the rows' sums (N eps cond H relative, a safety factor of 64) plus H's
    change over that distance, the relative noise times 2 tol (< 1e-6 here)."""
    for b, e in enumerate(loop):
        r, rp, V, Vp = args(b)
        n = r.shape[0]
        assert batch.converged[b] == e.converged and not batch.failed[b]
        tol = max(STATIONARITY_TOL, FLOOR_FACTOR * stationarity_floor(r, rp, V, Vp, e.R))
        C = e.covariance
        dx = logmap(e.R.T @ batch.R[b])
        assert np.sqrt(dx @ np.linalg.solve(C, dx)) <= 2 * tol + 64 * n * EPS
        assert abs(batch.cost[b] - e.cost) <= (2 * tol) ** 2 + 2 * FLOOR_FACTOR * cost_roundoff(r, rp, V, Vp, e.R)
        w = np.linalg.eigvalsh(C)
        assert np.abs(batch.covariance[b] - C).max() <= (1e-6 + 64 * n * EPS * w[-1] / w[0]) * w[-1]
        assert np.abs(batch.q[b] - e.q).max() <= 2 * np.abs(batch.R[b] - e.R).max() + 4 * EPS


def _svd_starts(r, rp):
    return np.asarray(gr.svd_rotation(r, rp).R)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("start", ["svd", "fns"])
def test_batched_rows_equal_single_fits(seed, start):
    rng = np.random.default_rng(seed)
    n = 20
    r, rp, V, Vp, _ = stack([make_problem(rng, n=n) for _ in range(10)])
    R0 = _svd_starts(r, rp) if start == "svd" else None
    res = gr.fit_rotation(r, rp, V, Vp, initial=R0)
    assert isinstance(res, gr.core.batch_results.RotationBatch) and res.method == "gtsam-lm"
    assert res.R.shape == (10, 3, 3) and res.covariance.shape == (10, 3, 3)
    loop = [gr.fit_rotation(r[b], rp[b], V[b], Vp[b], initial=None if R0 is None else R0[b]) for b in range(10)]
    assert_rows_match(res, loop, lambda b: (r[b], rp[b], V[b], Vp[b]))
    if R0 is None:  # from the FNS optimum LM only verifies, in both
        assert (res.iterations == 0).all() and [e.iterations for e in loop] == [0] * 10
    else:  # one joint LM run: its iteration count for every problem
        assert len(set(res.iterations.tolist())) == 1 and res.iterations[0] > 0
    assert all(m.startswith("LM: ") and "standard deviations" in m for m in res.message)


@pytest.mark.parametrize("kw", [dict(cond=1e6, spread=2.0), dict(noise_free_side="r"), dict(rotation="half_turn"),
                                dict(layout="plane"), dict(scale=1e3, rel_noise=1e-6, layout="stereo")])
def test_hard_problems_in_a_batch(kw):
    rng = np.random.default_rng(11)
    n = 30
    ps = [make_hard_problem(rng, n=n, **kw) for _ in range(4)]
    r, rp, V, Vp, _ = stack(ps)
    R0 = _svd_starts(r, rp)
    warnings.simplefilter("ignore", gr.ConvergenceWarning)
    res = gr.fit_rotation(r, rp, V, Vp, initial=R0)
    loop = [gr.fit_rotation(r[b], rp[b], V[b], Vp[b], initial=R0[b]) for b in range(4)]
    assert_rows_match(res, loop, lambda b: (r[b], rp[b], V[b], Vp[b]))


def test_far_problem_takes_the_single_path_bitwise_and_degenerate_fails():
    rng = np.random.default_rng(8)
    r, rp, V, Vp, _ = stack([make_problem(rng, n=12) for _ in range(4)])
    shift = np.array([1e4, 2e4, 3e4])
    R = make_problem(rng, n=12)["R"]
    r[0] += shift
    rp[0] += R @ shift
    line = np.outer(np.linspace(1, 2, 12), [1.0, 2.0, 3.0])
    r[2], rp[2] = line, line
    R0 = _svd_starts(r[[0, 1, 3]], rp[[0, 1, 3]])
    R0 = np.stack([R0[0], R0[1], np.eye(3), R0[2]])
    with pytest.warns(gr.ConvergenceWarning, match="1 of 4 problems did not converge"):
        res = gr.fit_rotation(r, rp, V, Vp, initial=R0)
    assert res.failed.tolist() == [False, False, True, False]
    assert "DegenerateGeometryError" in res.message[2] and np.isnan(res.R[2]).all() and not res.converged[2]
    e = gr.fit_rotation(r[0], rp[0], V[0], Vp[0], initial=R0[0])
    assert np.array_equal(res.R[0], e.R) and np.array_equal(res.covariance[0], e.covariance)
    assert res.message[0] == e.message and res.iterations[0] == e.iterations
    assert_rows_match(gr.fit_rotation(r[[1, 3]], rp[[1, 3]], V[[1, 3]], Vp[[1, 3]], initial=R0[[1, 3]]),
                      [gr.fit_rotation(r[b], rp[b], V[b], Vp[b], initial=R0[b]) for b in (1, 3)],
                      lambda i: (r[(1, 3)[i]], rp[(1, 3)[i]], V[(1, 3)[i]], Vp[(1, 3)[i]]))


def test_bad_input_names_the_problem():
    rng = np.random.default_rng(6)
    r, rp, V, Vp, _ = stack([make_problem(rng, n=8) for _ in range(5)])
    r[3, 2, 1] = np.nan
    with pytest.raises(ValueError, match=r"problem 3: Expected finite values in `r`"):
        gr.fit_rotation(r, rp, V, Vp)
    r[3, 2, 1] = 0.0
    bad = np.repeat(np.eye(3)[None], 5, axis=0)
    bad[4] *= 2.0
    with pytest.raises(ValueError, match=r"problem 4: Expected `initial` to be a proper rotation"):
        gr.fit_rotation(r, rp, V, Vp, initial=bad)
    with pytest.raises(ValueError, match=r"Expected `initial` for a batch"):
        gr.fit_rotation(r, rp, V, Vp, initial=np.eye(3))
    with pytest.raises(ValueError, match="robust=None for a stack"):
        gr.fit_rotation(r, rp, V, Vp, robust="ransac")


def _values(keys, rots):
    v = gtsam.Values()
    for k, R in zip(keys, rots):
        v.insert(k, gtsam.Rot3(R))
    return v


def test_shared_factor_cache_recomputes_where_its_key_moved():
    """Each factor's error and Jacobian equal the package's compressed
    PointSetFactor at the same rotation, also after another key moved (the
    moved factor recomputes; the cache holds the last Values evaluated)."""
    rng = np.random.default_rng(4)
    ps = [make_problem(rng, n=9) for _ in range(3)]
    r, rp, V, Vp, R = stack(ps)
    data, _ = validate_batch(r, rp, V, Vp)
    shared = BatchRows([data.problem(b) for b in range(3)])
    keys = [gtsam.symbol("x", b) for b in range(3)]
    factors = [SharedRowsFactor(shared, keys, b) for b in range(3)]
    single = [PointSetFactor(k, r[b], rp[b], V[b], Vp[b], compressed=True) for b, k in enumerate(keys)]
    rots = [R[b] for b in range(3)]
    v1 = _values(keys, rots)
    moved = list(rots)
    moved[1] = R[1] @ gtsam.Rot3.Expmap(np.array([1e-3, -2e-3, 5e-4])).matrix()
    v2 = _values(keys, moved)
    for v in (v1, v2, v1):
        for order in ([0, 1, 2], [2, 1, 0]):
            for b in order:
                f, g = factors[b], single[b]
                assert f.error(v) == pytest.approx(g.error(v), rel=64 * 9 * EPS)
                Af, bf = f.linearize(v).jacobian()
                Ag, bg = g.linearize(v).jacobian()
                assert np.allclose(Af, Ag, rtol=0, atol=64 * 9 * EPS * np.abs(Ag).max())
                assert np.allclose(bf, bg, rtol=0, atol=64 * 9 * EPS * np.abs(bg).max())
    # factor 0 evaluated at v2 after factor 1 cached v1: its rotation is the same, its slice is read
    factors[1].error(v1)
    cached = shared.cache
    factors[0].error(v2)
    assert shared.cache is cached
    factors[1].error(v2)  # key 1 moved: recomputed at v2
    assert shared.cache is not cached and shared.cache[0][1] == moved[1].tobytes()


def test_batched_roundoff_floor_equals_the_single_one():
    """The same formula in the batched layout: equal to summation-order
    round-off (N eps relative, safety factor 64)."""
    rng = np.random.default_rng(12)
    n = 15
    ps = [make_hard_problem(rng, n=n, cond=1e4, spread=1.0) for _ in range(5)]
    r, rp, V, Vp, R = stack(ps)
    data, _ = validate_batch(r, rp, V, Vp)
    fl, slack, ok = roundoff_floor_batch(data.r, data.rp, data.V, data.Vp, R)
    assert ok.all()
    for b in range(5):
        f, s = roundoff_floor(data.problem(b), R[b])
        assert fl[b] == pytest.approx(f, rel=64 * n * EPS * 1e4) and slack[b] == pytest.approx(s, rel=64 * n * EPS)
