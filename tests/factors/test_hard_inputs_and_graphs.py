"""The GTSAM side on hard inputs and inside larger graphs.

- Property tests: ``fit_rotation`` and ``fit_pose`` on the hard inputs of
  ``test_reliability_properties`` converge or say so, return finite values,
  and when converged equal an independent ML solve with all points kept
  (``ml_points``, ``ml_points_pose``). Tolerance: the fits stop when the
  remaining Gauss-Newton step is below ``fit.STATIONARITY_TOL`` = 1e-6
  standard deviations, i.e. |step| <= 1e-6 sqrt(lambda_max(H^-1)) <= 1e-6 x
  the RMS uncertainty; x2 because GTSAM's information differs from the
  reference's by O(noise) (fit.py's note). Where float64 cannot resolve
  1e-6 standard deviations the fits stop at 10 x the RMS round-off of that
  measure (``stationarity_floor``, derived from the covariances' condition
  numbers and the coordinates' size over the noise), which replaces 1e-6.
  + 10 x the RMS motion of the reference's stationary point under round-off
  (``roundoff_floor``, ``roundoff_floor_pose``) + the reference's last step
  + 4 eps (comparing rotation matrices, or ulps of |t|).
- Mixed graphs: the project's factors beside GTSAM's own priors and between
  factors optimize to the optimum of an independent least-squares solve of
  the same residuals (GTSAM factors through their own ``whitenedError``, the
  project's by an independent numpy whitening), with Marginals and ISAM2.
- Serialization, as far as GTSAM allows: Values and GTSAM's factors round-trip;
  a Python CustomFactor cannot (boost serialization has no Python callback),
  which must raise, not crash.
- Misuse: a wrong value type or a missing key reaches the user as a Python
  TypeError / KeyError naming the key and the factor, from every optimizer.
"""

from __future__ import annotations

import pickle
import warnings

import gtsam
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import gtsam_rotfit as gr
from gtsam_rotfit.factors import lm as fit_lm
from gtsam_rotfit.factors.fit import STATIONARITY_TOL

from helpers import (
    EPS,
    angle_between,
    full_covs,
    make_hard_problem,
    ml_points,
    ml_points_pose,
    roundoff_floor,
    roundoff_floor_pose,
    sample,
    stationarity_floor,
    summed_covariance,
)
from tests.estimators.test_hard_inputs import _describe, _settings, hard_problems


