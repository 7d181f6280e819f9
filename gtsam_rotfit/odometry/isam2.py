"""Incremental stereo back-end: ISAM2 on landmark tracks, every landmark
eliminated (:class:`~gtsam_rotfit.PointTrackFactor`).

Frame by frame, each frame's observations (landmark ids, 3-D points in its
camera frame and their covariances) extend the landmarks' tracks. A track
is *open* while its landmark was seen in one of the last ``max_gap`` + 1
frames (a gap: observations dropped by a disparity cut, a missed match) and
*closed* after that (a landmark id seen again later starts a new track). At
every frame:

- the tracks closed at this frame go into one ``PointTrackFactor`` over the
  frames they span, added for good;
- the open tracks (seen at least twice) go into one ``PointTrackFactor``
  that replaces the previous frame's open-track factor (ISAM2's
  ``removeFactorIndices``): the landmark's whole track stays one exact
  elimination, however long;
- a weak ``BetweenFactorPose3`` from the previous frame to the new one (the
  front-end's relative motion, 1 rad / 10 m standard deviations, i.e.
  information ~1e-6 of a typical track's) keeps a frame without shared
  landmarks determined without pulling the others;
- the first frame is held by a tight prior (1e-6 rad / m), and so is the
  first frame after a :meth:`Isam2Tracks.reset` (tracking lost: the new
  segment's gauge; the weak link alone would leave it nearly indeterminate).

So the graph is the landmark graph of all frames with its landmarks
eliminated exactly, solved incrementally (ISAM2's relinearization and
partial re-elimination). No outlier test here: the tracks are those the
front-end kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

__all__ = ["Isam2Tracks"]

_HOLD_SIGMA = 1e-6
_LINK_SIGMAS = np.array([1.0, 1.0, 1.0, 10.0, 10.0, 10.0])  # rad, m


def _key(i: int) -> int:
    return gtsam.symbol("x", int(i))


def _pose3(T):
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


@dataclass(eq=False)
class Isam2Tracks:
    """ISAM2 over all frames on landmark-track factors (module docstring).

    Same interface as :class:`~gtsam_rotfit.odometry.backend.SlidingWindow`
    (``add``, ``reset``, ``poses``, ``last_converged``, ``last_message``),
    plus ``frame_times`` and ``frame_cpu_times``: the wall and process CPU
    time of each ``add`` (s; on a shared machine the CPU time is the
    better measure of the work).

    Parameters
    ----------
    relinearize_threshold : float
        ISAM2's relinearization threshold (tangent units, rad / m).
    updates : int
        ISAM2 updates per frame (each one Gauss-Newton step on the affected
        part of the tree).
    max_gap : int
        Frames a track may miss and stay open.
    """

    relinearize_threshold: float = 0.01
    updates: int = 1
    max_gap: int = 2
    frame_times: list = field(default_factory=list)
    frame_cpu_times: list = field(default_factory=list)
    last_message: str = ""
    last_converged: bool = True

    def __post_init__(self):
        if not self.relinearize_threshold > 0:
            raise ValueError(f"Expected a positive `relinearize_threshold`, got {self.relinearize_threshold!r}")
        if int(self.updates) < 1:
            raise ValueError(f"Expected `updates` >= 1, got {self.updates!r}")
        if int(self.max_gap) < 0:
            raise ValueError(f"Expected `max_gap` >= 0, got {self.max_gap!r}")
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(float(self.relinearize_threshold))
        p.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(p)
        self._frames = []          # frame indices, in order of arrival
        self._guess = {}           # frame -> the front-end's pose (for the relative motions)
        self._open = None          # (frame, id, points, L^-1 and C^-1 of the covariances) of the open tracks
        self._open_factor = None   # ISAM2 index of the open-track factor
        self._link = gtsam.noiseModel.Diagonal.Sigmas(_LINK_SIGMAS)
        self._hold_next = True     # hold the next frame (the first, or the first after a reset)

    # ------------------------------------------------------------------
    def add(self, index, pose, ids, points, covariances, stereo=None):
        """Add frame ``index`` (``pose``: the front-end's camera-to-world
        estimate, 4x4) with its observations: ``ids`` (M,) landmark ids,
        ``points`` (M, 3) in the camera frame, ``covariances`` (M, 3, 3).

        ``stereo``: the rows as StereoPoints (the sliding window's interface);
        accepted and not used: ISAM2 takes ``covariances`` as given (the
        re-evaluation at fused landmarks is the batch and window back-ends').
        """
        from ..factors.track import PointTrackFactor, inverse_cholesky_factors

        t0, c0 = time.perf_counter(), time.process_time()
        index = int(index)
        ids = np.asarray(ids, dtype=np.int64)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if ids.shape != (pts.shape[0],):
            raise ValueError(f"Expected `ids` of shape ({pts.shape[0]},), got {ids.shape}")
        covs = inverse_cholesky_factors(covariances, pts.shape[0])  # validated once, kept as L^-1
        infos = np.swapaxes(covs, 1, 2) @ covs                       # and C^-1
        new = gtsam.NonlinearFactorGraph()
        theta = gtsam.Values()
        pose = np.asarray(pose, dtype=np.float64)
        if not self._frames:
            init = pose
        else:
            prev = self._frames[-1]
            rel = np.linalg.solve(self._guess[prev], pose)  # the front-end's motion prev -> index
            init = self._isam.calculateEstimatePose3(_key(prev)).matrix() @ rel
            new.add(gtsam.BetweenFactorPose3(_key(prev), _key(index), _pose3(rel), self._link))
        if self._hold_next:
            new.add(gtsam.PriorFactorPose3(_key(index), _pose3(init), gtsam.noiseModel.Isotropic.Sigma(6, _HOLD_SIGMA)))
            self._hold_next = False
        theta.insert(_key(index), _pose3(init))
        self._guess[index] = pose
        self._frames.append(index)
        # tracks: close those not seen in the last max_gap + 1 frames, extend the others
        if self._open is None:
            self._open = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                          np.zeros((0, 3, 3)))
        o_frame, o_ids = self._open[0], self._open[1]
        labels, inv = np.unique(o_ids, return_inverse=True)
        last = np.full(labels.size, -1, np.int64)
        np.maximum.at(last, inv.reshape(-1), o_frame)
        still = np.isin(o_ids, ids) | (last[inv.reshape(-1)] >= index - int(self.max_gap))
        closed = tuple(a[~still] for a in self._open)
        kept = tuple(a[still] for a in self._open)
        self._open = tuple(np.concatenate([a, b]) for a, b in
                           zip(kept, (np.full(ids.size, index), ids, pts, covs, infos)))
        n_closed = 0
        f = _tracks_factor(PointTrackFactor, closed)
        if f is not None:
            new.add(f)
            n_closed = f.n_landmarks
        slot = new.size()
        f = _tracks_factor(PointTrackFactor, self._open)
        if f is not None:
            new.add(f)
        remove = [] if self._open_factor is None else [self._open_factor]
        res = self._isam.update(new, theta, remove)
        self._open_factor = res.getNewFactorsIndices()[slot] if f is not None else None
        for _ in range(int(self.updates) - 1):
            self._isam.update()
        dt = time.perf_counter() - t0
        self.frame_times.append(dt)
        self.frame_cpu_times.append(time.process_time() - c0)
        n_open = 0 if f is None else f.n_landmarks
        self.last_message = (f"isam2: {n_open} open tracks, {n_closed} closed; "
                             f"{res.getVariablesRelinearized()} relinearized, {1e3 * dt:.1f} ms")
        self.last_converged = True

    def reset(self):
        """End every open track (the next frame starts new ones)."""
        if self._open is not None and self._open[0].size:
            from ..factors.track import PointTrackFactor

            new = gtsam.NonlinearFactorGraph()
            f = _tracks_factor(PointTrackFactor, self._open)
            if f is not None:
                new.add(f)
            remove = [] if self._open_factor is None else [self._open_factor]
            self._isam.update(new, gtsam.Values(), remove)
        self._open, self._open_factor = None, None
        self._hold_next = True

    def poses(self) -> dict:
        """The current estimate of every frame added: {index: 4x4 camera-to-world}."""
        est = self._isam.calculateEstimate()
        return {k: est.atPose3(_key(k)).matrix() for k in self._frames}

    def graph(self) -> gtsam.NonlinearFactorGraph:
        """ISAM2's current factors (null where replaced)."""
        return self._isam.getFactorsUnsafe()


def _tracks_factor(cls, obs):
    """One PointTrackFactor of the observations ``obs`` = (frame, id, points,
    L^-1 and C^-1 of their covariances), over the landmarks seen from >= 2
    frames; None if none."""
    frame, ids, pts, covs, infos = obs
    if frame.size == 0:
        return None
    labels, inv, counts = np.unique(ids, return_inverse=True, return_counts=True)
    use = counts[inv.reshape(-1)] >= 2
    if not use.any():
        return None
    frame, ids, pts, covs, infos = frame[use], ids[use], pts[use], covs[use], infos[use]
    frames = np.unique(frame)
    if frames.size < 2:
        return None
    return cls.from_inverse_factors([_key(k) for k in frames], np.searchsorted(frames, frame), ids, pts, covs,
                                    informations=infos)
