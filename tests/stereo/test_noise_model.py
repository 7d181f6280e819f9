"""Tests of the stereo noise model (gtsam_rotfit.stereo).

Every covariance is checked against an independent computation (the
Cramer-Rao bound from a closed-form projection Jacobian, itself checked by
finite differences) and against Monte Carlo with a tolerance derived from the
number of trials: the variance along a fixed axis estimated from n samples has
relative standard error sqrt(2/n) (Gaussian data), and we allow 5 standard
errors plus the O(sigma^2) bias of the first-order covariance (see
``_bias_bound``).
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import gtsam_rotfit as gr
from gtsam_rotfit.core.exceptions import ConvergenceWarning, DegenerateGeometryError
from gtsam_rotfit.stereo import (
    Camera,
    StereoRig,
    TriangulationError,
    correct_matches,
    paper_scene,
    triangulate as _triangulate,
)


def triangulate(*args, **kwargs):
    """The paper's first-order triangulation (the ML point r^): what these tests check."""
    kwargs.setdefault("second_order", False)
    return _triangulate(*args, **kwargs)

# cv2.correctMatches agreement required by the issue (pixels)
CV2_ATOL = 1e-9
# Monte Carlo: how many standard errors we allow (two-sided p ~ 6e-7 per check)
N_SE = 5.0


# ------------------------------------------------------------------ helpers
def _rel(a, b):
    """Max relative difference of two stacks of matrices, per matrix scale."""
    a, b = np.asarray(a), np.asarray(b)
    scale = np.abs(a).reshape(len(a), -1).max(axis=1)
    return float((np.abs(a - b).reshape(len(a), -1).max(axis=1) / scale).max())


def _projection_jacobian(cam: Camera, X: np.ndarray) -> np.ndarray:
    """d(pixel)/d(world point), closed form, shape (N, 2, 3) (no distortion).

    p = K R^T (X - t) = (u, v, w), pixel = (u / w, v / w).
    """
    c = (X - cam.t) @ cam.R
    u, v, w = (c @ cam.K.T).T
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0] = 1 / w
    J[:, 0, 2] = -u / w**2
    J[:, 1, 1] = 1 / w
    J[:, 1, 2] = -v / w**2
    return J @ (cam.K @ cam.R.T)


def _stacked_jacobian(rig: StereoRig, X: np.ndarray) -> np.ndarray:
    """A = d(x, y, x', y')/dX, shape (N, 4, 3)."""
    return np.concatenate([_projection_jacobian(rig.camera1, X), _projection_jacobian(rig.camera2, X)], axis=1)


def _cramer_rao(rig, X, sigma):
    A = _stacked_jacobian(rig, X)
    return sigma**2 * np.linalg.inv(np.swapaxes(A, 1, 2) @ A)


def _bias_bound(cov, depth):
    """Relative O(sigma^2) bias of the first-order variance.

    The depth is Z = c / d for a disparity-like d with error e; expanding
    1 / (d + e) to fourth order gives var = s^2 (1 + 8 s^2 + ...) with
    s = std(e) / d = sigma_Z / Z. The lateral coordinates, Z times the image
    coordinates, carry the same order. We allow 10 (sigma_Z / Z)^2, with
    sigma_Z the largest standard deviation of the point.
    """
    sz = np.sqrt(np.linalg.eigvalsh(cov)[..., -1])
    return 10.0 * (sz / depth) ** 2


def _random_opencv_rig(rng, dist=False):
    """A random calibrated rig in OpenCV's conventions: fx != fy, skew, any
    principal point, a mostly lateral baseline, slight vergence."""
    K1 = np.array([[rng.uniform(500, 1500), rng.uniform(-2, 2), rng.uniform(-200, 1500)],
                   [0, rng.uniform(500, 1500), rng.uniform(-200, 1000)], [0, 0, 1]])
    K2 = np.array([[rng.uniform(500, 1500), 0, rng.uniform(0, 1200)],
                   [0, rng.uniform(500, 1500), rng.uniform(0, 800)], [0, 0, 1]])
    R = Rotation.from_rotvec(rng.normal(0, 0.08, 3)).as_matrix()
    T = np.array([-rng.uniform(0.1, 0.5), rng.normal(0, 0.02), rng.normal(0, 0.02)])
    kw = {}
    if dist:
        kw = dict(dist1=[-0.2, 0.05, 0.001, -0.001, 0.01], dist2=[-0.1, 0.02, -0.001, 0.0005, 0.0])
    return StereoRig.from_opencv(K1, K2, R, T, **kw)


def _points_in_front(rng, n):
    return rng.uniform([-1.0, -0.7, 3.0], [1.0, 0.7, 6.0], (n, 3))


@pytest.fixture(scope="module")
def scene():
    return paper_scene()


def _noisy(rng, x1, x2, sigma, trials=1):
    """``trials`` noisy copies of every correspondence, trial-major."""
    n1 = np.tile(x1, (trials, 1)) + sigma * rng.standard_normal((trials * len(x1), 2))
    n2 = np.tile(x2, (trials, 1)) + sigma * rng.standard_normal((trials * len(x2), 2))
    return n1, n2


# --------------------------------------------------------------- the model
def test_paper_rig_projection_matrix_is_eq36():
    rng = np.random.default_rng(0)
    R1, R2 = Rotation.random(2, random_state=1).as_matrix()
    t1, t2 = rng.normal(size=(2, 3))
    f, fp, f0 = 700.0, 650.0, 300.0
    rig = StereoRig.from_paper(R1, t1, R2, t2, f, fp, f0=f0)
    P1, P2 = rig.projection_matrices(f0)
    for P, R, t, fk in ((P1, R1, t1, f), (P2, R2, t2, fp)):
        expected = np.diag([fk / f0, fk / f0, 1.0]) @ np.hstack([R.T, -(R.T @ t)[:, None]])  # eq. (36)
        np.testing.assert_allclose(P, expected, rtol=0, atol=1e-14)
    # x ~ P X (eq. 35): the pixel projection agrees with the f0-scaled P
    X = t1 + 5.0 * R1[:, 2] + rng.normal(size=(20, 3))
    x1, _ = rig.project(X)
    p = np.c_[X, np.ones(len(X))] @ P1.T
    np.testing.assert_allclose(x1, f0 * p[:, :2] / p[:, 2:], rtol=1e-12)


