"""Georeferenced coordinates: data far from the origin.

Pose (``fit_pose``): the problem does not depend on the origin, so the data
offset by o (r + o, r' + o') must give the estimate on the centred data
mapped to the caller's frame, R the same, t = t_0 + o' - R o, and the
covariance in GTSAM's Pose3 tangent (omega, v) mapped by the adjoint of the
translation A_o: C = Ad C_0 Ad^T with Ad = Pose3(I, o).AdjointMap() (GTSAM's
own, independent of the package's formula).

Tolerances (derived, not fitted):

- the offset data are stored with a quantisation of eps/2 |o|_inf per
  coordinate (the ulp of the coordinates), and t is returned with one of
  ~eps |t|; so the offset problem is the centred one with every point moved
  by |delta| <= sqrt(3) eps max(|o|, |o'|, |t|) and each residual
  e_a = r'_a - R r_a - t by <= 3 |delta|. A least-squares estimate moves,
  in the metric of its information H, by at most the whitened size of the
  perturbation: sqrt(dxi^T H dxi) <= sqrt(sum_a |de_a|^2 lambda_max(W_a)).
  Each fit stops within ``STATIONARITY_TOL`` standard deviations of its
  stationary point, so the two estimates differ by at most
  2 STATIONARITY_TOL + 3 |delta| sqrt(sum_a lambda_max(W_a)) in H-norm;
  x10 for the first-order approximations.
- covariances: H = sum A_a^T W_a A_a with A_a = [-R [u_a]x, -R]; moving the
  points by delta changes H relatively by ~2 |delta| / s_min (s_min the
  middle principal RMS extent of the centred points, a lower bound of
  their RMS distance from any axis) and moving the linearization
  point by the difference above changes it by ~its size in standard
  deviations times the relative noise; in whitened terms
  |C - C_0|_ij <= tol sqrt(C_ii C_jj) with tol = 10 (2 |delta| / s_min +
  2 STATIONARITY_TOL), propagated through |Ad|; plus the round-off of the
  product itself, 20 eps (|Ad| |C_0| |Ad|^T).
"""

from __future__ import annotations

import warnings

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gtsam_rotfit as gr
from gtsam_rotfit.core.validation import validate_pairs
from gtsam_rotfit.estimators.roundoff import residual_roundoff_bound
from gtsam_rotfit.factors.fit import STATIONARITY_TOL, pose_from_centred

EPS = np.finfo(float).eps


def _settings(n):
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _fit(f, *args, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = f(*args, **kw)
    cw = [w for w in caught if issubclass(w.category, gr.ConvergenceWarning)]
    assert est.converged == (not cw)
    return est


def _rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return gtsam.Rot3.Quaternion(*q).matrix()


def pose_problem(rng, n, spread, rel_noise, aniso=10.0):
    """A centred cloud of extent ``spread`` (anisotropic in shape), a random
    motion, per-pair anisotropic covariances of size rel_noise * spread."""
    shape = np.diag(rng.uniform(0.3, 1.0, 3)) * spread
    d = rng.uniform(-1, 1, (n, 3)) @ shape
    d -= d.mean(axis=0)
    R = _rotation(rng)
    t = rng.normal(size=3) * spread
    sd = rel_noise * spread * rng.uniform(0.5, 2.0, (n, 1)) * rng.uniform(1.0, aniso, (n, 3)) / aniso
    V = np.einsum("ni,ij->nij", sd**2, np.eye(3))
    Vp = V[::-1].copy()
    noise = rng.normal(size=(n, 3)) * sd + rng.normal(size=(n, 3)) * sd[::-1]
    dp = d @ R.T + t + noise
    return d, dp, V, Vp


def _pose_distance_sd(R1, t1, R2, t2, C):
    """sqrt(xi^T C^-1 xi) for xi = Log(T1^-1 T2) (body frame (omega, v))."""
    T1 = gtsam.Pose3(gtsam.Rot3(R1), t1)
    T2 = gtsam.Pose3(gtsam.Rot3(R2), t2)
    xi = gtsam.Pose3.Logmap(T1.between(T2))
    return float(np.sqrt(xi @ np.linalg.solve(C, xi)))


def _offsets():
    direction = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)
    size = st.one_of(st.just(0.0), st.floats(0.0, 7.0).map(lambda k: 10.0**k))
    return st.tuples(direction, size).map(lambda ds: np.array(ds[0]) / np.linalg.norm(ds[0]) * ds[1])


