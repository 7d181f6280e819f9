"""Every factor: error = the pair's term of J, and analytic Jacobians =
numerical derivatives through GTSAM's retract (so in GTSAM's tangent
convention), at random states, including the derivative of the weight.

Tolerance of the Jacobian check: gtsam's numericalDerivative11 is a central
difference with delta = 1e-5; its truncation error is ~delta^2 |J'''| and its
round-off ~eps |z| / delta, both ~1e-10 relative for these O(1)-conditioned
residuals. We require 1e-7 relative to max(1, max |H|) as the issue asks.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11, numericalDerivative21, numericalDerivative22

import gtsam_rotfit as gr
from gtsam_rotfit.estimators.cost import cost
from gtsam_rotfit.core.validation import validate_pairs
from gtsam_rotfit.factors.whitening import whiten
from gtsam_rotfit.core import linalg as la

from helpers import Scene, random_rotation, stereo_covariances, angle_between as angle

JAC_RTOL = 1e-7
SEEDS = range(4)
KR, KT, KI, KJ = gtsam.symbol("R", 0), gtsam.symbol("x", 0), gtsam.symbol("x", 1), gtsam.symbol("x", 2)


def _random_pose(rng, scale=1.0):
    return gtsam.Pose3(gtsam.Rot3(random_rotation(rng)), rng.normal(size=3) * scale)


def _data(rng, n, sigma=0.05):
    """Random points and covariances; r' unrelated to r beyond noise, so that
    the residuals (and the weight-derivative term) are not small."""
    r = rng.normal(size=(n, 3))
    rp = rng.normal(size=(n, 3))
    return r, rp, stereo_covariances(rng, n, sigma), stereo_covariances(rng, n, sigma)


def _values(**kv):
    v = gtsam.Values()
    for k, x in kv.items():
        v.insert({"R": KR, "T": KT, "Ti": KI, "Tj": KJ}[k], x)
    return v


def _assert_jacobian(H, Hn):
    assert H.shape == Hn.shape
    err = np.abs(H - Hn).max()
    assert err <= JAC_RTOL * max(1.0, np.abs(H).max()), f"max |H - H_num| = {err:.3g}"


def _jacobian(factor, values):
    A, _ = factor.linearize(values).jacobian()  # unit noise: A = dz/dx
    return A


@pytest.mark.parametrize("seed", SEEDS)
def test_rot3_set_factor_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(seed)
    r, rp, V, Vp = _data(rng, 9)
    R0 = gtsam.Rot3(random_rotation(rng))
    f = gr.PointSetFactor(KR, r, rp, V, Vp)
    Hn = numericalDerivative11(lambda R: f.whitenedError(_values(R=R)), R0)
    _assert_jacobian(_jacobian(f, _values(R=R0)), Hn)


@pytest.mark.parametrize("seed", SEEDS)
def test_rot3_pair_factor_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(seed)
    r, rp, V, Vp = _data(rng, 1)
    R0 = gtsam.Rot3(random_rotation(rng))
    f = gr.PointPairFactor(KR, r[0], rp[0], V[0], Vp[0])
    Hn = numericalDerivative11(lambda R: f.whitenedError(_values(R=R)), R0)
    _assert_jacobian(_jacobian(f, _values(R=R0)), Hn)


@pytest.mark.parametrize("seed", SEEDS)
def test_pose3_set_factor_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(seed)
    r, rp, V, Vp = _data(rng, 8)
    T0 = _random_pose(rng)
    f = gr.PosePointSetFactor(KT, r, rp, V, Vp)
    Hn = numericalDerivative11(lambda T: f.whitenedError(_values(T=T)), T0)
    _assert_jacobian(_jacobian(f, _values(T=T0)), Hn)


@pytest.mark.parametrize("seed", SEEDS)
def test_pose3_pair_factor_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(seed)
    r, rp, V, Vp = _data(rng, 1)
    T0 = _random_pose(rng)
    f = gr.PosePointPairFactor(KT, r[0], rp[0], V[0], Vp[0])
    Hn = numericalDerivative11(lambda T: f.whitenedError(_values(T=T)), T0)
    _assert_jacobian(_jacobian(f, _values(T=T0)), Hn)


@pytest.mark.parametrize("seed", SEEDS)
def test_between_set_factor_jacobians_match_numerical_for_both_keys(seed):
    rng = np.random.default_rng(seed)
    r, rp, V, Vp = _data(rng, 7)
    Ti, Tj = _random_pose(rng), _random_pose(rng)
    f = gr.PointSetBetweenFactor(KI, KJ, r, rp, V, Vp)

    def h(A, B):
        return f.whitenedError(_values(Ti=A, Tj=B))

    H = _jacobian(f, _values(Ti=Ti, Tj=Tj))
    _assert_jacobian(H[:, :6], numericalDerivative21(h, Ti, Tj))
    _assert_jacobian(H[:, 6:], numericalDerivative22(h, Ti, Tj))


@pytest.mark.parametrize("seed", SEEDS)
def test_between_pair_factor_jacobians_match_numerical_for_both_keys(seed):
    rng = np.random.default_rng(seed)
    r, rp, V, Vp = _data(rng, 1)
    Ti, Tj = _random_pose(rng), _random_pose(rng)
    f = gr.PointPairBetweenFactor(KI, KJ, r[0], rp[0], V[0], Vp[0])

    def h(A, B):
        return f.whitenedError(_values(Ti=A, Tj=B))

    H = _jacobian(f, _values(Ti=Ti, Tj=Tj))
    _assert_jacobian(H[:, :6], numericalDerivative21(h, Ti, Tj))
    _assert_jacobian(H[:, 6:], numericalDerivative22(h, Ti, Tj))


def test_jacobian_at_180_degrees_matches_numerical():
    rng = np.random.default_rng(11)
    r, rp, V, Vp = _data(rng, 6)
    for axis in np.eye(3):
        R0 = gtsam.Rot3.Expmap(np.pi * axis)
        f = gr.PointSetFactor(KR, r, rp, V, Vp)
        Hn = numericalDerivative11(lambda R: f.whitenedError(_values(R=R)), R0)
        _assert_jacobian(_jacobian(f, _values(R=R0)), Hn)


def test_weight_derivative_term_is_not_negligible():
    # The Jacobian without d(L^-1)/dR differs from the exact one by far more
    # than the check's tolerance: the check above does see the weight term.
    rng = np.random.default_rng(3)
    r, rp, V, Vp = _data(rng, 9)
    R0 = random_rotation(rng)
    f = gr.PointSetFactor(KR, r, rp, V, Vp)
    H = _jacobian(f, _values(R=gtsam.Rot3(R0)))
    model = f._model
    d = model.data
    s = R0 @ d.r
    e_D_d = np.stack([la.cross(s, R0[:, j : j + 1]) for j in range(3)])
    Sigma = d.Vp + la.congruence_matrix(R0) @ d.V
    _, z_D_d = whiten(d.rp - s, Sigma, e_D_d, None)  # weight held fixed
    H_fixed = np.transpose(z_D_d, (2, 1, 0)).reshape(-1, 3)
    assert np.abs(H - H_fixed).max() > 1e3 * JAC_RTOL * np.abs(H).max()


def test_dropping_weight_derivative_converges_to_a_wrong_point():
    # Gauss-Newton with the weight held fixed at each iterate (the Jacobian
    # without its weight term) has a fixed point that is not the ML estimate.
    rng = np.random.default_rng(5)
    scene = Scene(rng, 40, sigma=0.02)
    r, rp, V, Vp = scene.data(rng)
    ml = gr.fns(r, rp, V, Vp, tol=1e-14)
    f = gr.PointSetFactor(KR, r, rp, V, Vp)
    d = f._model.data
    R = np.array(ml.R)
    for _ in range(50):
        s = R @ d.r
        e_D_d = np.stack([la.cross(s, R[:, j : j + 1]) for j in range(3)])
        Sigma = d.Vp + la.congruence_matrix(R) @ d.V
        z, z_D_d = whiten(d.rp - s, Sigma, e_D_d, None)
        A = np.transpose(z_D_d, (2, 1, 0)).reshape(-1, 3)
        step = np.linalg.lstsq(A, -z.T.ravel(), rcond=None)[0]
        R = R @ gtsam.Rot3.Expmap(step).matrix()
    assert np.linalg.norm(step) < 1e-12  # it has reached its fixed point
    sd = float(np.sqrt(np.trace(ml.covariance)))
    # ... a sizeable fraction of a standard deviation from the ML estimate
    # (measured: 0.25 sd here), while with the exact Jacobian LM stays on
    # the ML point to 1e-9 rad (test_factors_fit)
    assert angle(R, ml.R) > 0.05 * sd


@pytest.mark.parametrize("seed", SEEDS)
def test_errors_equal_the_ml_cost_terms(seed):
    rng = np.random.default_rng(seed)
    r, rp, V, Vp = _data(rng, 6)
    R0 = random_rotation(rng)
    data = validate_pairs(r, rp, V, Vp, min_points=1, check_geometry=False)
    J = cost(data, R0)  # the estimators' cost (inverse, not Cholesky)
    vals = _values(R=gtsam.Rot3(R0))
    f = gr.PointSetFactor(KR, r, rp, V, Vp)
    pairs = [gr.PointPairFactor(KR, r[a], rp[a], V[a], Vp[a]) for a in range(6)]
    # cost terms are sums of O(10) positive numbers: equal to ~1e-14 relative
    assert f.error(vals) == pytest.approx(J, rel=1e-12)
    assert sum(p.error(vals) for p in pairs) == pytest.approx(J, rel=1e-12)
    np.testing.assert_allclose(f.pair_errors(R0), [p.error(vals) for p in pairs], rtol=1e-12)
    # weights scale the terms
    w = rng.uniform(0, 2, size=6)
    assert f.with_weights(w).error(vals) == pytest.approx(float(w @ f.pair_errors(R0)), rel=1e-12)

    # Pose3: e = r' - R r - t, same covariance
    T0 = _random_pose(rng)
    Rt, tt = T0.rotation().matrix(), np.asarray(T0.translation())
    Jp = cost(validate_pairs(r, rp - tt, V, Vp, min_points=1, check_geometry=False), Rt)
    fp = gr.PosePointSetFactor(KT, r, rp, V, Vp)
    assert fp.error(_values(T=T0)) == pytest.approx(Jp, rel=1e-12)
    assert sum(gr.PosePointPairFactor(KT, r[a], rp[a], V[a], Vp[a]).error(_values(T=T0)) for a in range(6)) == (
        pytest.approx(Jp, rel=1e-12)
    )

    # between: e = T_i r_i - T_j r_j, Sigma = R_i V_i R_i^T + R_j V_j R_j^T (dense, by solve)
    Ti, Tj = _random_pose(rng), _random_pose(rng)
    Ri, ti = Ti.rotation().matrix(), np.asarray(Ti.translation())
    Rj, tj = Tj.rotation().matrix(), np.asarray(Tj.translation())
    e = (r @ Ri.T + ti) - (rp @ Rj.T + tj)
    S = Ri @ V @ Ri.T + Rj @ Vp @ Rj.T
    Jb = 0.5 * float(np.einsum("ni,ni->", e, np.linalg.solve(S, e[..., None])[..., 0]))
    vb = _values(Ti=Ti, Tj=Tj)
    assert gr.PointSetBetweenFactor(KI, KJ, r, rp, V, Vp).error(vb) == pytest.approx(Jb, rel=1e-12)
    assert sum(gr.PointPairBetweenFactor(KI, KJ, r[a], rp[a], V[a], Vp[a]).error(vb) for a in range(6)) == (
        pytest.approx(Jb, rel=1e-12)
    )


def test_robust_pair_factor_error_is_the_kernel_of_the_mahalanobis_distance():
    rng = np.random.default_rng(8)
    r, rp, V, Vp = _data(rng, 1)
    R0 = gtsam.Rot3(random_rotation(rng))
    k = gtsam.noiseModel.mEstimator.Cauchy.Create(2.0)
    plain = gr.PointPairFactor(KR, r[0], rp[0], V[0], Vp[0])
    robust = gr.PointPairFactor(KR, r[0], rp[0], V[0], Vp[0], loss=k)
    d = np.sqrt(2.0 * plain.error(_values(R=R0)))
    assert robust.error(_values(R=R0)) == pytest.approx(k.loss(d), rel=1e-12)
    # the same through an explicit Robust noise model around a unit model
    rn = gtsam.noiseModel.Robust.Create(k, gtsam.noiseModel.Unit.Create(3))
    robust2 = gr.PointPairFactor(KR, r[0], rp[0], V[0], Vp[0], loss=rn)
    assert robust2.error(_values(R=R0)) == pytest.approx(k.loss(d), rel=1e-12)


def test_factors_are_gtsam_nonlinear_factors_usable_in_a_graph():
    rng = np.random.default_rng(9)
    r, rp, V, Vp = _data(rng, 4)
    g = gtsam.NonlinearFactorGraph()
    fs = [
        gr.PointSetFactor(KR, r, rp, V, Vp),
        gr.PosePointSetFactor(KT, r, rp, V, Vp),
        gr.PointSetBetweenFactor(KI, KJ, r, rp, V, Vp),
        gr.PointPairFactor(KR, r[0], rp[0], V[0], Vp[0]),
        gr.PosePointPairFactor(KT, r[0], rp[0], V[0], Vp[0]),
        gr.PointPairBetweenFactor(KI, KJ, r[0], rp[0], V[0], Vp[0]),
    ]
    for f in fs:
        assert isinstance(f, gtsam.NonlinearFactor)
        g.add(f)
    v = _values(R=gtsam.Rot3(), T=gtsam.Pose3(), Ti=gtsam.Pose3(), Tj=_random_pose(rng))
    assert g.error(v) == pytest.approx(sum(f.error(v) for f in fs), rel=1e-12)
    del fs  # the graph keeps the C++ factors; their error functions need no Python object
    import gc

    gc.collect()
    assert np.isfinite(g.error(v))
    assert g.linearize(v).size() == 6