def _run(f, *args, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = f(*args, **kw)
    return est, [w for w in caught if issubclass(w.category, gr.ConvergenceWarning)]


def _check_sane(est, cw, dim):
    assert np.isfinite(est.R).all() and np.isfinite(est.cost)
    np.testing.assert_allclose(est.R.T @ est.R, np.eye(3), atol=1e-12)
    assert est.converged == (len(cw) == 0), (est.message, cw)
    if est.converged:
        assert est.covariance is not None and est.covariance.shape == (dim, dim)
        assert np.isfinite(est.covariance).all()


def check_fit_rotation(params):
    _describe(params)
    params = dict(params)
    p = make_hard_problem(np.random.default_rng(params.pop("seed")), **params)
    est, cw = _run(gr.fit_rotation, p["r"], p["rp"], p["V"], p["Vp"])
    _check_sane(est, cw, 3)
    if not est.converged:
        return
    V, Vp = full_covs(p)
    R_ref, J_ref, C, last = ml_points(p["r"], p["rp"], V, Vp, p["R"])
    floor = roundoff_floor(p["r"], p["rp"], V, Vp, R_ref)
    sd = float(np.sqrt(np.trace(C)))
    d = angle_between(est.R, R_ref)
    tol = max(STATIONARITY_TOL, 10 * stationarity_floor(p["r"], p["rp"], V, Vp, R_ref))
    assert d <= 2 * tol * sd + 10 * (floor + last) + 4 * EPS, (d, sd, tol, floor, est.message)


def check_fit_pose(params, describe=True):
    if describe:
        _describe(params)
    params = dict(params)
    rng = np.random.default_rng(params.pop("seed"))
    p = make_hard_problem(rng, **params)
    t = params["scale"] * rng.uniform(-2, 2, 3)
    rp = p["rp"] + t
    est, cw = _run(gr.fit_pose, p["r"], rp, p["V"], p["Vp"])
    _check_sane(est, cw, 6)
    assert np.isfinite(est.t).all()
    if not est.converged:
        return
    V, Vp = full_covs(p)
    R_ref, t_ref, J_ref, C, last = ml_points_pose(p["r"], rp, V, Vp, p["R"], t)
    floor_R, floor_t = roundoff_floor_pose(p["r"], rp, V, Vp, R_ref, t_ref)
    sd_R, sd_t = float(np.sqrt(np.trace(C[:3, :3]))), float(np.sqrt(np.trace(C[3:, 3:])))
    d_R, d_t = angle_between(est.R, R_ref), float(np.linalg.norm(est.t - t_ref))
    tol = max(STATIONARITY_TOL, 10 * stationarity_floor(p["r"], rp, V, Vp, R_ref, t_ref))
    assert d_R <= 2 * tol * sd_R + 10 * (floor_R + last) + 4 * EPS, (d_R, sd_R, tol, floor_R, est.message)
    # translation: the same in its own standard deviation and floor; the
    # reference's last rotation step moves t by up to |last| x |r| (t = c' - R c)
    scale_t = float(np.abs(p["r"]).max())
    bound_t = 2 * tol * sd_t + 10 * (floor_t + last * scale_t) + 4 * EPS * float(np.linalg.norm(t_ref))
    assert d_t <= bound_t, (d_t, bound_t, sd_t, floor_t, est.message)


# fits are slower (GTSAM LM with Python factors): N up to 300 here
_FIT_N = st.one_of(st.integers(3, 10), st.integers(11, 60), st.integers(61, 300))


@_settings(300)
@given(params=hard_problems(n=_FIT_N))
def test_fit_rotation_converges_or_says_so_and_agrees_with_independent_ml(params):
    check_fit_rotation(params)


@_settings(200)
@given(params=hard_problems(n=_FIT_N))
def test_fit_pose_converges_or_says_so_and_agrees_with_independent_ml(params):
    check_fit_pose(params)


@pytest.mark.slow
@_settings(2000)
@given(params=hard_problems(n=_FIT_N))
def test_slow_fit_rotation_many_examples(params):
    check_fit_rotation(params)


@pytest.mark.slow
@_settings(1000)
@given(params=hard_problems(n=_FIT_N))
def test_slow_fit_pose_many_examples(params):
    check_fit_pose(params)


# ------------------------------------------------------------ mixed graphs
def _lm():
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-14)
    p.setAbsoluteErrorTol(0.0)
    p.setMaxIterations(200)
    return p