def check_pose_offset(seed, n, spread, rel_noise, o, o_p):
    rng = np.random.default_rng(seed)
    d, dp, V, Vp = pose_problem(rng, n, spread, rel_noise)
    ref = _fit(gr.fit_pose, d, dp, V, Vp)
    r, rp = d + o, dp + o_p
    est = _fit(gr.fit_pose, r, rp, V, Vp)
    if ref.converged:
        assert est.converged, est.message
    if not est.converged:
        return
    assert est.covariance is not None and ref.covariance is not None
    R0, t0 = ref.R, ref.t + o_p - ref.R @ o
    # perturbation bound (module docstring)
    delta = np.sqrt(3) * EPS * max(np.abs(o).max(), np.abs(o_p).max(), np.abs(t0).max())
    lam_max = np.array([1.0 / np.linalg.eigvalsh(Vp[a] + ref.R @ V[a] @ ref.R.T)[0] for a in range(n)])
    bound = 10 * (2 * STATIONARITY_TOL + 3 * delta * np.sqrt(lam_max.sum()))
    Ad = gtsam.Pose3(gtsam.Rot3(), o).AdjointMap()
    C0 = Ad @ ref.covariance @ Ad.T
    dist = _pose_distance_sd(R0, t0, est.R, est.t, C0)
    assert dist <= bound, (dist, bound)
    np.testing.assert_allclose(est.cost, ref.cost, rtol=1e-9 + 10 * bound, atol=0)
    # covariance: the centred one mapped by GTSAM's adjoint
    # the RMS distance of the points from any axis is at least the middle
    # principal extent (3 points lie in a plane: the smallest one is 0)
    s_min = float(np.sqrt(np.linalg.eigvalsh(d.T @ d / n)[1]))
    tol = 10 * (2 * delta / s_min + 2 * STATIONARITY_TOL)
    s = np.sqrt(np.diag(ref.covariance))
    scale = tol * np.outer(np.abs(Ad) @ s, np.abs(Ad) @ s) + 20 * EPS * (np.abs(Ad) @ np.abs(ref.covariance) @ np.abs(Ad).T)
    err = np.abs(est.covariance - C0)
    assert (err <= scale).all(), (err / scale).max()


@_settings(25)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(5, 30), spread=st.floats(0.0, 4.0).map(lambda k: 10.0**k),
       rel_noise=st.floats(-4.0, -2.0).map(lambda k: 10.0**k), o=_offsets(), o_p=_offsets())
def test_fit_pose_offset_equals_centred_mapped(seed, n, spread, rel_noise, o, o_p):
    check_pose_offset(seed, n, spread, rel_noise, o, o_p)


@pytest.mark.slow
@_settings(400)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 200), spread=st.floats(0.0, 4.0).map(lambda k: 10.0**k),
       rel_noise=st.floats(-5.0, -1.5).map(lambda k: 10.0**k), o=_offsets(), o_p=_offsets())
def test_fit_pose_offset_equals_centred_mapped_slow(seed, n, spread, rel_noise, o, o_p):
    check_pose_offset(seed, n, spread, rel_noise, o, o_p)


@pytest.mark.parametrize("offset", [1e5, 1e6, 1e7])
def test_issue_example_pose_far_from_origin(offset):
    """The issue's case: 50 points within +-10 m, 1-5 cm noise, offset 1e5..1e7 m."""
    rng = np.random.default_rng(14)
    n = 50
    d = rng.uniform(-10, 10, (n, 3))
    R = _rotation(rng)
    sd = rng.uniform(0.01, 0.05, n)
    V = np.einsum("n,ij->nij", sd**2, np.eye(3))
    dp = d @ R.T + np.array([1.0, 2.0, 3.0]) + rng.normal(size=(n, 3)) * sd[:, None] * np.sqrt(2)
    o = offset * np.array([1.0, 0.6, 0.3])
    ref = _fit(gr.fit_pose, d, dp, V, V)
    est = _fit(gr.fit_pose, d + o, dp + o, V, V)
    assert ref.converged and est.converged, est.message
    assert "Indeterminate" not in est.message and "Symbol" not in est.message
    Ad = gtsam.Pose3(gtsam.Rot3(), o).AdjointMap()
    C0 = Ad @ ref.covariance @ Ad.T
    assert _pose_distance_sd(ref.R, ref.t + o - ref.R @ o, est.R, est.t, C0) < 1e-4
    # the 1-sigma of the rotation does not depend on the origin
    np.testing.assert_allclose(est.covariance[:3, :3], ref.covariance[:3, :3], rtol=1e-6)


