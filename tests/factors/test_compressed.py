"""The compressed set factors (``compressed=True``): the same error, gradient,
Gauss-Newton model and marginals as the 3N whitened rows, in dim + 1 rows
(``factors._guard.compress``), evaluated in blocks of COMPRESS_BLOCK pairs.

Tolerances: the two forms sum the same squares and products in a different
order and through a Cholesky (or QR) factor of the 3x3 / 6x6 Gauss-Newton
matrix H, so they agree to a few eps times sqrt(N) relative in the error and
to eps cond(H) (Cholesky, cond(H) < 1e8 there) in the step measured in
standard deviations; the bounds below carry a factor 10-100 on those.

Every test runs twice: with the compressed rows' sums from the numpy blocks
(factors.whitening) and from the compiled pass (factors/_fastnormal.c,
skipped where it is not built), which sums per pair in blocks of 256 pairs:
round-off ~(256 + N / 256) eps at worst, within the bounds above.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam_rotfit import PointSetFactor, PosePointSetFactor
from gtsam_rotfit.factors._guard import COMPRESS_BLOCK
from helpers import Scene

EPS = np.finfo(float).eps
KEY = gtsam.symbol("x", 0)


@pytest.fixture(autouse=True, params=["numpy", "compiled"])
def sums_path(request, monkeypatch):
    from gtsam_rotfit.factors import whitening

    if request.param == "compiled" and whitening._fastnormal is None:
        pytest.skip("the compiled normal equations (gtsam_rotfit/factors/_fastnormal.c) are not built")
    monkeypatch.setattr(whitening, "COMPILED", request.param == "compiled")
    return request.param


def _values(x):
    v = gtsam.Values()
    v.insert(KEY, x)
    return v


def _problem(pose: bool, n: int, seed: int = 0, offset=0.0):
    rng = np.random.default_rng(seed)
    sc = Scene(rng, n, t=[0.3, -0.2, 0.1] if pose else None)
    r, rp, V, Vp = sc.data(rng)
    r = r + offset
    rp = rp + offset
    # a point away from the optimum: the gradient is not small
    R = sc.R @ gtsam.Rot3.Expmap(np.array([1e-3, -2e-3, 5e-4])).matrix()
    x = gtsam.Pose3(gtsam.Rot3(R), sc.t + [1e-3, 0.0, -1e-3]) if pose else gtsam.Rot3(R)
    return (r, rp, V, Vp), x


def _factors(pose, args, weights=None):
    cls = PosePointSetFactor if pose else PointSetFactor
    return (cls(KEY, *args, weights=weights), cls(KEY, *args, weights=weights, compressed=True))


def _gn(factor, x, qr=False):
    """(error, H, g, step) of the factor alone at x: step = H^-1 g."""
    g = gtsam.NonlinearFactorGraph()
    g.add(factor)
    gfg = g.linearize(_values(x))
    H, b = gfg.hessian()
    return g.error(_values(x)), H, b, np.linalg.solve(H, b)


def _assert_same_model(full, comp, x, n):
    e1, H1, b1, d1 = _gn(full, x)
    e2, H2, b2, d2 = _gn(comp, x)
    assert comp.dim() == (7 if isinstance(x, gtsam.Pose3) else 4)
    assert full.dim() == 3 * n
    # the error: the same sum of squares, another order
    assert abs(e1 - e2) <= 100 * np.sqrt(n) * EPS * e1
    # H = A^T A: Cholesky backward error ~eps |H| plus the summation order
    np.testing.assert_allclose(H2, H1, rtol=0, atol=100 * (np.sqrt(n) + 3) * EPS * np.abs(H1).max())
    # the Gauss-Newton step, in standard deviations (sqrt(d^T H d))
    diff = d2 - d1
    w = np.linalg.eigvalsh(H1)
    tol = 100 * EPS * (w[-1] / w[0]) * (1.0 + np.sqrt(d1 @ H1 @ d1)) + 1e-12
    assert np.sqrt(diff @ H1 @ diff) <= tol


@pytest.mark.parametrize("pose", [False, True])
@pytest.mark.parametrize("n", [5, 2 * COMPRESS_BLOCK + 1234])
def test_compressed_set_factor_has_the_same_gauss_newton_model(pose, n):
    args, x = _problem(pose, n)
    full, comp = _factors(pose, args)
    _assert_same_model(full, comp, x, n)


@pytest.mark.parametrize("pose", [False, True])
def test_compressed_weights_and_with_weights(pose):
    n = 40
    args, x = _problem(pose, n, seed=3)
    w = np.random.default_rng(4).uniform(0.0, 2.0, n)
    full, comp = _factors(pose, args, weights=w)
    _assert_same_model(full, comp, x, n)
    # with_weights keeps the form
    full2, comp2 = full.with_weights(w[::-1]), comp.with_weights(w[::-1])
    assert comp2.dim() == comp.dim() and full2.dim() == 3 * n
    _assert_same_model(full2, comp2, x, n)


def test_compressed_rotation_far_from_the_origin_takes_the_qr_rows():
    """Points 1e7 from the origin within +-1: H has an eigenvalue ratio
    ~1e-14, below the Cholesky threshold (1e-8), so the rows come from a
    blockwise QR of [J z]. Compared through the Jacobian's SVD (what the fits
    use there): the singular values agree to eps cond(J) relative, and the
    least-squares steps |J^+ z| in standard deviations to the same."""
    n = 2 * COMPRESS_BLOCK + 10  # three blocks: the stacked R factors are factored again
    rng = np.random.default_rng(5)
    R = gtsam.Rot3.Expmap(rng.normal(size=3)).matrix()
    r = 1e7 * np.array([0.6, 0.0, 0.8]) + rng.uniform(-1, 1, (n, 3))
    rp = r @ R.T + 1e-3 * rng.normal(size=(n, 3))
    V = 1e-6 * np.eye(3)
    x = gtsam.Rot3(R @ gtsam.Rot3.Expmap(np.array([1e-12, -2e-12, 1e-6])).matrix())
    full, comp = _factors(False, (r, rp, V, V))
    out = []
    for f in (full, comp):
        g = gtsam.NonlinearFactorGraph()
        g.add(f)
        A, b = g.linearize(_values(x)).jacobian()
        out.append((A, b))
    (A1, b1), (A2, b2) = out
    assert A2.shape == (4, 3)
    s1, s2 = np.linalg.svd(A1, compute_uv=False), np.linalg.svd(A2, compute_uv=False)
    cond = s1[0] / s1[-1]
    assert cond > 1e6  # the QR path is the one under test
    np.testing.assert_allclose(s2, s1, rtol=100 * np.sqrt(n) * EPS * cond)
    y1 = np.linalg.lstsq(A1, b1, rcond=None)[0]
    y2 = np.linalg.lstsq(A2, b2, rcond=None)[0]
    diff = A1 @ (y2 - y1)
    assert np.linalg.norm(diff) <= 100 * np.sqrt(n) * EPS * cond * (1 + np.linalg.norm(A1 @ y1))
    # the same error: |b|^2 / 2 of both rows
    assert abs(0.5 * b2 @ b2 - 0.5 * b1 @ b1) <= 100 * np.sqrt(n) * EPS * (b1 @ b1)


def test_compressed_lm_and_marginals_agree_with_full_rows():
    """LM from the same start on a graph with a prior: the same estimate and
    marginal covariance with either form."""
    n = 300
    args, x = _problem(True, n, seed=7)
    res = []
    for f in _factors(True, args):
        g = gtsam.NonlinearFactorGraph()
        g.add(f)
        g.add(gtsam.PriorFactorPose3(KEY, x, gtsam.noiseModel.Isotropic.Sigma(6, 10.0)))
        p = gtsam.LevenbergMarquardtParams()
        p.setRelativeErrorTol(1e-14)
        p.setAbsoluteErrorTol(0.0)
        v = gtsam.LevenbergMarquardtOptimizer(g, _values(x), p).optimize()
        res.append((v.atPose3(KEY), gtsam.Marginals(g, v).marginalCovariance(KEY)))
    (T1, C1), (T2, C2) = res
    # the two optima agree far below a standard deviation
    xi = gtsam.Pose3.Logmap(T1.between(T2))
    assert np.sqrt(xi @ np.linalg.solve(C1, xi)) < 1e-6
    np.testing.assert_allclose(C2, C1, rtol=1e-8, atol=0)


def test_compressed_singular_pair_in_a_later_block_names_its_index():
    n = 2 * COMPRESS_BLOCK + 100
    args, x = _problem(False, n, seed=9)
    r, rp, V, Vp = args
    V, Vp = V.copy(), Vp.copy()
    bad = 2 * COMPRESS_BLOCK + 42
    # V singular along z, V' along x: regular at R = I (validation passes),
    # singular at the quarter turn about y that takes z to x
    V[bad] = np.diag([1e-4, 1e-4, 0.0])
    Vp[bad] = np.diag([0.0, 1e-4, 1e-4])
    f = PointSetFactor(KEY, r, rp, V, Vp, compressed=True)
    with pytest.raises(ValueError, match=f"index {bad}"):
        f.error(_values(gtsam.Rot3.Ry(np.pi / 2)))


@pytest.mark.parametrize("pose", [False, True])
def test_fits_give_the_same_answer_with_either_form(pose, monkeypatch):
    """fit_rotation / fit_pose use the compressed rows where they are the
    cheaper (factors.fit._compressed: always with the compiled sums, else
    from _COMPRESS_MIN_PAIRS pairs on): with either form forced, the same
    estimate (to 1e-9 sd: both stop at a
    Gauss-Newton step below 1e-10 sd, the polish's tolerance, or at the
    round-off floor) and covariance (to 1e-8 relative: eps cond(H) of the two
    Cholesky routes)."""
    import gtsam_rotfit as gr
    from gtsam_rotfit.factors import fit as fit_mod

    n = 300
    args, _ = _problem(pose, n, seed=11)
    out = []
    for compressed in (True, False):
        monkeypatch.setattr(fit_mod, "_compressed", lambda n, c=compressed: c)
        est = (gr.fit_pose if pose else gr.fit_rotation)(*args, robust="gnc-tls" if not pose else None)
        assert est.converged, est.message
        out.append(est)
    a, b = out
    C = a.covariance
    if pose:
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(a.R), a.t).between(gtsam.Pose3(gtsam.Rot3(b.R), b.t)))
    else:
        xi = gtsam.Rot3.Logmap(gtsam.Rot3(a.R.T @ b.R))
    assert np.sqrt(xi @ np.linalg.solve(C, xi)) < 1e-9
    np.testing.assert_allclose(b.covariance, C, rtol=1e-8, atol=1e-8 * np.abs(C).max())


@pytest.mark.parametrize("pose", [False, True])
def test_the_polish_takes_j_from_linearizations_only_where_that_is_the_error(pose):
    """factors.lm._polish reads J from the linearizations (one factor
    evaluation per step) only where that is exact: for the set factors, full
    and compressed, and with a Gaussian prior, 0.5 |b|^2 of the linearization
    equals the graph error to round-off (the compressed rows' d and rho carry
    ~eps |z|^2); with a robust kernel (reweighted linearization) it does not,
    and the polish must then ask the graph."""
    from gtsam_rotfit import PointPairFactor
    from gtsam_rotfit.factors.lm import _linear_error_is_exact, linear_error

    args, x = _problem(pose, 300)
    for f in _factors(pose, args):
        g = gtsam.NonlinearFactorGraph()
        g.add(f)
        prior = gtsam.PriorFactorPose3(KEY, x, gtsam.noiseModel.Isotropic.Sigma(6, 0.1)) if pose else \
            gtsam.PriorFactorRot3(KEY, x, gtsam.noiseModel.Isotropic.Sigma(3, 0.1))
        g.add(prior)
        v = _values(x.retract(np.full(6 if pose else 3, 1e-3)))
        assert _linear_error_is_exact(g)
        J = g.error(v)
        assert abs(linear_error(g.linearize(v), v) - J) <= 100 * EPS * J
    if not pose:
        r, rp, V, Vp = args
        k = gtsam.noiseModel.mEstimator.Cauchy.Create(1.0)
        g = gtsam.NonlinearFactorGraph()
        for a in range(len(r)):
            g.add(PointPairFactor(KEY, r[a], rp[a], V[a], Vp[a], loss=k))
        v = _values(x)
        assert not _linear_error_is_exact(g)
        J = g.error(v)
        assert abs(linear_error(g.linearize(v), v) - J) > 1e-6 * J  # why the graph must be asked


def test_arena_reuses_its_buffer_and_gives_nested_use_fresh_arrays():
    """core.linalg.Arena: views of one buffer after the first evaluation
    (nothing allocated), sized by the largest block; a nested (or concurrent)
    lease of the same arena gets fresh arrays, so it cannot overwrite the
    outer lease's views; after either, and after an exception inside a lease,
    the arena is free and reused again."""
    from gtsam_rotfit.core.linalg import FRESH, Arena

    arena = Arena()
    for _ in range(2):
        with arena.lease() as a:
            for size in (5, 7, 3):  # blocks of different sizes
                a.block()
                x, y = a.take(2, size), a.take(size)
                x[:] = 1.0
                y[:] = 2.0
    for _ in range(2):  # the nested lease leaves the arena usable
        with arena.lease() as a:
            assert a is arena
            a.block()
            x = a.take(2, 7)
            assert np.shares_memory(x, arena._buf)
            x[:] = 3.0
            with arena.lease() as inner:
                assert inner is FRESH
                inner.block()
                y = inner.take(2, 7)
                assert not np.shares_memory(y, arena._buf)
                y[:] = 4.0
            assert (x == 3.0).all()
    with pytest.raises(ZeroDivisionError):
        with arena.lease() as a:
            a.block()
            a.take(3)
            raise ZeroDivisionError
    with arena.lease() as a:
        assert a is arena


@pytest.mark.parametrize("pose", [False, True])
def test_compressed_evaluation_in_the_arena_equals_fresh_arrays(pose):
    """The compressed factors evaluate their blocks in the model's arena:
    repeated linearizations, which reuse it, give the same rows to the bit
    as the first one, and the blocks' whitened residuals and Jacobians equal
    those computed in fresh arrays, to the bit."""
    from gtsam_rotfit.core.linalg import FRESH
    from gtsam_rotfit.factors import whitening

    whitening.COMPILED = False  # (the fixture restores it) the arena serves the numpy blocks
    n = 2 * COMPRESS_BLOCK + 300  # three blocks
    args, x = _problem(pose, n)
    f = _factors(pose, args)[1]
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    A1, b1 = g.linearize(_values(x)).jacobian()
    A2, b2 = g.linearize(_values(x)).jacobian()
    np.testing.assert_array_equal(A1, A2)
    np.testing.assert_array_equal(b1, b2)
    model = f._model
    R = x.rotation().matrix() if pose else x.matrix()
    t = np.asarray(x.translation()) if pose else None
    from gtsam_rotfit.factors._guard import _blocks

    sl = _blocks(n)[1]
    ev = (lambda arena: model.whitened(R, t, True, sl, sl.start, arena)) if pose else \
        (lambda arena: model.whitened(R, True, sl, sl.start, arena))
    z0, J0 = ev(FRESH)
    with model._arena.lease() as arena:
        z1, J1 = ev(arena)
        assert np.shares_memory(J1, arena._buf)  # the arena has grown by the linearizations above
        np.testing.assert_array_equal(z1, z0)
        np.testing.assert_array_equal(J1, J0)


@pytest.mark.parametrize("compressed", [False, True])
def test_factors_reuse_their_last_evaluation_at_the_same_state_only(compressed):
    """factors._guard.GuardedFactor keeps its last evaluation: a second
    linearization at the same state does not evaluate the model again, nor
    does an error there after a linearization when the residual is the same
    either way (full rows); the compressed rows' error-only residual
    (0, ..., |z|) differs from the linearization's [d; rho], so there the
    model is evaluated again. Every answer equals a fresh factor's to the
    bit, and a different state is evaluated anew."""
    args, x = _problem(False, 300)
    f = PointSetFactor(KEY, *args, compressed=compressed)
    calls = []
    real = f._model.evaluate

    def counting(states, jacobian):
        calls.append(jacobian)
        return real(states, jacobian)

    f._model.evaluate = counting
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    fresh = gtsam.NonlinearFactorGraph()
    fresh.add(PointSetFactor(KEY, *args, compressed=compressed))
    v = _values(x)
    A1, b1 = g.linearize(v).jacobian()
    A2, b2 = g.linearize(v).jacobian()
    assert calls == [True]
    A0, b0 = fresh.linearize(v).jacobian()
    np.testing.assert_array_equal(A1, A0)
    np.testing.assert_array_equal(b1, b0)
    np.testing.assert_array_equal(A2, A0)
    e = g.error(v)
    assert e == fresh.error(v)
    assert calls == ([True, False] if compressed else [True])
    v2 = _values(x.retract(np.array([1e-6, 0.0, 0.0])))
    assert g.error(v2) == fresh.error(v2)
    assert calls[-1] is False and len(calls) == (3 if compressed else 2)


@pytest.mark.parametrize("pose", [False, True])
@pytest.mark.parametrize("where", ["near the optimum", "half a turn", "far from the origin", "weighted"])
def test_compiled_sums_equal_the_numpy_blocks(pose, where, monkeypatch):
    """factors/_fastnormal.c's |z|^2, J^T J and J^T z against the numpy
    blocks' (two orders of the same sums: ~(256 + N / 256) eps of the
    largest entry at worst; the bound carries a factor ~30 on it)."""
    from gtsam_rotfit.factors import whitening

    if whitening._fastnormal is None:
        pytest.skip("the compiled normal equations are not built")
    monkeypatch.setattr(whitening, "COMPILED", True)
    n = COMPRESS_BLOCK + 777
    args, x = _problem(pose, n, seed=21, offset=1e4 if where == "far from the origin" else 0.0)
    if where == "half a turn":
        x = (gtsam.Pose3(x.rotation().compose(gtsam.Rot3.Rx(np.pi - 1e-3)), x.translation()) if pose
             else x.compose(gtsam.Rot3.Rx(np.pi - 1e-3)))
    weights = np.random.default_rng(3).uniform(0.0, 2.0, n) if where == "weighted" else None
    model = _factors(pose, args, weights)[1]._model
    state = [(x.rotation().matrix(), np.asarray(x.translation()))] if pose else [x.matrix()]
    R, t = (state[0] if pose else (state[0], None))
    got = whitening.compiled_normal_sums(model.data, R, t, model.sqrt_w, True)
    assert got is not None
    H = np.zeros((model_dim := 6 if pose else 3, model_dim))
    g = np.zeros(model_dim)
    zz = 0.0
    ev = (lambda sl: model.whitened(R, t, True, sl)) if pose else (lambda sl: model.whitened(R, True, sl))
    from gtsam_rotfit.factors._guard import _blocks, _weighted

    for sl in _blocks(n):
        z, J = _weighted(ev(sl), None if model.sqrt_w is None else model.sqrt_w[sl])
        Jr = J.reshape(model_dim, -1)
        zz += float(z.ravel() @ z.ravel())
        H += Jr @ Jr.T
        g += Jr @ z.ravel()
    tol = 30 * (256 + n / 256) * EPS
    assert abs(got[0] - zz) <= tol * zz
    np.testing.assert_allclose(got[1], H, rtol=0, atol=tol * np.abs(H).max())
    np.testing.assert_allclose(got[2], g, rtol=0, atol=tol * np.sqrt(zz * np.abs(H).max()))
    # without the Jacobian: the error alone
    zz_only, none_H, none_g = whitening.compiled_normal_sums(model.data, R, t, model.sqrt_w, False)
    assert none_H is None and none_g is None and abs(zz_only - zz) <= tol * zz


def test_fits_choose_the_compressed_rows_where_they_are_the_cheaper(monkeypatch):
    from gtsam_rotfit.factors import fit as fit_mod
    from gtsam_rotfit.factors import whitening

    monkeypatch.setattr(whitening, "COMPILED", True)
    assert fit_mod._compressed(3) and fit_mod._compressed(10**5)
    monkeypatch.setattr(whitening, "COMPILED", False)
    assert not fit_mod._compressed(fit_mod._COMPRESS_MIN_PAIRS - 1) and fit_mod._compressed(fit_mod._COMPRESS_MIN_PAIRS)


def test_pairs_near_the_singularity_threshold_are_decided_by_the_numpy_blocks(monkeypatch):
    """Sigma = V0' + R V0 R^T nearly singular: V0 and V0' singular along
    directions that R brings together, R moved across the numpy blocks'
    threshold (bisection along a random direction). Where the compiled
    pass's Sigma and the numpy blocks' round differently (pivots within a
    factor ~2 of whitening.PIVOT_RTOL tr / 3), the compiled pass must defer
    (return None): it never accepts a pair that the numpy blocks reject, so
    the factor's error and linearization raise, or succeed, together."""
    from gtsam_rotfit.factors import whitening
    from gtsam_rotfit.estimators.cost import SingularCovarianceError

    if whitening._fastnormal is None:
        pytest.skip("the compiled normal equations are not built")
    monkeypatch.setattr(whitening, "COMPILED", True)
    rng = np.random.default_rng(6)
    Vp = np.diag([2e-2, 0.0, 1e-2])  # singular along y
    probes = deferred = 0
    for _ in range(12):
        Q = gtsam.Rot3.Expmap(rng.normal(size=3)).matrix()
        V = Q @ np.diag([1e-2, 3e-2, 0.0]) @ Q.T  # singular along Q z
        R0 = gtsam.Rot3(gtsam.Rot3.Rx(-np.pi / 2).matrix() @ Q.T)  # Q z -> y: Sigma singular at R0
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        f = PointSetFactor(KEY, rng.normal(size=(1, 3)), rng.normal(size=(1, 3)), [V], [Vp], compressed=True)
        m = f._model

        def numpy_rejects(step):
            try:
                m.whitened(R0.retract(step * u).matrix(), False)
                return False
            except SingularCovarianceError:
                return True

        lo, hi = 1e-9, 1e-4
        assert numpy_rejects(lo) and not numpy_rejects(hi)
        for _ in range(50):
            mid = np.sqrt(lo * hi)
            lo, hi = (mid, hi) if numpy_rejects(mid) else (lo, mid)
        for step in np.linspace(lo * 0.5, lo * 2.0, 25):
            R = R0.retract(step * u)
            sums = whitening.compiled_normal_sums(m.data, R.matrix(), None, None, False)
            probes += 1
            deferred += sums is None
            if numpy_rejects(step):
                assert sums is None, step / lo
            outcome = []
            for call in (lambda: f.error(_values(R)), lambda: f.linearize(_values(R))):
                try:
                    call()
                    outcome.append("ok")
                except SingularCovarianceError:
                    outcome.append("singular")
            assert outcome[0] == outcome[1], (step / lo, outcome)
    assert 0 < deferred < probes  # the scan crosses the threshold and its margin


