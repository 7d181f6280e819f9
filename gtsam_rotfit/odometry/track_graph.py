"""Pose graphs of stereo landmark tracks on the package's 3-D factors.

From a :class:`~gtsam_rotfit.odometry.tracks.StereoTracks` (pixels of a
rectified rig), each observation becomes a 3-D point in its camera's frame
(the closed-form rectified triangulation) with the first-order covariance of
that closed form under GTSAM's pixel model, independent noise sigma on uL,
uR and v:

    C = J diag(sigma^2, sigma^2, sigma^2) J^T,   J = d(X, Y, Z) / d(uL, uR, v)

with d = uL - uR, Z = fx b / d, X = b (uL - cx) / d, Y = b fx (v - cy) / (fy d):

    dZ = (-Z / d, Z / d, 0),  dX = (b / d - X / d, X / d, 0),
    dY = (-Y / d, Y / d, Z / fy).

(``stereo.triangulate(rig, (uL, v), (uR, v))`` treats the row as two
measurements instead, which halves the variance along v.)

The first-order covariance is a poor model of far points (small disparity:
the depth's distribution is skewed, its error not small against Z), so the
3-D methods use observations up to a depth cut (``max_depth``, default
:data:`DEFAULT_MAX_DEPTH`); GTSAM's pixel BA uses all.

Graphs (poses ``X(k)``; the first pose held by a tight prior):

- :func:`track_graph`: :class:`~gtsam_rotfit.PointTrackFactor` s, every
  landmark eliminated exactly, landmarks grouped by the frame where their
  track starts (one factor per ``group`` start frames: each factor's keys are
  the frames its tracks span, so the graph stays banded);
- :func:`pairwise_graph`: ``PointSetBetweenFactor`` links k -> k + s for
  s in ``steps`` (k -> k+1 alone: the chain) between the frames sharing the
  landmark, each link the exact ML cost of its two observations, landmark l's
  links weighted (n_l - 1) / (its number of links) so that they add up to its
  n_l - 1 independent differences (weight 1 in the chain).
"""

from __future__ import annotations

import numpy as np

__all__ = ["stereo_covariances", "track_observations", "track_graph", "pairwise_graph", "DEFAULT_MAX_DEPTH",
           "pose_values", "HOLD_SIGMA"]

#: Depth cut of the 3-D methods (m): KITTI's rig (fx b = 386 px m) has a
#: disparity of 9.7 px there, a first-order depth error of 15 % at 1 px.
DEFAULT_MAX_DEPTH = 40.0
#: The held first pose's standard deviation (rad, m).
HOLD_SIGMA = 1e-6


def stereo_covariances(tracks, index=None, sigma: float | None = None) -> np.ndarray:
    """First-order covariances (n, 3, 3) of :meth:`StereoTracks.points_in_camera`
    for observations ``index`` (all by default), pixel noise ``sigma``
    (default ``tracks.sigma``, else 1 px) on each of uL, uR, v (module docstring)."""
    s = tracks.sigma if sigma is None else sigma
    s = 1.0 if s is None else float(s)
    if not s > 0:
        raise ValueError(f"Expected a positive pixel sigma, got {s}")
    px = tracks.pixels if index is None else tracks.pixels[index]
    P = tracks.points_in_camera(index)
    d = px[:, 0] - px[:, 1]
    X, Y, Z = P.T
    J = np.zeros((P.shape[0], 3, 3))
    J[:, 0, 0], J[:, 0, 1] = tracks.baseline / d - X / d, X / d
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = -Y / d, Y / d, Z / tracks.fy
    J[:, 2, 0], J[:, 2, 1] = -Z / d, Z / d
    return s**2 * J @ np.swapaxes(J, 1, 2)