def test_adjoint_of_the_change_of_origin_against_numerical_derivative():
    """xi = Ad xi_c: d/dxi_c Log(T^-1 A_c' T_c Exp(xi_c) A_c^-1) at 0 equals the
    map used by ``pose_from_centred`` (its covariance of a unit C_c is Ad Ad^T)."""
    rng = np.random.default_rng(3)
    c, cp = rng.normal(size=3) * 1e3, rng.normal(size=3) * 1e3
    Rc = _rotation(rng)
    Tc = gtsam.Pose3(gtsam.Rot3(Rc), rng.normal(size=3))
    Ac, Acp = gtsam.Pose3(gtsam.Rot3(), c), gtsam.Pose3(gtsam.Rot3(), cp)
    R, t, _ = pose_from_centred(Rc, np.asarray(Tc.translation()), None, c, cp)
    T = gtsam.Pose3(gtsam.Rot3(R), t)
    np.testing.assert_allclose(T.matrix(), (Acp * Tc * Ac.inverse()).matrix(), rtol=0, atol=1e-12 * 1e3)

    def f(xi_c):
        return gtsam.Pose3.Logmap(T.between(Acp * Tc.retract(xi_c) * Ac.inverse()))

    D = numericalDerivative11(f, np.zeros(6), delta=1e-6)
    _, _, AdAdT = pose_from_centred(Rc, np.asarray(Tc.translation()), np.eye(6), c, cp)
    # Ad has entries ~|c| = 1e3; central differences with h = 1e-6 are exact
    # for this linear-in-xi_c map up to round-off ~eps |c| / h
    np.testing.assert_allclose(D @ D.T, AdAdT, rtol=1e-6, atol=1e-6 * np.abs(AdAdT).max())
    # and the identity is exact (not only first order) for a finite step
    xi_c = rng.normal(size=6) * 0.3
    np.testing.assert_allclose(f(xi_c), D @ xi_c, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("offset", [1e3, 1e4])
def test_fit_pose_covariance_equals_gtsam_marginals_in_the_callers_frame(offset):
    """Where the caller's frame is still well-conditioned, GTSAM's Marginals
    computed directly there (no centring) equal the mapped covariance."""
    rng = np.random.default_rng(5)
    d, dp, V, Vp = pose_problem(rng, 40, 10.0, 1e-3)
    o = offset * np.array([0.3, -1.0, 0.5])
    r, rp = d + o, dp - 2 * o
    est = _fit(gr.fit_pose, r, rp, V, Vp)
    key = gtsam.symbol("x", 0)
    g = gtsam.NonlinearFactorGraph()
    g.add(gr.PosePointSetFactor(key, r, rp, V, Vp))
    vals = gtsam.Values()
    vals.insert(key, est.pose3)
    C = gtsam.Marginals(g, vals).marginalCovariance(key)
    # the direct Cholesky has relative round-off ~eps cond(H) ~ eps (|o| / spread)^2 * 1e2
    rel = 1e3 * EPS * (offset / 10.0) ** 2 + 1e-8
    L = np.linalg.cholesky(C)
    E = np.linalg.solve(L, np.linalg.solve(L, (est.covariance - C).T).T)
    assert np.abs(E).max() < rel


def test_fit_pose_covariance_far_from_origin_matches_monte_carlo():
    """Offset 1e6 m: the reported (mapped) covariance predicts the spread of
    the estimates: mean of xi^T C^-1 xi over K trials is 6 (chi-square(6)) to
    first order in the noise; its standard error is sqrt(12 / K), 4.5 of them
    allowed, + 3% for the second-order noise terms at 1e-3 relative noise."""
    rng = np.random.default_rng(11)
    n, K = 12, 150
    d = rng.uniform(-5, 5, (n, 3))
    R = _rotation(rng)
    t = np.array([3.0, -1.0, 2.0])
    sd = 5e-3 * rng.uniform(0.5, 2.0, (n, 3))
    V = np.einsum("ni,ij->nij", sd**2, np.eye(3))
    o = np.array([4e6, 5e6, 1e5])
    r_true = d + o
    T_true = gtsam.Pose3(gtsam.Rot3(R), t + o - R @ o)
    m = []
    for _ in range(K):
        r = r_true + rng.normal(size=(n, 3)) * sd
        # r'_true = R r_true + t_true = R d + t + o
        rp = (d @ R.T + t + o) + rng.normal(size=(n, 3)) * sd
        est = _fit(gr.fit_pose, r, rp, V, V)
        assert est.converged
        xi = gtsam.Pose3.Logmap(T_true.between(est.pose3))
        m.append(xi @ np.linalg.solve(est.covariance, xi))
    assert abs(np.mean(m) - 6.0) < 4.5 * np.sqrt(12.0 / K) + 0.03 * 6.0, np.mean(m)


# ---------------------------------------------------------------- rotation only
#
# r' = R r about the origin: an offset changes the problem (the rotation about
# the direction of the centroid c is determined |c| / spread times worse than
# about the others), so the reference is an independent solve of the same
# offset problem in a better-conditioned form. With V_a = V'_a = sigma_a^2 I,
# Sigma_a = 2 sigma_a^2 I does not depend on R, and with weights
# w_a = 1 / (4 sigma_a^2) and weighted centroids c, c' (exact identity):
#
#     J(R) = sum_a w_a |(r'_a - c') - R (r_a - c)|^2 + W |c' - R c|^2,
#
# a shape term of curvature ~spread^2 and a centroid term of curvature ~|c|^2,
# minimized by Gauss-Newton with the step from the SVD of the Jacobian
# (never the normal equations, whose condition is (|c| / spread)^2).
#
# Round-off (derived): every residual r'_a - R r_a is computed with an error
# <= 3 eps (|r_a| + |r'_a|) (3-term dot products; the data themselves are
# quantised at eps/2 |r|), i.e. |dz| <= 3 eps sqrt(sum_a (|r_a| + |r'_a|)^2 /
# (2 sigma_a^2)) in whitened units; the stationary point moves by at most
# |dz| in the metric |A dw| and by |dz| / sigma_min(A) in radians.


def rotation_reference(r, rp, sig2, R0, iters=50):
    """(R, A, z) at the optimum: A the Jacobian of the whitened residual in
    the left increment, z the residual."""
    w = 1.0 / (4.0 * sig2)
    W = w.sum()
    c = (w[:, None] * r).sum(axis=0) / W
    cp = (w[:, None] * rp).sum(axis=0) / W
    d, dp = r - c, rp - cp
    sw, sW = np.sqrt(2 * w), np.sqrt(2 * W)
    R = R0

    def system(R):
        Rd, Rc = d @ R.T, R @ c
        z = np.concatenate([(sw[:, None] * (dp - Rd)).ravel(), sW * (cp - Rc)])
        # d(-Exp(x) R y)/dx at 0 = [R y]x
        K = np.zeros((len(d) + 1, 3, 3))
        Y = np.vstack([Rd, Rc])
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -Y[:, 2], Y[:, 1], -Y[:, 0]
        K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = Y[:, 2], -Y[:, 1], Y[:, 0]
        K *= np.concatenate([sw, [sW]])[:, None, None]
        return K.reshape(-1, 3), z

    for _ in range(iters):
        A, z = system(R)
        step = np.linalg.lstsq(A, -z, rcond=None)[0]
        R = gtsam.Rot3.Expmap(step).matrix() @ R
        if np.linalg.norm(A @ step) < 1e-12:
            break
    A, z = system(R)
    return R, A, z


def rotation_problem(rng, n, spread, rel_noise, offset):
    d = rng.uniform(-1, 1, (n, 3)) @ np.diag(rng.uniform(0.3, 1.0, 3)) * spread
    R = _rotation(rng)
    sig = rel_noise * spread * rng.uniform(0.3, 3.0, n)
    r = offset + d
    rp = r @ R.T + rng.normal(size=(n, 3)) * sig[:, None] * np.sqrt(2.0)
    V = np.einsum("n,ij->nij", sig**2, np.eye(3))
    return r, rp, V, sig**2, R


def _left_log(Ra, Rb):
    return gtsam.Rot3.Logmap(gtsam.Rot3(Rb @ Ra.T))


def check_rotation_offset(seed, n, spread, rel_noise, offset):
    rng = np.random.default_rng(seed)
    r, rp, V, sig2, R_true = rotation_problem(rng, n, spread, rel_noise, offset)
    R_ref, A, z = rotation_reference(r, rp, sig2, R_true)
    sv = np.linalg.svd(A, compute_uv=False)
    dz = 3 * EPS * np.sqrt(np.sum((np.linalg.norm(r, axis=1) + np.linalg.norm(rp, axis=1)) ** 2 / (2 * sig2)))
    J_ref = 0.5 * float(z @ z)
    for f in (gr.fns, gr.fit_rotation):
        est = _fit(f, r, rp, V, V)
        assert est.converged, (f.__name__, est.message)
        assert est.covariance is not None
        dw = _left_log(R_ref, est.R)
        if f is gr.fns:
            # FNS's own guarantee: Newton step < 100 tol + 1e-12 rad (tol = 1e-10)
            assert np.linalg.norm(dw) <= 100 * 1e-10 + 1e-12 + 10 * dz / sv[-1] + 4 * EPS, f.__name__
        else:
            tol = max(STATIONARITY_TOL, residual_roundoff_bound(validate_pairs(r, rp, V, V), est.R))
            assert np.linalg.norm(A @ dw) <= 2 * tol + 10 * dz + 4 * EPS * sv[0], f.__name__
        # no worse than the reference: J within the round-off of both and the
        # quadratic change at the measured distance
        assert est.cost <= J_ref + 0.5 * float(np.linalg.norm(A @ dw)) ** 2 + 10 * dz * np.sqrt(2 * J_ref + 1) + 1e-12
        if est.method == "gtsam-lm" and EPS * (sv[0] / sv[-1]) ** 2 < 1e-4:
            # covariance where a dense 3x3 can hold it (condition (sv0 / sv2)^2
            # below 1e-4 / eps): GTSAM's information equals A^T A (Sigma_a does
            # not depend on R), evaluated at points |dw| apart; the dense
            # comparison carries eps cond round-off
            Ub = est.R.T @ np.linalg.svd(A, full_matrices=False)[2].T  # body-frame axes
            C_ref = (Ub / np.linalg.svd(A, compute_uv=False) ** 2) @ Ub.T
            L = np.linalg.cholesky(C_ref)
            E = np.linalg.solve(L, np.linalg.solve(L, (est.covariance - C_ref).T).T)
            assert np.abs(E).max() <= 1e-6 + 100 * EPS * (sv[0] / sv[-1]) ** 2, np.abs(E).max()


def _rotation_offsets(max_exp):
    direction = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)
    size = st.one_of(st.just(0.0), st.floats(0.0, max_exp).map(lambda k: 10.0**k))
    return st.tuples(direction, size).map(lambda ds: np.array(ds[0]) / np.linalg.norm(ds[0]) * ds[1])


