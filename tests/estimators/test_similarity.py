"""The similarity estimators (Umeyama with scale, exact ML) and the KCR bound.

Tolerances:

* agreement with the independent ML solve (scipy MINPACK over all 3N + 7
  unknowns, finished by Gauss-Newton steps, see
  ``helpers.similarity_reference``): the issue's 1e-8 (relative in
  s, rad in R); measured 1e-14 .. 2e-11, the round-off of J's gradient over
  its curvature for these O(1)-conditioned problems;
* noise-free recovery: 1e-12, a few hundred ulps of the O(1) normalized
  problem (Earth-centred: relative to the coordinates, whose ulp is the
  data's own precision);
* Monte Carlo: from the number of trials M (the RMS of M draws of a
  chi-square(k)/k variable has relative standard error <= 1/sqrt(2M)).
"""

from __future__ import annotations

import math
import warnings

import gtsam
import numpy as np
import pytest

import gtsam_rotfit as gr

from helpers import angle_between, rotation_about, sample
from helpers import geodetic_network, make_similarity, similarity_reference

AGREE = 1e-8


def _agree(est, R, s):
    assert abs(est.s / s - 1.0) < AGREE, f"relative scale difference {abs(est.s / s - 1):.3g}"
    assert angle_between(np.asarray(est.R), R) < AGREE, f"rotation difference {angle_between(np.asarray(est.R), R):.3g} rad"


def _reference(d):
    u = gr.umeyama_similarity(d["r"], d["rp"])
    return similarity_reference(d["r"], d["rp"], d["V"], d["Vp"], u.R, u.s, u.t)


# ----------------------------------------------------------- Umeyama
def test_umeyama_equals_gtsam_align():
    rng = np.random.default_rng(0)
    d = make_similarity(rng, n=25, s=0.37)
    est = gr.umeyama_similarity(d["r"], d["rp"])
    S = gtsam.Similarity3.Align([(d["rp"][i], d["r"][i]) for i in range(25)])  # aSb with a = S b
    # both are the same closed form; round-off of O(1) data
    assert abs(est.s - S.scale()) < 1e-12
    assert np.abs(np.asarray(est.R) - S.rotation().matrix()).max() < 1e-12
    assert np.abs(np.asarray(est.t) - S.scale() * S.translation()).max() < 1e-12
    assert est.similarity3.equals(S, 1e-12)
    assert est.iterations == 0 and est.converged and est.covariance is None


def test_umeyama_cost_with_covariances_is_the_ml_cost_at_its_estimate():
    rng = np.random.default_rng(1)
    d = make_similarity(rng, n=12)
    u = gr.umeyama_similarity(d["r"], d["rp"], d["V"], d["Vp"])
    e = d["rp"] - u.s * d["r"] @ np.asarray(u.R).T - u.t
    Sig = d["Vp"] + u.s**2 * np.einsum("ij,njk,lk->nil", u.R, d["V"], u.R)
    J = 0.5 * np.einsum("ni,ni->", e, np.linalg.solve(Sig, e[..., None])[..., 0])
    assert u.cost == pytest.approx(J, rel=1e-10)
    with pytest.raises(ValueError, match="Expected both"):
        gr.umeyama_similarity(d["r"], d["rp"], d["V"])


# ------------------------------------------------ independent ML solve
CASES = [(0.0, 1.0), (37.0, 1e-3), (90.0, 1e3), (150.0, 1.0), (179.99, 1e-3), (180.0, 1e3)]


@pytest.mark.parametrize("angle,scale", CASES)
def test_ml_equals_independent_solve_over_all_points(angle, scale):
    rng = np.random.default_rng(int(angle * 100) + int(math.log10(scale)) + 10)
    d = make_similarity(rng, n=15, R=rotation_about([1.0, 2.0, -1.0], angle), s=scale, t=np.array([1.0, -2.0, 3.0]) * scale)
    est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    R, s, t, J = _reference(d)
    assert est.converged, est.message
    _agree(est, R, s)
    assert est.cost == pytest.approx(J, rel=1e-10)  # J is flat at the optimum: both round-off level
    assert np.abs(np.asarray(est.t) - t).max() < AGREE * scale * 10  # t ~ 10 s in these data


