"""The odometry engine: the front-end on a stereo pair of known geometry,
the motion estimator, and run_odometry on a short rendered sequence (accuracy within
bounds from the pixel noise, baseline and depths; a blank frame reported as lost)."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from gtsam_rotfit.core.exceptions import ConvergenceWarning, DegenerateGeometryError
from gtsam_rotfit.odometry import frontend as fe
from gtsam_rotfit.odometry import synthetic as syn
from gtsam_rotfit.core.alignment import umeyama_alignment
from gtsam_rotfit.odometry.motion import estimate_motion, gauss_newton_motion, mahalanobis2
from gtsam_rotfit.odometry.pipeline import OdometryConfig, run_odometry
from gtsam_rotfit.stereo import StereoRig
from gtsam_rotfit.stereo import triangulate as _triangulate


def triangulate(*args, **kwargs):
    """The paper's first-order triangulation (the ML point r^): what these tests check."""
    kwargs.setdefault("second_order", False)
    return _triangulate(*args, **kwargs)

F, B = 300.0, 0.54
W, H = 320, 240
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
# sub-pixel accuracy required of the KLT matches on rendered images (1 grey level of
# noise on a band-limited texture): measured 0.02-0.06 px; 0.1 px is the requirement
SIGMA_LOC = 0.1


def rig():
    return StereoRig.from_opencv(K, K, np.eye(3), [-B, 0.0, 0.0], image_size=(W, H))


def plane_pair(rng, depth, shift=(0.0, 0.0), noise=1.0):
    """Left and right images of a fronto-parallel textured plane at `depth` (metres):
    the right image is the left shifted by the disparity f b / depth (bilinear remap of
    one band-limited texture). `shift` moves the texture in the left image (pixels)."""
    tex = syn.procedural_texture(rng, 512, min_wavelength=6.0) * 255.0
    d = F * B / depth
    xx, yy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))

    def view(dx):
        img = cv2.remap(tex, xx + np.float32(60 + dx - shift[0]), yy + np.float32(60 - shift[1]), cv2.INTER_LINEAR)
        return np.clip(np.rint(img + rng.normal(0, noise, img.shape)), 0, 255).astype(np.uint8)

    return view(0.0), view(d), d         # right(x) = left(x + d): x_r = x_l - d


def test_occupancy_mask_keeps_new_corners_away():
    rng = np.random.default_rng(0)
    left, _, _ = plane_pair(rng, 10.0)
    old = fe.detect(left, 60)
    mask = fe.occupancy_mask(left.shape, old, 8.0)
    new = fe.detect(left, 300, mask=mask, subpix_window=0)   # integer: as detected
    assert len(new) > 50
    dist = np.linalg.norm(new[:, None] - old[None], axis=2).min(axis=1)
    # a free pixel is >= 2 cells from each old point's cell in x or in y: > 1 cell (8 px)
    assert dist.min() > 8.0


def test_stereo_matches_on_the_epipolar_line_and_depth():
    """Fronto-parallel plane at 12 m (disparity 13.5 px): matches on the row, the
    disparity within the sub-pixel requirement, depths = f b / disparity, covariances
    2 sigma^2 (Z^2 / (f b))^2 in depth at the estimated sigma."""
    rng = np.random.default_rng(1)
    Z0 = 12.0
    left, right, d0 = plane_pair(rng, Z0)
    xl = fe.detect(left, 500)
    xr, ok = fe.match_stereo(left, right, xl)
    assert ok.sum() > 150
    dy, dd = xr[ok, 1] - xl[ok, 1], (xl[ok, 0] - xr[ok, 0]) - d0
    assert np.sqrt(np.mean(dy**2)) < SIGMA_LOC and np.sqrt(np.mean(dd**2)) < SIGMA_LOC * np.sqrt(2)
    m = fe.triangulate_matches(rig(), xl[ok], xr[ok], second_order=False)
    assert len(m) > 0.95 * ok.sum()
    Z = m.points[:, 2]
    disp = m.x_left[:, 0] - m.x_right[:, 0]
    # rectified: the optimal correction moves only y, so Z = f b / disparity exactly
    np.testing.assert_allclose(Z, F * B / disp, rtol=1e-9)
    # depth errors from the disparity errors: |dZ| = Z^2 / (f b) |dd|, first order
    assert np.sqrt(np.mean((Z - Z0) ** 2)) < Z0**2 / (F * B) * SIGMA_LOC * np.sqrt(2) * 1.05
    # covariance: first order, var Z = (Z^2 / (f b))^2 * 2 sigma^2 (both x's carry sigma)
    np.testing.assert_allclose(m.covariances[:, 2, 2], (Z**2 / (F * B)) ** 2 * 2 * m.sigma**2, rtol=1e-6)
    assert m.noise is not None and m.sigma == m.noise.sigma and 0 < m.sigma < SIGMA_LOC