@_settings(20)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(5, 40), spread=st.floats(0.0, 4.0).map(lambda k: 10.0**k),
       rel_noise=st.floats(-4.0, -2.0).map(lambda k: 10.0**k), offset=_rotation_offsets(8.0))
def test_rotation_far_from_origin_equals_independent_solve(seed, n, spread, rel_noise, offset):
    check_rotation_offset(seed, n, spread, rel_noise, offset)


@pytest.mark.slow
@_settings(300)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 200), spread=st.floats(0.0, 4.0).map(lambda k: 10.0**k),
       rel_noise=st.floats(-5.0, -1.5).map(lambda k: 10.0**k), offset=_rotation_offsets(8.0))
def test_rotation_far_from_origin_equals_independent_solve_slow(seed, n, spread, rel_noise, offset):
    check_rotation_offset(seed, n, spread, rel_noise, offset)


def _issue_rotation_case():
    rng = np.random.default_rng(0)
    r = 1e8 * np.ones((50, 3)) + rng.uniform(-1, 1, (50, 3))
    return r, r.copy(), np.eye(3) * 1e-4


@pytest.mark.parametrize("solver", ["fns", "fit_rotation"])
def test_issue_example_rotation_at_1e8(solver):
    """The issue's case: 50 points at 1e8 (1, 1, 1) +- 1 with r' = r exactly.
    Before: 35 degrees, J = 3.6e4 (J(I) = 0), 'pair covariances spanning more
    than ~1e14?'. J at the answer is round-off: residuals carry
    3 eps |r| ~ 1.2e-7 (sd 1e-2), 2J <= N (1.2e-7 / 1e-2)^2 ~ 1e-8."""
    r, rp, V = _issue_rotation_case()
    est = _fit(getattr(gr, solver), r, rp, V, V)
    assert est.converged, est.message
    assert est.cost < 1e-8
    # the weak axis: the data's quantisation, eps/2 1.7e8 / 1 (spread) ~ 2e-8 rad
    assert est.angle < 1e-7
    assert "spanning" not in est.message
    assert "the points lie within" in est.message and "from the origin" in est.message
    assert "[0.57735 0.57735 0.57735]" in est.message.replace("-", "")