def test_fundamental_matrix_conventions():
    rng = np.random.default_rng(1)
    rig = _random_opencv_rig(rng)
    X = _points_in_front(rng, 50)
    x1, x2 = rig.project(X)
    h1, h2 = np.c_[x1, np.ones(50)], np.c_[x2, np.ones(50)]
    f0 = rig.f0
    s1, s2 = h1 / [f0, f0, 1], h2 / [f0, f0, 1]
    Fp = rig.fundamental_matrix("paper")
    Fc = rig.fundamental_matrix("opencv")
    # both unit Frobenius norm; residuals at round-off of the unit-norm forms
    assert abs(np.linalg.norm(Fp) - 1) < 1e-14 and abs(np.linalg.norm(Fc) - 1) < 1e-14
    paper_res = np.einsum("ni,ij,nj->n", s1, Fp, s2)          # x^T F x' = 0
    cv_res = np.einsum("ni,ij,nj->n", h2, Fc, h1)             # x2^T F x1 = 0
    assert np.abs(paper_res).max() < 1e-13
    # pixel-unit residual: |F| = 1 with entries ~1/f^2 .. 1 times pixels ~1e3
    assert np.abs(cv_res).max() < 1e-10 * np.abs(h1).max() * np.abs(h2).max() / 1e3
    # OpenCV's formula (stereoCalibrate docs): F = K2^-T [T]x R K1^-1
    K1, K2 = rig.camera1.K, rig.camera2.K
    R = rig.camera2.R.T
    T = -R @ rig.camera2.t
    Tx = np.array([[0, -T[2], T[1]], [T[2], 0, -T[0]], [-T[1], T[0], 0]])
    Fo = np.linalg.inv(K2).T @ Tx @ R @ np.linalg.inv(K1)
    Fo /= np.linalg.norm(Fo)
    assert min(np.abs(Fo - Fc).max(), np.abs(Fo + Fc).max()) < 1e-12
    # at f0 = 1 the paper's F is the transpose of OpenCV's
    F1 = StereoRig(rig.camera1, rig.camera2, f0=1.0).fundamental_matrix("paper")
    assert min(np.abs(F1 - Fc.T).max(), np.abs(F1 + Fc.T).max()) < 1e-12
    with pytest.raises(ValueError, match="convention"):
        rig.fundamental_matrix("hz")


def test_from_opencv_pose_convention():
    """x2 = R x1 + T (stereoCalibrate) for camera coordinates; world = camera 1."""
    rng = np.random.default_rng(2)
    R = Rotation.from_rotvec([0.05, -0.2, 0.03]).as_matrix()
    T = np.array([-0.4, 0.02, 0.05])
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    rig = StereoRig.from_opencv(K, K, R, T, image_size=(640, 480))
    X = _points_in_front(rng, 10)
    np.testing.assert_allclose(rig.camera1.to_camera(X), X, atol=1e-15)
    np.testing.assert_allclose(rig.camera2.to_camera(X), X @ R.T + T, atol=1e-14)
    # and the pixels are cv2.projectPoints' with that pose
    x2_cv, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K, None)
    np.testing.assert_allclose(rig.project(X)[1], x2_cv.reshape(-1, 2), atol=1e-9)


# -------------------------------------------------------------- correction
def _cv2_correct(F, x1, x2, c1=(0.0, 0.0), c2=(0.0, 0.0), scale=1.0):
    """cv2.correctMatches on the similarity-transformed pixels (x - c) / scale,
    mapped back. The Hartley-Sturm cost is Euclidean, so its minimizer moves
    with the pixels; only OpenCV's round-off changes."""
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    T1 = np.array([[scale, 0, c1[0]], [0, scale, c1[1]], [0, 0, 1.0]])
    T2 = np.array([[scale, 0, c2[0]], [0, scale, c2[1]], [0, 0, 1.0]])
    Fs = T2.T @ F @ T1
    Fs /= np.linalg.norm(Fs)
    y1, y2 = cv2.correctMatches(Fs, ((x1 - c1) / scale).reshape(1, -1, 2), ((x2 - c2) / scale).reshape(1, -1, 2))
    return y1[0] * scale + c1, y2[0] * scale + c2


def _optimality_residual(F, n1, n2, c1, c2):
    """|tangential part of (observed - corrected)| per point, pixels.

    At the constrained minimum of |x - x^|^2 + |x' - x^'|^2 the displacement
    is parallel to the normal of the epipolar constraint at (x^, x^')
    (Lagrange condition); this measures how far a solution is from it.
    """
    h1, h2 = np.c_[c1, np.ones(len(c1))], np.c_[c2, np.ones(len(c2))]
    g2, g1 = h1 @ F.T, h2 @ F                 # gradients w.r.t. x2 and x1
    nrm = np.c_[g1[:, :2], g2[:, :2]]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    d = np.c_[n1 - c1, n2 - c2]
    return np.linalg.norm(d - (d * nrm).sum(axis=1, keepdims=True) * nrm, axis=1)


