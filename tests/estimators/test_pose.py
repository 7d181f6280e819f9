"""The numpy exact-ML pose estimator against independent solves.

Tolerances:
- vs the independent ML solve (scipy least squares over the pose and all N
  true points): 1e-8 rad (the issue's figure). Both solvers determine the
  optimum to ~sqrt(eps J / F) ~ 1e-10 rad (F ~ 1e5 the information, J ~ 30);
  the estimator stops when its Newton step is below tol = 1e-10 rad. The
  translation to the same relative level, 1e-8 x the coordinate scale (a
  rotation error d moves t by ~d |centroid|).
- noise-free recovery: 1e-11 rad and 1e-11 x scale (exact data; a few ulps
  of the 3x3 solves and of the data's ~10-unit coordinates).
- derivatives: central differences on SO(3) with h = 1e-4 (truncation
  ~h^2 |J'''| / |J'| ~ 1e-8 relative, round-off ~eps |J| / h^2 below that);
  1e-6 relative.
- Monte Carlo: whitened second moment diag entries chi-square(n)/n within
  4 sqrt(2/n) of 1 (as test_factors_mc).
"""

from __future__ import annotations


import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import gtsam_rotfit as gr
from gtsam_rotfit.core import linalg as la
from gtsam_rotfit.estimators import pose as pm
from gtsam_rotfit import pose_ml
from gtsam_rotfit.core.validation import validate_pairs

from helpers import angle_between, make_problem, rotation_about
from helpers import ml_points_pose

T_TRUE = np.array([0.4, -1.2, 2.5])


def _problem(rng, n=30, R=None, t=T_TRUE, noise=True, **kw):
    p = make_problem(rng, n=n, R=R, noise=noise, **kw)
    p["t"] = np.asarray(t, float)
    p["rp"] = p["rp"] + p["t"]
    p["Xp"] = p["Xp"] + p["t"]
    return p


