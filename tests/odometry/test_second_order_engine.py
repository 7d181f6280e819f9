"""The odometry engine to second order: the final motion of a frame pair from
de-biased points with covariances at the fused points, the back-end's
covariances at the fused landmarks, and the step lengths of the whole engine
against the truth of a simulated KITTI-like sequence (unbiased by default,
biased by O(sigma^2) with ``second_order=False``)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from gtsam_rotfit.odometry import frontend as fe
from gtsam_rotfit.odometry.backend import SlidingWindow, WindowFrame
from gtsam_rotfit.odometry.motion import estimate_motion
from gtsam_rotfit.odometry.pipeline import OdometryConfig, run_odometry
from gtsam_rotfit.stereo import StereoRig, link_covariances

from helpers.feature_world import FeatureWorld, step_errors

FX, B = 718.856, 0.537


def _rig():
    K = np.array([[FX, 0.0, 607.19], [0.0, FX, 185.22], [0.0, 0.0, 1.0]])
    return StereoRig.from_opencv(K, K, np.eye(3), [-B, 0.0, 0.0], image_size=(1241, 376))


def _frame_pair(rng, n=300, sigma=0.5, outliers=30):
    """Stereo matches of n landmarks at 5-40 m in two frames 1 m apart (a 1 degree yaw),
    pixel noise sigma on x, y, x', y'; the first `outliers` of the second frame moved
    by 2 m. Returns (rig, matches of the new frame, of the reference, the true motion)."""
    rig = _rig()
    X = np.column_stack([rng.uniform(-15, 15, n), rng.uniform(-2, 1.5, n), rng.uniform(5, 40, n)])
    a = np.deg2rad(1.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([0.02, 0.0, 1.0])
    Xn = (X - t) @ R                         # r' = R r + t: X (reference) = R Xn + t
    Xn[:outliers] += rng.normal(0, 2.0, (outliers, 3))

    def observe(P):
        x1, x2 = rig.project(P)
        return x1 + sigma * rng.standard_normal(x1.shape), x2 + sigma * rng.standard_normal(x2.shape)

    mr = fe.triangulate_matches(rig, *observe(X), sigma=sigma, second_order=False)
    mn = fe.triangulate_matches(rig, *observe(Xn), sigma=sigma, second_order=False)
    common, ir, jn = np.intersect1d(mr.index, mn.index, return_indices=True)
    return rig, mn, mr, ir, jn, R, t


def test_final_motion_is_the_ml_at_the_fused_points():
    """estimate_motion(stereo=...) keeps the first-order inlier set and returns the
    exact ML of the de-biased inlier points with the covariances of link_covariances
    (which is solved independently by pose_ml): equal to 1e-4 of a standard deviation
    (both fits stop within 1e-6 standard deviations of the optimum; LM's round-off
    floor reaches ~5e-6 on some frames, see motion.MOTION_ACCEPT_TOL)."""
    rng = np.random.default_rng(3)
    rig, mn, mr, ir, jn, R, t = _frame_pair(rng)
    args = (mn.points[jn], mr.points[ir], mn.covariances[jn], mr.covariances[ir])
    first = estimate_motion(*args, rng=np.random.default_rng(0))
    second = estimate_motion(*args, rng=np.random.default_rng(0), stereo=(mn.stereo[jn], mr.stereo[ir]))
    np.testing.assert_array_equal(first.inliers, second.inliers)
    assert second.converged and "second order" in second.message
    sel = np.flatnonzero(second.inliers)
    ref = link_covariances(mn.stereo[jn][sel], mr.stereo[ir][sel]).pose
    d = np.concatenate([np.zeros(3), second.T[:3, 3] - ref.t])
    w = np.array(ref.R).T @ second.T[:3, :3]
    d[:3] = [w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]]
    d[:3] *= 0.5
    d[3:] = np.array(ref.R).T @ d[3:]         # body-frame translation (Pose3 tangent)
    assert float(d @ np.linalg.solve(second.covariance, d)) < 1e-8
    # and it is not the first-order motion: they differ by the O(sigma^2) bias
    assert np.linalg.norm(first.T[:3, 3] - second.T[:3, 3]) > 1e-4


def test_estimate_motion_checks_stereo():
    rng = np.random.default_rng(4)
    rig, mn, mr, ir, jn, R, t = _frame_pair(rng, outliers=0)
    args = (mn.points[jn], mr.points[ir], mn.covariances[jn], mr.covariances[ir])
    with pytest.raises(ValueError, match=r"Expected `stereo` to be a pair of StereoPoints, got ndarray"):
        estimate_motion(*args, stereo=mn.points)
    with pytest.raises(ValueError, match=r"Expected `stereo` to hold the \d+ rows of `r` and `rp`, got \d+ and \d+"):
        estimate_motion(*args, stereo=(mn.stereo, mr.stereo[ir][:5]))
    with pytest.raises(ValueError, match=r"Expected `stereo` to be two StereoPoints, got ndarray and StereoPoints"):
        estimate_motion(*args, stereo=(mn.points[jn], mr.stereo[ir]))


def test_config_second_order_is_a_flag():
    assert OdometryConfig().second_order is True
    with pytest.raises(ValueError, match=r"Expected `second_order` to be True or False, got 'no'"):
        OdometryConfig(second_order="no")


def test_window_covariances_at_the_fused_landmarks():
    """SlidingWindow.covariances_at_landmarks, against a direct computation: each landmark
    seen twice or more is the information-weighted world mean of its observations, and
    each of its observations' covariances is the stereo model's at that mean seen from
    its frame; a landmark seen once keeps its covariance. Tolerance: the 3 x 3 solves
    carry eps x cond (cond ~ (Z / b)^2 <= 3e3 at 30 m) relative error in the landmark,
    times 4 in the covariance (~ Z^4): 3e-12; 1e-10 leaves a margin of 30."""
    rng = np.random.default_rng(5)
    rig = _rig()
    X = np.column_stack([rng.uniform(-10, 10, 40), rng.uniform(-2, 1, 40), rng.uniform(6, 30, 40)])
    T0, T1 = np.eye(4), np.eye(4)
    a = np.deg2rad(2.0)
    T1[:3, :3] = [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
    T1[:3, 3] = [0.1, 0.0, 1.0]
    ids0, ids1 = np.arange(0, 30), np.arange(10, 40)      # 10..29 in both frames
    ms = []
    for T, ids in ((T0, ids0), (T1, ids1)):
        x1, x2 = rig.project((X[ids] - T[:3, 3]) @ T[:3, :3])
        m = fe.triangulate_matches(rig, x1 + 0.5 * rng.standard_normal(x1.shape),
                                   x2 + 0.5 * rng.standard_normal(x2.shape), sigma=0.5)
        assert len(m) == len(ids)
        ms.append(m)
    win = SlidingWindow(size=3)
    perm = rng.permutation(len(ids0))                     # add() sorts by id
    m0, m1 = ms
    win.add(0, T0, ids0[perm], m0.stereo.points[perm], m0.covariances[perm], m0.stereo[perm])   # no solve yet
    win.frames.append(WindowFrame(1, T1, ids1, np.asarray(m1.stereo.points), m1.covariances.copy(), m1.stereo))
    before = [f.covariances.copy() for f in win.frames]
    win.covariances_at_landmarks()
    for lid in (10, 17, 29):
        i0, i1 = lid, lid - 10
        y0 = T0[:3, :3] @ m0.stereo.points[i0] + T0[:3, 3]
        y1 = T1[:3, :3] @ m1.stereo.points[i1] + T1[:3, 3]
        W0 = np.linalg.inv(T0[:3, :3] @ before[0][i0] @ T0[:3, :3].T)
        W1 = np.linalg.inv(T1[:3, :3] @ before[1][i1] @ T1[:3, :3].T)
        Xf = np.linalg.solve(W0 + W1, W0 @ y0 + W1 @ y1)
        for f, T, m, i, b in ((win.frames[0], T0, m0, i0, before[0]), (win.frames[1], T1, m1, i1, before[1])):
            expect = m.stereo[np.array([i])].covariances_at(((Xf - T[:3, 3]) @ T[:3, :3])[None])[0]
            np.testing.assert_allclose(f.covariances[i], expect, rtol=1e-10)
            assert not np.allclose(f.covariances[i], b[i], rtol=1e-6)
    np.testing.assert_array_equal(win.frames[0].covariances[:10], before[0][:10])   # seen once
    np.testing.assert_array_equal(win.frames[1].covariances[20:], before[1][20:])


def _engine_steps(seeds, n_frames, **config):
    """Per run, the step-length errors (m) of the windowed poses and of the frame-to-frame chain."""
    out = []
    for seed in seeds:
        world = FeatureWorld(np.random.default_rng(seed), sigma=0.5, n_frames=n_frames)
        with world.patched(), warnings.catch_warnings():
            warnings.simplefilter("error")
            res = run_odometry(world.frames(), world.rig, OdometryConfig(**config))
        assert not res.lost.any() and all(f.converged for f in res.frames)
        out.append((step_errors(res.poses, world.true_poses), step_errors(res.frame_to_frame, world.true_poses)))
    return out


def test_engine_step_lengths_unbiased_by_default():
    """The engine on a simulated KITTI-like sequence (0.5 px on x, y, x', y'; 14 steps of
    1 m): the mean step-length error within 3 standard errors of 0 by default, beyond 4
    with second_order=False (measured there: -5.3 mm per frame, 9.5 standard errors;
    by default +0.3 mm, 0.7 standard errors).
    The standard error is sd / sqrt(steps): adjacent steps share a frame's noise and are
    negatively correlated, so it over-states the error of the mean (conservative for
    the first bound; the slow test uses the spread of independent runs instead)."""
    for so, check in ((True, lambda z: abs(z) < 3), (False, lambda z: z < -4)):
        (ew, ef), = _engine_steps([11], 15, second_order=so)
        for e in (ew, ef):
            z = e.mean() / (e.std(ddof=1) / np.sqrt(e.size))
            assert check(z), (so, 1e3 * e.mean(), z)


@pytest.mark.slow
def test_engine_step_lengths_unbiased_monte_carlo():
    """As above over 8 independent 30-frame sequences, the standard error from the spread
    of the runs' mean step errors (independent runs): within 3 of 0 by default, beyond
    5 with second_order=False."""
    seeds = range(100, 108)
    for so in (True, False):
        runs = _engine_steps(seeds, 30, second_order=so)
        for which in (0, 1):
            means = np.array([r[which].mean() for r in runs])
            z = means.mean() / (means.std(ddof=1) / np.sqrt(means.size))
            assert (abs(z) < 3) if so else (z < -5), (so, which, 1e3 * means.mean(), z)