def test_rotations_that_are_not_orthonormal_take_the_numpy_blocks(monkeypatch):
    """The compiled Jacobian uses [R r]x R = R [r]x: where R^T R - I exceeds
    whitening._ORTHONORMAL_TOL (callers may pass rotations orthonormal to
    1e-6), the numpy blocks compute, and a fit from such a start gives what
    the numpy blocks give."""
    import gtsam_rotfit as gr
    from gtsam_rotfit.factors import whitening

    if whitening._fastnormal is None:
        pytest.skip("the compiled normal equations are not built")
    monkeypatch.setattr(whitening, "COMPILED", True)
    args, x = _problem(False, 200, seed=4)
    model = _factors(False, args)[1]._model
    R = x.matrix()
    assert whitening.compiled_normal_sums(model.data, R, None, None, True) is not None
    R_defect = R @ (np.eye(3) + 1e-7 * np.diag([1.0, -1.0, 0.5]))
    assert whitening.compiled_normal_sums(model.data, R_defect, None, None, True) is None
    fits = []
    for compiled in (True, False):
        monkeypatch.setattr(whitening, "COMPILED", compiled)
        fits.append(gr.fit_rotation(*args, initial=R_defect))
    a, b = fits
    xi = gtsam.Rot3.Logmap(gtsam.Rot3(a.R.T @ b.R))
    assert np.sqrt(xi @ np.linalg.solve(a.covariance, xi)) < 1e-9