@pytest.mark.parametrize("seed", [3, 4, 5, 9, 11])
def test_correction_equals_cv2_correctMatches_random_rigs(seed):
    """Random OpenCV-style rigs (fx != fy, skew, principal points anywhere).

    OpenCV's own accuracy depends on the pixel coordinates it is given (it
    works per point in raw pixels: an SVD of T2^T F T1 and a degree-6
    polynomial). Fed the f0-scaled coordinates centred at the principal
    points, (x - c) / 600, it agrees with us to < 1e-12 px (measured 9e-13 on
    these seeds), which is the required 1e-9 px. In raw pixels it is off by up
    to 1.4e-4 px on these rigs (seed 9); there we check that the whole
    disagreement is OpenCV's distance from the optimum: our cost is not
    larger, we satisfy the Lagrange condition to round-off, and OpenCV's
    violation of it bounds the gap.
    """
    rng = np.random.default_rng(seed)
    rig = _random_opencv_rig(rng)
    X = _points_in_front(rng, 500)
    n1, n2 = _noisy(rng, *rig.project(X), sigma=2.0)
    F = rig.fundamental_matrix("opencv")
    ours = correct_matches(F, n1, n2)
    c1, c2 = _cv2_correct(F, n1, n2, rig.camera1.K[:2, 2], rig.camera2.K[:2, 2], 600.0)
    err = max(np.abs(ours.x1 - c1).max(), np.abs(ours.x2 - c2).max())
    assert err < CV2_ATOL, f"max |ours - cv2.correctMatches| = {err:.3g} px"
    # triangulate() corrects identically (it uses the paper's F)
    sp = triangulate(rig, n1, n2, 2.0)
    assert max(np.abs(sp.x1 - c1).max(), np.abs(sp.x2 - c2).max()) < CV2_ATOL

    # raw pixels, as most users call it
    r1, r2 = _cv2_correct(F, n1, n2)
    gap = np.maximum(np.abs(ours.x1 - r1).max(axis=1), np.abs(ours.x2 - r2).max(axis=1))
    cost_cv = ((r1 - n1) ** 2).sum(axis=1) + ((r2 - n2) ** 2).sum(axis=1)
    # cost: ours <= OpenCV's up to the round-off of a ~50 px^2 sum (1e-14 relative)
    assert np.all(ours.squared_error <= cost_cv + 1e-11)
    assert _optimality_residual(F, n1, n2, ours.x1, ours.x2).max() < 1e-10
    assert np.all(gap <= _optimality_residual(F, n1, n2, r1, r2) + CV2_ATOL)


def test_correction_equals_cv2_correctMatches_paper_scene(scene):
    rng = np.random.default_rng(6)
    n1, n2 = _noisy(rng, *scene.rig.project(scene.points), sigma=1.0, trials=20)
    F = scene.rig.fundamental_matrix("opencv")
    c1, c2 = cv2.correctMatches(F, n1.reshape(1, -1, 2), n2.reshape(1, -1, 2))
    sp = triangulate(scene.rig, n1, n2, 1.0)
    err = max(np.abs(sp.x1 - c1[0]).max(), np.abs(sp.x2 - c2[0]).max())
    assert err < CV2_ATOL, f"max |ours - cv2.correctMatches| = {err:.3g} px"
    # squared_error is the minimized cost, the same as OpenCV's
    cv_sq = ((c1[0] - n1) ** 2).sum(1) + ((c2[0] - n2) ** 2).sum(1)
    np.testing.assert_allclose(sp.squared_error, cv_sq, rtol=1e-9, atol=1e-12)


def test_correction_stopping_rule_applies_last_update(scene):
    """The returned points are those after the update that met the tolerance:
    iterating on to round-off does not move them, while stopping one update
    earlier leaves a visible error."""
    rng = np.random.default_rng(7)
    n1, n2 = _noisy(rng, *scene.rig.project(scene.points), sigma=3.0, trials=5)
    F = scene.rig.fundamental_matrix("opencv")
    res = correct_matches(F, n1, n2)
    assert res.converged.all()
    # to round-off: pixels ~500 have ulp 1.1e-13, so 1e-12 px is the floor
    exact = correct_matches(F, n1, n2, tol=1e-12, max_iter=50)
    assert np.abs(res.x1 - exact.x1).max() < 1e-11 and np.abs(res.x2 - exact.x2).max() < 1e-11
    # one update fewer than each point used (at least the Sampson step)
    k = int(res.iterations.min())
    assert k >= 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        early = correct_matches(F, n1, n2, max_iter=k - 1)
    gap = max(np.abs(early.x1 - exact.x1).max(), np.abs(early.x2 - exact.x2).max())
    assert gap > 1e-9, f"stopping one update early should be visible, got {gap:.3g} px"
    # epipolar constraint exact to round-off
    h1, h2 = np.c_[res.x1, np.ones(len(n1))], np.c_[res.x2, np.ones(len(n1))]
    resid = np.einsum("ni,ij,nj->n", h2 / 600, F, h1 / 600)
    assert np.abs(resid).max() < 1e-15


def test_correction_reports_non_convergence(scene):
    x1, x2 = scene.rig.project(scene.points)
    rng = np.random.default_rng(8)
    n1, n2 = _noisy(rng, x1, x2, 1.0)
    with pytest.warns(ConvergenceWarning, match="did not reach"):
        res = correct_matches(scene.rig.fundamental_matrix("opencv"), n1, n2, max_iter=1)
    assert not res.converged.any() and (res.iterations == 1).all()


# ----------------------------------------------------------- triangulation
def test_triangulate_noise_free_recovers_points(scene):
    x1, x2 = scene.rig.project(scene.points)
    sp = triangulate(scene.rig, x1, x2, 1.0)
    np.testing.assert_allclose(sp.points, scene.points, atol=1e-10)
    assert sp.squared_error.max() < 1e-20
    rng = np.random.default_rng(9)
    rig = _random_opencv_rig(rng)
    X = _points_in_front(rng, 200)
    sp = triangulate(rig, *rig.project(X), 0.5)
    np.testing.assert_allclose(sp.points, X, atol=1e-11 * np.abs(X).max())
    # same relative round-off as the points (1e-11 of |X|, ~1e-12 of depth x Z / baseline)
    np.testing.assert_allclose(sp.depths[:, 0], rig.camera1.depth(X), rtol=1e-11)
    np.testing.assert_allclose(sp.depths[:, 1], rig.camera2.depth(X), rtol=1e-11)


