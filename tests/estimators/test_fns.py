"""FNS (and renormalization) against independent solves; the contract every
estimator meets is in test_contract.py.

Tolerances:
- FNS vs the independent ML solve: 1e-8 rad (the issue's figure). The ML
  optimum is only determined to ~sqrt(eps J / F) ~ 1e-10 rad by either solver
  (F ~ 1e5 the information, J ~ 30), so agreement at 1e-9 is the real level.
"""

from __future__ import annotations

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.estimators import fns as _fns
from gtsam_rotfit.estimators.iteration import unweighted_start
from gtsam_rotfit.core import linalg as la
from gtsam_rotfit.estimators.quaternion_form import anchor, moment, residual, weights
from gtsam_rotfit.core.validation import validate_pairs

from helpers import angle_between, make_problem, ml_reference, random_rotation, rotation_about


@pytest.mark.parametrize("angle", [30.0, 90.0, 179.9, 180.0])
@pytest.mark.parametrize("seed", [10, 11])
def test_fns_equals_independent_ml_solve(angle, seed):
    rng = np.random.default_rng(seed)
    R = rotation_about(rng.standard_normal(3), angle)
    p = make_problem(rng, R=R, lateral=0.01, depth_ratio=5.0)
    est = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    assert est.converged
    R_ml, J_ml = ml_reference(p["r"], p["rp"], p["V"], p["Vp"], gr.svd_rotation(p["r"], p["rp"]).R)
    assert angle_between(est.R, R_ml) < 1e-8
    # eq. (7) with the points eliminated equals the full cost at its minimum
    assert est.cost == pytest.approx(J_ml, rel=1e-10)


def test_fns_with_one_side_noise_free_equals_safeguard_optimum():
    """V0[r] = 0: the independent solve then is the Newton safeguard
    (exact gradient, fixed point = stationary point) run to convergence."""
    rng = np.random.default_rng(12)
    p = make_problem(rng)
    V = np.zeros_like(p["V"])
    est = gr.fns(p["X"], p["rp"], V, p["Vp"])
    from gtsam_rotfit.estimators import newton

    data = validate_pairs(p["X"], p["rp"], V, p["Vp"])
    gn = newton.minimize(data, gr.svd_rotation(p["X"], p["rp"]).R, tol=1e-13)
    assert gn.converged and est.converged
    assert angle_between(est.R, gn.R) < 1e-9
    assert est.cost == pytest.approx(gn.terms.J, rel=1e-12)


def _J_of_q(a, q):
    Xq = residual(a, q)
    p = la.matvec(weights(a, q), Xq)
    return 0.5 * float(np.einsum("ij,ij->", p, Xq))


@pytest.mark.parametrize("q0", [1.0, 0.5, 1e-3])
def test_quaternion_form_cost_is_the_two_sided_mahalanobis_cost(q0):
    """docs/derivations.md, section 1: X_a q = A (r'_a - R r_a) with
    A = q0 I - [q_l]x, V_a(q) = A Sigma_a A^T, so J of eq. (18) equals the
    rotation form 1/2 sum e^T (V0' + R V0 R^T)^-1 e for every q0 != 0 (here
    down to q0 = 1e-3, 179.9 degrees). Round-off: V_a has condition ~1/q0^2,
    so the agreement is ~eps / q0^2 relative."""
    from gtsam_rotfit.core.rotation import quat_to_matrix, skew
    from gtsam_rotfit.estimators.cost import cost

    rng = np.random.default_rng(31)
    p = make_problem(rng)
    data = validate_pairs(p["r"], p["rp"], p["V"], p["Vp"])
    a = anchor(data, np.eye(3))
    l = rng.normal(size=3)
    q = np.r_[q0, np.sqrt(1.0 - q0 * q0) * l / np.linalg.norm(l)]
    R = quat_to_matrix(q)
    A = q[0] * np.eye(3) - skew(q[1:])
    np.testing.assert_allclose(residual(a, q), A @ (data.rp - R @ data.r), atol=1e-12)
    assert _J_of_q(a, q) == pytest.approx(cost(data, R), rel=1e3 * np.finfo(float).eps / q0**2)