def ml_pose_reference(r, rp, V, Vp, R0, t0):
    """Independent ML pose: scipy least squares over (rotation vector, t) and
    all N true points P_a, residuals (r_a - P_a, r'_a - R P_a - t) whitened by
    the inverse Cholesky factors of V_a, V'_a (both positive definite)."""
    n = len(r)
    Li = np.linalg.inv(np.linalg.cholesky(V))
    Lpi = np.linalg.inv(np.linalg.cholesky(Vp))

    def res(x):
        Rm = Rotation.from_rotvec(x[:3]).as_matrix() @ R0
        P = x[6:].reshape(n, 3)
        a = np.einsum("nij,nj->ni", Li, r - P)
        b = np.einsum("nij,nj->ni", Lpi, rp - P @ Rm.T - x[3:6])
        return np.concatenate([a.ravel(), b.ravel()])

    # the points start at their ML values given (R0, t0) (closed form)
    Vi, Vpi = np.linalg.inv(V), np.linalg.inv(Vp)
    A = Vi + R0.T @ Vpi @ R0
    b = np.einsum("nij,nj->ni", Vi, r) + np.einsum("ij,njk,nk->ni", R0.T, Vpi, rp - t0)
    P0 = np.linalg.solve(A, b[..., None])[..., 0]
    x0 = np.concatenate([np.zeros(3), t0, P0.ravel()])
    sol = least_squares(res, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm", x_scale="jac")
    return Rotation.from_rotvec(sol.x[:3]).as_matrix() @ R0, sol.x[3:6], 0.5 * float(sol.fun @ sol.fun)


# ------------------------------------------------------------------ accuracy
@pytest.mark.parametrize("angle", [0.0, 30.0, 90.0, 150.0, 179.9, 180.0])
def test_pose_ml_equals_independent_ml_solve_at_every_angle(angle):
    rng = np.random.default_rng(int(angle * 10) + 1)
    axis = rng.standard_normal(3)
    R = rotation_about(axis, angle)
    if angle == 180.0:  # exactly: R = 2 u u^T - I, no trigonometric round-off
        u = axis / np.linalg.norm(axis)
        R = 2.0 * np.outer(u, u) - np.eye(3)
    p = _problem(rng, R=R, lateral=0.01, depth_ratio=5.0)
    est = pose_ml(p["r"], p["rp"], p["V"], p["Vp"])
    assert est.converged, est.message
    assert est.method == "pose-ml"
    # the reference starts at the truth, not at anything of the estimator's
    R_ml, t_ml, J_ml = ml_pose_reference(p["r"], p["rp"], p["V"], p["Vp"], p["R"], p["t"])
    assert angle_between(est.R, R_ml) < 1e-8
    assert np.linalg.norm(est.t - t_ml) < 1e-8 * np.abs(p["rp"]).max()
    # the cost with the translation and the points eliminated equals the full cost at its minimum
    assert est.cost == pytest.approx(J_ml, rel=1e-10)


def test_pose_ml_equals_fit_pose_and_its_marginals_to_first_order():
    rng = np.random.default_rng(3)
    p = _problem(rng, n=200)
    a = (p["r"], p["rp"], p["V"], p["Vp"])
    est, fp = pose_ml(*a), gr.fit_pose(*a)
    assert est.converged and fp.converged
    assert angle_between(est.R, fp.R) < 1e-8
    assert np.linalg.norm(est.t - fp.t) < 1e-8 * np.abs(p["rp"]).max()
    assert est.cost == pytest.approx(fp.cost, rel=1e-10)
    # Fisher vs GTSAM's Gauss-Newton information: equal to first order in the
    # noise (fit.py's note): relative difference O(sd / extent) = O(1e-2) here
    C, Cm = est.covariance, fp.covariance
    d = np.sqrt(np.diag(Cm))
    assert np.abs((C - Cm) / np.outer(d, d)).max() < 0.05


def test_one_side_noise_free_equals_independent_gauss_newton():
    rng = np.random.default_rng(4)
    p = _problem(rng, n=40)
    V = np.zeros_like(p["V"])
    est = pose_ml(p["X"], p["rp"], V, p["Vp"])
    assert est.converged
    R_ref, t_ref, J_ref, _, last = ml_points_pose(p["X"], p["rp"], V, p["Vp"], p["R"], p["t"])
    assert angle_between(est.R, R_ref) < 1e-8 + 10 * last
    assert np.linalg.norm(est.t - t_ref) < 1e-8 * np.abs(p["rp"]).max()
    assert est.cost == pytest.approx(J_ref, rel=1e-9)


@pytest.mark.parametrize("angle", [0.0, 90.0, 179.9, 180.0])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 0, 1), (1, -2, 0.5)])
def test_noise_free_recovery_at_edge_angles(angle, axis):
    rng = np.random.default_rng(5)
    p = _problem(rng, R=rotation_about(axis, angle), noise=False)
    est = pose_ml(p["r"], p["rp"], p["V"], p["Vp"])
    assert est.converged
    scale = np.abs(p["rp"]).max()
    assert angle_between(est.R, p["R"]) < 1e-11
    assert np.linalg.norm(est.t - p["t"]) < 1e-11 * scale
    assert est.cost < 1e-18


@pytest.mark.parametrize("offset", [1e3, 1e6])
def test_far_from_origin_equals_the_centred_problem(offset):
    """The pose problem does not depend on the origin: shifting both clouds by
    o (r -> r + o, r' -> r' + o) keeps R and maps t -> t + o - R o and the
    covariance by the adjoint of the shift (T_b = T_o T_a T_o^-1, so
    xi_b = Ad(T_o) xi_a: omega the same, v_b = v_a + [o]x omega), all to the
    precision of the shifted coordinates (eps * offset)."""
    rng = np.random.default_rng(6)
    p = _problem(rng, n=50)
    o = offset * np.array([0.6, -0.8, 0.3])
    a = pose_ml(p["r"], p["rp"], p["V"], p["Vp"])
    b = pose_ml(p["r"] + o, p["rp"] + o, p["V"], p["Vp"])
    assert a.converged and b.converged
    # coordinates carry eps * offset absolute error: the rotation moves by
    # ~eps * offset / extent (extent ~1), amplified by the weights' spread
    tol_R = 1e-8 + 1e3 * np.finfo(float).eps * offset
    assert angle_between(a.R, b.R) < tol_R
    assert np.linalg.norm(b.t - (a.t + o - a.R @ o)) < tol_R * offset + 1e-8
    A = gtsam.Pose3(gtsam.Rot3(), o).AdjointMap()
    Ca = A @ a.covariance @ A.T
    d = np.sqrt(np.diag(Ca))
    assert np.abs((b.covariance - Ca) / np.outer(d, d)).max() < 1e-6 + 1e3 * np.finfo(float).eps * offset