def test_newton_safeguard_recovers_from_the_blind_svd_start():
    """From the plain SVD start (42 degrees off about the centroid's axis: the
    SVD of sum r' r^T cannot see it), the safeguard reaches R = I."""
    from gtsam_rotfit.estimators.svd import svd_rotation_matrix as _svd_R

    r, rp, V = _issue_rotation_case()
    R0 = _svd_R(r.T, rp.T)
    assert np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R0)))) > 10
    est = _fit(gr.fns, r, rp, V, V, initial=R0)
    assert est.converged, est.message
    assert est.cost < 1e-8 and est.angle < 1e-7
    assert "safeguard" in est.message


@pytest.mark.parametrize("offset", [1e6, 1e8])
def test_rotation_far_from_origin_anisotropic_covariances(offset):
    """Anisotropic, randomly oriented covariances (condition 100), where the
    exact split of the reference does not apply: both solvers converge,
    agree in J to its round-off, and J is not above J at the true rotation
    (the ML minimum cannot be)."""
    from gtsam_rotfit.estimators.cost import cost
    from gtsam_rotfit.core.validation import validate_pairs

    rng = np.random.default_rng(int(offset) % 1000 + 7)
    n = 40
    d = rng.uniform(-5, 5, (n, 3))
    R = _rotation(rng)
    o = offset * np.array([0.2, -0.7, 0.68])
    Q = np.stack([_rotation(rng) for _ in range(2 * n)])
    D = np.diag([1e-4, 1e-3, 1e-2]) ** 2
    V, Vp = Q[:n] @ D @ Q[:n].transpose(0, 2, 1), Q[n:] @ D @ Q[n:].transpose(0, 2, 1)
    r_true = o + d
    noise_r = np.einsum("nij,nj->ni", np.linalg.cholesky(V), rng.normal(size=(n, 3)))
    noise_p = np.einsum("nij,nj->ni", np.linalg.cholesky(Vp), rng.normal(size=(n, 3)))
    r, rp = r_true + noise_r, r_true @ R.T + noise_p
    a = _fit(gr.fns, r, rp, V, Vp)
    b = _fit(gr.fit_rotation, r, rp, V, Vp)
    assert a.converged and b.converged, (a.message, b.message)
    J_true = cost(validate_pairs(r, rp, V, Vp), R)
    # J's round-off: |z| |dz| with |dz| <= 3 eps sqrt(sum (|r| + |r'|)^2 / lambda_min)
    dz = 3 * EPS * np.sqrt(np.sum((np.linalg.norm(r, axis=1) + np.linalg.norm(rp, axis=1)) ** 2 / (2 * 1e-8)))
    slack = 10 * dz * np.sqrt(2 * J_true) + 1e-12
    assert a.cost <= J_true + slack and b.cost <= J_true + slack
    assert abs(a.cost - b.cost) <= slack
    if offset >= 1e8:
        assert "from the origin" in a.message and "from the origin" in b.message


