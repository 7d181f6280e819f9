"""The ISAM2 back-end on landmark tracks (odometry.isam2): frame by frame on
a synthetic KITTI-like sequence, it reaches the batch optimum of the same
track factors (odometry.track_graph) and stays near the truth."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam_rotfit.odometry import track_graph as tg
from gtsam_rotfit.odometry.isam2 import Isam2Tracks
from gtsam_rotfit.odometry.tracks import kitti_like_tracks


def _feed(tracks, backend, poses):
    idx, sp = tg.track_observations(tracks)
    pts, covs = sp.points, sp.covariances
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    for k in range(tracks.n_frames):
        s = np.flatnonzero(fr == k)
        backend.add(k, poses[k], lm[s], pts[s], covs[s])
    return backend.poses()


def _drifted(tracks, rng, rot=2e-3, trans=0.02):
    """The truth with a random-walk drift of the relative motions (a VO-like start)."""
    T = tracks.true_poses
    out = [T[0]]
    for k in range(1, len(T)):
        rel = np.linalg.solve(T[k - 1], T[k])
        noise = gtsam.Pose3.Expmap(np.r_[rot * rng.normal(size=3), trans * rng.normal(size=3)]).matrix()
        out.append(out[-1] @ rel @ noise)
    return np.array(out)


def test_isam2_reaches_the_batch_optimum_of_the_track_factors():
    rng = np.random.default_rng(0)
    tracks = kitti_like_tracks(rng, n_frames=12, n_landmarks=400, track_length=5)
    start = _drifted(tracks, rng)
    # converged: relinearized below 1e-4 (~0.02 of the marginal sd), three
    # updates per frame, and every gap bridged
    b = Isam2Tracks(relinearize_threshold=1e-4, updates=3, max_gap=tracks.n_frames)
    est = _feed(tracks, b, start)
    assert len(b.frame_times) == tracks.n_frames
    g, v = tg.track_graph(tracks, initial_poses=start)
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-12)
    p.setAbsoluteErrorTol(0.0)
    batch = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
    m = gtsam.Marginals(g, batch)
    worst = 0.0
    for k in range(tracks.n_frames):
        key = gtsam.symbol("x", k)
        xi = gtsam.Pose3.Logmap(batch.atPose3(key).between(gtsam.Pose3(est[k])))
        C = m.marginalCovariance(key) if k else np.eye(6) * 1e-12
        worst = max(worst, float(np.sqrt(xi @ np.linalg.solve(C, xi))) if k else float(np.abs(xi).max()))
    # the same optimum (measured: < 1e-3 sd)
    assert worst < 0.01, worst
    # and near the truth: the last position within 20 cm over 11 m (measured
    # 14 cm: covariances at the triangulated points, whose correlation with
    # the noise shortens each step by ~1 cm at 0.5 px, docs/derivations.md
    # section 11 (b); the batch solve_track_graph re-evaluates them)
    err = np.linalg.norm(est[tracks.n_frames - 1][:3, 3] - tracks.true_poses[-1][:3, 3])
    assert err < 0.2, err


def test_isam2_reset_ends_tracks_and_keeps_going():
    rng = np.random.default_rng(1)
    tracks = kitti_like_tracks(rng, n_frames=6, n_landmarks=200, track_length=3)
    idx, sp = tg.track_observations(tracks)
    pts, covs = sp.points, sp.covariances
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    b = Isam2Tracks()
    for k in range(tracks.n_frames):
        if k == 3:
            b.reset()
        s = np.flatnonzero(fr == k)
        b.add(k, tracks.true_poses[k], lm[s], pts[s], covs[s])
    est = b.poses()
    assert sorted(est) == list(range(6))
    for k in range(6):  # frame 3 held at the previous estimate composed with the given motion
        assert np.linalg.norm(est[k][:3, 3] - tracks.true_poses[k][:3, 3]) < 0.1


def test_isam2_parameters_are_checked():
    with pytest.raises(ValueError, match="relinearize_threshold"):
        Isam2Tracks(relinearize_threshold=0.0)
    with pytest.raises(ValueError, match="updates"):
        Isam2Tracks(updates=0)
    with pytest.raises(ValueError, match="max_gap"):
        Isam2Tracks(max_gap=-1)