# ---------------------------------------------------- derivatives, covariance
def _reduced_cost_and_derivatives(seed=7, n=60):
    rng = np.random.default_rng(seed)
    p = _problem(rng, n=n)
    data = validate_pairs(p["r"], p["rp"], p["V"], p["Vp"], check_geometry=False)
    centred, c, cp = pm.centre_pose_data(data)
    ws = pm._Workspace(centred.n)
    # away from the optimum, so that the gradient and the weight-derivative terms are not small
    R = p["R"] @ rotation_about((0.3, -1.0, 0.5), 2.0)
    return centred, ws, R


def test_exact_gradient_and_hessian_of_the_reduced_cost_match_numerical():
    centred, ws, R = _reduced_cost_and_derivatives()
    terms = pm.pose_terms(centred, R, ws)
    g, G = pm.gradient(ws)
    H = pm.hessian(terms, ws, G)

    def J(Rot):  # J_red as a function on SO(3); gtsam retract is R Exp(delta) (right)
        return pm.pose_terms(centred, Rot.matrix(), ws).J

    R3 = gtsam.Rot3(R)
    g_right = numericalDerivative11(J, R3, delta=1e-4)[0]
    # left gradient g (R -> Exp(w) R) and right gradient: w = R delta, so g_right = R^T g
    np.testing.assert_allclose(g_right, R.T @ g, rtol=0, atol=1e-6 * np.abs(g).max())
    # Hessian of J(Exp(w) R) by second central differences
    h, E = 1e-4, np.eye(3) * 1e-4
    Jl = lambda w: pm.pose_terms(centred, gtsam.Rot3.Expmap(w).matrix() @ R, ws).J  # noqa: E731
    Hn = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Hn[i, j] = (Jl(E[i] + E[j]) - Jl(E[i] - E[j]) - Jl(E[j] - E[i]) + Jl(-E[i] - E[j])) / (4 * h * h)
    np.testing.assert_allclose(H, Hn, rtol=0, atol=1e-6 * np.abs(H).max())


def test_reduced_cost_is_the_minimum_over_the_translation():
    centred, ws, R = _reduced_cost_and_derivatives()
    terms = pm.pose_terms(centred, R, ws)
    V, Vp = la.from_sym6(centred.V), la.from_sym6(centred.Vp)
    Sigma = Vp + np.einsum("ij,njk,lk->nil", R, V, R)
    W = np.linalg.inv(Sigma)

    def J(t):
        e = centred.rp.T - centred.r.T @ R.T - t
        return 0.5 * float(np.einsum("ni,nij,nj->", e, W, e))

    assert J(terms.t) == pytest.approx(terms.J, rel=1e-12)
    for dt in np.eye(3) * 1e-3:
        assert J(terms.t + dt) > terms.J and J(terms.t - dt) > terms.J