def _fns_case(seed, n, spread, rel_noise, offset):
    """fns on rotation_problem's data with the independent solve: (est,
    distance to the reference (rad), dz, smallest singular value of the
    whitened Jacobian, reference residual z); dz is check_rotation_offset's
    bound of the whitened residuals' round-off."""
    rng = np.random.default_rng(seed)
    r, rp, V, sig2, R_true = rotation_problem(rng, n, spread, rel_noise, offset)
    R_ref, A, z = rotation_reference(r, rp, sig2, R_true)
    est = _fit(gr.fns, r, rp, V, V)
    dz = 3 * EPS * np.sqrt(np.sum((np.linalg.norm(r, axis=1) + np.linalg.norm(rp, axis=1)) ** 2 / (2 * sig2)))
    sv_min = np.linalg.svd(A, compute_uv=False)[-1]
    return est, float(np.linalg.norm(_left_log(R_ref, est.R))), dz, sv_min, z


def test_fns_newton_stops_at_the_round_off_floor_far_from_the_origin():
    """The slow suite's example: N = 3 within 1 of (0, 1e8, 0), 1%
    noise. The rotation about the centroid's direction has sd ~1e-2 rad, and
    its step's round-off (~eps |r| / sigma ~ 1e-6 sd, ~1e-8 rad) is far above
    FNS's tol of 1e-10 rad: before, Newton ran its 100 iterations and reported
    converged=False at J 5e-7 above the reference's. Now it stops at the
    floor of these data (estimators.roundoff.step_floor), says so, and is as
    close to the independent solve as the test above allows."""
    est, dist, dz, sv_min, z = _fns_case(0, 3, 1.0, 0.01, np.array([0.0, 1e8, 0.0]))
    assert est.converged, est.message
    assert "at the round-off floor" in est.message
    assert dist <= 10 * dz / sv_min
    assert est.cost <= 0.5 * float(z @ z) + 10 * dz * np.sqrt(float(z @ z) + 1)


