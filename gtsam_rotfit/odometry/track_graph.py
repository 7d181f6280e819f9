"""Pose graphs of stereo landmark tracks on the package's 3-D factors.

From a :class:`~gtsam_rotfit.odometry.tracks.StereoTracks` (pixels (uL, uR, v)
of a rectified rig), each observation becomes a 3-D point in its camera's
frame by :func:`gtsam_rotfit.stereo.triangulate_rectified` (GTSAM's pixel
model: noise sigma on each of uL, uR and one v; the exact first-order
covariance), de-biased to second order by default
(``docs/derivations.md``, section 11), as the README's stereo back-end
example does. Observations with a disparity below ``min_disparity`` are
dropped, and so are landmarks left with fewer than two frames.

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

Covariances at the fused landmarks
----------------------------------
A covariance evaluated at the noisy point is correlated with that point's
noise, which biases the weighted fit by O(sigma^2) whatever the number of
points (``docs/derivations.md``, section 11 (b)). The landmark fused over
all its observations at given poses (the information-weighted mean, the
track factor's eliminated landmark) is uncorrelated with each observation's
residual at first order, so :func:`fused_covariances` evaluates every
observation's covariance there (``StereoPoints.covariances_at``), and
:func:`solve_track_graph` iterates: covariances fused at the current poses,
one Gauss-Newton step of the track graph, until the step is below a
fraction of the poses' standard deviations. With ``second_order=False``:
the first-order covariances at the measured points, one LM solve.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

__all__ = ["track_observations", "fused_landmarks", "fused_covariances", "track_graph", "pairwise_graph",
           "solve_track_graph", "TrackSolution", "pose_values", "DEFAULT_MIN_DISPARITY", "HOLD_SIGMA", "PASSES",
           "PASS_ITERATIONS"]

#: Disparity cut of the 3-D methods (px): at or below it a point is too far
#: for its first-order covariance (KITTI's rig at 0.5 px: 770 m).
DEFAULT_MIN_DISPARITY = 0.5
#: The held first pose's standard deviation (rad, m).
HOLD_SIGMA = 1e-6
#: solve_track_graph's passes (covariances fused at the current poses, then
#: LM) and LM iterations per pass.
PASSES = 3
PASS_ITERATIONS = 1


def track_observations(tracks, *, sigma: float | None = None, min_disparity: float = DEFAULT_MIN_DISPARITY,
                       second_order: bool = True):
    """(index, points) of the observations used by the 3-D methods.

    Disparity > ``min_disparity``, landmarks left with observations from at
    least two frames; ``points`` the :class:`~gtsam_rotfit.stereo.StereoPoints`
    of ``triangulate_rectified(tracks.rig(), pixels, sigma, second_order=...)``
    (``sigma`` default ``tracks.sigma``, else 1 px), in the observing
    camera's frame.
    """
    from ..stereo import triangulate_rectified

    s = tracks.sigma if sigma is None else sigma
    s = 1.0 if s is None else float(s)
    if not s > 0:
        raise ValueError(f"Expected a positive pixel sigma, got {s}")
    ok = (tracks.pixels[:, 0] - tracks.pixels[:, 1]) > float(min_disparity)
    idx = np.flatnonzero(ok)
    lm, fr = tracks.landmark[idx], tracks.frame[idx]
    cells = np.unique(lm * tracks.n_frames + fr)
    n_frames = np.bincount(cells // tracks.n_frames, minlength=tracks.n_landmarks)
    idx = idx[n_frames[lm] >= 2]
    if idx.size == 0:
        raise ValueError("Expected landmarks seen from at least two frames above the disparity cut, got none")
    return idx, triangulate_rectified(tracks.rig(), tracks.pixels[idx], s, second_order=second_order)


def fused_landmarks(frame, landmark, points, covariances, poses):
    """The landmarks fused over their observations at ``poses``: the
    information-weighted means in the world, (labels (L,), X (L, 3)).

    ``frame`` (M,) indexes ``poses`` (F, 4, 4) camera-to-world; ``points``
    (M, 3) and ``covariances`` (M, 3, 3) in the camera frames. The same
    landmarks as :meth:`PointTrackFactor.landmarks` of these observations.
    """
    import scipy.sparse as sp

    poses = np.asarray(poses, dtype=np.float64)
    R, t = poses[frame, :3, :3], poses[frame, :3, 3]
    y = np.einsum("mij,mj->mi", R, points) + t
    W = R @ np.linalg.inv(covariances) @ np.swapaxes(R, 1, 2)
    labels, inv = np.unique(landmark, return_inverse=True)
    m = inv.size
    by = sp.csr_matrix((np.ones(m), (inv.reshape(-1), np.arange(m))), shape=(labels.size, m))
    A = by @ W.reshape(-1, 9)
    b = by @ np.einsum("mij,mj->mi", W, y)
    return labels, np.linalg.solve(A.reshape(-1, 3, 3), b[..., None])[..., 0]


def fused_covariances(frame, landmark, points, poses, covariances=None) -> np.ndarray:
    """Covariances (M, 3, 3) of ``points`` (StereoPoints, camera frames)
    evaluated at their landmarks fused at ``poses``
    (:func:`fused_landmarks` with weights ``covariances``, default
    ``points.covariances``), seen from each observation's camera."""
    poses = np.asarray(poses, dtype=np.float64)
    C = points.covariances if covariances is None else covariances
    labels, X = fused_landmarks(frame, landmark, points.points, C, poses)
    R, t = poses[frame, :3, :3], poses[frame, :3, 3]
    u = np.einsum("mji,mj->mi", R, X[np.searchsorted(labels, landmark)] - t)   # T_k^-1 X_l
    return points.covariances_at(u)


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