def _polished_least_squares(residuals, dim):
    """scipy's MINPACK LM from 0, then Gauss-Newton steps with its
    difference Jacobian (LM stops on cost decreases, which J cannot resolve
    below ~sqrt(eps J) standard deviations; the Gauss-Newton step, from the
    gradient, can) until the step stops shrinking."""
    sol = least_squares(residuals, np.zeros(dim), method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    x, prev = sol.x, np.inf
    for _ in range(10):
        fx = residuals(x)
        J = np.column_stack([(residuals(x + h) - residuals(x - h)) / (2 * 1e-7) for h in 1e-7 * np.eye(dim)])
        step = -np.linalg.lstsq(J, fx, rcond=None)[0]
        x = x + step
        size = float(np.linalg.norm(step))
        if size > 0.5 * prev:
            break
        prev = size
    sol.x, sol.fun = x, residuals(x)
    return sol


def _whitened_pairs(e, S):
    """L^-1 e with S = L L^T, per pair (independent of the library)."""
    L = np.linalg.cholesky(S)
    return np.linalg.solve(L, e[..., None])[..., 0].ravel()


def _rot3_scene(seed):
    rng = np.random.default_rng(seed)
    R0 = Rotation.random(random_state=seed).as_matrix()
    R1 = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix() @ R0
    p = make_hard_problem(rng, n=40, rel_noise=3e-3, cond=1e4, layout="stereo")
    r = p["r"]
    rp = p["X"] @ R1.T + (p["rp"] - p["Xp"])  # r' = R1 r + noise (the generator's noise)
    V, Vp = full_covs(p)
    meas0 = Rotation.from_rotvec(rng.normal(scale=0.01, size=3)).as_matrix() @ R0
    meas01 = Rotation.from_rotvec(rng.normal(scale=0.02, size=3)).as_matrix() @ (R0.T @ R1)
    return R0, R1, r, rp, V, Vp, meas0, meas01


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mixed_rot3_graph_equals_independent_least_squares(seed):
    """Prior (GTSAM) on R0, BetweenFactorRot3 (GTSAM) R0 -> R1, the
    project's PointSetFactor on R1 and PointPairFactors on R0 (its points
    mapped back): GTSAM LM reaches the optimum of scipy's least squares on
    the same residuals (polished to the round-off floor). Tolerance: 1e-5
    of the posterior standard deviation: GTSAM's LM stops on a relative cost
    decrease of 1e-14, i.e. within ~sqrt(2e-14 J) ~ 1e-6 standard deviations
    for J ~ 50 (measured 1e-9 .. 2e-6)."""
    R0, R1, r, rp, V, Vp, meas0, meas01 = _rot3_scene(seed)
    k0, k1 = gtsam.symbol("R", 0), gtsam.symbol("R", 1)
    n0, n01 = gtsam.noiseModel.Isotropic.Sigma(3, 0.01), gtsam.noiseModel.Isotropic.Sigma(3, 0.02)
    prior = gtsam.PriorFactorRot3(k0, gtsam.Rot3(meas0), n0)
    between = gtsam.BetweenFactorRot3(k0, k1, gtsam.Rot3(meas01), n01)
    g = gtsam.NonlinearFactorGraph()
    g.add(prior)
    g.add(between)
    g.add(gr.PointSetFactor(k1, r, rp, V, Vp))
    # pairs on R0: r0 = R0 r (exact), r' as before, so r' = (R1 R0^T) r0: not on R0 alone;
    # use r'' = R0 r + noise instead: a second data set on R0
    rng = np.random.default_rng(100 + seed)
    rpp = r @ R0.T + rng.normal(scale=1e-3, size=r.shape)
    Vpp = np.broadcast_to(1e-6 * np.eye(3), V.shape)
    for a in range(0, len(r), 4):
        g.add(gr.PointPairFactor(k0, r[a], rpp[a], V[a], Vpp[a]))
    v = gtsam.Values()
    v.insert(k0, gtsam.Rot3(meas0))
    v.insert(k1, gtsam.Rot3(meas0 @ meas01))
    res = gtsam.LevenbergMarquardtOptimizer(g, v, _lm()).optimize()
    A0, A1 = res.atRot3(k0).matrix(), res.atRot3(k1).matrix()

    idx = np.arange(0, len(r), 4)

    def residuals(x):
        Q0 = Rotation.from_rotvec(x[:3]).as_matrix() @ meas0
        Q1 = Rotation.from_rotvec(x[3:]).as_matrix() @ (meas0 @ meas01)
        vals = gtsam.Values()
        vals.insert(k0, gtsam.Rot3(Q0))
        vals.insert(k1, gtsam.Rot3(Q1))
        z_set = _whitened_pairs(rp - r @ Q1.T, summed_covariance(V, Vp, Q1))
        z_pairs = _whitened_pairs(rpp[idx] - r[idx] @ Q0.T, summed_covariance(V[idx], Vpp[idx], Q0))
        return np.concatenate([prior.whitenedError(vals), between.whitenedError(vals), z_set, z_pairs])

    sol = _polished_least_squares(residuals, 6)
    B0 = Rotation.from_rotvec(sol.x[:3]).as_matrix() @ meas0
    B1 = Rotation.from_rotvec(sol.x[3:]).as_matrix() @ (meas0 @ meas01)
    marg = gtsam.Marginals(g, res)
    sd0 = np.sqrt(np.trace(marg.marginalCovariance(k0)))
    sd1 = np.sqrt(np.trace(marg.marginalCovariance(k1)))
    assert angle_between(A0, B0) < 1e-5 * sd0 and angle_between(A1, B1) < 1e-5 * sd1
    assert g.error(res) == pytest.approx(0.5 * sol.fun @ sol.fun, rel=1e-9)
    # the same graph through ISAM2 (incremental; relinearizing every step, its
    # default threshold of 0.1 rad would freeze the linearization point): same optimum
    ip = gtsam.ISAM2Params()
    ip.setRelinearizeThreshold(0.0)
    ip.relinearizeSkip = 1
    isam = gtsam.ISAM2(ip)
    isam.update(g, v)
    for _ in range(10):
        isam.update()
    est = isam.calculateEstimate()
    assert angle_between(est.atRot3(k1).matrix(), A1) < 1e-3 * sd1


@pytest.mark.parametrize("seed", [0, 1])
def test_mixed_pose3_graph_equals_independent_least_squares(seed):
    """PriorFactorPose3 on x0, BetweenFactorPose3 (odometry) x0 -> x1, the
    project's PointSetBetweenFactor (landmarks seen in both frames): GTSAM
    LM reaches the optimum of scipy's least squares on the same residuals,
    to 1e-5 in the posterior Mahalanobis distance (as above; measured ~1e-6)."""
    rng = np.random.default_rng(seed)
    T0 = gtsam.Pose3(gtsam.Rot3(Rotation.random(random_state=seed).as_matrix()), rng.normal(size=3))
    T01 = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(scale=0.2, size=3)), rng.normal(scale=0.5, size=3))
    T1 = T0.compose(T01)
    n = 30
    L = rng.uniform(-1, 1, (n, 3)) * [1, 0.7, 0.3] + [0, 0, 3]  # landmarks in frame 0
    Lw = np.array([T0.transformFrom(x) for x in L])
    p = make_hard_problem(rng, n=n, rel_noise=3e-3, cond=1e3, layout="stereo")
    V, Vp = full_covs(p)
    ri = np.array([T0.transformTo(x) for x in Lw]) + sample(rng, V)
    rj = np.array([T1.transformTo(x) for x in Lw]) + sample(rng, Vp)
    k0, k1 = gtsam.symbol("x", 0), gtsam.symbol("x", 1)
    prior = gtsam.PriorFactorPose3(k0, T0, gtsam.noiseModel.Isotropic.Sigma(6, 0.01))
    odo = gtsam.BetweenFactorPose3(k0, k1, T01.compose(gtsam.Pose3.Expmap(rng.normal(scale=0.02, size=6))),
                                   gtsam.noiseModel.Isotropic.Sigma(6, 0.05))
    g = gtsam.NonlinearFactorGraph()
    for f in (prior, odo, gr.PointSetBetweenFactor(k0, k1, ri, rj, V, Vp)):
        g.add(f)
    v = gtsam.Values()
    v.insert(k0, T0)
    v.insert(k1, T0.compose(T01))
    res = gtsam.LevenbergMarquardtOptimizer(g, v, _lm()).optimize()

    def poses(x):
        return [gtsam.Pose3(gtsam.Rot3(Rotation.from_rotvec(x[6 * i:6 * i + 3]).as_matrix() @ T.rotation().matrix()),
                            T.translation() + x[6 * i + 3:6 * i + 6]) for i, T in enumerate((T0, T0.compose(T01)))]

    def residuals(x):
        P0, P1 = poses(x)
        vals = gtsam.Values()
        vals.insert(k0, P0)
        vals.insert(k1, P1)
        R0m, R1m = P0.rotation().matrix(), P1.rotation().matrix()
        e = (ri @ R0m.T + P0.translation()) - (rj @ R1m.T + P1.translation())
        S = np.einsum("ij,njk,lk->nil", R0m, V, R0m) + np.einsum("ij,njk,lk->nil", R1m, Vp, R1m)
        return np.concatenate([prior.whitenedError(vals), odo.whitenedError(vals), _whitened_pairs(e, S)])

    sol = _polished_least_squares(residuals, 12)
    B0, B1 = poses(sol.x)
    marg = gtsam.Marginals(g, res)
    for k, B in ((k0, B0), (k1, B1)):
        A = res.atPose3(k)
        C = marg.marginalCovariance(k)  # (omega, v) in the body frame
        d = B.localCoordinates(A)
        # Mahalanobis distance of the difference in the posterior: tiny
        assert float(d @ np.linalg.solve(C, d)) ** 0.5 < 1e-5
    assert g.error(res) == pytest.approx(0.5 * sol.fun @ sol.fun, rel=1e-9)


