"""Second order of the stereo model: the bias of the triangulated point (rectified and
two-view rigs), the bias of the ML motion with covariances at the noisy points, and
the correction (de-biased points, covariances at the fused points).

Formulas: docs/derivations.md, section "Second order". Each is checked against an
independent expansion (finite second differences of the estimator) and against Monte
Carlo: bias / sigma^2 constant over sigma, and the formula within N_SE standard
errors of the Monte Carlo mean (seeded; the standard error from the trial count).
"""

from __future__ import annotations

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit import stereo
from gtsam_rotfit.stereo import StereoRig, paper_scene, triangulate, triangulate_rectified, triangulation_bias

# a Monte Carlo mean within 4.5 standard errors: two-sided p ~ 7e-6 per check
N_SE = 4.5
F, B, CX, CY = 718.856, 0.53716571890, 607.1928, 185.2157


def kitti_rig():
    K = np.array([[F, 0.0, CX], [0.0, F, CY], [0.0, 0.0, 1.0]])
    return StereoRig.from_projection_matrices(np.hstack([K, np.zeros((3, 1))]),
                                              np.hstack([K, (K @ [-B, 0.0, 0.0])[:, None]]))


def project_rectified(P):
    return np.stack([F * P[:, 0] / P[:, 2] + CX, F * (P[:, 0] - B) / P[:, 2] + CX, F * P[:, 1] / P[:, 2] + CY], 1)


def scene_points(rng, n, zmin=5.0, zmax=30.0):
    Z = rng.uniform(zmin, zmax, n)
    return np.stack([rng.uniform(-0.5, 0.5, n) * Z, rng.uniform(-0.15, 0.2, n) * Z, Z], 1)


def second_difference_bias(f, u, h):
    """1/2 sum_i d^2 f / du_i^2 at u (N, m) by central differences of step h: the O(sigma^2) bias per sigma^2."""
    out = 0.0
    f0 = f(u)
    for i in range(u.shape[1]):
        e = np.zeros(u.shape[1])
        e[i] = h
        out = out + (f(u + e) - 2 * f0 + f(u - e)) / h**2
    return 0.5 * out


# ------------------------------------------------------------ the point
def test_rectified_bias_is_the_second_difference_of_the_closed_form():
    rig = kitti_rig()
    P = scene_points(np.random.default_rng(0), 50, 3.0, 80.0)
    px = project_rectified(P)
    num = second_difference_bias(lambda u: np.asarray(triangulate_rectified(rig, u, 1.0, second_order=False).points),
                                 px, 1e-2)
    # truncation O(h^2 (sigma/d)^2) relative (d >= 4.8 px) and round-off ~ eps Z / h^2 ~ 1e-10 m
    np.testing.assert_allclose(triangulation_bias(rig, P, 1.0, model="rectified"), num, rtol=1e-4, atol=1e-9)


def test_box_bias_is_the_second_difference_of_the_ml_triangulation():
    """General rig (the paper's converging pair): Box's formula against the ML triangulation map."""
    scene = paper_scene()
    P = np.asarray(scene.points)[::7]
    x1, x2 = scene.rig.project(P)

    def tri(u):
        return np.asarray(triangulate(scene.rig, u[:, :2], u[:, 2:], 1.0, second_order=False, tol=1e-12).points)

    num = second_difference_bias(tri, np.hstack([x1, x2]), 0.05)
    pred = triangulation_bias(scene.rig, P, 1.0)
    # second differences of a map computed to ~1e-12 relative at 20 units: round-off ~ 20e-12 / h^2 = 1e-8;
    # truncation O(h^2 * (1 / depth-error scale)^2): measured 1e-5 relative at h = 0.05 px
    np.testing.assert_allclose(pred, num, rtol=2e-4, atol=1e-7)
    # the rectified rig as a two-view rig (four measurements, the row twice): Box's formula there too
    rig = kitti_rig()
    Q = scene_points(np.random.default_rng(1), 20)
    px = project_rectified(Q)

    def tri2(u):
        return np.asarray(triangulate(rig, u[:, :2], u[:, 2:], 1.0, second_order=False, tol=1e-12).points)

    num = second_difference_bias(tri2, np.stack([px[:, 0], px[:, 2], px[:, 1], px[:, 2]], 1), 0.02)
    np.testing.assert_allclose(triangulation_bias(rig, Q, 1.0), num, rtol=2e-4, atol=1e-8)


