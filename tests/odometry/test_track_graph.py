"""odometry.track_graph: the first-order stereo covariances (against a
numerical Jacobian of the closed-form triangulation), the depth cut, and the
pose graphs of track factors and pairwise links on a small synthetic
sequence (near the truth from the truth)."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from gtsam_rotfit.odometry import track_graph as tg
from gtsam_rotfit.odometry.tracks import kitti_like_tracks


@pytest.fixture(scope="module")
def tracks():
    return kitti_like_tracks(np.random.default_rng(3), n_frames=8, n_landmarks=300, track_length=4)


def test_stereo_covariances_are_the_first_order_covariance_of_the_closed_form(tracks):
    """J diag(s^2) J^T with J by central differences (step 1e-5 px:
    truncation ~(1e-5 / d)^2, round-off ~eps Z / 1e-5; 1e-7 relative)."""
    idx = np.arange(0, len(tracks), 97)
    s = 0.7
    C = tg.stereo_covariances(tracks, idx, s)
    J = np.zeros((idx.size, 3, 3))
    h = 1e-5
    for c in range(3):
        up, dn = tracks.pixels.copy(), tracks.pixels.copy()
        up[:, c] += h
        dn[:, c] -= h
        J[:, :, c] = (replace(tracks, pixels=up).points_in_camera(idx)
                      - replace(tracks, pixels=dn).points_in_camera(idx)) / (2 * h)
    ref = s**2 * J @ np.swapaxes(J, 1, 2)
    rel = np.abs(C - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))
    assert rel.max() < 1e-7, rel.max()
    with pytest.raises(ValueError, match="positive pixel sigma"):
        tg.stereo_covariances(tracks, idx, 0.0)


def test_depth_cut_and_landmarks_seen_twice(tracks):
    idx, pts, covs = tg.track_observations(tracks, max_depth=20.0)
    assert (pts[:, 2] <= 20.0).all() and covs.shape == (idx.size, 3, 3)
    lm, fr = tracks.landmark[idx], tracks.frame[idx]
    for l in np.unique(lm)[:20]:
        assert np.unique(fr[lm == l]).size >= 2
    assert tg.track_observations(tracks, max_depth=None)[0].size > idx.size


@pytest.mark.parametrize("kind", ["track", "pairs", "chain"])
def test_graphs_solve_near_the_truth(tracks, kind):
    if kind == "track":
        g, v = tg.track_graph(tracks)
    else:
        g, v = tg.pairwise_graph(tracks, steps=(1, 2) if kind == "pairs" else (1,))
    est = gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    # 7 m of travel, 0.5 px: the last pose within 10 cm and 0.2 degrees of the truth
    T = est.atPose3(gtsam.symbol("x", tracks.n_frames - 1))
    d = gtsam.Pose3(tracks.true_poses[-1]).between(T)
    assert np.linalg.norm(d.translation()) < 0.1
    assert np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(d.rotation()))) < 0.2
