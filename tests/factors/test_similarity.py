"""Similarity3 factors and fit_similarity.

Jacobian tolerance as in test_factors_jacobians: gtsam's central difference
(delta 1e-5) has truncation and round-off errors ~1e-10 relative for these
O(1)-conditioned residuals; we require 1e-7 relative to max(1, max |H|).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11, numericalDerivative21, numericalDerivative22

import gtsam_rotfit as gr
from helpers import angle_between, random_rotation
from helpers import geodetic_network, make_similarity, random_covariances

JAC_RTOL = 1e-7
KA, KB = gtsam.symbol("S", 0), gtsam.symbol("S", 1)


def lm_params():
    """LM settings as the package's fits use them (relative tolerance 1e-10, no absolute one)."""
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(0.0)
    p.setMaxIterations(100)
    return p


def _values(**kv):
    v = gtsam.Values()
    for k, x in kv.items():
        v.insert({"a": KA, "b": KB}[k], x)
    return v


def _random_sim3(rng):
    return gtsam.Similarity3(gtsam.Rot3(random_rotation(rng)), rng.normal(size=3), float(np.exp(rng.normal())))


def _data(rng, n):
    """Unrelated r, r' (large residuals: the weight-derivative term matters)."""
    return (rng.normal(size=(n, 3)), 3.0 * rng.normal(size=(n, 3)), random_covariances(rng, n, 0.1),
            random_covariances(rng, n, 0.2))


def _assert_jacobian(H, Hn):
    assert H.shape == Hn.shape
    err = np.abs(H - Hn).max()
    assert err <= JAC_RTOL * max(1.0, np.abs(H).max()), f"max |H - H_num| = {err:.3g}"


# ------------------------------------------------------- conventions
def test_similarity3_tangent_convention():
    """What the module of SimilarityEstimate states: S(p) = s (R p + t_g);
    retract(xi) = S Exp(xi) with xi = (omega, u, lambda) moving, to first
    order, R -> R Exp(omega), log s -> log s + lambda, t = s t_g -> t + s R u."""
    rng = np.random.default_rng(0)
    S = _random_sim3(rng)
    R, tg, s = S.rotation().matrix(), np.asarray(S.translation()), S.scale()
    p = rng.normal(size=3)
    np.testing.assert_allclose(S.transformFrom(p), s * (R @ p + tg), rtol=1e-14)
    xi = rng.normal(size=7)
    assert S.retract(xi).equals(S.compose(gtsam.Similarity3.Expmap(xi)), 1e-12)
    np.testing.assert_allclose(S.localCoordinates(S.retract(xi)), xi, rtol=1e-9)
    h = 1e-6  # central differences: O(h^2) = 1e-12 truncation
    D = np.empty((7, 7))
    for k in range(7):
        vals = []
        for sign in (1, -1):
            Sk = S.retract(sign * h * np.eye(7)[k])
            Rk = Sk.rotation().matrix()
            w = gtsam.Rot3.Logmap(gtsam.Rot3(R.T @ Rk))
            vals.append(np.r_[w, np.log(Sk.scale() / s), Sk.scale() * np.asarray(Sk.translation())])
        D[:, k] = (vals[0] - vals[1]) / (2 * h)
    expect = np.zeros((7, 7))
    expect[:3, :3] = np.eye(3)  # body-frame rotation
    expect[3, 6] = 1.0  # log s <- lambda
    expect[4:, 3:6] = s * R  # t <- s R u
    np.testing.assert_allclose(D, expect, atol=1e-8)


# --------------------------------------------------------- Jacobians
@pytest.mark.parametrize("seed", range(3))
def test_set_factor_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(seed)
    f = gr.SimilarityPointSetFactor(KA, *_data(rng, 7), weights=rng.uniform(0.2, 2.0, 7))
    S0 = _random_sim3(rng)
    Hn = numericalDerivative11(lambda S: f.whitenedError(_values(a=S)), S0)
    _assert_jacobian(f.linearize(_values(a=S0)).jacobian()[0], Hn)


@pytest.mark.parametrize("seed", range(3))
def test_pair_factor_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(10 + seed)
    r, rp, V, Vp = _data(rng, 1)
    f = gr.SimilarityPointPairFactor(KA, r[0], rp[0], V[0], Vp[0])
    S0 = _random_sim3(rng)
    Hn = numericalDerivative11(lambda S: f.whitenedError(_values(a=S)), S0)
    _assert_jacobian(f.linearize(_values(a=S0)).jacobian()[0], Hn)


@pytest.mark.parametrize("seed", range(3))
def test_between_factors_jacobians_match_numerical(seed):
    rng = np.random.default_rng(20 + seed)
    r, rp, V, Vp = _data(rng, 5)
    Si, Sj = _random_sim3(rng), _random_sim3(rng)
    for f in (gr.SimilarityPointSetBetweenFactor(KA, KB, r, rp, V, Vp),
              gr.SimilarityPointPairBetweenFactor(KA, KB, r[0], rp[0], V[0], Vp[0])):
        H1 = numericalDerivative21(lambda a, b: f.whitenedError(_values(a=a, b=b)), Si, Sj)
        H2 = numericalDerivative22(lambda a, b: f.whitenedError(_values(a=a, b=b)), Si, Sj)
        _assert_jacobian(f.linearize(_values(a=Si, b=Sj)).jacobian()[0], np.hstack([H1, H2]))