def test_ml_equals_independent_solve_earth_centred_mm_covariances():
    d = geodetic_network(np.random.default_rng(3), n=12)
    est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    R, s, t, J = _reference(d)
    assert est.converged, est.message
    _agree(est, R, s)
    # the reference's residuals are differences of ~6.4e6 m terms: each carries
    # ~eps 6.4e6 m = 7e-10 m of round-off, 2e-7 of its ~3 mm sigma, so its J
    # is good to ~1e-6 relative; the same holds for t (0.5 m sd) to ~1e-5 m
    assert est.cost == pytest.approx(J, rel=1e-6)
    assert np.abs(np.asarray(est.t) - t).max() < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_ml_equals_independent_solve_sweep(seed):
    rng = np.random.default_rng(100 + seed)
    worst = 0.0
    for angle in (0.0, 1e-6, 10.0, 45.0, 90.0, 135.0, 170.0, 179.9, 180.0):
        for scale in (1e-3, 1e-1, 1.0, 10.0, 1e3):
            axis = rng.normal(size=3)
            d = make_similarity(rng, n=int(rng.integers(6, 30)), R=rotation_about(axis, angle), s=scale,
                                t=rng.normal(size=3) * scale)
            est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
            R, s, _, _ = _reference(d)
            _agree(est, R, s)
            worst = max(worst, angle_between(np.asarray(est.R), R), abs(est.s / s - 1))
    worst_geo = 0.0
    for _ in range(3):
        d = geodetic_network(rng, n=int(rng.integers(5, 30)))
        est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
        R, s, _, _ = _reference(d)
        _agree(est, R, s)
        worst_geo = max(worst_geo, angle_between(np.asarray(est.R), R), abs(est.s / s - 1))
    print(f"\nworst difference from the independent solve: {worst:.2g} (sweep), {worst_geo:.2g} (Earth-centred)")


# --------------------------------------------------------- noise-free
@pytest.mark.parametrize("angle", [0.0, 90.0, 180.0])
def test_noise_free_recovery_from_a_far_start(angle):
    rng = np.random.default_rng(5)
    R = rotation_about([0.3, -1.0, 0.4], angle)
    d = make_similarity(rng, n=10, R=R, s=4.0, noise=False)
    start = gtsam.Similarity3(gtsam.Rot3(R @ rotation_about([1, 0, 0], 40.0)), np.zeros(3), 1.5)
    est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"], initial=start)
    assert est.converged, est.message
    assert angle_between(np.asarray(est.R), R) < 1e-12
    assert abs(est.s / 4.0 - 1) < 1e-12
    assert np.abs(np.asarray(est.t) - d["t"]).max() < 1e-12 * 4.0 * 10
    assert est.cost < 1e-20


def test_noise_free_recovery_earth_centred():
    d = geodetic_network(np.random.default_rng(6), n=8, noise=False)
    est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"], initial=np.eye(4))
    assert est.converged, est.message
    # the data are exact to one ulp of 6.4e6 m (9e-10 m) over a 1e5 m network: 1e-14
    assert angle_between(np.asarray(est.R), d["R"]) < 1e-12
    assert abs(est.s / d["s"] - 1) < 1e-12
    assert np.abs(np.asarray(est.t) - d["t"]).max() < 1e-12 * 6.4e6


# -------------------------------------------------------- Monte Carlo
def _errors(est, d):
    S = gtsam.Similarity3(gtsam.Rot3(d["R"]), d["t"] / d["s"], d["s"])
    return S.localCoordinates(est.similarity3)


def _monte_carlo(rng, trials, base):
    E_ml, E_um, maha = [], [], []
    for _ in range(trials):
        r = base["X"] + sample(rng, base["V"])
        rp = base["Xp"] + sample(rng, base["Vp"])
        est = gr.similarity_ml(r, rp, base["V"], base["Vp"])
        assert est.converged
        um = gr.umeyama_similarity(r, rp)
        xi = _errors(est, base)
        E_ml.append(xi)
        E_um.append(_errors(um, base))
        maha.append(xi @ np.linalg.solve(est.covariance, xi))
    return np.array(E_ml), np.array(E_um), np.array(maha)


