"""fit_rotation / fit_pose: GTSAM's optimum is the ML estimate (equal to FNS,
equal to an independent solve with the true points as unknowns), its
Marginals covariance is the KCR covariance to first order, the joint pose
beats the centroid shortcut, and non-convergence is reported."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.optimize import least_squares

import gtsam_rotfit as gr
from gtsam_rotfit.factors import fit as fit_module
from gtsam_rotfit.factors.fit import STATIONARITY_TOL, centroid_pose

from helpers import Scene, angle_between as angle

# GTSAM vs FNS: the issue asks for 1e-9 rad. Both are polished to their
# stationary points (FNS tol 1e-14; GTSAM to < 1e-10 standard deviations of
# ~3e-3 rad), so the expected difference is ~1e-13 rad.
ML_ATOL = 1e-9


def _start_away(R, deg, rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return gtsam.Rot3(R) * gtsam.Rot3.Expmap(np.deg2rad(deg) * axis)


CASES = [(30.0, None), (90.0, None), (179.9, None), (180.0, [1, 0, 0]), (180.0, [0, 1, 0]), (180.0, [0, 0, 1]),
         (180.0, None)]


@pytest.mark.parametrize("angle_deg, axis", CASES)
def test_fit_rotation_equals_fns_from_a_start_35_degrees_away(angle_deg, axis):
    rng = np.random.default_rng(int(angle_deg * 10) + (0 if axis is None else int(np.argmax(axis)) + 1))
    u = rng.normal(size=3) if axis is None else np.asarray(axis, float)
    R = gtsam.Rot3.Expmap(np.deg2rad(angle_deg) * u / np.linalg.norm(u)).matrix()
    scene = Scene(rng, 60, R=R)
    r, rp, V, Vp = scene.data(rng)
    ref = gr.fns(r, rp, V, Vp, tol=1e-14)
    start = _start_away(ref.R, 35.0, rng)
    assert angle(start.matrix(), ref.R) > np.deg2rad(30)
    est = gr.fit_rotation(r, rp, V, Vp, initial=start)
    assert est.converged and est.method == "gtsam-lm"
    assert angle(est.R, ref.R) < ML_ATOL
    assert est.cost == pytest.approx(ref.cost, rel=1e-12)
    np.testing.assert_allclose(np.asarray(est.R) @ np.asarray(est.R).T, np.eye(3), atol=1e-12)


def test_fit_rotation_default_start_and_result_fields():
    rng = np.random.default_rng(1)
    r, rp, V, Vp = Scene(rng, 40).data(rng)
    est = gr.fit_rotation(r, rp, V, Vp)
    ref = gr.fns(r, rp, V, Vp, tol=1e-14)
    assert angle(est.R, ref.R) < ML_ATOL
    assert isinstance(est, gr.RotationEstimate) and est.inliers is None
    C = np.asarray(est.covariance)
    assert C.shape == (3, 3) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert "remaining step" in est.message
    np.testing.assert_allclose(est.rot3.matrix(), est.R)


def test_non_convergence_is_reported():
    rng = np.random.default_rng(2)
    scene = Scene(rng, 40)
    r, rp, V, Vp = scene.data(rng)
    p = fit_module.default_lm_params()
    p.setMaxIterations(1)
    with pytest.warns(gr.ConvergenceWarning, match="not stationary"):
        est = gr.fit_rotation(r, rp, V, Vp, params=p, initial=_start_away(scene.R, 60.0, rng))
    assert not est.converged
    assert "LM: 1 iterations (the maximum)" in est.message
    with pytest.warns(gr.ConvergenceWarning):
        est = gr.fit_pose(r, rp, V, Vp, params=p, initial=gtsam.Pose3(_start_away(scene.R, 60.0, rng), np.ones(3)))
    assert not est.converged


def test_stationarity_tolerance_is_met_at_the_result():
    rng = np.random.default_rng(3)
    r, rp, V, Vp = Scene(rng, 50).data(rng)
    est = gr.fit_rotation(r, rp, V, Vp)
    g = gtsam.NonlinearFactorGraph()
    g.add(gr.PointSetFactor(0, r, rp, V, Vp))
    v = gtsam.Values()
    v.insert(0, est.rot3)
    s, _ = fit_module.stationarity(g, v)
    assert s < STATIONARITY_TOL


def _whitened_difference(C, C_ref):
    """|| C_ref^-1/2 C C_ref^-1/2 - I ||_2: relative difference of covariances."""
    W = np.linalg.inv(np.linalg.cholesky(C_ref))
    return float(np.linalg.norm(W @ C @ W.T - np.eye(len(C)), 2))


def _noise_to_size(r, rp, V, Vp, R):
    """eps = rms over pairs of sqrt(tr Sigma_a) / |m_a|, m_a = (r'_a + R r_a)/2:
    the relative size of a residual, which sets the O(noise) terms."""
    m = 0.5 * (rp + r @ R.T)
    S = Vp + R @ V @ R.T
    return float(np.sqrt(np.mean(np.trace(S, axis1=1, axis2=2) / np.sum(m * m, axis=1))))


def test_marginals_covariance_equals_kcr_at_the_estimate_to_first_order():
    # GTSAM's information includes d(L^-1)/dR e (the weight-derivative term
    # times the residual) and uses s = R r where the Fisher information of the
    # KCR bound uses m = (r' + R r)/2: both are O(eps) per pair with random
    # sign, so the covariances differ by ~eps / sqrt(N) (measured over 20
    # seeds: 1.2 eps / sqrt(N) on average, 2.3 at most), and the difference
    # vanishes linearly with the noise.
    diffs = {}
    for sigma in (0.005, 0.0005):
        d, bound = [], []
        for seed in range(6):
            rng = np.random.default_rng(100 + seed)
            scene = Scene(rng, 50, sigma=sigma)
            r, rp, V, Vp = scene.data(rng)
            est = gr.fit_rotation(r, rp, V, Vp)
            kcr = gr.kcr_bound(r, rp, V, Vp, est.R)
            d.append(_whitened_difference(np.asarray(est.covariance), kcr.covariance))
            bound.append(_noise_to_size(r, rp, V, Vp, est.R) / np.sqrt(scene.n))
        d, bound = np.array(d), np.array(bound)
        assert np.all(d < 4.0 * bound), (d, bound)  # first order: a few eps / sqrt(N)
        diffs[sigma] = d.mean()
    # linear in the noise: 10x less noise, ~10x smaller difference (allow 5x)
    assert diffs[0.0005] < diffs[0.005] / 5.0, diffs


def test_fns_covariance_equals_kcr_at_the_estimate_exactly():
    # (the FNS covariance is the Fisher form; the package's two numpy paths agree)
    rng = np.random.default_rng(4)
    r, rp, V, Vp = Scene(rng, 30).data(rng)
    est = gr.fns(r, rp, V, Vp)
    np.testing.assert_allclose(est.covariance, gr.kcr_bound(r, rp, V, Vp, est.R).covariance, rtol=1e-10)


def _independent_pose_solve(r, rp, V, Vp, x0):
    """ML with all true points as unknowns (scipy), independent of the
    factors: unknowns (rotation vector, t, p_1..p_N), residuals
    L^-1 (r_a - p_a) and L'^-1 (r'_a - R p_a - t)."""
    n = len(r)
    Wv = np.linalg.inv(np.linalg.cholesky(V))
    Wp = np.linalg.inv(np.linalg.cholesky(Vp))

    def rot(w):
        return gtsam.Rot3.Expmap(w).matrix()

    def res(x):
        R, t, p = rot(x[:3]), x[3:6], x[6:].reshape(n, 3)
        a = np.einsum("nij,nj->ni", Wv, r - p)
        b = np.einsum("nij,nj->ni", Wp, rp - p @ R.T - t)
        return np.concatenate([a.ravel(), b.ravel()])

    sol = least_squares(res, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000)
    return rot(sol.x[:3]), sol.x[3:6], 0.5 * float(sol.fun @ sol.fun)


def test_pose_factor_equals_an_independent_solve_with_true_points_as_unknowns():
    rng = np.random.default_rng(6)
    scene = Scene(rng, 20, t=[0.4, -0.2, 0.3], angle_deg=50)
    r, rp, V, Vp = scene.data(rng)
    est = gr.fit_pose(r, rp, V, Vp)
    x0 = np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(scene.R)) * 0.9, scene.t * 0.9, r.ravel()])
    R_ref, t_ref, J_ref = _independent_pose_solve(r, rp, V, Vp, x0)
    sd = np.sqrt(np.diag(est.covariance))
    # scipy's stopping rule leaves ~1e-7 relative in x; compare in standard
    # deviations of the estimate
    assert angle(est.R, R_ref) < 1e-6 * sd[:3].min() + 1e-10
    assert np.linalg.norm(est.t - t_ref) < 1e-6 * sd[3:].min() + 1e-10
    assert est.cost == pytest.approx(J_ref, rel=1e-9)  # the eliminated cost is the minimum over the points


def _pose_error(T_true: gtsam.Pose3, R, t):
    return np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(T_true.rotation().matrix().T @ R))), np.linalg.norm(
        t - np.asarray(T_true.translation())
    )


def test_joint_pose_beats_centroid_plus_fns_on_inhomogeneous_data():
    # 150 trials, N = 30, per-point noise scale spread 3x either way (seed 7).
    # Measured: RMS rotation error 7.2e-3 (joint) vs 7.8e-3 rad (centroid +
    # FNS), translation 3.9e-3 vs 9.9e-3. Asserted as a paired comparison of
    # squared errors, trial by trial: mean(e_c^2 - e_j^2) more than 3 standard
    # errors above zero, for the rotation and for the translation.
    rng = np.random.default_rng(7)
    scene = Scene(rng, 30, t=[0.5, -0.3, 0.2], spread=3.0)
    T = gtsam.Pose3(gtsam.Rot3(scene.R), scene.t)
    ej, ec = [], []
    for _ in range(150):
        r, rp, V, Vp = scene.data(rng)
        est = gr.fit_pose(r, rp, V, Vp)
        ej.append(_pose_error(T, est.R, est.t))
        ec.append(_pose_error(T, *centroid_pose(r, rp, V, Vp)))
    gain = np.square(ec) - np.square(ej)  # (trials, [rotation, translation])
    z = gain.mean(axis=0) / (gain.std(axis=0, ddof=1) / np.sqrt(len(gain)))
    assert np.all(z > 3.0), z


@pytest.mark.parametrize("angle_deg", [20.0, 180.0])
def test_fit_pose_recovers_noise_free_motion(angle_deg):
    rng = np.random.default_rng(8)
    scene = Scene(rng, 25, t=[1.0, 2.0, -0.5], angle_deg=angle_deg)
    est = gr.fit_pose(scene.pts, scene.pts_prime, scene.V, scene.Vp)
    assert est.converged and est.method == "gtsam-lm"
    assert angle(est.R, scene.R) < 1e-10
    np.testing.assert_allclose(est.t, scene.t, atol=1e-10)
    assert est.cost < 1e-15
    assert est.covariance.shape == (6, 6)
    np.testing.assert_allclose(est.pose3.matrix(), est.matrix, atol=1e-15)


def test_fit_pose_rotation_part_equals_fit_rotation_when_t_is_zero_and_known():
    # with t = 0 fixed the pose problem is the rotation problem; here we check
    # the weaker, exact statement that the pose factor's error at (R, 0) is J(R)
    rng = np.random.default_rng(9)
    r, rp, V, Vp = Scene(rng, 30).data(rng)
    est = gr.fit_rotation(r, rp, V, Vp)
    f = gr.PosePointSetFactor(0, r, rp, V, Vp)
    v = gtsam.Values()
    v.insert(0, gtsam.Pose3(est.rot3, np.zeros(3)))
    assert f.error(v) == pytest.approx(est.cost, rel=1e-12)


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("fit", ["fit_rotation", "fit_pose"])
def test_fits_validate_their_input_once(fit, fused, monkeypatch):
    """The input goes through validation once (fit_pose used to validate
    again inside its FNS start): one pass of the numpy tests (each covariance
    array once) or of the compiled one."""
    from gtsam_rotfit.core import validation

    if fused and validation._fastcheck is None:
        pytest.skip("the compiled validation pass is not built")
    monkeypatch.setattr(validation, "FUSED", fused)
    calls = []
    real_cov, real_fused = validation.as_covariances, validation._validate_fused

    def counting(c, name, n, *scratch, **out):
        calls.append(name)
        return real_cov(c, name, n, *scratch, **out)

    def counting_fused(*args):
        calls.append("compiled")
        return real_fused(*args)

    monkeypatch.setattr(validation, "as_covariances", counting)
    monkeypatch.setattr(validation, "_validate_fused", counting_fused)
    rng = np.random.default_rng(11)
    r, rp, V, Vp = Scene(rng, 20).data(rng)
    est = getattr(gr, fit)(r, rp, V, Vp)
    assert est.converged
    assert calls == (["compiled"] if fused else ["cov", "cov_prime"])