def test_covariance_is_the_fisher_information_in_the_pose3_tangent():
    """Independent construction of the reported covariance: the Jacobians of
    e_a(T) = r'_a - T X_a (X_a the midpoint estimate of the true point) in
    GTSAM's Pose3 tangent by numericalDerivative11 through Pose3.retract, in
    the caller's frame with the points 50 units from its origin."""
    rng = np.random.default_rng(8)
    p = _problem(rng, n=25, t=[3.0, 40.0, -20.0])
    o = np.array([30.0, -40.0, 10.0])
    r, rp = p["r"] + o, p["rp"]
    est = pose_ml(r, rp, p["V"], p["Vp"])
    assert est.converged
    R, t = est.R, est.t
    T = gtsam.Pose3(gtsam.Rot3(R), t)
    X = 0.5 * (r + (rp - t) @ R)  # (r_a + R^T (r'_a - t)) / 2
    F = np.zeros((6, 6))
    for a in range(len(r)):
        W = np.linalg.inv(p["Vp"][a] + R @ p["V"][a] @ R.T)
        D = numericalDerivative11(lambda T_: rp[a] - T_.transformFrom(X[a]), T, delta=1e-6)
        F += D.T @ W @ D
    C = np.linalg.inv(F)
    d = np.sqrt(np.diag(C))
    # numerical Jacobians to ~1e-9 relative (central differences, O(50)-unit lever arms)
    assert np.abs((est.covariance - C) / np.outer(d, d)).max() < 1e-6


def test_monte_carlo_covariance_matches_the_predicted_one():
    rng = np.random.default_rng(9)
    p = _problem(rng, n=40, lateral=0.01)
    L, Lp = np.linalg.cholesky(p["V"]), np.linalg.cholesky(p["Vp"])
    T_true = gtsam.Pose3(gtsam.Rot3(p["R"]), p["t"])
    n_trials = 400
    xis, covs = [], []
    for _ in range(n_trials):
        r = p["X"] + np.einsum("nij,nj->ni", L, rng.standard_normal((40, 3)))
        rp = p["Xp"] + np.einsum("nij,nj->ni", Lp, rng.standard_normal((40, 3)))
        est = pose_ml(r, rp, p["V"], p["Vp"])
        assert est.converged
        xis.append(gtsam.Pose3.Logmap(T_true.between(est.pose3)))  # T_hat = T Exp(xi)
        covs.append(est.covariance)
    xis = np.array(xis)
    S = xis.T @ xis / n_trials
    C = np.mean(covs, axis=0)
    Wc = np.linalg.inv(np.linalg.cholesky(C))
    diag = np.diag(Wc @ S @ Wc.T)
    assert np.all(np.abs(diag - 1.0) < 4.0 * np.sqrt(2.0 / n_trials)), diag
    # power: a covariance 30% too large or too small is rejected by the same statistic
    for f in (0.7, 1.3):
        Wf = np.linalg.inv(np.linalg.cholesky(f * C))
        assert not np.all(np.abs(np.diag(Wf @ S @ Wf.T) - 1.0) < 4.0 * np.sqrt(2.0 / n_trials))


# ------------------------------------------------------------ options, input
def test_initial_options_reach_the_same_optimum():
    rng = np.random.default_rng(10)
    p = _problem(rng, R=rotation_about((1, 1, 0), 120.0))
    a = (p["r"], p["rp"], p["V"], p["Vp"])
    ref = pose_ml(*a)
    T4 = np.eye(4)
    T4[:3, :3] = p["R"]
    for initial in ("svd", "fns", p["R"], gtsam.Rot3(p["R"]), gtsam.Pose3(gtsam.Rot3(p["R"]), p["t"]), T4,
                    gr.svd_rotation(p["r"], p["rp"]).q):
        est = pose_ml(*a, initial=initial)
        assert est.converged
        assert angle_between(est.R, ref.R) < 1e-9


def test_non_convergence_is_reported_with_a_warning():
    rng = np.random.default_rng(11)
    p = _problem(rng, R=rotation_about((0, 1, 0), 90.0))
    with pytest.warns(gr.ConvergenceWarning, match="maximum number of iterations"):
        est = pose_ml(p["r"], p["rp"], p["V"], p["Vp"], initial=np.eye(3), max_iter=1)
    assert not est.converged


def test_result_is_a_frozen_pose_estimate():
    rng = np.random.default_rng(12)
    p = _problem(rng)
    est = pose_ml(p["r"], p["rp"], p["V"], p["Vp"])
    assert isinstance(est, gr.PoseEstimate)
    np.testing.assert_allclose(est.R.T @ est.R, np.eye(3), atol=1e-14)
    assert est.covariance.shape == (6, 6)
    np.testing.assert_allclose(est.pose3.matrix(), est.matrix, atol=1e-15)
    with pytest.raises(ValueError):
        est.t[0] = 1.0