def test_factor_error_is_the_ml_cost():
    rng = np.random.default_rng(30)
    d = make_similarity(rng, n=12)
    est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    f = gr.SimilarityPointSetFactor(KA, d["r"], d["rp"], d["V"], d["Vp"])
    assert f.error(_values(a=est.similarity3)) == pytest.approx(est.cost, rel=1e-12)
    pairs = [gr.SimilarityPointPairFactor(KA, d["r"][a], d["rp"][a], d["V"][a], d["Vp"][a]) for a in range(12)]
    assert sum(p.error(_values(a=est.similarity3)) for p in pairs) == pytest.approx(est.cost, rel=1e-12)
    np.testing.assert_allclose(f.pair_errors(est.similarity3), f.pair_errors(est.matrix), rtol=1e-12)


def test_factor_input_errors():
    rng = np.random.default_rng(31)
    r, rp, V, Vp = _data(rng, 4)
    with pytest.raises(ValueError, match="Expected two different keys"):
        gr.SimilarityPointSetBetweenFactor(KA, KA, r, rp, V, Vp)
    with pytest.raises(ValueError, match=r"Expected `r_j` to have shape \(4, 3\)"):
        gr.SimilarityPointSetBetweenFactor(KA, KB, r, rp[:3], V, Vp)
    with pytest.raises(ValueError, match=r"Expected `r` to have shape \(3,\)"):
        gr.SimilarityPointPairFactor(KA, r, rp[0], V[0], Vp[0])
    f = gr.SimilarityPointSetFactor(KA, r, rp, V, Vp)
    v = gtsam.Values()
    v.insert(KA, gtsam.Pose3())
    with pytest.raises(TypeError, match="Similarity3"):
        f.error(v)
    with pytest.raises(KeyError):
        f.error(gtsam.Values())


# ------------------------------------------------------------- fit
def test_fit_similarity_equals_numpy_ml_with_marginals_covariance():
    rng = np.random.default_rng(40)
    d = make_similarity(rng, n=30, s=0.2, lateral=0.002)
    ml = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    fit = gr.fit_similarity(d["r"], d["rp"], d["V"], d["Vp"])
    assert fit.converged and fit.method == "gtsam-lm", fit.message
    # both reach the stationary point (fit: within 1e-6 sd, STATIONARITY_TOL)
    sd_R = math.sqrt(np.trace(ml.covariance[:3, :3]))
    assert angle_between(np.asarray(fit.R), np.asarray(ml.R)) < 1e-6 * sd_R
    assert abs(math.log(fit.s / ml.s)) < 1e-6 * math.sqrt(ml.covariance[6, 6])
    assert fit.cost == pytest.approx(ml.cost, rel=1e-10)
    # Marginals (exact Hessian of the whitened residual) and the Fisher
    # information at the estimate agree to first order in the noise
    # (relative noise ~1e-3 here): 2%
    np.testing.assert_allclose(np.sqrt(np.diag(fit.covariance)), np.sqrt(np.diag(ml.covariance)), rtol=2e-2)


def test_fit_similarity_earth_centred():
    d = geodetic_network(np.random.default_rng(41), n=15)
    ml = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    fit = gr.fit_similarity(d["r"], d["rp"], d["V"], d["Vp"])
    assert fit.converged, fit.message
    assert angle_between(np.asarray(fit.R), np.asarray(ml.R)) < 1e-6 * math.sqrt(np.trace(ml.covariance[:3, :3]))
    assert abs(fit.s / ml.s - 1) < 1e-6 * math.sqrt(ml.covariance[6, 6])
    # mm covariances over 1e5 m: the relative noise is 3e-8, so the two
    # covariances agree to far better than 1e-3
    np.testing.assert_allclose(fit.translation_covariance, ml.translation_covariance, rtol=1e-3)
    np.testing.assert_allclose(np.diag(fit.covariance), np.diag(ml.covariance), rtol=1e-3)


def test_fit_similarity_gnc_tls_rejects_outliers():
    rng = np.random.default_rng(42)
    d = make_similarity(rng, n=40, s=3.0, lateral=0.002)
    rp = d["rp"].copy()
    bad = np.arange(0, 40, 5)
    rp[bad] += rng.normal(size=(len(bad), 3)) * 0.5
    fit = gr.fit_similarity(d["r"], rp, d["V"], d["Vp"], robust="gnc-tls")
    assert fit.method == "gtsam-lm+gnc-tls" and fit.converged, fit.message
    assert set(np.flatnonzero(~fit.inliers)) == set(bad)
    keep = fit.inliers
    ml = gr.similarity_ml(d["r"][keep], rp[keep], d["V"][keep], d["Vp"][keep])
    assert angle_between(np.asarray(fit.R), np.asarray(ml.R)) < 1e-8 and abs(fit.s / ml.s - 1) < 1e-8