def _mc_rectified(rng, P, sigma, trials):
    rig = kitti_rig()
    px = project_rectified(P)
    noisy = px[None] + sigma * rng.standard_normal((trials,) + px.shape)
    r = np.asarray(triangulate_rectified(rig, noisy.reshape(-1, 3), sigma, second_order=False).points)
    r = r.reshape(trials, -1, 3)
    return (r.mean(0) - P) / sigma**2, r.std(0, ddof=1) / np.sqrt(trials) / sigma**2


@pytest.mark.parametrize("sigma", [0.25, 0.5])
def test_rectified_point_bias_monte_carlo(sigma):
    rng = np.random.default_rng(10)
    P = scene_points(rng, 6, 5.0, 25.0)               # disparities 15-77 px: sigma / d <= 0.033
    mc, se = _mc_rectified(rng, P, sigma, 20000)
    pred = triangulation_bias(kitti_rig(), P, 1.0, model="rectified")
    assert np.all(np.abs(mc - pred) < N_SE * se), (mc, pred, se)
    # the depth bias is positive (E[Z] > Z), and the Monte Carlo resolves it where it is largest
    assert np.all(pred[:, 2] > 0)
    if sigma == 0.5:
        assert mc[:, 2].sum() > 3 * np.sqrt((se[:, 2] ** 2).sum())


def test_rectified_covariance_is_exact_first_order():
    rig = kitti_rig()
    P = scene_points(np.random.default_rng(2), 30, 3.0, 60.0)
    px = project_rectified(P)
    sp = triangulate_rectified(rig, px, 0.5)
    eps = 1e-4
    J = np.stack([(np.asarray(triangulate_rectified(rig, px + eps * e, 0.5, second_order=False).points)
                   - np.asarray(triangulate_rectified(rig, px - eps * e, 0.5, second_order=False).points)) / (2 * eps)
                  for e in np.eye(3)], axis=2)
    np.testing.assert_allclose(sp.covariances, 0.25 * J @ np.swapaxes(J, 1, 2), rtol=1e-6)
    # the row is one measurement: vertical variance (fy = fx) Z^2 sigma^2 / f^2 (+ disparity part), not half of it
    np.testing.assert_allclose(sp.covariances[:, 1, 1],
                               0.25 * (P[:, 2] / F) ** 2 * (1 + 2 * (P[:, 1] / B) ** 2), rtol=1e-6)
    # the two-view triangulation of (uL, v), (uR, v) counts the row twice: half the pure row term
    tv = triangulate(rig, px[:, [0, 2]], px[:, [1, 2]], 0.5, second_order=False)
    np.testing.assert_allclose(tv.covariances[:, 1, 1],
                               0.25 * (P[:, 2] / F) ** 2 * (0.5 + 2 * (P[:, 1] / B) ** 2), rtol=1e-6)
    np.testing.assert_allclose(sp.covariances_at(np.asarray(sp.points) + sp.bias), sp.covariances, rtol=1e-12)


def test_two_view_point_bias_monte_carlo_and_default():
    scene = paper_scene()
    P = np.asarray(scene.points)[::20]
    x1, x2 = scene.rig.project(P)
    rng = np.random.default_rng(4)
    sigma, trials = 1.0, 20000
    n1 = (x1[None] + sigma * rng.standard_normal((trials,) + x1.shape)).reshape(-1, 2)
    n2 = (x2[None] + sigma * rng.standard_normal((trials,) + x2.shape)).reshape(-1, 2)
    first = np.asarray(triangulate(scene.rig, n1, n2, sigma, second_order=False).points).reshape(trials, -1, 3)
    mc, se = (first.mean(0) - P) / sigma**2, first.std(0, ddof=1) / np.sqrt(trials) / sigma**2
    pred = triangulation_bias(scene.rig, P, 1.0)
    assert np.all(np.abs(mc - pred) < N_SE * se)
    # the default (second_order=True) subtracts it: unbiased within the Monte Carlo error
    sp = triangulate(scene.rig, n1, n2, sigma)
    second = np.asarray(sp.points).reshape(trials, -1, 3)
    assert sp.second_order and np.all(np.abs(second.mean(0) - P) < N_SE * se * sigma**2)
    np.testing.assert_allclose(np.asarray(sp.points) + sp.bias, first.reshape(-1, 3), rtol=0, atol=1e-12)
    # the covariance as a function of the point is eq. (47) at the same point
    head = np.arange(50)
    np.testing.assert_allclose(sp[head].covariances_at(first.reshape(-1, 3)[:50]), np.asarray(sp.covariances)[:50],
                               rtol=1e-8, atol=1e-14)