def test_analytic_gradient_eq32_matches_numerical_gradient():
    """grad J = M q - L q (eq. 32) with J(q) = (1/2) sum (X q)^T V(q)^-1 (X q)
    as a function on R^4 (V is quadratic in q); central differences with step
    1e-6 have truncation error ~1e-12 |J'''| and round-off ~eps J / h ~ 1e-9 J."""
    rng = np.random.default_rng(6)
    p = make_problem(rng)
    data = validate_pairs(p["r"], p["rp"], p["V"], p["Vp"])
    a = anchor(data, gr.svd_rotation(p["r"], p["rp"]).R)
    for _ in range(3):
        q = np.array([1.0, *rng.normal(scale=0.05, size=3)])
        q /= np.linalg.norm(q)
        W = weights(a, q)
        pvec = la.matvec(W, residual(a, q))
        grad = moment(a, W) @ q - _fns._L_matrix(a, W, pvec) @ q
        h = 1e-6
        num = np.array([(_J_of_q(a, q + h * e) - _J_of_q(a, q - h * e)) / (2 * h) for e in np.eye(4)])
        np.testing.assert_allclose(grad, num, rtol=1e-6, atol=1e-6 * np.abs(num).max())
        # J is homogeneous of degree 0 in q, so its gradient is orthogonal to q
        assert abs(grad @ q) < 1e-9 * np.abs(grad).max()