def track_observations(tracks, *, max_depth: float | None = DEFAULT_MAX_DEPTH, sigma: float | None = None):
    """(index, points, covariances) of the observations used by the 3-D
    methods: positive disparity, depth <= ``max_depth`` (None: all), and
    landmarks left with >= 2 observations from >= 2 frames."""
    P = tracks.points_in_camera()
    ok = (tracks.pixels[:, 0] - tracks.pixels[:, 1]) > 0
    if max_depth is not None:
        ok &= P[:, 2] <= max_depth
    idx = np.flatnonzero(ok)
    lm, fr = tracks.landmark[idx], tracks.frame[idx]
    # landmarks seen from at least two frames
    cells = np.unique(lm * tracks.n_frames + fr)
    n_frames = np.bincount(cells // tracks.n_frames, minlength=tracks.n_landmarks)
    idx = idx[n_frames[lm] >= 2]
    return idx, P[idx], stereo_covariances(tracks, idx, sigma)


def _key(k: int) -> int:
    import gtsam

    return gtsam.symbol("x", int(k))


def pose_values(poses):
    """gtsam.Values of ``X(k)`` = poses[k] (camera-to-world 4x4)."""
    import gtsam

    v = gtsam.Values()
    for k, T in enumerate(np.asarray(poses, dtype=np.float64)):
        v.insert(_key(k), gtsam.Pose3(T))
    return v


def _held_graph(first_pose):
    import gtsam

    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(_key(0), gtsam.Pose3(np.asarray(first_pose, dtype=np.float64)),
                                 gtsam.noiseModel.Isotropic.Sigma(6, HOLD_SIGMA)))
    return g


def track_graph(tracks, *, initial_poses=None, max_depth: float | None = DEFAULT_MAX_DEPTH,
                sigma: float | None = None, group: int = 1, compressed: bool | None = None):
    """The poses' graph of :class:`~gtsam_rotfit.PointTrackFactor` s of
    ``tracks`` and its initial values (module docstring).

    Returns
    -------
    graph : gtsam.NonlinearFactorGraph
    values : gtsam.Values
        ``initial_poses`` (default ``tracks.poses``).
    """
    from ..factors.track import PointTrackFactor

    if int(group) < 1:
        raise ValueError(f"Expected `group` >= 1, got {group!r}")
    poses = tracks.poses if initial_poses is None else np.asarray(initial_poses, dtype=np.float64)
    idx, pts, covs = track_observations(tracks, max_depth=max_depth, sigma=sigma)
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    start = np.full(tracks.n_landmarks, np.iinfo(np.int64).max)
    np.minimum.at(start, lm, fr)
    chunk = start[lm] // int(group)
    g = _held_graph(poses[0])
    order = np.argsort(chunk, kind="stable")
    bounds = np.flatnonzero(np.diff(chunk[order])) + 1
    for part in np.split(order, bounds):  # one factor per chunk of start frames
        frames = np.unique(fr[part])
        g.add(PointTrackFactor([_key(k) for k in frames], np.searchsorted(frames, fr[part]), lm[part], pts[part],
                               covs[part], compressed=compressed))
    return g, pose_values(poses)


def pairwise_graph(tracks, *, steps=(1, 2), initial_poses=None, max_depth: float | None = DEFAULT_MAX_DEPTH,
                   sigma: float | None = None):
    """The poses' graph of compressed ``PointSetBetweenFactor`` links
    k -> k + s, s in ``steps`` (``(1,)``: the chain), over the landmarks seen
    in both frames, each term weighted 2 / n_l (n_l the landmark's
    observations), and its initial values."""
    from ..factors.pose import PointSetBetweenFactor

    poses = tracks.poses if initial_poses is None else np.asarray(initial_poses, dtype=np.float64)
    idx, pts, covs = track_observations(tracks, max_depth=max_depth, sigma=sigma)
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    n_obs = np.bincount(lm, minlength=tracks.n_landmarks)
    n_links = sum(np.maximum(n_obs - int(s), 0) for s in steps)
    weight = np.where(n_links > 0, (n_obs - 1) / np.maximum(n_links, 1), 0.0)
    g = _held_graph(poses[0])
    K = tracks.n_frames
    by_frame = [np.flatnonzero(fr == k) for k in range(K)]
    for s in steps:
        for k in range(K - int(s)):  # one factor per frame pair
            a, b = by_frame[k], by_frame[k + int(s)]
            _, ia, ib = np.intersect1d(lm[a], lm[b], return_indices=True)
            if ia.size < 3:
                continue
            ia, ib = a[ia], b[ib]
            g.add(PointSetBetweenFactor(_key(k), _key(k + int(s)), pts[ia], pts[ib], covs[ia], covs[ib],
                                        weights=weight[lm[ia]], compressed=True))
    return g, pose_values(poses)