# ------------------------------------------------------------ the motion
def motion_bias_formula(P, R, t, sigma, *, point_bias=True):
    """Leading O(sigma^2) bias of the ML motion (omega, t), r' = Exp(omega) R r + t, with the
    covariances evaluated at the noisy points (docs/derivations.md, eq. (S5)): independent of the package
    (numerical derivatives of V(r) = sigma^2 J J^T)."""
    rig = kitti_rig()

    def V(r):
        return stereo.covariances_at(rig, r, sigma, model="rectified")

    Pp = P @ R.T + t
    Va, Vb = V(P), V(Pp)
    W = np.linalg.inv(Vb + R @ Va @ R.T)
    dVa = np.stack([(V(P + h) - V(P - h)) / 2e-6 for h in 1e-6 * np.eye(3)], 1)     # (N, k, 3, 3)
    dVb = np.stack([(V(Pp + h) - V(Pp - h)) / 2e-6 for h in 1e-6 * np.eye(3)], 1)
    # u = E[dW e] = -W [sum_k dV'_k W V'[:, k] - sum_k R dV_k R^T W R V[:, k]]
    s1 = np.einsum("nkij,njl,nlk->ni", dVb, W, Vb)
    RWR = np.einsum("ji,njl,lm->nim", R, W, R)
    s2 = np.einsum("ij,nkjl,nlm,nmk->ni", R, dVa, RWR, Va)
    u = -np.einsum("nij,nj->ni", W, s1 - s2)
    if point_bias:
        ba = triangulation_bias(rig, P, sigma, model="rectified")
        bb = triangulation_bias(rig, Pp, sigma, model="rectified")
        u = u + np.einsum("nij,nj->ni", W, bb - ba @ R.T)
    Rr = P @ R.T
    E = np.zeros((P.shape[0], 3, 6))
    E[:, 0, 1], E[:, 0, 2], E[:, 1, 0] = -Rr[:, 2], Rr[:, 1], Rr[:, 2]      # de/domega = [R r]x
    E[:, 1, 2], E[:, 2, 0], E[:, 2, 1] = -Rr[:, 0], -Rr[:, 1], Rr[:, 0]
    E[:, :, 3:] = -np.eye(3)                                                 # de/dt = -I
    H = np.einsum("nki,nkl,nlj->ij", E, W, E)
    g = np.einsum("nki,nk->i", E, u)
    return -np.linalg.solve(H, g)


def _link_scene(n=200):
    rng = np.random.default_rng(20)
    P = scene_points(rng, n, 5.0, 50.0)
    a = np.radians(0.5)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([0.02, 0.0, -1.0])      # the camera drives 1 m forward: points come 1 m nearer
    return P, R, t


def _motion_mc(P, R, t, sigma, trials, rng, setting):
    rig = kitti_rig()
    pa, pb = project_rectified(P), project_rectified(P @ R.T + t)
    out = np.empty((trials, 6))
    for i in range(trials):
        a = triangulate_rectified(rig, pa + sigma * rng.standard_normal(pa.shape), sigma,
                                  second_order=(setting == "corrected"))
        b = triangulate_rectified(rig, pb + sigma * rng.standard_normal(pb.shape), sigma,
                                  second_order=(setting == "corrected"))
        if setting == "corrected":
            est = stereo.link_covariances(a, b).pose
        else:
            est = gr.pose_ml(a.points, b.points, a.covariances, b.covariances, initial=R)
        w = gtsam_log(est.R @ R.T)
        out[i] = np.concatenate([w, est.t - t])
    return out.mean(0), out.std(0, ddof=1) / np.sqrt(trials)


def gtsam_log(R):
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