def test_rays_meet_after_correction():
    """After correction the rays intersect exactly: the triangulated point
    reprojects onto the corrected pixels in both images."""
    rng = np.random.default_rng(10)
    rig = _random_opencv_rig(rng)
    n1, n2 = _noisy(rng, *rig.project(_points_in_front(rng, 300)), sigma=3.0)
    sp = triangulate(rig, n1, n2, 3.0)
    p1, p2 = rig.project(sp.points)
    assert np.abs(p1 - sp.x1).max() < 1e-9 and np.abs(p2 - sp.x2).max() < 1e-9


def _distorted_scene():
    rng = np.random.default_rng(11)
    rig = _random_opencv_rig(rng, dist=True)
    # wide angles (|x/z| up to ~0.5), where k1 = -0.2 matters
    X = np.array([[1.5, 1.0, 3.0], [-1.4, 0.9, 3.2], [1.2, -1.0, 3.5], [-1.5, -1.1, 3.0], [0.0, 0.0, 4.0]])
    return rig, X


def test_undistortion_jacobian_matches_finite_differences():
    rig, X = _distorted_scene()
    d1, _ = rig.project(X)
    u, J = rig.camera1.undistort(d1, return_jacobian=True)
    h = 1e-3   # undistortion converged to 1e-12 px: FD error ~1e-9, truncation ~h^2 * 1e-6
    num = np.stack([(rig.camera1.undistort(d1 + e) - rig.camera1.undistort(d1 - e)) / (2 * h)
                    for e in (np.array([h, 0.0]), np.array([0.0, h]))], axis=2)
    np.testing.assert_allclose(J, num, rtol=0, atol=1e-7)
    assert np.abs(J - np.eye(2)).max() > 0.1         # the distortion is far from a translation here


