"""The compressed between factor (``PointSetBetweenFactor(...,
compressed=True)``): the same error, Gauss-Newton matrix H = A^T A and
gradient as its 3N whitened rows (the reference), in 13 rows.

Every test runs twice: with the compressed rows' sums from the numpy blocks
(factors._guard.compress over BetweenPairsModel.whitened) and from the
compiled pass (factors/_fastnormal.c between_sums, skipped where it is not
built). Either way the rows are the Cholesky factor of H on the complement
of the translation gauge (rank 9 of 12; the rotation gauge is not null, the
whitening is not rotation-equivariant), or the QR rows of [J z] where that
is ill-conditioned. Tolerances as in tests/factors/test_compressed.py: the
two forms sum the same squares and products in another order, so they agree
to ~eps sqrt(N) relative in the error and to ~eps sqrt(N) |H| in H and
eps sqrt(N) |J| |z| in the gradient (the compiled pass, summing in blocks of
256 pairs: ~(256 + N / 256) eps at worst, within these for the N here); the
bounds carry a factor 100.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from gtsam_rotfit import PointSetBetweenFactor
from gtsam_rotfit.factors import _guard, pose, whitening
from gtsam_rotfit.factors._guard import COMPRESS_BLOCK
from helpers import random_rotation, stereo_covariances

EPS = np.finfo(float).eps
KI, KJ = gtsam.symbol("x", 0), gtsam.symbol("x", 1)


@pytest.fixture(autouse=True, params=["numpy", "compiled"])
def sums_path(request, monkeypatch):
    if request.param == "compiled" and whitening._fastnormal is None:
        pytest.skip("the compiled normal equations (gtsam_rotfit/factors/_fastnormal.c) are not built")
    monkeypatch.setattr(whitening, "COMPILED", request.param == "compiled")
    return request.param


def _problem(n, seed=0, offset=0.0):
    """Landmarks seen from two poses (world-from-frame), stereo-like
    covariances, and values near (not at) the truth; ``offset`` moves the
    landmarks that far along pose i's optical axis."""
    rng = np.random.default_rng(seed)
    Ti = gtsam.Pose3(gtsam.Rot3(random_rotation(rng)), rng.normal(size=3))
    Tj = Ti.compose(gtsam.Pose3(gtsam.Rot3.Expmap(0.1 * rng.normal(size=3)), [1.0, 0.1, -0.2]))
    world = rng.uniform(-5, 5, size=(n, 3)) + Ti.translation() + (3 + offset) * Ti.rotation().matrix()[:, 2]
    Vi, Vj = stereo_covariances(rng, n, 0.02), stereo_covariances(rng, n, 0.02)
    ri = np.array([Ti.transformTo(p) for p in world[:3]])  # (a check of the vectorized form below)
    Ri, Rj = Ti.rotation().matrix(), Tj.rotation().matrix()
    r_i = (world - Ti.translation()) @ Ri
    r_j = (world - Tj.translation()) @ Rj
    np.testing.assert_allclose(r_i[:3], ri, atol=1e-12)
    r_i = r_i + np.einsum("nij,nj->ni", np.linalg.cholesky(Vi), rng.normal(size=(n, 3)))
    r_j = r_j + np.einsum("nij,nj->ni", np.linalg.cholesky(Vj), rng.normal(size=(n, 3)))
    v = gtsam.Values()
    v.insert(KI, Ti.retract(1e-3 * rng.normal(size=6)))
    v.insert(KJ, Tj.retract(1e-3 * rng.normal(size=6)))
    return (r_i, r_j, Vi, Vj), v


def _model(factor, v):
    g = gtsam.NonlinearFactorGraph()
    g.add(factor)
    H, b = g.linearize(v).hessian()
    return g.error(v), H, b