def _track_factors(frame, landmark, points, covariances, group, compressed):
    """The PointTrackFactors of the observations, one per ``group`` start frames."""
    from ..factors.track import PointTrackFactor

    start = np.full(int(landmark.max()) + 1, np.iinfo(np.int64).max)
    np.minimum.at(start, landmark, frame)
    chunk = start[landmark] // int(group)
    order = np.argsort(chunk, kind="stable")
    bounds = np.flatnonzero(np.diff(chunk[order])) + 1
    out = []
    for part in np.split(order, bounds):  # one factor per chunk of start frames
        frames = np.unique(frame[part])
        out.append((part, PointTrackFactor([_key(k) for k in frames], np.searchsorted(frames, frame[part]),
                                           landmark[part], points[part], covariances[part], compressed=compressed)))
    return out


def track_graph(tracks, *, initial_poses=None, sigma: float | None = None,
                min_disparity: float = DEFAULT_MIN_DISPARITY, second_order: bool = True, fused_at=None,
                group: int = 1, compressed: bool | None = None):
    """The poses' graph of :class:`~gtsam_rotfit.PointTrackFactor` s of
    ``tracks`` and its initial values (module docstring).

    ``fused_at``: poses (F, 4, 4) at which to fuse the landmarks for the
    covariances (:func:`fused_covariances`); None: the covariances at the
    triangulated points.

    Returns
    -------
    graph : gtsam.NonlinearFactorGraph
    values : gtsam.Values
        ``initial_poses`` (default ``tracks.poses``).
    """
    if int(group) < 1:
        raise ValueError(f"Expected `group` >= 1, got {group!r}")
    poses = tracks.poses if initial_poses is None else np.asarray(initial_poses, dtype=np.float64)
    idx, sp = track_observations(tracks, sigma=sigma, min_disparity=min_disparity, second_order=second_order)
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    C = sp.covariances if fused_at is None else fused_covariances(fr, lm, sp, fused_at)
    g = _held_graph(poses[0])
    for _, f in _track_factors(fr, lm, sp.points, C, group, compressed):
        g.add(f)
    return g, pose_values(poses)


@dataclass(frozen=True, eq=False)
class TrackSolution:
    """Result of :func:`solve_track_graph`.

    Attributes
    ----------
    poses : ndarray (F, 4, 4)
        Camera-to-world poses.
    graph : gtsam.NonlinearFactorGraph
        The last pass's track graph.
    values : gtsam.Values
        The poses as ``X(k)``.
    passes : int
        Passes made (covariances fused at the poses, then LM).
    iterations : int
        LM iterations, all passes.
    seconds : float
        Wall time, the triangulation included.
    last_step : tuple of float
        How far the last pass moved the poses: the largest rotation (rad) and
        translation (m) change of a pose (first order: of the LM solve).
    """

    poses: np.ndarray
    graph: object
    values: object
    passes: int
    iterations: int
    seconds: float
    last_step: tuple = (0.0, 0.0)


def _graph(first_pose, factors):
    g = _held_graph(first_pose)
    for _, f in factors:
        g.add(f)
    return g