def _good(rng):
    p = _problem(rng, n=10)
    return [p["r"], p["rp"], p["V"], p["Vp"]]


@pytest.mark.parametrize(
    "index, value, match",
    [
        (0, np.zeros((10, 2)), r"Expected `r` to have shape \(N, 3\)"),
        (1, np.zeros((9, 3)), r"Expected `r_prime` to have shape \(10, 3\)"),
        (0, np.full((10, 3), np.nan), "Expected finite values in `r`"),
        (2, -np.broadcast_to(np.eye(3), (10, 3, 3)), "positive semidefinite"),
        (3, np.zeros((10, 3, 3)), None),  # one side exact: fine
        (2, np.ones((10, 3)), r"Expected `cov` to have shape"),
    ],
)
def test_bad_input_gets_a_clear_error(index, value, match):
    a = _good(np.random.default_rng(13))
    a[index] = value
    if match is None:
        assert pose_ml(*a).converged
        return
    with pytest.raises(ValueError, match=match):
        pose_ml(*a)


def test_both_sides_exact_and_too_few_pairs_are_rejected():
    a = _good(np.random.default_rng(14))
    z = np.zeros((10, 3, 3))
    with pytest.raises(ValueError, match="summed covariance"):
        pose_ml(a[0], a[1], z, z)
    with pytest.raises(ValueError, match="at least 3 point pairs"):
        pose_ml(a[0][:2], a[1][:2], a[2][:2], a[3][:2])
    for kw, match in (({"tol": 0.0}, "tol"), ({"max_iter": 0}, "max_iter"), ({"initial": "best"}, "initial")):
        with pytest.raises(ValueError, match=match):
            pose_ml(*a, **kw)


def test_collinear_points_on_any_line_are_degenerate():
    rng = np.random.default_rng(15)
    line = np.array([1.0, 2.0, 3.0]) + np.outer(rng.uniform(-1, 1, 12), [0.3, -0.5, 0.8])
    V = np.broadcast_to(1e-4 * np.eye(3), (12, 3, 3))
    with pytest.raises(gr.DegenerateGeometryError, match="one line"):
        pose_ml(line, line + 1.0, V, V)


def test_singular_summed_covariance_at_the_estimate_is_an_error():
    """V0 flat across z, V0' flat across x: their sum is regular at R = I (the
    validation passes) but singular at the true rotation, which maps z to x."""
    rng = np.random.default_rng(16)
    R = rotation_about((0, 1, 0), 90.0)
    X = rng.uniform(-1, 1, (20, 3))
    V = np.broadcast_to(np.diag([1e-4, 1e-4, 0.0]), (20, 3, 3))
    Vp = np.broadcast_to(np.diag([0.0, 1e-4, 1e-4]), (20, 3, 3))
    with pytest.raises(ValueError, match="singular"):
        pose_ml(X, X @ R.T + 1.0, V, Vp)
    # fit_pose: its numpy start leaves the test at the estimate to the
    # factor's whitening there (the same Sigma_a), which names the pair
    with pytest.raises(ValueError, match="singular one at pair index 0"):
        gr.fit_pose(X, X @ R.T + 1.0, V, Vp)


def test_fit_pose_start_reports_a_singular_pair_as_a_value_error(monkeypatch):
    """A pair singular during the start's Newton iteration reaches the
    caller of fit_pose as a ValueError (not the estimator's private type)."""
    def singular(*args, **kwargs):
        raise pm._SingularPair("Expected V0[r'_a] + R V0[r_a] R^T to be positive definite, got a singular one")

    monkeypatch.setattr(pm, "_newton", singular)
    rng = np.random.default_rng(17)
    X = rng.uniform(-1, 1, (20, 3))
    V = np.broadcast_to(1e-4 * np.eye(3), (20, 3, 3))
    with pytest.raises(ValueError, match="positive definite") as info:
        gr.fit_pose(X, X + 1.0, V, V)
    assert type(info.value) is ValueError