@pytest.mark.parametrize("n", [1, 7, 2 * COMPRESS_BLOCK + 321])
def test_compressed_between_factor_has_the_same_gauss_newton_model(n):
    args, v = _problem(n, seed=n)
    w = np.random.default_rng(1).uniform(0.2, 2.0, n)
    for weights in (None, w):
        full = PointSetBetweenFactor(KI, KJ, *args, weights=weights)
        comp = PointSetBetweenFactor(KI, KJ, *args, weights=weights, compressed=True)
        assert comp.dim() == 13 and full.dim() == 3 * n
        e1, H1, b1 = _model(full, v)
        e2, H2, b2 = _model(comp, v)
        assert abs(e2 - e1) <= 100 * np.sqrt(n) * EPS * e1
        np.testing.assert_allclose(H2, H1, rtol=0, atol=100 * (np.sqrt(n) + 12) * EPS * np.abs(H1).max())
        gscale = np.sqrt(np.abs(np.diag(H1)).max() * 2 * e1)  # |J| |z|
        np.testing.assert_allclose(b2, b1, rtol=0, atol=100 * (np.sqrt(n) + 12) * EPS * gscale)
        np.testing.assert_allclose(comp.pair_errors(v.atPose3(KI), v.atPose3(KJ)),
                                   full.pair_errors(v.atPose3(KI), v.atPose3(KJ)), rtol=0, atol=0)
    assert comp.with_weights(w[::-1]).dim() == 13