def test_distortion_noise_model():
    """Noise on the observed (distorted) pixels: noise-free recovery, the
    Cramer-Rao bound through the distortion, and Monte Carlo."""
    rig, X = _distorted_scene()
    ideal = StereoRig(
        Camera(rig.camera1.K, rig.camera1.R, rig.camera1.t), Camera(rig.camera2.K, rig.camera2.R, rig.camera2.t)
    )
    d1, d2 = rig.project(X)                       # distorted pixels (cv2.projectPoints)
    assert np.abs(d1 - ideal.project(X)[0]).max() > 10.0
    sigma = 0.5
    pred = triangulate(rig, d1, d2, sigma)
    np.testing.assert_allclose(pred.points, X, atol=1e-9)

    # Cramer-Rao through the distortion: A = d(distorted x, y, x', y')/dX by
    # central differences of cv2.projectPoints (h = 1e-5: error ~1e-9 relative)
    h = 1e-5
    A = np.empty((len(X), 4, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        p, m = rig.project(X + e), rig.project(X - e)
        A[:, :, j] = np.concatenate([p[0] - m[0], p[1] - m[1]], axis=1) / (2 * h)
    CR = sigma**2 * np.linalg.inv(np.swapaxes(A, 1, 2) @ A)
    assert _rel(CR, pred.covariances) < 1e-6

    # Monte Carlo on the observed pixels
    trials = 10_000
    rng = np.random.default_rng(21)
    n1, n2 = _noisy(rng, d1, d2, sigma, trials)
    sp = triangulate(rig, n1, n2, sigma)
    bias = _bias_bound(pred.covariances, pred.depths.min(axis=1))
    _mc_check_axes(sp.points.reshape(trials, len(X), 3), X, pred.covariances, bias)
    # the corrected (undistorted) pixels: rank 3, checked on the non-null axes
    c = np.concatenate([sp.x1, sp.x2], axis=1).reshape(trials, len(X), 4)
    w, U = np.linalg.eigh(pred.pixel_covariances)
    proj = np.einsum("tni,nik->tnk", c - c.mean(axis=0), U[:, :, 1:])
    var = (proj**2).sum(axis=0) / (trials - 1) / w[:, 1:]
    assert np.abs(var - 1).max() < N_SE * np.sqrt(2 / trials) + bias.max()

    # the test has power: treating the undistorted noise as iid (sigma^2 I)
    # predicts variances outside the Monte Carlo tolerance
    naive = triangulate(ideal, rig.camera1.undistort(d1), rig.camera2.undistort(d2), sigma)
    with pytest.raises(AssertionError):
        _mc_check_axes(sp.points.reshape(trials, len(X), 3), X, naive.covariances, bias)


def test_distorted_correction_is_the_weighted_optimum():
    """With distortion the correction minimizes the Mahalanobis distance in the
    metric (J J^T)^-1 of the undistorted pixels: the Lagrange condition is
    that V^-1 (observed - corrected) is parallel to the constraint normal."""
    rig, X = _distorted_scene()
    rng = np.random.default_rng(22)
    n1, n2 = _noisy(rng, *rig.project(X), sigma=2.0)
    sp = triangulate(rig, n1, n2, 2.0)
    u1, J1 = rig.camera1.undistort(n1, return_jacobian=True)
    u2, J2 = rig.camera2.undistort(n2, return_jacobian=True)
    F = rig.fundamental_matrix("opencv")
    h1, h2 = np.c_[sp.x1, np.ones(len(X))], np.c_[sp.x2, np.ones(len(X))]
    nrm = np.c_[(h2 @ F)[:, :2], (h1 @ F.T)[:, :2]]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    g1 = np.linalg.solve(J1 @ np.swapaxes(J1, 1, 2), (u1 - sp.x1)[:, :, None])[:, :, 0]
    g2 = np.linalg.solve(J2 @ np.swapaxes(J2, 1, 2), (u2 - sp.x2)[:, :, None])[:, :, 0]
    g = np.c_[g1, g2]
    perp = g - (g * nrm).sum(axis=1, keepdims=True) * nrm
    assert np.abs(perp).max() < 1e-10 * np.abs(g).max()


# ------------------------------------------------------------- covariances
def test_projection_jacobian_matches_finite_differences(scene):
    """The Cramer-Rao reference itself: closed form vs central differences."""
    X = scene.points[::13]
    A = _stacked_jacobian(scene.rig, X)
    h = 1e-5
    num = np.empty_like(A)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        p1, p2 = scene.rig.project(X + e)
        m1, m2 = scene.rig.project(X - e)
        num[:, :, j] = np.concatenate([p1 - m1, p2 - m2], axis=1) / (2 * h)
    # central-difference truncation error ~ h^2 |d3x/dX3| ~ 1e-10 * f / Z^3 ... << 1e-6
    np.testing.assert_allclose(num, A, rtol=0, atol=1e-6 * np.abs(A).max())


@pytest.mark.parametrize("which", ["paper", "opencv"])
def test_covariance_equals_cramer_rao(which, scene):
    """sigma^2 V0[r^] (eq. 47) = sigma^2 (A^T A)^-1, A = d(x, y, x', y')/dX."""
    if which == "paper":
        rig, X = scene.rig, scene.points
    else:
        rng = np.random.default_rng(12)
        rig, X = _random_opencv_rig(rng), _points_in_front(rng, 100)
    sigma = 0.7
    sp = triangulate(rig, *rig.project(X), sigma)
    CR = _cramer_rao(rig, X, sigma)
    # both are computed to round-off; the inverse of A^T A (cond ~1e3) and the
    # eq. (47) chain lose a few digits: 1e-10 relative is ~1e6 ulps
    assert _rel(CR, sp.covariances) < 1e-10
    # at noisy data the prediction is the Cramer-Rao bound at the estimate
    rng = np.random.default_rng(13)
    n1, n2 = _noisy(rng, *rig.project(X), sigma)
    sp = triangulate(rig, n1, n2, sigma)
    assert _rel(_cramer_rao(rig, sp.points, sigma), sp.covariances) < 1e-10
    # covariances are symmetric positive definite
    np.testing.assert_array_equal(sp.covariances, np.swapaxes(sp.covariances, 1, 2))
    assert (np.linalg.eigvalsh(sp.covariances) > 0).all()


def test_corrected_pixel_covariance_is_eq37_projector(scene):
    """Eq. (37) in pixels is sigma^2 times the orthogonal projector onto the
    tangent space of the epipolar manifold, i.e. sigma^2 A (A^T A)^-1 A^T."""
    x1, x2 = scene.rig.project(scene.points)
    sigma = 1.3
    sp = triangulate(scene.rig, x1, x2, sigma)
    A = _stacked_jacobian(scene.rig, scene.points)
    proj = A @ np.linalg.inv(np.swapaxes(A, 1, 2) @ A) @ np.swapaxes(A, 1, 2)
    np.testing.assert_allclose(sp.pixel_covariances, sigma**2 * proj, rtol=0, atol=1e-12 * sigma**2)


def _mc_check_axes(samples, truth, cov_pred, bias):
    """Check a predicted covariance against samples on its principal axes.

    samples : (n, N, d); truth : (N, d); cov_pred : (N, d, d); bias : (N,).
    Returns the measured / predicted variance ratios, (N, d).
    Along each predicted principal axis u_k: the variance ratio must be within
    N_SE sqrt(2/n) + bias of 1; between axes the sample correlation
    u_i^T C u_j / sqrt(l_i l_j) must be within N_SE / sqrt(n) of 0 (its
    standard error for independent Gaussian components).
    """
    n = samples.shape[0]
    w, U = np.linalg.eigh(cov_pred)                         # (N, d), (N, d, d)
    err = samples - samples.mean(axis=0)                    # unbiased with ddof = 1
    proj = np.einsum("tni,nik->tnk", err, U)                # components on the axes
    C = np.einsum("tnk,tnl->nkl", proj, proj) / (n - 1)
    ratios = np.einsum("nkk->nk", C) / w
    tol = N_SE * np.sqrt(2.0 / n) + bias[:, None]
    assert np.all(np.abs(ratios - 1) < tol), (
        f"variance ratio measured/predicted out of [1 -/+ tol]: worst {ratios.flat[np.argmax(np.abs(ratios - 1) - tol)]:.4f}"
    )
    d = cov_pred.shape[1]
    corr = C / np.sqrt(w[:, :, None] * w[:, None, :])
    off = corr[:, ~np.eye(d, dtype=bool)]
    assert np.abs(off).max() < N_SE / np.sqrt(n), f"axis correlation {np.abs(off).max():.4f}"
    return ratios


@pytest.mark.parametrize("which", ["paper", "opencv"])
def test_covariances_match_monte_carlo(which, scene):
    """Predicted 3-D and corrected-pixel covariances vs 10,000 trials."""
    trials = 10_000
    rng = np.random.default_rng(14)
    if which == "paper":
        sigma, rig = 1.0, scene.rig
        X = scene.points[[0, 5, 10, 55, scene.center_index, 65, 110, 115, 120]]  # corners, edges, centre
    else:
        # fx != fy, skew, off-centre principal points; baseline 0.22, depths 3-6
        sigma, rig = 0.5, _random_opencv_rig(np.random.default_rng(20))
        X = _points_in_front(rng, 9)
    x1, x2 = rig.project(X)
    n1, n2 = _noisy(rng, x1, x2, sigma, trials)
    sp = triangulate(rig, n1, n2, sigma)
    pred = triangulate(rig, x1, x2, sigma)              # first order, at the true points
    samples = sp.points.reshape(trials, len(X), 3)
    bias = _bias_bound(pred.covariances, pred.depths.min(axis=1))
    assert bias.max() < 0.1 * N_SE * np.sqrt(2 / trials)   # sigma small enough: bias negligible
    ratios = _mc_check_axes(samples, X, pred.covariances, bias)
    # mean over all points and axes (independent): a much sharper check
    assert abs(ratios.mean() - 1) < N_SE * np.sqrt(2 / trials / ratios.size) + bias.max()

    # corrected pixels: rank-3 covariance; check the three non-null axes and
    # that the variance along the epipolar normal is O(sigma^4) (second order)
    c = np.concatenate([sp.x1, sp.x2], axis=1).reshape(trials, len(X), 4)
    pc = pred.pixel_covariances
    w, U = np.linalg.eigh(pc)
    assert np.all(w[:, 0] < 1e-12) and np.allclose(w[:, 1:], sigma**2)
    U3 = U[:, :, 1:]
    proj = np.einsum("tni,nik->tnk", c - c.mean(axis=0), U3)
    var = (proj**2).sum(axis=0) / (trials - 1) / sigma**2
    assert np.abs(var - 1).max() < N_SE * np.sqrt(2 / trials) + bias.max()
    null = np.einsum("tni,ni->tn", c - c.mean(axis=0), U[:, :, 0])
    assert np.sqrt((null**2).mean()) < 1e-2 * sigma     # sigma^2 / (image scale) ~ 1e-3 px


def test_error_ellipsoid_ratios_predicted_vs_measured(scene):
    """The paper's mean error ellipsoid, vertical : horizontal : depth, over the
    whole grid (section 7), predicted by eq. (47) vs measured in 5,000 trials.

    For each point, axes from ``rig.viewing_axes``; the predicted semi-axis is
    sqrt(u^T V u), the measured one the RMS error along u; both averaged over
    the points and divided by the vertical one. A per-point standard deviation
    from n samples has relative standard error sqrt(1/(2n)); the points are
    independent, so the mean's is sqrt(1/(2n)) sqrt(sum s_a^2) / sum s_a, and a
    ratio of two means at most the sum of theirs.
    """
    trials, sigma = 5_000, 1.0
    X = scene.points
    x1, x2 = scene.rig.project(X)
    rng = np.random.default_rng(15)
    n1, n2 = _noisy(rng, x1, x2, sigma, trials)
    sp = triangulate(scene.rig, n1, n2, sigma)
    pred = triangulate(scene.rig, x1, x2, sigma)
    axes = scene.rig.viewing_axes(X)                                   # (N, 3, 3)
    s_pred = np.sqrt(np.einsum("nki,nij,nkj->nk", axes, pred.covariances, axes))
    err = sp.points.reshape(trials, len(X), 3) - X
    s_meas = np.sqrt((np.einsum("tni,nki->tnk", err, axes) ** 2).mean(axis=0))
    m_pred, m_meas = s_pred.mean(axis=0), s_meas.mean(axis=0)
    r_pred, r_meas = m_pred / m_pred[0], m_meas / m_meas[0]
    se = np.sqrt(1 / (2 * trials)) * np.sqrt((s_pred**2).sum(axis=0)) / s_pred.sum(axis=0)
    bias = _bias_bound(pred.covariances, pred.depths.min(axis=1)).max()
    tol = N_SE * (se + se[0]) + bias
    msg = f"predicted 1 : {r_pred[1]:.4f} : {r_pred[2]:.4f}, measured 1 : {r_meas[1]:.4f} : {r_meas[2]:.4f}"
    assert np.all(np.abs(r_meas / r_pred - 1) < tol), msg
    # the geometry's expected shape: depth error ~ 1 / sin(5 deg) ~ 11.5 times
    # the vertical one at the centre; horizontal ~ vertical
    assert 8 < r_pred[2] < 15 and 0.9 < r_pred[1] < 1.2, msg


@pytest.mark.slow
def test_error_ellipsoid_ratios_50k_trials(scene):
    """As above with 50,000 trials (in chunks), a 3x sharper tolerance."""
    trials, chunk, sigma = 50_000, 5_000, 1.0
    X = scene.points
    x1, x2 = scene.rig.project(X)
    pred = triangulate(scene.rig, x1, x2, sigma)
    axes = scene.rig.viewing_axes(X)
    s_pred = np.sqrt(np.einsum("nki,nij,nkj->nk", axes, pred.covariances, axes))
    rng = np.random.default_rng(23)
    ss = np.zeros((len(X), 3))
    for _ in range(trials // chunk):
        sp = triangulate(scene.rig, *_noisy(rng, x1, x2, sigma, chunk), sigma)
        err = sp.points.reshape(chunk, len(X), 3) - X
        ss += (np.einsum("tni,nki->tnk", err, axes) ** 2).sum(axis=0)
    s_meas = np.sqrt(ss / trials)
    m_pred, m_meas = s_pred.mean(axis=0), s_meas.mean(axis=0)
    r_pred, r_meas = m_pred / m_pred[0], m_meas / m_meas[0]
    se = np.sqrt(1 / (2 * trials)) * np.sqrt((s_pred**2).sum(axis=0)) / s_pred.sum(axis=0)
    tol = N_SE * (se + se[0]) + _bias_bound(pred.covariances, pred.depths.min(axis=1)).max()
    msg = f"predicted 1 : {r_pred[1]:.4f} : {r_pred[2]:.4f}, measured 1 : {r_meas[1]:.4f} : {r_meas[2]:.4f}"
    assert np.all(np.abs(r_meas / r_pred - 1) < tol), msg


def test_error_grows_with_depth_squared():
    """Sanity of scale: the predicted standard deviations scale with Z^2 (depth)
    and Z (lateral) when the rig is fixed and the point recedes."""
    K = np.array([[600.0, 0, 0], [0, 600.0, 0], [0, 0, 1]])
    rig = StereoRig.from_opencv(K, K, np.eye(3), [-1.0, 0, 0])
    X = np.array([[0.5, 0.0, 10.0], [0.5, 0.0, 20.0]])
    sp = triangulate(rig, *rig.project(X), 1.0)
    s = np.sqrt(np.einsum("nii->ni", sp.covariances))
    np.testing.assert_allclose(s[1, 2] / s[0, 2], 4.0, rtol=0.02)   # depth ~ Z^2 / baseline
    np.testing.assert_allclose(s[1, 1] / s[0, 1], 2.0, rtol=0.02)   # vertical ~ Z / f


def test_sigma_scales_covariances(scene):
    x1, x2 = scene.rig.project(scene.points)
    a = triangulate(scene.rig, x1, x2, 1.0)
    per_point = np.linspace(0.5, 2.0, len(x1))
    b = triangulate(scene.rig, x1, x2, per_point)
    np.testing.assert_allclose(b.covariances, per_point[:, None, None] ** 2 * a.covariances, rtol=1e-13)
    np.testing.assert_allclose(b.pixel_covariances, per_point[:, None, None] ** 2 * a.pixel_covariances, rtol=1e-13, atol=1e-15)


# -------------------------------------------------------------- invariance
def _noisy_scene(scene, seed, sigma=1.0):
    rng = np.random.default_rng(seed)
    return _noisy(rng, *scene.rig.project(scene.points), sigma)


@pytest.mark.parametrize("f0", [60.0, 300.0, 3000.0, 1e5])
def test_results_do_not_depend_on_f0(f0, scene):
    """f0 only conditions the arithmetic. Measured on this 800 x 500 px scene:
    points and pixels agree to ~5e-13, covariances to ~1e-13 relative for
    f0 in [60, 1e5] (1e-11 at f0 = 10, 1e-7 at f0 = 1: f0 far below the
    coordinates' scale unbalances the homogeneous vectors, which is why the
    paper introduces f0). Tolerances: 10x the measured round-off."""
    n1, n2 = _noisy_scene(scene, 16)
    a = triangulate(scene.rig, n1, n2, 1.0)
    b = triangulate(StereoRig(scene.rig.camera1, scene.rig.camera2, f0=f0), n1, n2, 1.0)
    assert np.abs(a.points - b.points).max() < 1e-11
    assert np.abs(a.x1 - b.x1).max() < 1e-11 and np.abs(a.x2 - b.x2).max() < 1e-11
    assert _rel(a.covariances, b.covariances) < 1e-11
    assert np.abs(a.pixel_covariances - b.pixel_covariances).max() < 1e-11
    np.testing.assert_array_equal(a.iterations, b.iterations)


@pytest.mark.parametrize("shift", [(-400.0, -250.0), (1000.0, -3000.0), (-2e4, 5e3)])
def test_results_do_not_depend_on_image_origin(shift, scene):
    """Moving the pixel origin (principal point and observations shifted
    together) moves the corrected pixels by the same shift and leaves the 3-D
    results unchanged. Tolerance: round-off of coordinates of size |shift|
    (ulp(2e4) = 3.6e-12) amplified by the ~1e3 condition of the chain."""
    n1, n2 = _noisy_scene(scene, 17)
    a = triangulate(scene.rig, n1, n2, 1.0)
    c1, c2 = scene.rig.camera1, scene.rig.camera2
    K1, K2 = c1.K.copy(), c2.K.copy()
    K1[:2, 2] += shift
    K2[:2, 2] += shift
    rig = StereoRig(Camera(K1, c1.R, c1.t), Camera(K2, c2.R, c2.t), f0=scene.rig.f0)
    b = triangulate(rig, n1 + shift, n2 + shift, 1.0)
    scale = max(1.0, np.abs(shift).max() / 600.0)
    assert np.abs(a.points - b.points).max() < 1e-11 * scale
    assert np.abs(a.x1 + shift - b.x1).max() < 1e-10 * scale
    assert _rel(a.covariances, b.covariances) < 1e-10 * scale


# --------------------------------------------------------------- the scene
def test_paper_scene_layout(scene):
    X = scene.points
    assert X.shape == (121, 3) and scene.grid_shape == (11, 11)
    np.testing.assert_array_equal(X[scene.center_index], 0.0)
    rig = scene.rig
    # both lines of sight to the origin meet at 10 degrees
    d1, d2 = -rig.camera1.t, -rig.camera2.t
    ang = np.degrees(np.arccos(d1 @ d2 / np.linalg.norm(d1) / np.linalg.norm(d2)))
    assert abs(ang - 10.0) < 1e-12
    # the optical axes pass through the origin
    for cam in (rig.camera1, rig.camera2):
        np.testing.assert_allclose(rig.camera1.K @ cam.to_camera(np.zeros((1, 3)))[0] / 20.0, [400, 250, 1], atol=1e-12)
    assert rig.camera1.image_size == (800.0, 500.0) and rig.camera1.K[0, 0] == 600.0
    # every grid point stays in both images under 10-degree rotations about
    # random axes through the origin
    rng = np.random.default_rng(18)
    for axis in rng.normal(size=(50, 3)):
        R = Rotation.from_rotvec(np.radians(10.0) * axis / np.linalg.norm(axis)).as_matrix()
        assert rig.visible(X @ R.T).all()


def test_viewing_axes_orthonormal(scene):
    A = scene.rig.viewing_axes(scene.points)
    np.testing.assert_allclose(A @ np.swapaxes(A, 1, 2), np.broadcast_to(np.eye(3), A.shape), atol=1e-14)
    np.testing.assert_allclose(np.abs(A[scene.center_index]), np.eye(3)[[1, 0, 2]], atol=1e-14)


def test_points_and_covariances_are_ready_for_fns(scene):
    """Both views of a rotated grid, triangulated with noise, feed fns; the
    error is consistent with fns's own covariance (chi-square, 3 dof)."""
    rng = np.random.default_rng(19)
    R = Rotation.from_rotvec(np.radians(10.0) * np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])).as_matrix()
    X, Xp = scene.points, scene.points @ R.T
    sigma = 1.0
    a = triangulate(scene.rig, *_noisy(rng, *scene.rig.project(X), sigma), sigma)
    b = triangulate(scene.rig, *_noisy(rng, *scene.rig.project(Xp), sigma), sigma)
    est = gr.fns(a.points, b.points, a.covariances, b.covariances)
    assert est.converged
    w = Rotation.from_matrix(R.T @ est.R).as_rotvec()
    chi2 = w @ np.linalg.solve(est.covariance, w)
    assert chi2 < 27.9  # chi-square(3) at p = 4e-6


# -------------------------------------------------------------- bad input
def test_bad_correspondences(scene):
    rig = scene.rig
    x1, x2 = rig.project(scene.points)
    with pytest.raises(ValueError, match=r"Expected `x2` to have shape \(121, 2\).*got \(120, 2\)"):
        triangulate(rig, x1, x2[:-1])
    with pytest.raises(ValueError, match=r"Expected `x1` to have shape \(N, 2\).*got \(121, 3\)"):
        triangulate(rig, np.c_[x1, np.ones(121)], x2)
    bad = x2.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match=r"Expected finite values in `x2`, got \[.*nan\] at index 7"):
        triangulate(rig, x1, bad)
    with pytest.raises(ValueError, match="at least one correspondence"):
        triangulate(rig, np.zeros((0, 2)), np.zeros((0, 2)))
    with pytest.raises(ValueError, match="sigma"):
        triangulate(rig, x1, x2, sigma=0.0)
    with pytest.raises(ValueError, match=r"sigma.*\(121,\)"):
        triangulate(rig, x1, x2, sigma=np.ones(3))
    with pytest.raises(ValueError, match="StereoRig"):
        triangulate("rig", x1, x2)
    with pytest.raises(ValueError, match="tol"):
        triangulate(rig, x1, x2, tol=-1)
    with pytest.raises(ValueError, match=r"Expected `F` to have shape \(3, 3\)"):
        correct_matches(np.eye(4), x1, x2)
    # OpenCV's (1, N, 2) layout is accepted
    assert len(triangulate(rig, x1[None], x2[None])) == 121