# ------------------------------------------------------------ serialization
def test_serialization_as_far_as_gtsam_allows():
    R0, R1, r, rp, V, Vp, meas0, meas01 = _rot3_scene(3)
    k0, k1 = gtsam.symbol("R", 0), gtsam.symbol("R", 1)
    prior = gtsam.PriorFactorRot3(k0, gtsam.Rot3(meas0), gtsam.noiseModel.Isotropic.Sigma(3, 0.01))
    between = gtsam.BetweenFactorRot3(k0, k1, gtsam.Rot3(meas01), gtsam.noiseModel.Isotropic.Sigma(3, 0.02))
    ours = gr.PointSetFactor(k1, r, rp, V, Vp)
    v = gtsam.Values()
    v.insert(k0, gtsam.Rot3(meas0))
    v.insert(k1, gtsam.Rot3(meas0 @ meas01))
    g = gtsam.NonlinearFactorGraph()
    for f in (prior, between, ours):
        g.add(f)
    res = gtsam.LevenbergMarquardtOptimizer(g, v, _lm()).optimize()
    # results (Values) round-trip exactly, through GTSAM's serialization and pickle
    for back in (lambda x: (lambda y: (y.deserialize(x.serialize()), y)[1])(gtsam.Values()),
                 lambda x: pickle.loads(pickle.dumps(x))):
        res2 = back(res)
        for k in (k0, k1):
            assert res2.atRot3(k).matrix().tobytes() == res.atRot3(k).matrix().tobytes()
    # GTSAM's own factors round-trip, with the same error
    gg = gtsam.NonlinearFactorGraph()
    gg.add(prior)
    gg.add(between)
    gg2 = gtsam.NonlinearFactorGraph()
    gg2.deserialize(gg.serialize())
    assert gg2.error(res) == gg.error(res)
    # a Python CustomFactor cannot go through boost serialization: an
    # exception, not a crash; pickle takes the graph and the factor
    # (factors/pickling.py: stock factors by GTSAM's serialization, ours by
    # their recipe; tests/factors/test_pickling.py covers every factor)
    with pytest.raises(RuntimeError):
        g.serialize()
    assert pickle.loads(pickle.dumps(g)).error(res) == g.error(res)
    assert pickle.loads(pickle.dumps(ours)).error(res) == ours.error(res)


