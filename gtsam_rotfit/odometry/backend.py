"""Sliding-window back-end on :class:`gtsam_rotfit.PointTrackFactor`.

The window holds the last ``size`` tracked frames (camera-to-world poses T_k
of the left camera). Every landmark observed (triangulated in its own frame,
with its stereo covariance) in at least two frames of the window enters one
``PointTrackFactor`` over the window's poses: its observations' 3-D ML cost

    1/2 sum_m (T_k p_m - X)^T (R_k C_m R_k^T)^-1 (T_k p_m - X)

with the landmark X eliminated exactly (at its information-weighted mean),
for unequal covariances too. (The pairwise ``PointSetBetweenFactor`` terms
with weights 2 / k that this replaces are exact only for equal isotropic
covariances.)

The oldest pose of the window is held (a tight ``PriorFactorPose3``): the
gauge and the information of the frames that left the window. A frame's
pose is final when it leaves the window. Only landmarks kept as inliers by
the frame-to-frame fits enter (an outlier track is ended by the
front-end); after the solve, landmarks whose eliminated cost 2 J_l exceeds
the ``inlier_probability`` quantile of chi-square(3 (k_l - 1)) (k_l its
observations) are dropped and the window is solved once more.

What the window can add to the frame-to-frame chain
---------------------------------------------------
Little, when (as here) every landmark is a free 3-D point observed by
stereo in each frame. In the linear analogue y_m = x_m + L + n_m (pose x_m,
landmark L, noise n_m), the landmark cancels from every difference, and the
best estimate of x_{k+1} - x_k from all observations is y_{k+1} - y_k: the
other frames' observations of L carry no information on that step unless the
poses are tied otherwise. With many landmarks seen in all frames of the
window the windowed estimate is the frame-to-frame chain; it gains only from
landmarks with different track lengths (entering, leaving), from the
rotation coupling of the anisotropic covariances, and from the
re-classification of outliers with more observations. Measured on the KITTI
snippets with the pairwise terms: the windowed poses differed from the chain
by ~0.002 degrees and ~1 mm per frame (see ``benchmarks/bench_odometry.py``).
For landmark tracks over many frames, see :mod:`gtsam_rotfit.odometry.isam2`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.stats import chi2

from ..core.exceptions import ConvergenceWarning

__all__ = ["SlidingWindow", "WindowFrame", "make_backend"]

# The held pose: 1e-6 rad / m standard deviation, far below any estimate's
# uncertainty (~1e-3), far above round-off.
_HOLD_SIGMA = 1e-6


def make_backend(kind: str = "window", size: int = 3, max_iterations: int = 30):
    """The odometry back-end ``kind``: "window" (:class:`SlidingWindow` of
    ``size`` frames; None for ``size`` < 2: frame-to-frame only) or "isam2"
    (:class:`~gtsam_rotfit.odometry.isam2.Isam2Tracks`, landmark tracks over
    all frames)."""
    if kind == "isam2":
        from .isam2 import Isam2Tracks

        return Isam2Tracks()
    if kind != "window":
        raise ValueError(f"Expected the back-end 'window' or 'isam2', got {kind!r}")
    return SlidingWindow(size=size, max_iterations=max_iterations) if size >= 2 else None


def _key(i: int) -> int:
    return gtsam.symbol("x", int(i))


def _pose3(T):
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3])


@dataclass(eq=False)
class WindowFrame:
    """One frame of the window: its pose and its landmark observations."""

    index: int
    pose: np.ndarray            # (4, 4) camera-to-world
    ids: np.ndarray             # (M,) landmark ids, sorted
    points: np.ndarray          # (M, 3) in the frame
    covariances: np.ndarray     # (M, 3, 3)
    stereo: object = None       # StereoPoints of the rows (second order), or None


@dataclass(eq=False)
class SlidingWindow:
    """Fixed-lag smoother over the last ``size`` frames (see the module docstring).

    Parameters
    ----------
    size : int
        Frames in the window (>= 2).
    inlier_probability : float
        Chi-square(3) quantile for dropping landmarks after a solve.
    max_iterations : int
        Levenberg-Marquardt iterations per solve.
    """

    size: int = 5
    inlier_probability: float = 0.999
    max_iterations: int = 30
    frames: list = field(default_factory=list)
    final: dict = field(default_factory=dict)
    last_message: str = ""
    last_converged: bool = True

    def __post_init__(self):
        if int(self.size) < 2:
            raise ValueError(f"Expected a window `size` >= 2, got {self.size!r}")

    def reset(self):
        """Finalize every frame of the window and start empty."""
        for f in self.frames:
            self.final[f.index] = f.pose.copy()
        self.frames = []

    def add(self, index, pose, ids, points, covariances, stereo=None):
        """Add a tracked frame (initial pose from the frame-to-frame chain) and
        solve the window; a frame leaving the window is finalized.

        ``stereo`` (second order): the rows as de-biased
        :class:`~gtsam_rotfit.stereo.StereoPoints` (``points`` should be
        theirs); before each solve, the covariances of the landmarks seen
        more than once are then re-evaluated at the landmarks fused at the
        current poses (:meth:`covariances_at_landmarks`)."""
        order = np.argsort(ids, kind="stable")
        self.frames.append(WindowFrame(int(index), np.array(pose, float), np.asarray(ids)[order],
                                       np.asarray(points, float)[order], np.asarray(covariances, float)[order],
                                       None if stereo is None else stereo[order]))
        while len(self.frames) > self.size:
            f = self.frames.pop(0)
            self.final[f.index] = f.pose.copy()
        if len(self.frames) >= 2:
            self.covariances_at_landmarks()
            self._solve()

    def covariances_at_landmarks(self):
        """Re-evaluate the covariances of the frames with ``stereo`` at the
        landmarks fused at the current poses.

        The fused landmark is the information-weighted world mean of its
        observations T_k p_m (weights (R_k C_m R_k^T)^-1); each observation's
        covariance becomes its stereo model's covariance at the landmark seen
        from its frame. A covariance at the noisy observation itself is
        correlated with that observation's noise and biases the window's
        poses by O(sigma^2); at the fused landmark the correlation is gone to
        first order (``docs/derivations.md``, section "Second order")."""
        fr = [f for f in self.frames if f.stereo is not None]
        if not fr:
            return
        ids = np.concatenate([f.ids for f in fr])
        uniq, inv, counts = np.unique(ids, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        Rs = [f.pose[:3, :3] for f in fr]
        y = np.concatenate([f.points @ R.T + f.pose[:3, 3] for f, R in zip(fr, Rs)])
        W = np.linalg.inv(np.concatenate([np.einsum("ij,mjk,lk->mil", R, f.covariances, R) for f, R in zip(fr, Rs)]))
        A = np.zeros((uniq.size, 3, 3))
        g = np.zeros((uniq.size, 3))
        np.add.at(A, inv, W)
        np.add.at(g, inv, np.einsum("mij,mj->mi", W, y))
        shared = counts >= 2
        X = np.zeros((uniq.size, 3))
        X[shared] = np.linalg.solve(A[shared], g[shared][..., None])[..., 0]
        start = 0
        for f, R in zip(fr, Rs):
            rows = inv[start:start + f.ids.size]
            start += f.ids.size
            use = shared[rows]
            if use.any():
                cov = f.covariances.copy()
                cov[use] = f.stereo[np.flatnonzero(use)].covariances_at((X[rows[use]] - f.pose[:3, 3]) @ R)
                f.covariances = cov

    def poses(self) -> dict:
        """Current estimate of every frame seen: final ones and the window's."""
        out = dict(self.final)
        for f in self.frames:
            out[f.index] = f.pose.copy()
        return out

    # ------------------------------------------------------------------
    def _observations(self, drop=None):
        """(frame positions, ids, points, covariances) of the landmarks seen
        in >= 2 frames of the window (minus ``drop``)."""
        fr = self.frames
        pos = np.concatenate([np.full(f.ids.size, a) for a, f in enumerate(fr)])
        ids = np.concatenate([f.ids for f in fr])
        pts = np.concatenate([f.points for f in fr])
        covs = np.concatenate([f.covariances for f in fr])
        uniq, inv, counts = np.unique(ids, return_inverse=True, return_counts=True)
        use = counts[inv.reshape(-1)] >= 2
        if drop is not None:
            use &= ~np.isin(ids, drop)
        return pos[use], ids[use], pts[use], covs[use]

    def _graph(self, obs):
        from ..factors.track import PointTrackFactor

        fr = self.frames
        pos, ids, pts, covs = obs
        connected = np.unique(np.concatenate([[0], pos]))
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(_key(fr[0].index), _pose3(fr[0].pose),
                                     gtsam.noiseModel.Isotropic.Sigma(6, _HOLD_SIGMA)))
        f = PointTrackFactor([_key(fr[a].index) for a in connected], np.searchsorted(connected, pos), ids, pts,
                             covs)
        g.add(f)
        return g, f, [int(a) for a in connected]

    def _optimize(self, g, connected):
        v = gtsam.Values()
        for a in connected:
            f = self.frames[a]
            v.insert(_key(f.index), _pose3(f.pose))
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(int(self.max_iterations))
        p.setRelativeErrorTol(1e-8)
        p.setAbsoluteErrorTol(0.0)
        opt = gtsam.LevenbergMarquardtOptimizer(g, v, p)
        res = opt.optimize()
        return res, int(opt.iterations())

    def _solve(self):
        obs = self._observations()
        if obs[0].size == 0 or np.unique(obs[0]).size < 2:
            self.last_message, self.last_converged = "window: no landmark shared between frames", True
            return
        g, factor, connected = self._graph(obs)
        try:
            res, it = self._optimize(g, connected)
        except RuntimeError as exc:  # indeterminate (a frame without landmarks to the others)
            self.last_message, self.last_converged = f"window solve failed ({exc}); frame-to-frame kept", False
            warnings.warn(self.last_message, ConvergenceWarning, stacklevel=3)
            return
        # drop landmarks inconsistent at the solution (chi-square(3 (k - 1)) of
        # each landmark's eliminated cost), solve once more
        err = factor.observation_errors(res)
        uniq, inv, counts = np.unique(obs[1], return_inverse=True, return_counts=True)
        d2 = 2.0 * np.bincount(inv.reshape(-1), weights=err, minlength=uniq.size)
        bad = uniq[d2 > chi2.ppf(self.inlier_probability, 3 * (counts - 1))]
        msg = f"window {len(connected)} frames, {uniq.size} landmarks, LM {it} iterations"
        if len(bad):
            obs2 = self._observations(drop=bad)
            if obs2[0].size and [int(a) for a in np.unique(np.concatenate([[0], obs2[0]]))] == connected:
                g, factor, _ = self._graph(obs2)
                try:
                    res, it2 = self._optimize(g, connected)
                    msg += f"; {len(bad)} landmarks beyond chi2 {self.inlier_probability:g} dropped, LM {it2}"
                except RuntimeError:
                    pass
        converged = it < self.max_iterations
        for a in connected:
            f = self.frames[a]
            f.pose = res.atPose3(_key(f.index)).matrix()
        self.last_message, self.last_converged = msg + ("" if converged else " (iteration limit)"), converged