def test_left_gradient_of_rotation_form_matches_numerical():
    from gtsam_rotfit.estimators.cost import cost, cost_terms, gradient_left
    from gtsam_rotfit.core.rotation import expmap

    rng = np.random.default_rng(7)
    p = make_problem(rng)
    data = validate_pairs(p["r"], p["rp"], p["V"], p["Vp"])
    R = random_rotation(rng)
    g = gradient_left(cost_terms(data, R))
    h = 1e-6
    num = np.array([(cost(data, expmap(h * e) @ R) - cost(data, expmap(-h * e) @ R)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(g, num, rtol=1e-7)


def test_renormalization_is_within_its_expected_accuracy_of_fns():
    """Renormalization is not exactly ML: its difference from FNS is of higher
    order in the noise. Over several draws it must stay far below the
    estimation error itself (the KCR RMS angle)."""
    rng = np.random.default_rng(8)
    diffs, errors = [], []
    for _ in range(20):
        p = make_problem(rng)
        f = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
        rn = gr.renormalization(p["r"], p["rp"], p["V"], p["Vp"])
        assert rn.converged
        diffs.append(angle_between(f.R, rn.R))
        errors.append(gr.kcr_bound(p["X"], p["Xp"], p["V"], p["Vp"], p["R"]).rms_angle)
        assert rn.cost >= f.cost * (1 - 1e-12)  # FNS is the minimum of J
    assert np.sqrt(np.mean(np.square(diffs))) < 0.1 * np.mean(errors)


def test_ill_conditioned_covariances_unweighted_start_is_guarded():
    """Covariance condition numbers 1e8, start from eq. (34): plain FNS
    increases J from this start; the guard must still deliver the optimum."""
    rng = np.random.default_rng(0)
    n = 20
    R = random_rotation(rng)
    X = rng.uniform(-1, 1, (n, 3))

    def cov():
        Q = np.array([random_rotation(rng) for _ in range(n)])
        ev = np.exp(rng.uniform(np.log(1e-8), 0, (n, 3)))
        ev[:, 0], ev[:, 2] = 1e-8, 1.0
        return np.einsum("nij,nj,nkj->nik", Q, 1e-2 * ev, Q)

    V, Vp = cov(), cov()
    from helpers import sample

    r, rp = X + sample(rng, V), X @ R.T + sample(rng, Vp)
    data = validate_pairs(r, rp, V, Vp)
    # plain FNS from eq. (34) breaks the "J must not grow" rule here
    out = _fns.fns_iterations(data, unweighted_start(data), 1e-10, 100)
    assert out.status == "cost increased"
    a = gr.fns(r, rp, V, Vp, initial="unweighted")
    b = gr.fns(r, rp, V, Vp)
    assert a.converged and b.converged
    assert "safeguard" in a.message
    R_ml, J_ml = ml_reference(r, rp, V, Vp, b.R)
    assert a.cost == pytest.approx(J_ml, rel=1e-9)
    assert b.cost == pytest.approx(J_ml, rel=1e-9)
    # the condition number 1e8 costs ~4 digits of the 1e-9 level above
    assert angle_between(a.R, R_ml) < 1e-7 and angle_between(b.R, R_ml) < 1e-7


def test_non_convergence_is_reported_with_a_warning():
    rng = np.random.default_rng(9)
    p = make_problem(rng, lateral=0.05)
    with pytest.warns(gr.ConvergenceWarning, match="did not converge"):
        est = gr.fns(p["r"], p["rp"], p["V"], p["Vp"], max_iter=1, tol=1e-15)
    assert not est.converged
    with pytest.warns(gr.ConvergenceWarning):
        est = gr.renormalization(p["r"], p["rp"], p["V"], p["Vp"], max_iter=1)
    assert not est.converged


def test_fns_initial_options():
    rng = np.random.default_rng(13)
    p = make_problem(rng, R=rotation_about([0, 0, 1], 120))
    args = (p["r"], p["rp"], p["V"], p["Vp"])
    ref = gr.fns(*args)
    for init in ["svd", "unweighted", np.eye(3), p["R"], gr.svd_rotation(p["r"], p["rp"]).rot3, [1, 0, 0, 0]]:
        est = gr.fns(*args, initial=init)
        assert est.converged
        assert angle_between(est.R, ref.R) < 1e-9
    with pytest.raises(ValueError, match="Expected `initial`"):
        gr.fns(*args, initial="bogus")
    with pytest.raises(ValueError, match="proper rotation"):
        gr.fns(*args, initial=2 * np.eye(3))


def test_fns_covariance_is_kcr_at_the_estimate():
    rng = np.random.default_rng(14)
    p = make_problem(rng)
    est = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    k = gr.kcr_bound(p["r"], p["rp"], p["V"], p["Vp"], est.R)
    np.testing.assert_allclose(est.covariance, k.covariance, rtol=1e-10)


def test_gross_outliers_fns_still_reaches_the_stationary_point():
    """Non-robust FNS on data with 30% gross outliers: plain FNS breaks the
    'J must not grow' rule, the Newton safeguard must still converge (it once
    crawled linearly with the Fisher Hessian and gave up at 100 iterations)."""
    from gtsam_rotfit.estimators.cost import cost_terms, gradient_left, information_left

    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        p = make_problem(rng, n=100)
        rp = p["rp"].copy()
        k = rng.choice(100, 30, replace=False)
        rp[k] += rng.normal(scale=1.0, size=(30, 3))
        est = gr.fns(p["r"], rp, p["V"], p["Vp"])
        assert est.converged, est.message
        data = validate_pairs(p["r"], rp, p["V"], p["Vp"])
        t = cost_terms(data, est.R)
        step = np.linalg.solve(information_left(t, t.s), gradient_left(t))
        assert np.linalg.norm(step) < 1e-9


def test_renormalization_N_matrix_is_the_noise_expectation():
    """N of eq. (55) must equal E[dX^T W dX] for fixed W (dX the noise part of
    X_a, eq. 16). With zero true points X_a = dX, so the Monte Carlo mean of
    M (eq. 19) estimates N; each entry is compared within 5 standard errors
    of that mean. This fixes the sign of the n-vector (the
    paper prints the opposite one; docs/derivations.md, section 5)."""
    from gtsam_rotfit.estimators.renormalization import _N_matrix
    from helpers import sample

    rng = np.random.default_rng(30)
    p = make_problem(rng, n=5, noise=False, R=np.eye(3))
    W = la.to_sym6(np.linalg.inv(p["V"] + p["Vp"] + 1e-5 * np.eye(3)))
    N = _N_matrix(anchor(validate_pairs(p["X"], p["Xp"], p["V"], p["Vp"]), np.eye(3)), W)
    trials = 4000
    Ms = np.array([
        moment(anchor(validate_pairs(sample(rng, p["V"]), sample(rng, p["Vp"]), p["V"], p["Vp"],
                                     check_geometry=False), np.eye(3)), W)
        for _ in range(trials)
    ])
    se = Ms.std(axis=0) / np.sqrt(trials)
    assert np.all(np.abs(Ms.mean(axis=0) - N) < 5 * se)
    # the n-vector is resolved: its entries are well outside their error bars
    assert np.all(np.abs(N[0, 1:]) > 5 * se[0, 1:])


def test_cost_summary_over_blocks_equals_the_independent_sums():
    """cost.cost_summary sums J, the left gradient and the left Fisher
    information over blocks of cost._BLOCK pairs: over three blocks they must
    equal the independent einsum sums (tests/helpers/hard_problems.py:
    J by np.linalg.solve; F = sum [m]x^T W [m]x, m = (r' + R r) / 2; the
    gradient by central differences of the independent J, step h = 1e-6,
    truncation ~h^2 |J'''| ~ 1e-12 J and cancellation ~eps J / h ~ 1e-10 J).
    Summation order differs, so J and F agree to ~N eps relative; and a
    pair whose V0' + R V0 R^T is singular in the last block is named by
    its index among all pairs."""
    from gtsam_rotfit.core.rotation import expmap
    from gtsam_rotfit.estimators.cost import _BLOCK, SingularCovarianceError, cost, cost_summary
    from gtsam_rotfit.core import linalg as la
    from gtsam_rotfit.core.validation import PairData
    from helpers import cost_independent, summed_covariance

    rng = np.random.default_rng(12)
    n = 2 * _BLOCK + 777
    p = make_problem(rng, n=n)
    r, rp, V, Vp = p["r"], p["rp"], p["V"], p["Vp"]
    data = validate_pairs(r, rp, V, Vp)
    R = random_rotation(rng)
    s = cost_summary(data, R)
    J = cost_independent(r, rp, V, Vp, R)
    tol = 100 * n * np.finfo(float).eps
    assert abs(s.J - J) <= tol * J and abs(cost(data, R) - J) <= tol * J
    W = np.linalg.inv(summed_covariance(V, Vp, R))
    m = 0.5 * (rp + r @ R.T)
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -m[:, 2], m[:, 1], -m[:, 0]
    K -= np.swapaxes(K, 1, 2)
    F = np.einsum("nji,njk,nkl->il", K, W, K)
    np.testing.assert_allclose(s.fisher, F, rtol=tol, atol=tol * np.abs(F).max())
    h = 1e-6
    num = np.array([(cost_independent(r, rp, V, Vp, expmap(h * e) @ R)
                     - cost_independent(r, rp, V, Vp, expmap(-h * e) @ R)) / (2 * h) for e in np.eye(3)])
    # central differences: cancellation ~eps J / h, truncation ~h^2 J (third derivative ~J)
    np.testing.assert_allclose(s.gradient, num, rtol=0, atol=10 * (np.finfo(float).eps * J / h + h**2 * J))
    bad = 2 * _BLOCK + 400
    d = PairData(data.r, data.rp, data.V.copy(), data.Vp.copy())
    # V0 = R^T D R and V0' = D, D singular: V0' + R V0 R^T = 2 D is singular
    D = np.array([1e-6, 1e-6, 0.0, 0.0, 0.0, 0.0])
    d.V[:, bad] = la.apply(la.congruence_matrix(R.T), D[:, None])[:, 0]
    d.Vp[:, bad] = D
    with pytest.raises(SingularCovarianceError, match=f"index {bad}"):
        cost_summary(d, R)