@pytest.mark.parametrize("sigma", [0.25, 0.5])
def test_motion_bias_with_covariances_at_the_noisy_points(sigma):
    P, R, t = _link_scene()
    mean, se = _motion_mc(P, R, t, sigma, 300, np.random.default_rng(30), "first-order")
    pred = motion_bias_formula(P, R, t, sigma)
    assert np.all(np.abs(mean - pred) < N_SE * se), (mean, pred, se)
    # the step is short: the forward translation's bias (t_z = -1 m) is positive, far beyond its error
    assert pred[5] > 5 * se[5] and mean[5] > 3 * se[5]


def test_motion_bias_over_sigma_is_constant_and_the_correction_removes_it():
    P, R, t = _link_scene()
    pred = motion_bias_formula(P, R, t, 1.0)
    for k, sigma in enumerate((0.25, 0.5)):
        np.testing.assert_allclose(motion_bias_formula(P, R, t, sigma) / sigma**2, pred, rtol=1e-6)
    mean, se = _motion_mc(P, R, t, 0.5, 200, np.random.default_rng(31), "corrected")
    # de-biased points + covariances at the fused points: unbiased within the Monte Carlo error,
    # where the first-order bias is ~ 13 standard errors
    assert np.all(np.abs(mean) < N_SE * se), (mean, se, pred * 0.25)
    assert abs(pred[5] * 0.25) > 8 * se[5]


def test_motion_bias_parts():
    """The two parts of the first-order bias: the point bias alone (weights at the true points) and the
    weight-noise correlation alone (de-biased points)."""
    P, R, t = _link_scene()
    total = motion_bias_formula(P, R, t, 0.5)
    weights_only = motion_bias_formula(P, R, t, 0.5, point_bias=False)
    # opposite signs in the forward translation, as in the synthetic sequence (+2.7 and -14.4 mm / 1 m step)
    assert weights_only[5] > 0 and total[5] - weights_only[5] < 0


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.1, 0.25, 0.5, 1.0])
def test_motion_bias_monte_carlo_slow(sigma):
    P, R, t = _link_scene()
    mean, se = _motion_mc(P, R, t, sigma, 3000, np.random.default_rng(40), "first-order")
    assert np.all(np.abs(mean - motion_bias_formula(P, R, t, sigma)) < N_SE * se)
    mean, se = _motion_mc(P, R, t, sigma, 1500, np.random.default_rng(41), "corrected")
    assert np.all(np.abs(mean) < N_SE * se)


# ------------------------------------------------------------ the factor
def test_stereo_between_factor_is_the_exact_ml_of_its_covariances():
    gtsam = pytest.importorskip("gtsam")
    P, R, t = _link_scene(60)
    rig = kitti_rig()
    rng = np.random.default_rng(50)
    pa, pb = project_rectified(P), project_rectified(P @ R.T + t)
    a = triangulate_rectified(rig, pa + 0.5 * rng.standard_normal(pa.shape), 0.5)
    b = triangulate_rectified(rig, pb + 0.5 * rng.standard_normal(pb.shape), 0.5)
    lc = stereo.link_covariances(a, b)
    X = gtsam.symbol_shorthand.X
    f = gr.stereo_between_factor(X(0), X(1), a, b)
    ref = gr.PointSetBetweenFactor(X(0), X(1), a.points, b.points, lc.cov_i, lc.cov_j)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3())
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    v.insert(X(1), gtsam.Pose3(np.linalg.inv(M)))
    assert f.error(v) == pytest.approx(ref.error(v), rel=1e-12)
    # first-order points: the paper's factor of the arrays as given
    a1 = triangulate_rectified(rig, pa, 0.5, second_order=False)
    b1 = triangulate_rectified(rig, pb, 0.5, second_order=False)
    f1 = gr.stereo_between_factor(X(0), X(1), a1, b1)
    ref1 = gr.PointSetBetweenFactor(X(0), X(1), a1.points, b1.points, a1.covariances, b1.covariances)
    assert f1.error(v) == ref1.error(v)
    # the link's motion is pose_ml's of the re-evaluated covariances
    est = gr.pose_ml(a.points, b.points, lc.cov_i, lc.cov_j)
    np.testing.assert_allclose(lc.pose.R, est.R, atol=1e-9)