def test_fit_similarity_robust_kernel():
    rng = np.random.default_rng(43)
    d = make_similarity(rng, n=15, s=3.0, lateral=0.002)
    fit = gr.fit_similarity(d["r"], d["rp"], d["V"], d["Vp"], robust=gtsam.noiseModel.mEstimator.Huber.Create(10.0))
    ml = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    assert fit.method == "gtsam-lm+robust" and fit.inliers.shape == (15,)
    # no outliers and a wide kernel: the ML estimate (up to the few pairs beyond the kernel)
    assert angle_between(np.asarray(fit.R), np.asarray(ml.R)) < 0.1 * math.sqrt(np.trace(ml.covariance[:3, :3]))


def test_fit_similarity_bad_input():
    d = make_similarity(np.random.default_rng(44), n=6)
    with pytest.raises(ValueError, match="Expected `robust`"):
        gr.fit_similarity(d["r"], d["rp"], d["V"], d["Vp"], robust="lmeds")
    with pytest.raises(ValueError, match="Expected a gtsam.Similarity3 or a 4x4"):
        gr.fit_similarity(d["r"], d["rp"], d["V"], d["Vp"], initial=np.eye(3))
    with pytest.raises(gr.DegenerateGeometryError, match="coincide"):
        gr.fit_similarity(np.ones((5, 3)), d["rp"][:5], d["V"][:5], d["Vp"][:5])


# ------------------------------------------------------ mixed graph
def test_between_factor_in_a_graph_with_stock_similarity3_factors():
    """Prior on S0 (gauge), a stock BetweenFactorSimilarity3 S0 -> S1 and our
    landmark factor between S1 and S2, plus a loose stock between S1 -> S2:
    the optimum of the graph agrees with the ML similarity of the landmarks
    when the stock factors are loose, and moves toward them when tight."""
    rng = np.random.default_rng(50)
    d = make_similarity(rng, n=25, s=1.3, lateral=0.003)
    S01 = gtsam.Similarity3(gtsam.Rot3.Rz(0.1), np.array([1.0, 0.0, 0.0]), 1.1)
    # landmarks: r_1 in frame 1, r_2 in frame 2, S1 r_1 = S2 r_2, i.e. r_1 = S12 r_2
    ml = gr.similarity_ml(d["rp"], d["r"], d["Vp"], d["V"])  # frame 2 -> frame 1 (r_2 = d["rp"])
    K0, K1, K2 = (gtsam.symbol("s", k) for k in range(3))
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorSimilarity3(K0, gtsam.Similarity3(), gtsam.noiseModel.Isotropic.Sigma(7, 1e-9)))
    g.add(gtsam.BetweenFactorSimilarity3(K0, K1, S01, gtsam.noiseModel.Isotropic.Sigma(7, 1e-9)))
    g.add(gr.SimilarityPointSetBetweenFactor(K1, K2, d["r"], d["rp"], d["V"], d["Vp"]))
    g.add(gtsam.BetweenFactorSimilarity3(K1, K2, gtsam.Similarity3(), gtsam.noiseModel.Isotropic.Sigma(7, 1e3)))
    v = gtsam.Values()
    v.insert(K0, gtsam.Similarity3())
    v.insert(K1, S01)
    v.insert(K2, S01)
    out = gtsam.LevenbergMarquardtOptimizer(g, v, lm_params()).optimize()
    S12 = out.atSimilarity3(K1).between(out.atSimilarity3(K2))
    # the loose stock factor (sigma 1e3) moves the optimum by ~(1e-2 / 1e3)^2
    # of the landmark information's standard deviations: far below 1e-3 sd
    sd_R = math.sqrt(np.trace(ml.covariance[:3, :3]))
    assert angle_between(S12.rotation().matrix(), np.asarray(ml.R)) < 1e-3 * sd_R
    assert abs(S12.scale() / ml.s - 1) < 1e-3 * math.sqrt(ml.covariance[6, 6])
    assert out.atSimilarity3(K1).equals(S01, 1e-6)
    m = gtsam.Marginals(g, out).marginalCovariance(K2)
    assert m.shape == (7, 7) and np.isfinite(m).all()


def test_fit_similarity_from_a_given_start_and_weights():
    rng = np.random.default_rng(45)
    d = make_similarity(rng, n=12, s=0.5, lateral=0.002)
    ml = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    start = gtsam.Similarity3(gtsam.Rot3(np.asarray(ml.R) @ gtsam.Rot3.Rx(0.2).matrix()), np.zeros(3), 0.6)
    fit = gr.fit_similarity(d["r"], d["rp"], d["V"], d["Vp"], initial=start)
    assert fit.converged and angle_between(np.asarray(fit.R), np.asarray(ml.R)) < 1e-8
    f = gr.SimilarityPointSetFactor(KA, d["r"], d["rp"], d["V"], d["Vp"])
    w = np.zeros(12)
    w[:4] = 1.0
    g = f.with_weights(w)
    assert g.n == 12 and np.array_equal(g.weights, w)
    assert g.error(_values(a=ml.similarity3)) == pytest.approx(f.pair_errors(ml.similarity3)[:4].sum(), rel=1e-12)
