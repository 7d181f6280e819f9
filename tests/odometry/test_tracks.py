"""Stereo landmark tracks: GTSAM's shipped KITTI-00 VO files, the KITTI-like
synthetic sequence and GTSAM's stereo bundle adjustment of them."""

from __future__ import annotations

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from gtsam_rotfit.odometry import StereoTracks, kitti_like_tracks, read_gtsam_vo, stereo_ba_graph  # noqa: E402


def test_read_gtsam_vo_kitti00_counts_and_ids():
    tracks = read_gtsam_vo()
    # the shipped files: 135 poses (ids 0..153 with gaps), 88,781 observations of 26,136 landmarks
    assert (tracks.n_frames, len(tracks), tracks.n_landmarks) == (135, 88781, 26136)
    assert tracks.frame_ids[0] == 0 and tracks.frame_ids[-1] == 153
    assert np.all(np.diff(tracks.frame_ids) > 0)
    # the files' own (X, Y, Z) column is the VO's point in the camera frame: the same convention (x right,
    # y down, z forward) as the rectified triangulation of (uL, uR, v), though not from exactly these pixels
    # (measured: within 0.22% of the distance on the first 200 rows)
    raw = np.loadtxt(tracks_file("VO_stereo_factors00.txt"), max_rows=200)
    p = tracks.points_in_camera(np.arange(200))
    rel = np.linalg.norm(p - raw[:, 5:8], axis=1) / np.linalg.norm(raw[:, 5:8], axis=1)
    assert np.all(rel < 5e-3)
    assert np.array_equal(tracks.landmark_ids[tracks.landmark[:200]], raw[:, 1].astype(int))
    assert np.array_equal(tracks.frame_ids[tracks.frame[:200]], raw[:, 0].astype(int))


def tracks_file(name):
    from gtsam_rotfit.odometry.tracks import gtsam_data_dir

    return gtsam_data_dir() / name


def test_points_in_camera_equals_gtsam_backproject():
    tracks = read_gtsam_vo()
    K = gtsam.Cal3_S2Stereo(tracks.fx, tracks.fy, 0.0, tracks.cx, tracks.cy, tracks.baseline)
    cam = gtsam.StereoCamera(gtsam.Pose3(), K)
    idx = np.arange(0, len(tracks), 997)
    ours = tracks.points_in_camera(idx)
    theirs = np.array([cam.backproject(gtsam.StereoPoint2(*tracks.pixels[i])) for i in idx])
    # both evaluate the same closed form; round-off of a few operations on depths up to ~800 m
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12)


def test_kitti_like_tracks_noise_free_is_consistent():
    tracks = kitti_like_tracks(np.random.default_rng(3), n_frames=12, n_landmarks=400, sigma=0.0)
    assert (tracks.n_frames, tracks.n_landmarks, len(tracks)) == (12, 400, 400 * 6)
    T, X = tracks.true_poses, tracks.true_landmarks
    p = tracks.points_in_camera()
    world = np.einsum("mij,mj->mi", T[tracks.frame, :3, :3], p) + T[tracks.frame, :3, 3]
    # depths <= 60 m: the closed form loses ~ 60 * few eps
    np.testing.assert_allclose(world, X[tracks.landmark], atol=1e-11)
    assert p[:, 2].min() >= 4.0 and p[:, 2].max() <= 60.0
    # every landmark is seen over one run of consecutive frames
    for j in range(0, 400, 37):
        f = np.sort(tracks.frame[tracks.landmark == j])
        assert np.array_equal(f, np.arange(f[0], f[0] + 6))
    graph, values = stereo_ba_graph(tracks, sigma=0.5)
    assert graph.error(values) < 1e-15


def test_kitti_like_tracks_is_seeded_and_noisy():
    a = kitti_like_tracks(np.random.default_rng(5), n_frames=6, n_landmarks=100, sigma=0.5)
    b = kitti_like_tracks(np.random.default_rng(5), n_frames=6, n_landmarks=100, sigma=0.5)
    c = kitti_like_tracks(np.random.default_rng(5), n_frames=6, n_landmarks=100, sigma=0.0)
    assert np.array_equal(a.pixels, b.pixels)
    d = (a.pixels - c.pixels).ravel()
    # 900 draws of N(0, 0.25): the sample sd within ~5 standard errors (0.5 / sqrt(2 * 900) = 0.012)
    assert abs(d.std() - 0.5) < 0.06


def test_bad_input_messages():
    with pytest.raises(ValueError, match="Expected `rng`"):
        kitti_like_tracks(0)
    with pytest.raises(ValueError, match=r"Expected `poses` of shape \(K, 4, 4\)"):
        StereoTracks(1.0, 1.0, 0.0, 0.0, 0.5, np.eye(4), [0], [0], [[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="frame indices"):
        StereoTracks(1.0, 1.0, 0.0, 0.0, 0.5, np.eye(4)[None], [1], [0], [[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="Expected finite pixels"):
        StereoTracks(1.0, 1.0, 0.0, 0.0, 0.5, np.eye(4)[None], [0], [0], [[np.nan, 0.0, 0.0]])