def test_stereo_mismatches_dropped():
    """A match moved off its row by 1.5 px (inside the 2 px pre-filter) is a mismatch at
    the estimated sigma: triangulate_matches drops it."""
    rng = np.random.default_rng(2)
    left, right, _ = plane_pair(rng, 10.0)
    xl = fe.detect(left, 400)
    xr, ok = fe.match_stereo(left, right, xl)
    xl, xr = xl[ok], xr[ok].copy()
    bad = np.arange(0, len(xl), 10)
    xr[bad, 1] += 1.5
    m = fe.triangulate_matches(rig(), xl, xr)
    assert not np.isin(bad, m.index).any()
    assert len(m) > 0.95 * (len(xl) - len(bad))


def test_track_subpixel_shift():
    rng = np.random.default_rng(3)
    a, _, _ = plane_pair(rng, 10.0)
    rng = np.random.default_rng(3)
    b, _, _ = plane_pair(rng, 10.0, shift=(3.3, -1.7))
    x = fe.detect(a, 300)
    y, ok = fe.track(a, b, x)
    assert ok.mean() > 0.9
    err = y[ok] - (x[ok] + [3.3, -1.7])
    assert np.sqrt(np.mean(err**2)) < SIGMA_LOC


def test_bad_images():
    with pytest.raises(ValueError, match="grayscale uint8"):
        fe.detect(np.zeros((50, 50, 3), np.uint8), 10)
    with pytest.raises(ValueError, match="grayscale uint8"):
        fe.match_stereo(np.zeros((50, 50)), np.zeros((50, 50)), np.zeros((1, 2)))


