"""The odometry engine on simulated features with known pixel noise.

:func:`~gtsam_rotfit.odometry.run_odometry` takes images; its front-end
(``frontend.detect``, ``frontend.track``, ``frontend.match_stereo``) turns them
into pixel observations. :class:`FeatureWorld` replaces those three calls
(:meth:`FeatureWorld.patched`) by look-ups in a simulated sequence: the truth
of :func:`~gtsam_rotfit.odometry.tracks.kitti_like_tracks` (KITTI-00's rig,
frames ``step`` metres apart, landmarks at 4-60 m each seen over a run of
consecutive frames) observed as (x, y) in the left and (x', y') in the right
image with independent Gaussian noise of ``sigma`` pixels on each of the four
coordinates -- the measurement model of the engine's two-view triangulation.
Everything after the front-end (triangulation, noise level, motion, back-end)
is the engine's own. The images are blank, with the frame index written in
their first two pixels.
"""

from __future__ import annotations

import contextlib

import numpy as np

from gtsam_rotfit.odometry import frontend
from gtsam_rotfit.odometry.tracks import kitti_like_tracks
from gtsam_rotfit.stereo import StereoRig

__all__ = ["FeatureWorld", "step_errors"]


class FeatureWorld:
    """A simulated KITTI-like sequence for the engine (module docstring)."""

    def __init__(self, rng: np.random.Generator, *, sigma: float = 0.5, n_frames: int = 30, step: float = 1.0,
                 n_landmarks: int = 3200, track_length: int | None = None):
        tr = kitti_like_tracks(rng, n_frames=n_frames, step=step, sigma=0.0, n_landmarks=n_landmarks,
                               track_length=track_length)
        K = np.array([[tr.fx, 0.0, tr.cx], [0.0, tr.fy, tr.cy], [0.0, 0.0, 1.0]])
        self.image_size = (1241, 376)
        self.rig = StereoRig.from_opencv(K, K, np.eye(3), [-tr.baseline, 0.0, 0.0], image_size=self.image_size)
        self.true_poses = tr.true_poses
        self.sigma = float(sigma)
        uL, uR, v = tr.pixels.T
        obs = np.stack([uL, v, uR, v], axis=1) + sigma * rng.standard_normal((uL.size, 4))
        self.n_frames = int(n_frames)
        self._left, self._right, self._where = [], [], []
        for k in range(self.n_frames):
            sel = np.flatnonzero(tr.frame == k)
            order = sel[np.argsort(tr.landmark[sel], kind="stable")]
            self._left.append(np.ascontiguousarray(obs[order, :2]))
            self._right.append(np.ascontiguousarray(obs[order, 2:]))
            self._where.append({tr.landmark[j]: n for n, j in enumerate(order)})
        self._landmark = [np.sort(tr.landmark[tr.frame == k]) for k in range(self.n_frames)]
        self._row = [{x.tobytes(): n for n, x in enumerate(L)} for L in self._left]

    # ------------------------------------------------------------ the images
    def frames(self):
        """(left, right) blank uint8 images, the frame index in pixels (0, 0) and (0, 1)."""
        w, h = self.image_size
        out = []
        for k in range(self.n_frames):
            img = np.zeros((h, w), np.uint8)
            img[0, 0], img[0, 1] = k % 256, k // 256
            out.append((img, img))
        return out

    @staticmethod
    def _index(image) -> int:
        return int(image[0, 0]) + 256 * int(image[0, 1])

    def _rows(self, k, x):
        """Rows of frame k's observations at the left pixels x (-1: none)."""
        row = self._row[k]
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 2))
        return np.array([row.get(p.tobytes(), -1) for p in x], dtype=np.int64)

    # ------------------------------------------------------------ the front-end's calls
    def detect(self, image, max_corners, *, mask=None, border=8, **_):
        k = self._index(image)
        x = self._left[k]
        w, h = self.image_size
        ok = (x[:, 0] >= border) & (x[:, 0] <= w - 1 - border) & (x[:, 1] >= border) & (x[:, 1] <= h - 1 - border)
        if mask is not None:
            ij = np.clip(np.rint(x[:, ::-1]).astype(np.int64), 0, [h - 1, w - 1])
            ok &= mask[ij[:, 0], ij[:, 1]] > 0
        return x[ok][: max(int(max_corners), 0)].copy()

    def track(self, prev, curr, x_prev, **_):
        kp, kc = self._index(prev), self._index(curr)
        x_prev = np.asarray(x_prev, dtype=np.float64).reshape(-1, 2)
        rows = self._rows(kp, x_prev)
        out, ok = x_prev.copy(), np.zeros(len(rows), bool)
        for n, r in enumerate(rows):
            if r >= 0:
                j = self._where[kc].get(self._landmark[kp][r], -1)
                if j >= 0:
                    out[n], ok[n] = self._left[kc][j], True
        return out, ok

    def match_stereo(self, left, right, x_left, *, max_dy=2.0, min_disparity=0.5, max_disparity=None, **_):
        k = self._index(left)
        x = np.asarray(x_left, dtype=np.float64).reshape(-1, 2)
        rows = self._rows(k, x)
        ok = rows >= 0
        xr = x.copy()
        xr[ok] = self._right[k][rows[ok]]
        disp = x[:, 0] - xr[:, 0]
        ok &= (np.abs(xr[:, 1] - x[:, 1]) <= max_dy) & (disp >= min_disparity)
        if max_disparity is not None:
            ok &= disp <= max_disparity
        return xr, ok

    @contextlib.contextmanager
    def patched(self):
        """The engine's front-end calls answered by this world (restored on exit)."""
        saved = {name: getattr(frontend, name) for name in ("detect", "track", "match_stereo")}
        try:
            frontend.detect, frontend.track, frontend.match_stereo = self.detect, self.track, self.match_stereo
            yield self
        finally:
            for name, f in saved.items():
                setattr(frontend, name, f)


def step_errors(poses, true_poses) -> np.ndarray:
    """Estimated minus true length of each step k-1 -> k (metres), shape (K - 1,)."""
    def steps(P):
        rel = np.linalg.inv(P[:-1]) @ P[1:]
        return np.linalg.norm(rel[:, :3, 3], axis=1)

    return steps(np.asarray(poses)) - steps(np.asarray(true_poses))