@pytest.mark.parametrize("trials", [400])
def test_monte_carlo_ml_at_the_kcr_bound_umeyama_above(trials):
    rng = np.random.default_rng(7)
    # ray-like covariances 6x longer in depth, each point's precision varying
    # 10x (inhomogeneous): measured Umeyama / KCR ~2.9 (R) and ~2.2 (s)
    d = make_similarity(rng, n=20, s=2.5, lateral=0.001, depth_ratio=6.0, noise=False, spread=10.0)
    bound = gr.similarity_kcr_bound(d["X"], d["Xp"], d["V"], d["Vp"], d["R"], d["s"], d["t"])
    E, Eu, maha = _monte_carlo(rng, trials, d)
    rms_R = math.sqrt(np.mean(np.sum(E[:, :3] ** 2, axis=1)))
    rms_s = math.sqrt(np.mean(E[:, 6] ** 2))
    # the RMS of M chi-square(k)/k draws has relative standard error <= 1/sqrt(2M)
    # (k = 1 is the worst case); 4 standard errors, plus the O(sigma^2 / L^2)
    # second-order effects, 1e-4 here
    tol = 4.0 / math.sqrt(2 * trials)
    assert abs(rms_R / bound.rms_angle - 1) < tol, (rms_R, bound.rms_angle)
    assert abs(rms_s / bound.rms_log_scale - 1) < tol, (rms_s, bound.rms_log_scale)
    rms_R_um = math.sqrt(np.mean(np.sum(Eu[:, :3] ** 2, axis=1)))
    rms_s_um = math.sqrt(np.mean(Eu[:, 6] ** 2))
    print(f"\nML/KCR: R {rms_R / bound.rms_angle:.3f}, s {rms_s / bound.rms_log_scale:.3f}; Umeyama/KCR: "
          f"R {rms_R_um / bound.rms_angle:.3f}, s {rms_s_um / bound.rms_log_scale:.3f}; mean Mahalanobis "
          f"{maha.mean():.3f} (7 +- {math.sqrt(14 / trials):.3f})")
    assert rms_R_um > 1.5 * bound.rms_angle and rms_s_um > 1.5 * bound.rms_log_scale, (rms_R_um, rms_s_um)
    # predicted covariance (at each estimate) = Monte Carlo: the mean of
    # xi^T C^-1 xi is 7 with standard error sqrt(14 / M)
    assert abs(maha.mean() - 7.0) < 4.0 * math.sqrt(14.0 / trials)
    # and the Monte Carlo covariance whitened by the bound has eigenvalues in
    # the Marchenko-Pastur range (1 +- sqrt(7/M))^2, widened by half
    C = bound.covariance
    Lc = np.linalg.cholesky(np.linalg.inv(C))
    Cmc = E.T @ E / trials
    ev = np.linalg.eigvalsh(Lc.T @ Cmc @ Lc)
    q = 1.5 * math.sqrt(7 / trials)
    print(f"whitened MC covariance eigenvalues {np.array2string(ev, precision=3)}")
    assert (1 - q) ** 2 < ev.min() and ev.max() < (1 + q) ** 2, ev