def test_points_behind_a_camera_are_rejected(scene):
    rig = scene.rig
    X = scene.points.copy()
    X[[3, 40]] = 2 * rig.camera1.t - X[[3, 40]]          # mirrored through the lens centre: behind
    x1, x2 = rig.project(X)
    with pytest.raises(TriangulationError, match=r"in front of both cameras, got 2 behind a camera \(indices \[3, 40\]") as info:
        triangulate(rig, x1, x2)
    np.testing.assert_array_equal(info.value.indices, [3, 40])
    assert isinstance(info.value, ValueError) and isinstance(info.value, DegenerateGeometryError)
    keep = np.setdiff1d(np.arange(len(X)), info.value.indices)
    triangulate(rig, x1[keep], x2[keep])                  # dropping them works


def test_degenerate_rigs_are_rejected():
    K = np.diag([600.0, 600.0, 1.0])
    with pytest.raises(ValueError, match="non-zero baseline"):
        StereoRig.from_opencv(K, K, np.eye(3), [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-zero baseline"):
        StereoRig.from_paper(np.eye(3), [1.0, 2.0, 3.0], np.eye(3), [1.0, 2.0, 3.0], 600.0)
    with pytest.raises(ValueError, match="intrinsic matrix"):
        StereoRig.from_opencv(np.ones((3, 3)), K, np.eye(3), [1.0, 0, 0])
    with pytest.raises(ValueError, match="positive focal lengths"):
        StereoRig.from_opencv(np.diag([-600.0, 600.0, 1.0]), K, np.eye(3), [1.0, 0, 0])
    with pytest.raises(ValueError, match="proper rotation"):
        StereoRig.from_opencv(K, K, np.diag([1.0, 1.0, -1.0]), [1.0, 0, 0])
    with pytest.raises(ValueError, match=r"Expected `T` to have shape \(3,\)"):
        StereoRig.from_opencv(K, K, np.eye(3), [1.0, 0])
    with pytest.raises(ValueError, match="f0"):
        StereoRig.from_opencv(K, K, np.eye(3), [1.0, 0, 0], f0=0.0)
    with pytest.raises(ValueError, match="distortion"):
        StereoRig.from_opencv(K, K, np.eye(3), [1.0, 0, 0], dist1=[0.1, 0.2, 0.3])


def test_correspondence_at_the_epipoles_is_rejected():
    """A forward-moving rig has its epipoles inside the images; a pair sitting
    on both has no epipolar line to correct along."""
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    rig = StereoRig.from_opencv(K, K, np.eye(3), [0.0, 0.0, -1.0])
    x1, x2 = rig.project(np.array([[0.5, 0.3, 5.0], [-0.4, 0.2, 4.0]]))
    e = np.array([[320.0, 240.0]])                         # both epipoles: camera 2 is at (0, 0, 1)
    with pytest.raises(TriangulationError, match=r"epipoles of both images \(indices \[1\]\)"):
        triangulate(rig, np.r_[x1[:1], e, x1[1:]], np.r_[x2[:1], e, x2[1:]])
    with pytest.raises(TriangulationError, match="epipoles"):
        correct_matches(rig.fundamental_matrix("opencv"), e, e)
    # identical pixels under forward motion: parallel rays (point at infinity)
    with pytest.raises(TriangulationError, match=r"parallel rays \(indices \[0\]\)"):
        triangulate(rig, [[100.0, 80.0]], [[100.0, 80.0]])
    assert len(triangulate(rig, x1, x2)) == 2


def test_results_are_read_only(scene):
    x1, x2 = scene.rig.project(scene.points)
    sig = np.ones(len(x1))
    sp = triangulate(scene.rig, x1, x2, sig)
    for a in (sp.points, sp.covariances, sp.x1, sp.pixel_covariances, sp.depths):
        with pytest.raises(ValueError):
            a[0] = 0
    sig[0] = 2.0                                              # the input stays writable, unaliased
    assert sp.sigma[0] == 1.0
