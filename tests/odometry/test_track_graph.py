"""odometry.track_graph: the observations the 3-D methods use (disparity cut,
landmarks seen twice, the stereo layer's points), the fused landmarks and
covariances (against the track factor's eliminated landmarks and the stereo
layer's covariances_at), and the pose graphs and the second-order solve on a
small synthetic sequence (near the truth from a perturbed start)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.odometry import track_graph as tg
from gtsam_rotfit.odometry.tracks import kitti_like_tracks
from gtsam_rotfit.stereo import triangulate_rectified


@pytest.fixture(scope="module")
def tracks():
    return kitti_like_tracks(np.random.default_rng(3), n_frames=8, n_landmarks=300, track_length=4, sigma=0.5)


def test_observations_are_the_stereo_layers_points_above_the_disparity_cut(tracks):
    idx, sp = tg.track_observations(tracks, sigma=0.5, min_disparity=10.0)
    d = tracks.pixels[idx, 0] - tracks.pixels[idx, 1]
    assert (d > 10.0).all() and len(sp) == idx.size
    lm, fr = tracks.landmark[idx], tracks.frame[idx]
    for l in np.unique(lm):
        assert np.unique(fr[lm == l]).size >= 2
    ref = triangulate_rectified(tracks.rig(), tracks.pixels[idx], 0.5)
    np.testing.assert_array_equal(sp.points, ref.points)
    np.testing.assert_array_equal(sp.covariances, ref.covariances)
    assert tg.track_observations(tracks)[0].size > idx.size
    first = tg.track_observations(tracks, sigma=0.5, second_order=False)[1]
    assert not first.second_order and not np.array_equal(first.points, tg.track_observations(tracks, sigma=0.5)[1].points)
    with pytest.raises(ValueError, match="positive pixel sigma"):
        tg.track_observations(tracks, sigma=0.0)
    with pytest.raises(ValueError, match="at least two frames"):
        tg.track_observations(tracks, min_disparity=1e6)


def test_fused_landmarks_are_the_track_factors_and_covariances_are_evaluated_there(tracks):
    idx, sp = tg.track_observations(tracks, sigma=0.5)
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    labels, X = tg.fused_landmarks(fr, lm, sp.points, sp.covariances, tracks.true_poses)
    f = gr.PointTrackFactor([gtsam.symbol("x", k) for k in range(tracks.n_frames)], fr, lm, sp.points,
                            sp.covariances)
    labels_f, X_f = f.landmarks(tg.pose_values(tracks.true_poses))
    np.testing.assert_array_equal(labels, labels_f)
    np.testing.assert_allclose(X, X_f, rtol=0, atol=1e-9 * np.abs(X).max())
    C = tg.fused_covariances(fr, lm, sp, tracks.true_poses)
    T = tracks.true_poses[fr]
    u = np.einsum("mji,mj->mi", T[:, :3, :3], X[np.searchsorted(labels, lm)] - T[:, :3, 3])
    np.testing.assert_allclose(C, sp.covariances_at(u), rtol=1e-12, atol=0)


@pytest.mark.parametrize("kind", ["track", "pairs", "chain"])
def test_graphs_solve_near_the_truth(tracks, kind):
    if kind == "track":
        g, v = tg.track_graph(tracks, sigma=0.5)
    else:
        g, v = tg.pairwise_graph(tracks, sigma=0.5, steps=(1, 2) if kind == "pairs" else (1,))
    est = gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    # 7 m of travel, 0.5 px: the last pose within 10 cm and 0.2 degrees of the truth
    T = est.atPose3(gtsam.symbol("x", tracks.n_frames - 1))
    d = gtsam.Pose3(tracks.true_poses[-1]).between(T)
    assert np.linalg.norm(d.translation()) < 0.1
    assert np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(d.rotation()))) < 0.2


def test_second_order_solve_is_the_fixed_point_and_near_the_truth(tracks):
    """From poses perturbed by 5 cm / 0.1 deg: each pass re-evaluates the
    covariances at the landmarks fused at its start; the result is the LM
    optimum of its last graph (converged further, it moves < 0.05 sd) and
    within 5 cm of the truth; the first-order solve is the LM optimum of the
    triangulated points' covariances."""
    rng = np.random.default_rng(4)
    start = tracks.true_poses.copy()
    for k in range(1, tracks.n_frames):
        start[k] = start[k] @ gtsam.Pose3.Expmap(np.r_[np.radians(0.1) * rng.normal(size=3),
                                                       0.05 * rng.normal(size=3)]).matrix()
    for second_order in (True, False):
        s = tg.solve_track_graph(tracks, initial_poses=start, sigma=0.5, second_order=second_order)
        assert s.passes == (tg.PASSES if second_order else 1) and s.poses.shape == (tracks.n_frames, 4, 4)
        if second_order:  # the last pass's change is small against the 5 cm / 0.1 deg start error
            assert s.last_step[0] < 2e-4 and s.last_step[1] < 0.005, s.last_step
        else:  # the LM solve's own change: of the start error's size
            assert s.last_step[1] > 0.01, s.last_step
        p = gtsam.LevenbergMarquardtParams()
        p.setRelativeErrorTol(1e-12)
        opt = gtsam.LevenbergMarquardtOptimizer(s.graph, s.values, p).optimize()
        m = gtsam.Marginals(s.graph, opt)
        for k in range(1, tracks.n_frames):
            key = gtsam.symbol("x", k)
            xi = gtsam.Pose3.Logmap(opt.atPose3(key).between(gtsam.Pose3(s.poses[k])))
            assert np.sqrt(xi @ np.linalg.solve(m.marginalCovariance(key), xi)) < 0.05
        err = np.linalg.norm(s.poses[:, :3, 3] - tracks.true_poses[:, :3, 3], axis=1).max()
        assert err < 0.05, err
    with pytest.raises(ValueError, match="passes"):
        tg.solve_track_graph(tracks, passes=0)
