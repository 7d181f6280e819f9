"""The KCR bound (eq. 50) and the Monte Carlo claims of the paper.

Monte Carlo tolerances: with n trials, the mean of |dq|^2 (a quadratic form
in a Gaussian with covariance eigenvalues l_i) has standard error
sqrt(2 sum l_i^2 / n); E = sqrt(mean) has half that relative error. The
tests allow 4 standard errors, plus 1% for the O(sigma^2) bias at the small
noise used (lateral 2 mm at 3 m; measured bias ~0.3%).
"""

from __future__ import annotations

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.estimators.quaternion_form import anchor, moment, weights
from gtsam_rotfit.core.rotation import matrix_to_quat
from gtsam_rotfit.core.validation import validate_pairs

from helpers import make_problem, rotation_about, sample


def _dq(q_true, R_hat):
    """eq. (48): dq = P_q q_hat, P_q = I - q q^T (the sign of q_hat does not matter)."""
    q = matrix_to_quat(R_hat)
    return q - (q @ q_true) * q_true


def test_kcr_equals_quaternion_form_pseudo_inverse():
    """sqrt(tr M^-) of eq. (50) computed literally (M of eq. 19 at the true
    values in the original frame, pseudo-inverse) equals the rotation-form
    bound; the 4x4 covariance M^- maps to the Rot3 tangent covariance."""
    rng = np.random.default_rng(0)
    R = rotation_about([1, 2, 3], 70)
    p = make_problem(rng, R=R, noise=False)
    data = validate_pairs(p["X"], p["Xp"], p["V"], p["Vp"])
    a = anchor(data, np.eye(3))
    q = matrix_to_quat(R)
    M = moment(a, weights(a, q))
    np.testing.assert_allclose(M @ q, 0, atol=1e-9 * np.abs(M).max())  # null vector q
    Mp = np.linalg.pinv(M, rcond=1e-10, hermitian=True)
    k = gr.kcr_bound(p["X"], p["Xp"], p["V"], p["Vp"], R)
    assert k.rms == pytest.approx(np.sqrt(np.trace(Mp)), rel=1e-8)
    # dq = (1/2) q * (0, delta) for R_hat = R Exp(delta): delta = 2 G^T dq
    q0, q1, q2, q3 = q
    Lq = np.array([[q0, -q1, -q2, -q3], [q1, q0, -q3, q2], [q2, q3, q0, -q1], [q3, -q2, q1, q0]])
    G = 2.0 * Lq.T[1:]
    np.testing.assert_allclose(G @ Mp @ G.T, k.covariance, rtol=1e-7, atol=1e-12 * np.abs(k.covariance).max())
    assert k.rms_angle == pytest.approx(2 * k.rms, rel=1e-12)


def test_kcr_scales_with_the_covariances_and_accepts_rot3():
    rng = np.random.default_rng(1)
    p = make_problem(rng, noise=False)
    k1 = gr.kcr_bound(p["X"], p["Xp"], p["V"], p["Vp"], p["R"])
    import gtsam

    k2 = gr.kcr_bound(p["X"], p["Xp"], 4 * p["V"], 4 * p["Vp"], gtsam.Rot3(p["R"]))
    assert k2.rms == pytest.approx(2 * k1.rms, rel=1e-12)
    np.testing.assert_allclose(k2.covariance, 4 * k1.covariance, rtol=1e-10)


def test_kcr_is_defined_at_180_degrees():
    rng = np.random.default_rng(2)
    p = make_problem(rng, R=rotation_about([0, 1, 1], 180), noise=False)
    k = gr.kcr_bound(p["X"], p["Xp"], p["V"], p["Vp"], p["R"])
    p2 = make_problem(np.random.default_rng(2), R=rotation_about([0, 1, 1], 179.99), noise=False)
    k2 = gr.kcr_bound(p2["X"], p2["Xp"], p2["V"], p2["Vp"], p2["R"])
    assert np.isfinite(k.rms) and k.rms == pytest.approx(k2.rms, rel=1e-3)


def test_kcr_degenerate_axis_raises():
    X = np.outer(np.linspace(1, 2, 10), [0, 0, 1.0])
    V = np.broadcast_to(1e-4 * np.eye(3), (10, 3, 3))
    with pytest.raises(gr.DegenerateGeometryError, match="unobservable"):
        gr.kcr_bound(X, X, V, V, np.eye(3))


@pytest.fixture(scope="module")
def monte_carlo():
    """400 trials of SVD, renormalization and FNS on one stereo-like scene."""
    rng = np.random.default_rng(20)
    base = make_problem(rng, noise=False, n=30, lateral=0.002)
    q_true = matrix_to_quat(base["R"])
    out = {m: [] for m in ("svd", "renormalization", "fns")}
    deltas = []
    trials = 400
    for _ in range(trials):
        r = base["X"] + sample(rng, base["V"])
        rp = base["Xp"] + sample(rng, base["Vp"])
        f = gr.fns(r, rp, base["V"], base["Vp"])
        out["fns"].append(_dq(q_true, f.R))
        out["svd"].append(_dq(q_true, gr.svd_rotation(r, rp).R))
        out["renormalization"].append(_dq(q_true, gr.renormalization(r, rp, base["V"], base["Vp"]).R))
        from gtsam_rotfit.core.rotation import logmap

        deltas.append(logmap(base["R"].T @ f.R))
    k = gr.kcr_bound(base["X"], base["Xp"], base["V"], base["Vp"], base["R"])
    return {m: np.array(v) for m, v in out.items()}, np.array(deltas), k, trials


def test_monte_carlo_fns_attains_kcr_and_svd_does_not(monte_carlo):
    dq, _, k, n = monte_carlo
    lam = np.linalg.eigvalsh(k.covariance) / 4.0  # covariance of dq_l ~ delta / 2
    rel_se = 0.5 * np.sqrt(2 * np.sum(lam**2) / n) / np.sum(lam)
    E = {m: np.sqrt(np.mean(np.sum(v**2, axis=1))) for m, v in dq.items()}  # eq. (49)
    assert abs(E["fns"] / k.rms - 1) < 4 * rel_se + 0.01
    assert abs(E["renormalization"] / k.rms - 1) < 4 * rel_se + 0.01
    # measured 1.76x on this scene; "clearly above" = beyond 10 standard errors
    assert E["svd"] / k.rms > 1 + 10 * rel_se + 0.01


def test_monte_carlo_covariance_matches_predicted(monte_carlo):
    """The sample covariance of delta (Rot3 tangent) along each principal axis
    of the KCR covariance: relative standard error sqrt(2/n) of a variance."""
    _, D, k, n = monte_carlo
    w, U = np.linalg.eigh(k.covariance)
    ratio = np.diag(U.T @ (D.T @ D / n) @ U) / w
    np.testing.assert_allclose(ratio, 1.0, atol=4 * np.sqrt(2 / n) + 0.01)
    np.testing.assert_allclose(D.mean(axis=0), 0, atol=4 * np.sqrt(w.max() / n))