def test_fns_newton_differences_above_the_rounding_of_r():
    """The slow suite's second example: N = 92 within 1 of
    (0, 3.16e7, 0), noise 3.2e-4. The best determined axes have a standard
    deviation of ~1e-12 rad, so the Hessian's difference step of 1e-4 sd was
    1e-16 rad, below the rounding of R: the differenced Hessian was noise and
    Newton's steps stayed at 0.02 sd until its line search gave up
    (converged=False). The step is now at least 1e3 times that noise
    (newton._preconditioned_step); FNS converges to the independent solve."""
    est, dist, dz, sv_min, _ = _fns_case(90, 92, 1.0, 10**-3.5, np.array([0.0, 31622776.60168379, 0.0]))
    assert est.converged, est.message
    assert dist <= 100 * 1e-10 + 1e-12 + 10 * dz / sv_min + 4 * EPS


def test_fns_newton_trusts_steps_that_j_cannot_judge():
    """The slow suite's example under Haswell's kernel: N = 170
    within 1 of a point 2.9e5 from the origin, noise 1e-5. Newton's steps of
    1e-3 sd (predicted decrease of J 5e-7) sat just above the floor, J's
    round-off (2e-3) made the line search halve them at random, and they
    never shrank: converged=False; the second start, which converged, was
    then refused for a J 6e-5 higher (inside J's round-off). Now such steps
    are taken in full, and a converged second start is kept within J's
    round-off of a non-converged first."""
    offset = np.array([-182929.06935469198, 45388.87409624068, 220895.4799754771])
    est, dist, dz, sv_min, _ = _fns_case(783780, 170, 1.0, 1e-5, offset)
    assert est.converged, est.message
    assert dist <= 100 * 1e-10 + 1e-12 + 10 * dz / sv_min + 4 * EPS