# ------------------------------------------------------------ the motion
@pytest.mark.parametrize("robust", ["ransac", "gnc-tls"])
def test_motion_estimate_against_an_independent_solve(robust):
    """estimate_motion on stereo points with 25% gross outliers: the inliers found, and
    the motion equal to the ML motion of the true inliers by scipy least squares."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(4)
    r_rig = rig()
    X = np.column_stack([rng.uniform(-8, 8, 400), rng.uniform(-2, 2, 400), rng.uniform(5, 40, 400)])
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.01, 0.03, -0.005]))[0]
    T[:3, 3] = [0.05, -0.02, 0.9]
    Xn = (X - T[:3, 3]) @ T[:3, :3]                       # the points in the new frame
    sig = 0.3

    def stereo(P):
        x1, x2 = r_rig.project(P)
        return triangulate(r_rig, x1 + rng.normal(0, sig, x1.shape), x2 + rng.normal(0, sig, x2.shape), sig)

    a, b = stereo(Xn), stereo(X)
    r, rp = np.array(a.points), np.array(b.points)
    out = rng.random(400) < 0.25
    rp[out] += rng.normal(0, 2.0, (out.sum(), 3))
    est = estimate_motion(r, rp, np.array(a.covariances), np.array(b.covariances), rng=np.random.default_rng(0),
                          robust=robust)
    assert est.converged
    # a gross outlier (2 m) is never kept; an inlier rejected with probability ~1%
    assert not (est.inliers & out).any() and (est.inliers[~out]).mean() > 0.97
    ci, cpi = np.array(a.covariances)[est.inliers], np.array(b.covariances)[est.inliers]

    def resid(x):
        R = cv2.Rodrigues(x[:3])[0]
        e = rp[est.inliers] - r[est.inliers] @ R.T - x[3:]
        L = np.linalg.cholesky(cpi + np.einsum("ij,ajk,lk->ail", R, ci, R))
        return np.linalg.solve(L, e[..., None])[..., 0].ravel()

    x0 = np.r_[cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]]
    ref = least_squares(resid, x0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    # agreement: far below the estimate's own spread (its covariance ~1e-3 rad, m)
    np.testing.assert_allclose(cv2.Rodrigues(est.T[:3, :3])[0].ravel(), ref.x[:3], atol=1e-7)
    np.testing.assert_allclose(est.T[:3, 3], ref.x[3:], atol=1e-6)
    assert est.cost == pytest.approx(0.5 * np.sum(ref.fun**2), rel=1e-6)
    # fewer inliers than required: lost, not a silent identity
    with pytest.raises(DegenerateGeometryError):
        estimate_motion(r[:5], rp[:5], np.array(a.covariances)[:5], np.array(b.covariances)[:5])


def test_batched_gauss_newton_and_alignment():
    """The batched rigid alignment recovers an exact motion; the batched Gauss-Newton steps converge to the
    anisotropic ML motion from the alignment's start (vs mahalanobis2 being stationary)."""
    rng = np.random.default_rng(5)
    R = cv2.Rodrigues(np.array([0.2, -0.1, 0.3]))[0]
    t = np.array([1.0, 2.0, 3.0])
    A = rng.normal(size=(2, 6, 3))
    Rk, tk, _ = umeyama_alignment(A, A @ R.T + t)
    np.testing.assert_allclose(Rk, np.broadcast_to(R, Rk.shape), atol=1e-12)
    np.testing.assert_allclose(tk, np.broadcast_to(t, tk.shape), atol=1e-12)
    L = rng.normal(size=(2, 6, 3, 3)) * [1, 1, 5]
    cov = L @ np.swapaxes(L, -1, -2) + 0.01 * np.eye(3)
    Bp = A @ R.T + t + rng.normal(0, 0.1, A.shape)
    R0, t0, _ = umeyama_alignment(A, Bp)
    R1, t1 = gauss_newton_motion(R0, t0, A, Bp, cov * 0, cov, iterations=8)
    for h in range(2):
        f0 = mahalanobis2(R1[h], t1[h], A[h], Bp[h], cov[h] * 0, cov[h]).sum()
        for k in range(6):   # a small perturbation raises the cost
            d = np.zeros(6)
            d[k] = 1e-5
            Rp = cv2.Rodrigues(d[:3])[0] @ R1[h]
            assert mahalanobis2(Rp, t1[h] + d[3:], A[h], Bp[h], cov[h] * 0, cov[h]).sum() > f0 - 1e-9


# ------------------------------------------------------------ the engine
N_FRAMES = 6
BLANK = 3


@pytest.fixture(scope="module")
def sequence():
    """6 rendered frames, 256 x 192 px, KITTI-like rig (b = 0.54 m, f = 238 px), street
    scene at 4-32 m, 0.8 m forward per frame with yaw swings, 1 grey level of noise."""
    rng = np.random.default_rng(7)
    scene = syn.street_scene(rng)
    r = syn.kitti_like_rig((256, 192))
    poses = syn.forward_trajectory(N_FRAMES, rng=rng)
    return syn.render_sequence(scene, r, poses, noise_sigma=1.0, rng=rng)


def _inv(T):
    return np.linalg.inv(T)


def _bounds(c, sigma):
    """RMS rotation (rad) and translation (m) errors of the ML motion of this frame's
    inlier points at pixel noise `sigma`, to first order: sqrt(trace) of the blocks of
    the ML covariance (fit_pose's marginal, verified against Monte Carlo in the factor
    tests) with the stereo covariances rescaled from the estimated sigma to `sigma`
    (covariances scale with sigma^2, eq. 47): it carries the baseline, focal length and
    depths of the points."""
    import gtsam_rotfit as gr

    m = c.inliers
    C = gr.fit_pose(c.r[m], c.r_ref[m], c.cov[m] * (sigma / c.sigma) ** 2,
                    c.cov_ref[m] * (sigma / c.sigma_ref) ** 2).covariance
    return np.sqrt(np.trace(C[:3, :3])), np.sqrt(np.trace(C[3:, 3:]))


def _rel_err(P, G, k):
    E = _inv(_inv(G[k - 1]) @ G[k]) @ (_inv(P[k - 1]) @ P[k])
    return np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)), np.linalg.norm(E[:3, 3])


