"""Sliding-window back-end on :class:`gtsam_rotfit.PointSetBetweenFactor`.

The window holds the last ``size`` tracked frames (camera-to-world poses T_k
of the left camera). Landmark a, observed (triangulated in its own frame,
with its stereo covariance) in k_a frames of the window, contributes to every
pair (i, j) of those frames a term of a ``PointSetBetweenFactor(X(i), X(j))``

    w_a/2 e^T (R_i V_i R_i^T + R_j V_j R_j^T)^-1 e,  e = T_i r_i,a - T_j r_j,a,

with the weight w_a = 2 / k_a. Why 2 / k_a: eliminating the landmark from k
observations with equal covariances sigma^2 I gives (1/2) sum_m
|y_m - mean|^2 / sigma^2, and sum over pairs |y_i - y_j|^2 = k sum_m
|y_m - mean|^2, so the pairwise terms (each with covariance 2 sigma^2) reproduce
the exact eliminated cost with weight 2 / k. For k = 2 it is the factor's
exact ML cost; for unequal covariances it is the approximation that keeps
every pairwise whitening exact and counts each observation's information
once on average (unweighted pairwise or star factors would count a shared
observation k - 1 times).

The oldest pose of the window is held (a tight ``PriorFactorPose3``): the
gauge and the information of the frames that left the window. A frame's
pose is final when it leaves the window. Only landmarks kept as inliers by
the frame-to-frame fits enter (an outlier track is ended by the
front-end); after the solve, landmarks with a pairwise d^2 beyond the
``inlier_probability`` quantile of chi-square(3) are dropped and the window
is solved once more.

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
snippets: the windowed poses differ from the chain by ~0.002 degrees and ~1 mm
per frame (see ``benchmarks/bench_odometry.py``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.stats import chi2

from ..core.exceptions import ConvergenceWarning

__all__ = ["SlidingWindow", "WindowFrame"]

# The held pose: 1e-6 rad / m standard deviation, far below any estimate's
# uncertainty (~1e-3), far above round-off.
_HOLD_SIGMA = 1e-6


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
    def _pairs(self, drop=None):
        """(i, j, idx_i, idx_j, weights) for every frame pair of the window."""
        fr = self.frames
        all_ids = np.concatenate([f.ids for f in fr])
        uniq, counts = np.unique(all_ids, return_counts=True)
        out = []
        for a in range(len(fr)):
            for b in range(a + 1, len(fr)):
                common, ia, ib = np.intersect1d(fr[a].ids, fr[b].ids, assume_unique=True, return_indices=True)
                if drop is not None and len(common):
                    keep = ~np.isin(common, drop)
                    common, ia, ib = common[keep], ia[keep], ib[keep]
                if len(common) < 3:
                    continue
                k = counts[np.searchsorted(uniq, common)]
                out.append((a, b, ia, ib, 2.0 / k))
        return out

    def _graph(self, pairs):
        from ..factors.pose import PointSetBetweenFactor

        fr = self.frames
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(_key(fr[0].index), _pose3(fr[0].pose),
                                     gtsam.noiseModel.Isotropic.Sigma(6, _HOLD_SIGMA)))
        factors = []
        for a, b, ia, ib, w in pairs:
            f = PointSetBetweenFactor(_key(fr[a].index), _key(fr[b].index), fr[a].points[ia], fr[b].points[ib],
                                      fr[a].covariances[ia], fr[b].covariances[ib], weights=w)
            g.add(f)
            factors.append(f)
        return g, factors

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
        pairs = self._pairs()
        connected = sorted({0} | {a for a, *_ in pairs} | {b for _, b, *_ in pairs})
        if len(connected) < 2:
            self.last_message, self.last_converged = "window: no landmark shared between frames", True
            return
        g, factors = self._graph(pairs)
        try:
            res, it = self._optimize(g, connected)
        except RuntimeError as exc:  # indeterminate (a frame without landmarks to the others)
            self.last_message, self.last_converged = f"window solve failed ({exc}); frame-to-frame kept", False
            warnings.warn(self.last_message, ConvergenceWarning, stacklevel=3)
            return
        # drop landmarks inconsistent at the solution, solve once more
        c2 = float(chi2.ppf(self.inlier_probability, 3))
        bad = []
        for (a, b, ia, ib, _), f in zip(pairs, factors):
            d2 = 2.0 * f.pair_errors(res.atPose3(_key(self.frames[a].index)), res.atPose3(_key(self.frames[b].index)))
            bad.append(self.frames[a].ids[ia][d2 > c2])
        bad = np.unique(np.concatenate(bad)) if bad else np.empty(0)
        msg = f"window {len(connected)} frames, {len(pairs)} factors, LM {it} iterations"
        if len(bad):
            pairs2 = self._pairs(drop=bad)
            conn2 = sorted({0} | {a for a, *_ in pairs2} | {b for _, b, *_ in pairs2})
            if conn2 == connected:
                g, factors = self._graph(pairs2)
                try:
                    res, it2 = self._optimize(g, connected)
                    msg += f"; {len(bad)} landmarks beyond chi2_3 {self.inlier_probability:g} dropped, LM {it2}"
                except RuntimeError:
                    pass
        converged = it < self.max_iterations
        for a in connected:
            f = self.frames[a]
            f.pose = res.atPose3(_key(f.index)).matrix()
        self.last_message, self.last_converged = msg + ("" if converged else " (iteration limit)"), converged