def test_kcr_bound_at_an_estimate_is_its_covariance():
    rng = np.random.default_rng(8)
    d = make_similarity(rng, n=15)
    est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    b = gr.similarity_kcr_bound(d["r"], d["rp"], d["V"], d["Vp"], est.R, est.s, est.t)
    np.testing.assert_allclose(b.covariance, est.covariance, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(b.translation_covariance, est.translation_covariance, rtol=1e-9, atol=1e-15)


# -------------------------------------------------------- degenerate
def test_coincident_points_raise_scale_and_rotation_unobservable():
    rng = np.random.default_rng(9)
    r = np.tile([[1.0, 2.0, 3.0]], (6, 1))
    rp = rng.normal(size=(6, 3))
    with pytest.raises(gr.DegenerateGeometryError, match="coincide: the scale and the rotation are unobservable"):
        gr.similarity_ml(r, rp, np.eye(3) * 1e-4, np.eye(3) * 1e-4)
    with pytest.raises(gr.DegenerateGeometryError, match="`r_prime` coincide"):
        gr.similarity_ml(rp, np.tile([[6.4e6, 1.0, 2.0]], (6, 1)), np.eye(3) * 1e-4, np.eye(3) * 1e-4)
    with pytest.raises(gr.DegenerateGeometryError, match="coincide"):
        gr.umeyama_similarity(r, rp)


def test_collinear_points_raise_rotation_about_the_line_unobservable():
    rng = np.random.default_rng(10)
    u = np.array([1.0, 2.0, 2.0]) / 3.0
    r = 6.4e6 * np.array([0.6, 0.0, 0.8]) + np.outer(rng.normal(size=8) * 1e4, u)  # any line, far from the origin
    rp = rng.normal(size=(8, 3))
    with pytest.raises(gr.DegenerateGeometryError, match="one line.*rotation about that axis is unobservable") as exc:
        gr.similarity_ml(r, rp, np.eye(3) * 1e-6, np.eye(3) * 1e-6)
    assert abs(abs(exc.value.axis @ u) - 1) < 1e-9
    with pytest.raises(gr.DegenerateGeometryError, match="one line"):
        gr.similarity_kcr_bound(rp, r, np.eye(3) * 1e-6, np.eye(3) * 1e-6, np.eye(3), 1.0, np.zeros(3))


# ------------------------------------------------ never s < 0 or NaN
def test_scale_is_positive_and_finite_on_hostile_data():
    rng = np.random.default_rng(11)
    for k in range(20):
        n = int(rng.integers(3, 12))
        r = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-3, 3)
        if k % 2:
            rp = -2.0 * r + rng.normal(size=(n, 3)) * 1e-3  # a reflection: no similarity fits
        else:
            rp = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-3, 3)  # unrelated
        V = np.eye(3) * 10.0 ** rng.uniform(-6, 0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", gr.ConvergenceWarning)
            try:
                est = gr.similarity_ml(r, rp, V, V)
            except gr.RotfitError:
                continue
        assert est.s > 0 and math.isfinite(est.s) and np.isfinite(est.t).all() and np.isfinite(est.R).all()
        assert math.isfinite(est.cost)


# --------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(r=np.zeros((5, 2))), r"Expected `r` to have shape \(N, 3\), got \(5, 2\)"),
        (dict(r_prime=np.zeros((4, 3))), r"Expected `r_prime` to have shape \(5, 3\)"),
        (dict(cov=np.ones((5, 3, 3)) * np.nan), "Expected finite values in `cov`"),
        (dict(cov_prime=-np.eye(3)), "Expected `cov_prime` to hold positive semidefinite"),
        (dict(r=np.zeros((2, 3)), r_prime=np.zeros((2, 3)), cov=np.eye(3), cov_prime=np.eye(3)),
         "Expected at least 3 point pairs, got 2"),
        (dict(tol=0.0), "Expected `tol` > 0, got 0.0"),
        (dict(max_iter=0), "Expected `max_iter` to be a positive integer"),
        (dict(initial="svd"), "Expected `initial` to be None, 'umeyama'"),
        (dict(initial=np.eye(3)), r"Expected `initial` .* got shape \(3, 3\)"),
        (dict(initial=-np.eye(4)), "Expected `initial` with a positive scale"),
    ],
)
def test_bad_input_raises_expected_got(kwargs, match):
    rng = np.random.default_rng(12)
    d = make_similarity(rng, n=5)
    args = dict(r=d["r"], r_prime=d["rp"], cov=d["V"], cov_prime=d["Vp"])
    other = {k: kwargs.pop(k) for k in list(kwargs) if k in ("tol", "max_iter", "initial")}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        gr.similarity_ml(args["r"], args["r_prime"], args["cov"], args["cov_prime"], **other)


def test_kcr_bound_bad_scale():
    d = make_similarity(np.random.default_rng(13), n=6, noise=False)
    with pytest.raises(ValueError, match="Expected `s` to be a finite positive scale, got -1.0"):
        gr.similarity_kcr_bound(d["X"], d["Xp"], d["V"], d["Vp"], d["R"], -1.0, d["t"])


def test_non_convergence_is_reported():
    d = make_similarity(np.random.default_rng(14), n=10)
    with pytest.warns(gr.ConvergenceWarning, match="did not converge"):
        est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"], max_iter=1, initial=np.eye(4))
    assert not est.converged and "did not converge" in est.message


# --------------------------------------------------- result / gtsam
def test_estimate_is_frozen_and_converts_to_similarity3():
    d = make_similarity(np.random.default_rng(15), n=10)
    est = gr.similarity_ml(d["r"], d["rp"], d["V"], d["Vp"])
    with pytest.raises(Exception):
        est.R[0, 0] = 2.0
    with pytest.raises(Exception):
        est.s = 2.0
    S = est.similarity3
    np.testing.assert_allclose(S.transformFrom(d["r"][0]), est.transform(d["r"][0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.matrix[:3, :3], est.s * np.asarray(est.R))
    assert est.q[0] >= 0 and abs(np.linalg.norm(est.q) - 1) < 1e-15
    assert est.covariance.shape == (7, 7)