# -------------------------------------------------------------------- misuse
@pytest.fixture
def mixed():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(6, 3))
    I3 = 1e-4 * np.eye(3)
    k = gtsam.symbol("x", 0)
    g = gtsam.NonlinearFactorGraph()
    g.add(gr.PointSetFactor(k, r, r, I3, I3))  # wants a Rot3 ...
    g.add(gtsam.PriorFactorPose3(k, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))  # ... GTSAM a Pose3
    v = gtsam.Values()
    v.insert(k, gtsam.Pose3())
    return g, v, r, I3


@pytest.mark.parametrize("how", ["LM", "GaussNewton", "Dogleg", "ISAM2", "Marginals", "linearize", "error"])
def test_wrong_value_type_in_a_mixed_graph_is_a_type_error_from_every_entry_point(mixed, how):
    g, v, _, _ = mixed
    run = {
        "LM": lambda: gtsam.LevenbergMarquardtOptimizer(g, v).optimize(),
        "GaussNewton": lambda: gtsam.GaussNewtonOptimizer(g, v).optimize(),
        "Dogleg": lambda: gtsam.DoglegOptimizer(g, v).optimize(),
        "ISAM2": lambda: gtsam.ISAM2().update(g, v),
        "Marginals": lambda: gtsam.Marginals(g, v),
        "linearize": lambda: g.linearize(v),
        "error": lambda: g.error(v),
    }[how]
    with pytest.raises(TypeError, match=r"value at key x0 to be a gtsam\.Rot3 for PointSetFactor"):
        run()