def test_compressed_between_lm_and_marginals_agree_with_full_rows():
    """LM with a prior on pose i: the same pose j and marginals with either
    form (to 1e-6 sd and 1e-8 relative: eps cond(H) of the two Cholesky
    routes, cond ~1e6 here)."""
    args, v = _problem(200, seed=3)
    out = []
    for compressed in (False, True):
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(KI, v.atPose3(KI), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        g.add(PointSetBetweenFactor(KI, KJ, *args, compressed=compressed))
        p = gtsam.LevenbergMarquardtParams()
        p.setRelativeErrorTol(1e-14)
        p.setAbsoluteErrorTol(0.0)
        est = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
        out.append((est.atPose3(KJ), gtsam.Marginals(g, est).marginalCovariance(KJ)))
    (T1, C1), (T2, C2) = out
    xi = gtsam.Pose3.Logmap(T1.between(T2))
    assert np.sqrt(xi @ np.linalg.solve(C1, xi)) < 1e-6
    np.testing.assert_allclose(C2, C1, rtol=1e-8, atol=0)


def _poses(v):
    Ti, Tj = v.atPose3(KI), v.atPose3(KJ)
    return Ti.rotation().matrix(), np.asarray(Ti.translation()), Tj.rotation().matrix(), np.asarray(Tj.translation())


def _numpy_sums(model, Ri, ti, Rj, tj):
    """|z|^2, J^T J and J^T z from the numpy blocks (the reference)."""
    zz, H, g = 0.0, np.zeros((12, 12)), np.zeros(12)
    for sl in _guard._blocks(model.data.n):
        z, J = _guard._weighted(model.whitened(Ri, ti, Rj, tj, True, sl),
                                None if model.sqrt_w is None else model.sqrt_w[sl])
        Jr = J.reshape(12, -1)
        zz += float(z.ravel() @ z.ravel())
        H += Jr @ Jr.T
        g += Jr @ z.ravel()
    return zz, H, g


@pytest.mark.parametrize("where", ["near the optimum", "half a turn", "far from the origin", "weighted"])
def test_compiled_between_sums_equal_the_numpy_blocks(where, sums_path):
    """between_sums' |z|^2, J^T J and J^T z against the numpy blocks'. Both
    sum N per-pair terms, in blocks (256 pairs compiled, COMPRESS_BLOCK in
    numpy): ~(256 + N / 256) eps relative to the sums of the terms' sizes;
    the per-pair terms themselves differ by ~eps cond(Sigma_a) (the two
    Cholesky factors of differently rounded Sigma_a, U = R V R^T formed in
    another order). Bound: 30 (256 + N / 256 + max_a cond(Sigma_a)) eps of
    the largest entry (of |z|^2; of |H|; of sqrt(|z|^2 |H|) for g)."""
    if sums_path == "numpy":
        pytest.skip("compares the compiled pass with the numpy blocks")
    n = COMPRESS_BLOCK + 777
    args, v = _problem(n, seed=21, offset=1e3 if where == "far from the origin" else 0.0)
    if where == "half a turn":
        Tj = v.atPose3(KJ)
        v.update(KJ, gtsam.Pose3(Tj.rotation().compose(gtsam.Rot3.Rx(np.pi - 1e-3)), Tj.translation()))
    weights = np.random.default_rng(3).uniform(0.0, 2.0, n) if where == "weighted" else None
    model = PointSetBetweenFactor(KI, KJ, *args, weights=weights, compressed=True)._model
    Ri, ti, Rj, tj = _poses(v)
    got = whitening.compiled_between_sums(model.data, Ri, ti, Rj, tj, model.sqrt_w, True)
    assert got is not None
    zz, H, g = _numpy_sums(model, Ri, ti, Rj, tj)
    Vi, Vj = args[2], args[3]
    Sigma = Ri @ Vi @ Ri.T + Rj @ Vj @ Rj.T
    kappa = np.linalg.cond(Sigma).max()
    tol = 30 * (256 + n / 256 + kappa) * EPS
    assert abs(got[0] - zz) <= tol * zz
    np.testing.assert_allclose(got[1], H, rtol=0, atol=tol * np.abs(H).max())
    np.testing.assert_allclose(got[2], g, rtol=0, atol=tol * np.sqrt(zz * np.abs(H).max()))
    zz_only, none_H, none_g = whitening.compiled_between_sums(model.data, Ri, ti, Rj, tj, model.sqrt_w, False)
    assert none_H is None and none_g is None and abs(zz_only - zz) <= tol * zz


def test_compressed_rows_come_from_the_sums_alone_where_compiled(sums_path, monkeypatch):
    """With the compiled pass, a linearization evaluates no numpy block (the
    gauge-complement Cholesky rows take the sums as they are); with the numpy
    blocks, one pass over them (not a second one for the QR rows)."""
    args, v = _problem(300, seed=5)
    f = PointSetBetweenFactor(KI, KJ, *args, compressed=True)
    calls = []
    whitened = f._model.whitened
    monkeypatch.setattr(f._model, "whitened", lambda *a, **k: calls.append(1) or whitened(*a, **k))
    f.linearize(v)
    assert len(calls) == (0 if sums_path == "compiled" else 1)


def test_compressed_gradient_matches_the_numerical_derivative_of_the_error():
    """A^T b of the 13 rows is the gradient of the factor's error: against
    numericalDerivative of the error on the manifold (central differences,
    delta 1e-5: truncation ~delta^2 |E'''|, round-off ~eps E / delta, both
    ~1e-10 relative here; bound 1e-7 of max(1, |g|) as tests/factors/test_jacobians.py)."""
    args, v = _problem(50, seed=8)
    f = PointSetBetweenFactor(KI, KJ, *args, weights=np.random.default_rng(2).uniform(0.2, 2.0, 50),
                              compressed=True)
    Ti, Tj = v.atPose3(KI), v.atPose3(KJ)

    def err(A, B):
        w = gtsam.Values()
        w.insert(KI, A)
        w.insert(KJ, B)
        return np.array([f.error(w)])

    A, b = f.linearize(v).jacobian()
    g = -(A.T @ b)  # b = -residual
    gn = np.hstack([numericalDerivative21(err, Ti, Tj)[0], numericalDerivative22(err, Ti, Tj)[0]])
    assert np.abs(g - gn).max() <= 1e-7 * max(1.0, np.abs(g).max())


def test_compressed_between_singular_pair_in_a_later_block_names_its_index(sums_path):
    """Sigma_a singular at the evaluated poses (regular at construction):
    the compiled pass returns the pair's index, defers to the numpy blocks,
    and the error and the linearization raise naming it."""
    n = 2 * COMPRESS_BLOCK + 100
    args, _ = _problem(n, seed=9)
    r_i, r_j, Vi, Vj = args
    Vi, Vj = Vi.copy(), Vj.copy()
    bad = 2 * COMPRESS_BLOCK + 42
    # Vi singular along z, Vj along x: at Ri = I, Rj = Ry(pi/2) (x -> -z) both along z
    Vi[bad] = np.diag([1e-4, 1e-4, 0.0])
    Vj[bad] = np.diag([0.0, 1e-4, 1e-4])
    f = PointSetBetweenFactor(KI, KJ, r_i, r_j, Vi, Vj, compressed=True)
    v = gtsam.Values()
    v.insert(KI, gtsam.Pose3())
    v.insert(KJ, gtsam.Pose3(gtsam.Rot3.Ry(np.pi / 2), [0.5, 0.0, 0.0]))
    Ri, ti, Rj, tj = _poses(v)
    m = f._model
    if sums_path == "compiled":
        H, g = np.empty((12, 12)), np.empty(12)
        data = [np.ascontiguousarray(x) for x in (m.data.r, m.data.rp, m.data.V, m.data.Vp, Ri, ti, Rj, tj)]
        _, index = whitening._fastnormal.between_sums(*data, np.empty(0), True, H, g, whitening.PIVOT_RTOL)
        assert index == bad
        assert whitening.compiled_between_sums(m.data, Ri, ti, Rj, tj, None, True) is None
    for call in (f.error, f.linearize):
        with pytest.raises(ValueError, match=f"index {bad}"):
            call(v)


def test_fallbacks_to_the_numpy_blocks(monkeypatch):
    """Not built or switched off (COMPILED False), or a rotation not
    orthonormal to whitening._ORTHONORMAL_TOL: compiled_between_sums gives
    None and the factor's rows come from the numpy blocks (the same model)."""
    args, v = _problem(100, seed=4)
    m = PointSetBetweenFactor(KI, KJ, *args, compressed=True)._model
    Ri, ti, Rj, tj = _poses(v)
    built = whitening._fastnormal
    monkeypatch.setattr(whitening, "COMPILED", False)
    assert whitening.compiled_between_sums(m.data, Ri, ti, Rj, tj, None, True) is None
    ref = _model(PointSetBetweenFactor(KI, KJ, *args, compressed=True), v)
    monkeypatch.setattr(whitening, "_fastnormal", None)  # as where the C file was not built
    got = _model(PointSetBetweenFactor(KI, KJ, *args, compressed=True), v)
    assert got[0] == ref[0] and np.array_equal(got[1], ref[1]) and np.array_equal(got[2], ref[2])
    if built is None:
        return
    monkeypatch.setattr(whitening, "_fastnormal", built)
    monkeypatch.setattr(whitening, "COMPILED", True)
    assert whitening.compiled_between_sums(m.data, Ri, ti, Rj, tj, None, True) is not None
    R_defect = Rj @ (np.eye(3) + 1e-7 * np.diag([1.0, -1.0, 0.5]))
    assert whitening.compiled_between_sums(m.data, Ri, ti, R_defect, tj, None, True) is None


def test_span_leaving_out_rows_of_j_takes_the_qr_rows():
    """Where the given subspace does not hold J's rows (here: the first nine
    coordinates, without v_j), compress takes the QR rows of [J z], which
    keep the full rows' model; with the between factor's own subspace, the
    Cholesky rows on it (9 rows) keep it too."""
    args, v = _problem(80, seed=6)
    m = PointSetBetweenFactor(KI, KJ, *args, compressed=True)._model
    Ri, ti, Rj, tj = _poses(v)
    wrong = np.eye(12)[:, :9]
    whitened = lambda sl, jac, o: m.whitened(Ri, ti, Rj, tj, jac, sl, o)  # noqa: E731
    r1, A1 = _guard.compress(whitened, m.data.n, None, 12, True, None, wrong)
    r2, A2 = _guard.compress(whitened, m.data.n, None, 12, True, None, None)  # (rank 9: the QR rows too)
    r3, A3 = _guard.compress(whitened, m.data.n, None, 12, True, None, pose._between_span(Ri, Rj))
    np.testing.assert_array_equal(A1, A2)
    assert not A3[9:].any() and A3[:9].any()
    z, J = m.whitened(Ri, ti, Rj, tj, True)
    Jr = J.reshape(12, -1)
    H, g = Jr @ Jr.T, Jr @ z.ravel()
    for r, A in ((r1, A1), (r3, A3)):
        np.testing.assert_allclose(A.T @ A, H, rtol=0, atol=100 * 12 * EPS * np.abs(H).max())
        np.testing.assert_allclose(A.T @ r, g, rtol=0, atol=100 * 12 * EPS * np.sqrt(np.abs(H).max() * (z**2).sum()))
        assert abs(r @ r - (z**2).sum()) <= 100 * 12 * EPS * (z**2).sum()
