"""The compressed between factor (``PointSetBetweenFactor(...,
compressed=True)``): the same error, Gauss-Newton matrix H = A^T A and
gradient as its 3N whitened rows (the reference), in 13 rows.

(The between factor has no compiled normal sums: its compressed rows come
from the numpy blocks of factors._guard.compress.) Tolerances as in
tests/factors/test_compressed.py: the two forms sum the same
squares and products in another order and through the Cholesky factor of
the 12x12 H (rank 6 alone, the gauge: then the QR rows of [J z]), so they
agree to ~eps sqrt(N) relative in the error and to ~eps sqrt(N) |H| in H and
eps sqrt(N) |J| |z| in the gradient; the bounds carry a factor 100.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam_rotfit import PointSetBetweenFactor
from gtsam_rotfit.factors._guard import COMPRESS_BLOCK
from helpers import random_rotation, stereo_covariances

EPS = np.finfo(float).eps
KI, KJ = gtsam.symbol("x", 0), gtsam.symbol("x", 1)


def _problem(n, seed=0):
    """Landmarks seen from two poses (world-from-frame), stereo-like
    covariances, and values near (not at) the truth."""
    rng = np.random.default_rng(seed)
    Ti = gtsam.Pose3(gtsam.Rot3(random_rotation(rng)), rng.normal(size=3))
    Tj = Ti.compose(gtsam.Pose3(gtsam.Rot3.Expmap(0.1 * rng.normal(size=3)), [1.0, 0.1, -0.2]))
    world = rng.uniform(-5, 5, size=(n, 3)) + Ti.translation() + 3 * Ti.rotation().matrix()[:, 2]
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