def test_bad_input_messages():
    rig = kitti_rig()
    with pytest.raises(ValueError, match=r"Expected `pixels` of shape \(N, 3\)"):
        triangulate_rectified(rig, np.zeros((4, 2)))
    with pytest.raises(stereo.TriangulationError, match="Expected disparities"):
        triangulate_rectified(rig, [[100.0, 101.0, 50.0]])
    with pytest.raises(ValueError, match="Expected a rectified rig"):
        triangulate_rectified(paper_scene().rig, [[100.0, 90.0, 50.0]])
    with pytest.raises(ValueError, match="Expected `model`"):
        triangulation_bias(rig, np.ones((1, 3)), 1.0, model="x")
    a = triangulate_rectified(rig, [[700.0, 690.0, 200.0]] * 3, 0.5)
    with pytest.raises(ValueError, match="same length"):
        stereo.link_covariances(a, a[np.array([0, 1])])
    with pytest.raises(ValueError, match="index array"):
        a[0]


# ------------------------------------------------------------ the README's stereo back-end example
def _readme_chain(tracks, second_order):
    """The README's calls: triangulate_rectified per frame -> stereo_between_factor links -> LM."""
    gtsam = pytest.importorskip("gtsam")
    rig = tracks.rig()
    X = gtsam.symbol_shorthand.X
    frames = []
    for k in range(tracks.n_frames):
        idx = tracks.in_frame(k)
        frames.append((tracks.landmark[idx],
                       triangulate_rectified(rig, tracks.pixels[idx], sigma=tracks.sigma, second_order=second_order)))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    initial = gtsam.Values()
    for k in range(tracks.n_frames):
        initial.insert(X(k), gtsam.Pose3())
    for k in range(tracks.n_frames - 1):
        (ids_i, a), (ids_j, b) = frames[k], frames[k + 1]
        _, ia, ib = np.intersect1d(ids_i, ids_j, return_indices=True)
        graph.add(gr.stereo_between_factor(X(k), X(k + 1), a[ia], b[ib]))
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    return np.array([result.atPose3(X(k)).matrix() for k in range(tracks.n_frames)])


def test_readme_stereo_backend_example_is_unbiased():
    from gtsam_rotfit.odometry import kitti_like_tracks

    tracks = kitti_like_tracks(np.random.default_rng(0), n_frames=6, n_landmarks=800, sigma=0.5)
    steps = np.linalg.norm(np.diff(tracks.true_poses[:, :3, 3], axis=0), axis=1)
    err = {}
    for so in (False, True):
        p = _readme_chain(tracks, so)
        err[so] = np.linalg.norm(np.diff(p[:, :3, 3], axis=0), axis=1) - steps
    # five 1 m steps over ~400 common landmarks each (tracks of 3 frames). Measured over seeds 0-7: the mean of
    # the five step errors is -6.5 mm first order and +0.2 mm with the defaults, with a seed-to-seed sd of 2.2 mm
    # for each (seed 0: -4.9 and +1.9 mm); the thresholds sit ~1.5 sd from each
    assert err[False].mean() < -3e-3
    assert abs(err[True].mean()) < 3e-3 and abs(err[True].mean()) < abs(err[False].mean()) / 2, err


def _readme_block(heading):
    """The first ```python block after ``heading`` in the repository's README.md (skips if not shipped)."""
    from pathlib import Path

    readme = Path(gr.__file__).resolve().parent.parent / "README.md"
    if not readme.exists():
        pytest.skip("README.md is not next to the package (installed without the repository)")
    text = readme.read_text(encoding="utf-8")
    start = text.index(heading)
    body = text[text.index("```python\n", start) + len("```python\n"):]
    return body[:body.index("```")]


def test_readme_stereo_backend_example_runs_as_written():
    """The README's stereo back-end block, executed verbatim, is the defaults' chain tested above."""
    pytest.importorskip("gtsam")
    ns = {}
    exec(compile(_readme_block("### A stereo back-end"), "README.md", "exec"), ns)
    tracks, result, X = ns["tracks"], ns["result"], ns["X"]
    poses = np.array([result.atPose3(X(k)).matrix() for k in range(tracks.n_frames)])
    # the same calls in the same order (the README's start and LM parameters): the same optimum to LM's
    # convergence, far below the 2 mm sd of a step's error
    np.testing.assert_allclose(poses, _readme_chain(tracks, True), rtol=0, atol=1e-6)
    err = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) - np.linalg.norm(
        np.diff(tracks.true_poses[:, :3, 3], axis=0), axis=1)
    assert abs(err.mean()) < 3e-3, err