def _poses_of(values, n):
    return np.array([values.atPose3(_key(k)).matrix() for k in range(n)])


def _step(before, after):
    """(largest rotation change (rad), largest translation change (m)) of a pose."""
    dR = np.einsum("kji,kjl->kil", before[:, :3, :3], after[:, :3, :3])
    angle = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    return float(angle.max()), float(np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1).max())


def solve_track_graph(tracks, *, initial_poses=None, sigma: float | None = None,
                      min_disparity: float = DEFAULT_MIN_DISPARITY, second_order: bool = True, group: int = 4,
                      passes: int = PASSES, iterations: int = PASS_ITERATIONS) -> TrackSolution:
    """Solve the track graph of ``tracks`` from ``initial_poses`` (default
    ``tracks.poses``, e.g. a front-end's).

    ``second_order`` (default): de-biased points, and ``passes`` times the
    covariances evaluated at the landmarks fused at the current poses
    (:func:`fused_covariances`; the first pass at the initial poses), then at
    most ``iterations`` LM iterations (GTSAM's defaults otherwise) from the
    current poses. False: the paper's first-order points with their
    covariances, one LM solve to convergence.
    """
    import gtsam

    t0 = time.perf_counter()
    if int(group) < 1 or int(passes) < 1 or int(iterations) < 1:
        raise ValueError(f"Expected `group`, `passes` and `iterations` >= 1, got {group!r}, {passes!r}, {iterations!r}")
    poses = np.array(tracks.poses if initial_poses is None else initial_poses, dtype=np.float64)
    n = poses.shape[0]
    idx, sp = track_observations(tracks, sigma=sigma, min_disparity=min_disparity, second_order=second_order)
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    factors = _track_factors(fr, lm, sp.points, sp.covariances, group, None)
    v = pose_values(poses)
    if not second_order:
        g = _graph(poses[0], factors)
        opt = gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams())
        v = opt.optimize()
        P = _poses_of(v, n)
        return TrackSolution(P, g, v, 1, int(opt.iterations()), time.perf_counter() - t0, _step(poses, P))
    total = 0
    for _ in range(int(passes)):
        u = np.empty_like(sp.points)  # the fused landmarks seen from each observation's camera
        for part, f in factors:
            labels, X = f.landmarks(v)
            T = poses[fr[part]]
            u[part] = np.einsum("mji,mj->mi", T[:, :3, :3], X[np.searchsorted(labels, lm[part])] - T[:, :3, 3])
        C = sp.covariances_at(u)
        factors = [(part, f.with_covariances(C[part])) for part, f in factors]
        g = _graph(poses[0], factors)
        prm = gtsam.LevenbergMarquardtParams()
        prm.setMaxIterations(int(iterations))
        opt = gtsam.LevenbergMarquardtOptimizer(g, v, prm)
        v = opt.optimize()
        total += int(opt.iterations())
        before, poses = poses, _poses_of(v, n)
    return TrackSolution(poses, g, v, int(passes), total, time.perf_counter() - t0, _step(before, poses))


def pairwise_graph(tracks, *, steps=(1, 2), initial_poses=None, sigma: float | None = None,
                   min_disparity: float = DEFAULT_MIN_DISPARITY, second_order: bool = True):
    """The poses' graph of ``PointSetBetweenFactor`` links k -> k + s, s in
    ``steps`` (``(1,)``: the chain), over the landmarks seen in both frames,
    each term weighted (n_l - 1) / (landmark l's number of links), and its
    initial values. Second order (default): the links are
    :func:`~gtsam_rotfit.stereo_between_factor` s (covariances at each link's
    fused points), as the README's stereo example."""
    from ..factors.pose import PointSetBetweenFactor
    from ..factors.stereo import stereo_between_factor

    poses = tracks.poses if initial_poses is None else np.asarray(initial_poses, dtype=np.float64)
    idx, sp = track_observations(tracks, sigma=sigma, min_disparity=min_disparity, second_order=second_order)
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
            if second_order:
                g.add(stereo_between_factor(_key(k), _key(k + int(s)), sp[ia], sp[ib], weights=weight[lm[ia]]))
            else:
                g.add(PointSetBetweenFactor(_key(k), _key(k + int(s)), sp.points[ia], sp.points[ib],
                                            sp.covariances[ia], sp.covariances[ib], weights=weight[lm[ia]],
                                            compressed=True))
    return g, pose_values(poses)