def test_run_odometry_accuracy(sequence):
    seq = sequence
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        calls = []
        res = run_odometry(seq, seq.rig, OdometryConfig(keep_correspondences=True),
                           progress=lambda i, n: calls.append((i, n)))
    assert calls == [(i, N_FRAMES) for i in range(1, N_FRAMES + 1)]
    assert res.poses.shape == (N_FRAMES, 4, 4) and res.frame_to_frame.shape == (N_FRAMES, 4, 4)
    np.testing.assert_allclose(res.poses[0], np.eye(4), atol=1e-9)
    assert [f.index for f in res.frames] == list(range(N_FRAMES))
    assert all(f.converged and not f.lost for f in res.frames)
    assert all(f.inliers >= 40 and f.inliers <= f.matches for f in res.frames[1:])
    assert 0 < res.sigma < SIGMA_LOC
    assert set(res.timings) == {"frontend", "motion", "backend"}
    # errors against the first-order RMS of the ML motion at SIGMA_LOC. Per frame, |e|^2
    # / trace(C) is below chi2_1(0.999) = 10.8 (the worst, one-dimensional case), so
    # |e| < 3.3 sqrt(trace); times 2 since the temporal KLT matches are less accurate
    # than the stereo ones (scale change 16% at 5 m): 7. The RMS over the 5 frames: 4.
    # Measured (seed 7): ratios 0.5-2.5 (frame to frame), 0.7-3.2 (window); RMS 1.5, 2.0
    for P in (res.frame_to_frame, res.poses):
        ratios = []
        for c in res.correspondences:
            rb, tb = _bounds(c, SIGMA_LOC)
            er, et = _rel_err(P, seq.poses, c.index)
            ratios.append((er / rb, et / tb))
        ratios = np.array(ratios)
        assert ratios.max() < 7, ratios
        assert np.sqrt(np.mean(ratios**2, axis=0)).max() < 4, ratios


def test_blank_frame_reported_lost(sequence):
    """A blank image: the frame is lost (not converged, 0 inliers), its pose carried by
    constant velocity (not identity), the next frame tracked from the last good one."""
    seq = sequence
    frames = [(l, r) for l, r in seq]
    frames[BLANK] = (np.zeros_like(frames[BLANK][0]), np.zeros_like(frames[BLANK][1]))
    with pytest.warns(ConvergenceWarning, match="lost"):
        res = run_odometry(frames, seq.rig)
    rep = res.frames[BLANK]
    assert rep.lost and not rep.converged and rep.inliers == 0 and "constant velocity" in rep.message
    assert list(res.lost) == [BLANK]
    P = res.frame_to_frame
    velocity = _inv(P[BLANK - 2]) @ P[BLANK - 1]
    np.testing.assert_allclose(P[BLANK], P[BLANK - 1] @ velocity, atol=1e-12)
    assert np.linalg.norm(P[BLANK][:3, 3] - P[BLANK - 1][:3, 3]) > 0.5       # moved ~0.8 m
    nxt = res.frames[BLANK + 1]
    assert not nxt.lost and nxt.converged and "lost frame" in nxt.message
    # across the gap (BLANK - 1 -> BLANK + 1, tracked over two frames): accurate, 0.05
    # degrees and 2 cm (the per-frame errors are ~0.02 deg, ~1 cm, see the accuracy test)
    G = seq.poses
    E = _inv(_inv(G[BLANK - 1]) @ G[BLANK + 1]) @ (_inv(P[BLANK - 1]) @ P[BLANK + 1])
    assert np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))) < 0.05
    assert np.linalg.norm(E[:3, 3]) < 0.02
    # the carried frame errs by the change of the true motion (the yaw swings), plus
    # the error of the previous estimate
    er, et = _rel_err(P, G, BLANK)
    dv = _inv(_inv(G[BLANK - 2]) @ G[BLANK - 1]) @ (_inv(G[BLANK - 1]) @ G[BLANK])
    assert er < np.arccos(np.clip((np.trace(dv[:3, :3]) - 1) / 2, -1, 1)) + np.radians(0.05)
    assert et < np.linalg.norm(dv[:3, 3]) + 0.02