def test_missing_key_and_wrong_key_types(mixed):
    _, _, r, I3 = mixed
    g = gtsam.NonlinearFactorGraph()
    g.add(gr.PointSetFactor(gtsam.symbol("R", 0), r, r, I3, I3))
    with pytest.raises(KeyError, match="Rot3 at key R0 for PointSetFactor"):
        gtsam.LevenbergMarquardtOptimizer(g, gtsam.Values()).optimize()
    # (gtsam.Symbol objects are keys: tests/factors/test_validation.py)
    for bad in ["R0", 1.0, None, True]:
        with pytest.raises(TypeError, match="Expected `key` to be an integer gtsam key"):
            gr.PointSetFactor(bad, r, r, I3, I3)
    with pytest.raises(TypeError, match="Expected `key_j` to be an integer gtsam key"):
        gr.PointSetBetweenFactor(1, "x1", r, r, I3, I3)


# ------------------------------------------- round-off floor of the polish
_FLOOR_POSE = {'n': 196, 'rotation': 'half_turn', 'scale': 1.0, 'rel_noise': 1.8434229924091105e-05, 'cond': 10.0,
               'cov_factor': 1e-06, 'layout': 'box', 'noise_free_side': 'r_prime', 'shared': True, 'spread': 0.0}


def _floor_pose_problem():
    rng = np.random.default_rng(1)
    p = make_hard_problem(rng, **_FLOOR_POSE)
    t = rng.uniform(-2, 2, 3)
    return p, p["rp"] + t, t


def test_polish_stops_at_the_round_off_floor_and_says_so():
    """The issue's example (found on an AVX-512 machine): coordinates ~5e7
    noise standard deviations, so the stationarity measure cannot go below
    ~eps |r| / sigma ~ 1e-7 standard deviations; the polish used to run to its
    cap of 20 steps there. Now it stops at the derived floor, says so, and
    the answer equals the independent solve (as check_fit_pose)."""
    p, rp, t = _floor_pose_problem()
    est, cw = _run(gr.fit_pose, p["r"], rp, p["V"], p["Vp"])
    assert est.converged and not cw
    steps = int(est.message.split(" Gauss-Newton polish steps")[0].rsplit(" ", 1)[-1])
    assert steps < fit_lm._MAX_POLISH, est.message
    check_fit_pose(dict(_FLOOR_POSE, seed=1), describe=False)


def test_stationarity_floor_matches_the_measured_round_off():
    """The floor of fit.roundoff_floor against the round-off it models: at a
    fixed estimate, perturb every coordinate by its own round-off (relative
    eps x uniform(-1, 1), what forming e_a = r'_a - R r_a - t does) and
    measure the stationarity measure sqrt(delta^T H delta) each time. Its RMS
    over 16 draws must agree with the floor's first-order model: at most
    3 x floor (the estimate's own offset from the exact stationary point, of
    the floor's size, adds in quadrature: sqrt(2); 16 draws of a chi-like
    variable with 6 dof estimate the RMS to ~10%; the rest for the model's
    unit constants -- the polish stops at 10 x floor, so an underestimate
    beyond that would stall it), and at least floor / 10 (an overestimate
    would stop the polish early)."""
    from gtsam_rotfit.core.validation import validate_pairs
    from gtsam_rotfit.factors.lm import roundoff_floor, stationarity

    p, rp, t = _floor_pose_problem()
    est, _ = _run(gr.fit_pose, p["r"], rp, p["V"], p["Vp"])
    T = gtsam.Pose3(gtsam.Rot3(est.R), est.t)
    floor, _ = roundoff_floor(validate_pairs(p["r"], rp, p["V"], p["Vp"]), est.R, est.t)
    rng = np.random.default_rng(5)
    vals = gtsam.Values()
    vals.insert(gtsam.symbol("x", 0), T)
    s = []
    for _ in range(16):
        r1 = p["r"] * (1 + EPS * rng.uniform(-1, 1, p["r"].shape))
        rp1 = rp * (1 + EPS * rng.uniform(-1, 1, rp.shape))
        g = gtsam.NonlinearFactorGraph()
        g.add(gr.PosePointSetFactor(gtsam.symbol("x", 0), r1, rp1, p["V"], p["Vp"]))
        s.append(stationarity(g, vals)[0])
    rms = float(np.sqrt(np.mean(np.square(s))))
    assert floor / 10 <= rms <= 3 * floor, (rms, floor)