def test_bad_input(sequence):
    seq = sequence
    frames = [(l, r) for l, r in seq][:2]
    with pytest.raises(ValueError, match="size"):
        run_odometry([frames[0], (frames[1][0][:-2], frames[1][1][:-2])], seq.rig)
    with pytest.raises(ValueError, match="grayscale uint8"):
        run_odometry([(frames[0][0].astype(float), frames[0][1])], seq.rig)
    with pytest.raises(ValueError, match="rectified"):
        bad = StereoRig.from_opencv(K, K, cv2.Rodrigues(np.array([0, 0.1, 0.0]))[0], [-B, 0, 0])
        run_odometry(frames, bad)
    with pytest.raises(ValueError, match="window"):
        OdometryConfig(window=-1)
    with pytest.raises(ValueError, match="at least one"):
        run_odometry([], seq.rig)


# ------------------------------------------------------------ the back-end
def test_window_weights_give_the_eliminated_cost():
    """The 2/k weights of the pairwise factors reproduce the exact cost of a landmark
    seen k times with the landmark eliminated, (1/2) sum |y_m - mean|^2 / s^2, for
    equal isotropic covariances s^2 I (the pairwise terms the windowed back-end
    used before its landmark-track factor; PointTrackFactor gives the same)."""
    import gtsam

    import gtsam_rotfit as gr

    rng = np.random.default_rng(8)
    k, n, s = 4, 7, 0.3
    Y = rng.normal(size=(k, n, 3))                 # observations, poses = identity
    cov = np.broadcast_to(s**2 * np.eye(3), (n, 3, 3))
    I = gtsam.Pose3()
    total = 0.0
    for i in range(k):
        for j in range(i + 1, k):
            f = gr.PointSetBetweenFactor(1, 2, Y[i], Y[j], cov, cov, weights=np.full(n, 2.0 / k))
            v = gtsam.Values()
            v.insert(1, I)
            v.insert(2, I)
            total += f.error(v)
    exact = 0.5 * np.sum((Y - Y.mean(axis=0)) ** 2) / s**2
    assert total == pytest.approx(exact, rel=1e-12)
    keys = [gtsam.symbol("x", i) for i in range(k)]
    track = gr.PointTrackFactor(keys, np.repeat(np.arange(k), n), np.tile(np.arange(n), k), Y.reshape(-1, 3),
                                s**2 * np.eye(3))
    v = gtsam.Values()
    for key in keys:
        v.insert(key, I)
    assert track.error(v) == pytest.approx(exact, rel=1e-12)


def test_sliding_window_holds_and_finalizes():
    """SlidingWindow on noisy 3-D observations of 150 landmarks from 6 known poses: the
    oldest pose held, poses within a few standard deviations of the truth, frames
    finalized when they leave the window."""
    from gtsam_rotfit.odometry.backend import SlidingWindow

    rng = np.random.default_rng(9)
    L = np.column_stack([rng.uniform(-10, 10, 150), rng.uniform(-2, 2, 150), rng.uniform(5, 30, 150)])
    poses = syn.forward_trajectory(6, rng=rng)
    s = 0.02                                        # m, isotropic observation noise
    win = SlidingWindow(size=3)
    for k, T in enumerate(poses):
        obs = (L - T[:3, 3]) @ T[:3, :3] + rng.normal(0, s, L.shape)
        init = T.copy()
        init[:3, 3] += rng.normal(0, 0.05, 3) if k else 0.0     # a perturbed start
        win.add(k, init, np.arange(150), obs, np.broadcast_to(s**2 * np.eye(3), (150, 3, 3)))
        assert len(win.frames) == min(k + 1, 3)
        assert set(win.final) == set(range(max(0, k - 2)))
    est = win.poses()
    assert sorted(est) == list(range(6))
    np.testing.assert_allclose(est[0], poses[0], atol=1e-5)       # held (1e-6 prior)
    # per-pose error: ~ s sqrt(2 / N) per axis from the frame before (~2.3 mm), summed
    # over up to 5 steps; 2 cm is > 8 standard deviations of that
    for k in range(6):
        assert np.linalg.norm(est[k][:3, 3] - poses[k][:3, 3]) < 0.02
