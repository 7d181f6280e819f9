"""Stereo visual odometry: :func:`run_odometry`.

Per frame: KLT tracks of the reference frame's landmarks into the new left
image (started from the constant-velocity prediction), new sub-pixel corners
where the image has none, KLT stereo matches on the rows of the rectified
pair, triangulation with covariances at the noise level estimated from the
frame's own stereo residuals (:mod:`gtsam_rotfit.stereo.noise_level`), the
frame-to-frame motion by RANSAC + the exact ML fit
(:func:`gtsam_rotfit.odometry.motion.estimate_motion`), and the back-end on
the inlier tracks (:class:`gtsam_rotfit.odometry.backend.SlidingWindow`, or
ISAM2 on landmark tracks: :mod:`gtsam_rotfit.odometry.isam2`). By default
(``OdometryConfig.second_order``) the final motion and the back-end use
de-biased points with covariances at fused points, so that the steps are
unbiased to O(sigma^2).

Lost frames
-----------
A frame is *lost* when its motion cannot be estimated (an unreadable or blank
image, fewer than ``min_inliers`` inliers, a degenerate geometry). Its pose is
then carried by the constant-velocity model (the last estimated frame-to-frame
motion applied again; identity motion only if no motion was ever estimated),
it is reported with ``lost=True`` and ``converged=False``, and it is never
used as a reference: the next frame is tracked from the last good frame
(with the velocity applied once per frame of the gap). After ``max_gap``
lost frames in a row, or when the reference has too few landmarks, tracking
restarts from the newest frame with features (new landmarks; the window
restarts there).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np

from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError
from ..core.rotation import invert_rigid
from ..stereo import StereoRig
from ..stereo.noise_level import estimate_noise_level
from . import frontend as fe
from .backend import make_backend
from .motion import MotionEstimate, estimate_motion
from .results import FrameCorrespondences, FrameReport, OdometryResult
from .sequence import check_rectified

__all__ = ["OdometryConfig", "OdometryResult", "FrameReport", "FrameCorrespondences", "run_odometry"]


@dataclass(frozen=True)
class OdometryConfig:
    """Settings of :func:`run_odometry` (defaults tuned on KITTI, 1241 x 376 px).

    Features
        ``max_features`` (1500) landmarks kept per frame; ``min_distance``
        (8 px) between corners; ``quality`` (0.01) relative Shi-Tomasi
        threshold; ``subpix_window`` (5: half window of ``cv2.cornerSubPix``;
        0 for integer corners).
    Matching
        ``klt_window`` (21 px) and ``klt_levels`` (4) of the pyramidal KLT used
        for stereo and temporal matching; ``fb_tol`` (0.5 px) forward-backward
        tolerance; ``max_dy`` (2 px) pre-filter on the distance from the
        epipolar row; ``min_disparity`` (1 px) (points beyond ~b f / 1 px are
        dropped; KITTI: ~380 m); ``max_depth`` (None) optional depth cut.
    Noise
        ``sigma`` (None: estimated per frame from the stereo residuals; a
        number fixes it, px; a frame with fewer than 30 stereo matches uses the
        last estimate, 1 px before any); ``flag_probability`` (0.999) chi-square(1)
        quantile beyond which a stereo match is a mismatch; ``trend_degree``
        (2) of the polynomial misalignment removed from the vertical
        disparities before the estimate (-1: none), see
        :func:`~gtsam_rotfit.stereo.estimate_noise_level_rectified`.
    Motion
        ``inlier_probability`` (0.99) chi-square(3) inlier quantile;
        ``ransac_iterations`` (2000, the cap of the adaptive count); ``min_inliers`` (12); ``seed`` (0) of
        the RANSAC generator; ``robust`` ("ransac": RANSAC inliers then
        ML refits until the inlier set is stable; "gnc-tls": ``fit_pose(...,
        robust="gnc-tls")`` from the RANSAC motion), see
        :func:`~gtsam_rotfit.odometry.motion.estimate_motion`;
        ``second_order`` (True: on the settled inliers, the final motion from
        de-biased points with covariances at the fused points, and the same
        for the back-end's landmarks, so that the trajectory is unbiased to
        O(sigma^2); False: the first-order engine, whose covariances at the
        noisy points shorten every step by O(sigma^2), see
        ``docs/odometry_engine.md``).
    Back-end
        ``window`` (3 frames; 0 or 1 disables it: poses = frame-to-frame;
        longer windows cost more and gain nothing measurable, see
        :mod:`~gtsam_rotfit.odometry.backend`);
        ``backend_iterations`` (30) LM iterations per solve;
        ``backend`` ("window": the sliding window; "isam2": ISAM2 over all
        frames on landmark tracks, :mod:`~gtsam_rotfit.odometry.isam2`).
    Lost frames
        ``max_gap`` (2): lost frames in a row before tracking restarts.
    Output
        ``keep_correspondences`` (False): keep every frame's temporal
        correspondences in the result (for benchmarks on the same features).
    """

    max_features: int = 1500
    min_distance: float = 8.0
    quality: float = 0.01
    subpix_window: int = 5
    klt_window: int = 21
    klt_levels: int = 4
    fb_tol: float = 0.5
    max_dy: float = 2.0
    min_disparity: float = 1.0
    max_depth: float | None = None
    sigma: float | None = None
    flag_probability: float = 0.999
    trend_degree: int = 2
    inlier_probability: float = 0.99
    ransac_iterations: int = 2000
    min_inliers: int = 12
    robust: str = "ransac"
    second_order: bool = True
    seed: int = 0
    window: int = 3
    backend_iterations: int = 30
    backend: str = "window"
    max_gap: int = 2
    keep_correspondences: bool = False

    def __post_init__(self):
        for name in ("max_features", "ransac_iterations", "min_inliers", "klt_window", "klt_levels",
                     "backend_iterations", "max_gap"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"Expected `{name}` to be a positive integer, got {v!r}")
        if int(self.window) != self.window or self.window < 0:
            raise ValueError(f"Expected `window` to be a non-negative integer, got {self.window!r}")
        for name in ("min_distance", "fb_tol", "max_dy"):
            if not (getattr(self, name) > 0):
                raise ValueError(f"Expected a positive `{name}`, got {getattr(self, name)!r}")
        if int(self.trend_degree) != self.trend_degree or self.trend_degree < -1:
            raise ValueError(f"Expected `trend_degree` to be an integer >= -1, got {self.trend_degree!r}")
        if self.backend not in ("window", "isam2"):
            raise ValueError(f"Expected `backend` to be 'window' or 'isam2', got {self.backend!r}")
        if self.robust not in ("ransac", "gnc-tls"):
            raise ValueError(f"Expected `robust` to be 'ransac' or 'gnc-tls', got {self.robust!r}")
        if not isinstance(self.second_order, bool):
            raise ValueError(f"Expected `second_order` to be True or False, got {self.second_order!r}")
        if self.sigma is not None and not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"Expected `sigma` to be None or a positive number (px), got {self.sigma!r}")
        for name in ("flag_probability", "inlier_probability"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"Expected `{name}` in (0, 1), got {getattr(self, name)!r}")


@dataclass(eq=False)
class _Ref:
    """The reference frame: its left image and its landmarks."""

    index: int
    left: np.ndarray
    x_left: np.ndarray   # (M, 2)
    ids: np.ndarray      # (M,)
    points: np.ndarray   # (M, 3)
    cov: np.ndarray      # (M, 3, 3)
    sigma: float = float("nan")
    stereo: object = None   # StereoPoints of the rows, de-biased (second order)


class _Engine:
    def __init__(self, rig: StereoRig, cfg: OdometryConfig):
        self.rig, self.cfg = rig, cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.K = np.array(rig.camera1.K)
        self.next_id = 0
        self.residuals = []
        self.last_sigma = 1.0   # px, until a frame has enough matches to estimate it

    def stereo(self, left, right, x_left):
        """Stereo-match and triangulate left points; returns (StereoMatches, used sigma)."""
        c = self.cfg
        x_r, ok = fe.match_stereo(left, right, x_left, max_dy=c.max_dy, min_disparity=c.min_disparity,
                                  window=c.klt_window, levels=c.klt_levels, fb_tol=c.fb_tol)
        sel = np.flatnonzero(ok)
        m = fe.triangulate_matches(self.rig, x_left[sel], x_r[sel], sigma=c.sigma,
                                   flag_probability=c.flag_probability, max_depth=c.max_depth,
                                   trend_degree=c.trend_degree, fallback_sigma=self.last_sigma,
                                   second_order=False)
        if m.noise is not None:
            self.residuals.append(np.asarray(m.noise.chi2) * m.noise.sigma**2)
            self.last_sigma = m.noise.sigma
        return m, sel[m.index]

    def detect(self, left, existing):
        c = self.cfg
        budget = c.max_features - len(existing)
        if budget <= 0:
            return np.empty((0, 2))
        mask = fe.occupancy_mask(left.shape, existing, c.min_distance) if len(existing) else None
        return fe.detect(left, budget, min_distance=c.min_distance, quality=c.quality, mask=mask,
                         subpix_window=c.subpix_window)

    def new_ref(self, index, left, right):
        x = self.detect(left, np.empty((0, 2)))
        m, _ = self.stereo(left, right, x) if len(x) else (fe.triangulate_matches(self.rig, x, x, second_order=False), None)
        ids = np.arange(self.next_id, self.next_id + len(m))
        self.next_id += len(m)
        return _Ref(index, left, m.x_left, ids, m.points, m.covariances, m.sigma, m.stereo), m.sigma

    def project(self, points):
        p = points @ self.K.T
        return p[:, :2] / p[:, 2:3]


def _frames_iter(frames):
    for i, item in enumerate(frames):
        try:
            left, right = item
        except (TypeError, ValueError):
            raise ValueError(
                f"Expected frame {i} to be a (left, right) pair of images, got {type(item).__name__}") from None
        yield i, fe.as_gray(left, f"left image {i}"), fe.as_gray(right, f"right image {i}")


def run_odometry(frames, rig: StereoRig, config: OdometryConfig | None = None, *, progress=None) -> OdometryResult:
    """Stereo visual odometry on a rectified stereo sequence.

    Parameters
    ----------
    frames : iterable of (left, right)
        Grayscale uint8 images (H, W), all of one size; the rig's camera 1 is
        the left camera. A sequence (with ``len``) lets ``progress`` know the total.
    rig : StereoRig
        Rectified, in camera 1's frame: both cameras with R = I, camera 2 at
        (b, 0, 0), the same fx, fy, cy, no distortion (e.g.
        ``StereoRig.from_projection_matrices(P0, P1)`` or
        ``StereoRig.from_opencv(K, K, I, (-b, 0, 0))``).
    config : OdometryConfig or None
        Default ``OdometryConfig()``.
    progress : callable (i, n) or None
        Called after each frame with the frames done and the total (None if
        ``frames`` has no ``len``).

    Returns
    -------
    OdometryResult

    Raises
    ------
    ValueError
        On images that are not 2-D uint8 or of different sizes;
        :class:`~gtsam_rotfit.odometry.sequence.SequenceError` (a ValueError)
        for a rig that is not rectified.

    Warns
    -----
    ConvergenceWarning
        Once at the end if any frame was lost or its fit did not converge
        (details in ``frames``).
    """
    cfg = _checked_config(config, rig)
    total = len(frames) if hasattr(frames, "__len__") else None
    t_start = time.perf_counter()
    run = _Run(rig, cfg)
    for i, left, right in _frames_iter(frames):
        run.frame(i, left, right)
        if progress is not None:
            progress(i + 1, total)
    if not run.f2f:
        raise ValueError("Expected at least one (left, right) frame, got none")
    f2f = np.array(run.f2f)
    poses = _smoothed_poses(f2f, run.window, run.carried)
    sigma = _run_sigma(cfg, run.eng.residuals)
    bad = [r.index for r in run.reports if r.lost or not r.converged]
    if bad:
        warnings.warn(f"run_odometry: {len(bad)} frames lost or not converged (frames {bad[:10]}); see `frames`",
                      ConvergenceWarning, stacklevel=2)
    return OdometryResult(poses, f2f, tuple(run.reports), sigma, time.perf_counter() - t_start, run.tm,
                          tuple(run.corr) if cfg.keep_correspondences else None, tuple(run.backend_times))


def _checked_config(config, rig) -> OdometryConfig:
    """The configuration (default ``OdometryConfig()``), after checking it and the rig."""
    cfg = OdometryConfig() if config is None else config
    if not isinstance(cfg, OdometryConfig):
        raise ValueError(f"Expected `config` to be an OdometryConfig or None, got {type(cfg).__name__}")
    if not isinstance(rig, StereoRig):
        raise ValueError(f"Expected `rig` to be a StereoRig, got {type(rig).__name__}")
    check_rectified(rig, "`rig`")   # camera 1 at the origin: points in its frame
    return cfg


class _Run:
    """The state of one run, frame by frame: the chained frame-to-frame
    poses, the reports, the reference frame, the constant-velocity model and
    the back-end. :meth:`frame` takes the next frame through the steps
    (a new reference, or tracking, motion, and the lost or accepted frame's
    bookkeeping)."""

    def __init__(self, rig: StereoRig, cfg: OdometryConfig):
        self.cfg = cfg
        self.eng = _Engine(rig, cfg)
        self.window = make_backend(cfg.backend, cfg.window, cfg.backend_iterations)
        self.backend_times = []   # seconds of each frame's back-end update
        self.f2f = []          # chained frame-to-frame poses
        self.reports = []
        self.corr = []
        self.carried = {}      # lost frame -> (predecessor index, relative motion)
        self.ref = None
        self.velocity = np.eye(4)   # last frame-to-frame motion (one frame)
        self.have_velocity = False
        self.shape = None
        self.tm = {"frontend": 0.0, "motion": 0.0, "backend": 0.0}

    def frame(self, i, left, right):
        """Take frame i through the steps."""
        t0 = time.perf_counter()
        if self.shape is None:
            self.shape = left.shape
        if left.shape != self.shape or right.shape != self.shape:
            raise ValueError(f"Expected every image of size {self.shape}, got {left.shape} / {right.shape} at frame {i}")
        if self.ref is None:
            self.start_reference(i, left, right, t0)
            return
        gap = i - self.ref.index
        T_pred = np.linalg.matrix_power(self.velocity, gap)   # pose of frame i in ref, predicted
        m, is_tracked, ref_rows = self.track(left, right, T_pred)
        n_match = int(is_tracked.sum())
        t1 = time.perf_counter()
        self.tm["frontend"] += t1 - t0
        mot, why = self.motion(m, is_tracked, ref_rows, n_match, T_pred)
        self.tm["motion"] += time.perf_counter() - t1
        if mot is None:
            self.lost(i, gap, n_match, m.sigma, why)
        else:
            self.accept(i, left, gap, mot, m, is_tracked, ref_rows, n_match)

    def start_reference(self, i, left, right, t0):
        """A new reference at frame i (the first frame, or a tracking restart)."""
        cfg, window = self.cfg, self.window
        pose = np.eye(4) if i == 0 else self.f2f[-1] @ self.velocity
        ref, s = self.eng.new_ref(i, left, right)
        self.ref = ref
        self.tm["frontend"] += time.perf_counter() - t0
        self.f2f.append(pose)
        ok = len(ref.ids) >= cfg.min_inliers
        if i == 0 and ok:
            self.reports.append(FrameReport(i, True, False, 0, 0, s, f"first frame: {len(ref.ids)} stereo landmarks"))
        elif i == 0:
            self.reports.append(FrameReport(i, False, True, 0, 0, s,
                                            f"first frame: only {len(ref.ids)} stereo landmarks; identity pose"))
        else:
            self.reports.append(FrameReport(i, False, True, 0, 0, s, f"tracking restart ({len(ref.ids)} landmarks); "
                                            "pose carried by constant velocity"))
        if ok:
            if window is not None:
                t0 = time.perf_counter()
                window.reset()
                window.add(i, pose, ref.ids, *self.landmarks(ref))
                self.tm["backend"] += time.perf_counter() - t0
        else:
            self.carried[i] = (i - 1, self.velocity) if i > 0 else None
            self.ref = None

    def track(self, left, right, T_pred):
        """The front-end on a new frame: the stereo matches of its landmarks,
        which of them are tracked from the reference, and their rows there."""
        cfg, eng, ref = self.cfg, self.eng, self.ref
        # 1. temporal tracks from the reference, started at the prediction
        pc = (ref.points - T_pred[:3, 3]) @ T_pred[:3, :3]
        front = pc[:, 2] > 0.1
        guess = np.where(front[:, None], eng.project(np.where(front[:, None], pc, 1.0)), ref.x_left)
        x_t, ok_t = fe.track(ref.left, left, ref.x_left, guess=guess, window=cfg.klt_window,
                             levels=cfg.klt_levels, fb_tol=cfg.fb_tol)
        tr = np.flatnonzero(ok_t)
        # 2. new corners away from the tracked ones; 3. stereo for all
        x_new = eng.detect(left, x_t[tr])
        x_all = np.vstack([x_t[tr], x_new])
        m, used = eng.stereo(left, right, x_all)
        is_tracked = used < len(tr)
        ref_rows = tr[used[is_tracked]]            # rows of ref for tracked landmarks with stereo
        return m, is_tracked, ref_rows

    def motion(self, m, is_tracked, ref_rows, n_match, T_pred):
        """The motion from the reference (RANSAC + ML fit), or None and why not."""
        cfg, ref = self.cfg, self.ref
        try:
            if n_match < max(cfg.min_inliers, 3):
                raise DegenerateGeometryError(f"only {n_match} tracked landmarks with stereo (min {cfg.min_inliers})")
            mot: MotionEstimate = estimate_motion(
                m.points[is_tracked], ref.points[ref_rows], m.covariances[is_tracked], ref.cov[ref_rows],
                inlier_probability=cfg.inlier_probability, ransac_iterations=cfg.ransac_iterations, rng=self.eng.rng,
                R0=T_pred[:3, :3], t0=T_pred[:3, 3], min_inliers=cfg.min_inliers, robust=cfg.robust,
                stereo=(m.stereo[is_tracked], ref.stereo[ref_rows]) if cfg.second_order else None)
        except (DegenerateGeometryError, np.linalg.LinAlgError, ValueError) as exc:
            # (a ValueError: data the fit refuses, e.g. covariances not numerically
            # positive definite; reported with its message, the run goes on)
            return None, f"{type(exc).__name__}: {exc}"
        return mot, ""

    def landmarks(self, ref):
        """The reference's (points, covariances[, stereo]) for the back-end:
        second order, the de-biased points (their covariances re-evaluated
        there at the fused landmarks); first order, the ML points."""
        if self.cfg.second_order:
            return ref.stereo.points, ref.cov, ref.stereo
        return ref.points, ref.cov

    def lost(self, i, gap, n_match, sigma, why):
        """Frame i lost: its pose carried by constant velocity; the reference kept."""
        self.f2f.append(self.f2f[-1] @ self.velocity)
        self.carried[i] = (i - 1, self.velocity)
        self.reports.append(FrameReport(i, False, True, 0, n_match, sigma,
                                        f"lost ({why}); pose carried by constant velocity"
                                        + ("" if self.have_velocity else " (no motion yet: identity)")))
        if gap >= self.cfg.max_gap:
            self.ref = None   # restart tracking at the next frame
            if self.window is not None:
                self.window.reset()

    def accept(self, i, left, gap, mot, m, is_tracked, ref_rows, n_match):
        """Frame i's motion accepted: its pose and report, and it becomes the
        reference (inlier tracks with their ids, and new landmarks) in the
        back-end."""
        cfg, eng, ref, window = self.cfg, self.eng, self.ref, self.window
        T_rel = mot.T
        pose = self.f2f[ref.index] @ T_rel
        self.f2f.append(pose)
        if gap == 1:
            self.velocity, self.have_velocity = T_rel, True
        self.reports.append(FrameReport(i, mot.converged, False, mot.n_inliers, n_match, m.sigma,
                                        f"{mot.message}; 2J/(3n-6) = {mot.consistency:.3g}"
                                        + (f"; tracked across {gap - 1} lost frame(s)" if gap > 1 else "")))
        if cfg.keep_correspondences:
            self.corr.append(FrameCorrespondences(i, ref.index, ref.points[ref_rows], ref.cov[ref_rows],
                                                  m.points[is_tracked], m.covariances[is_tracked],
                                                  m.x_left[is_tracked], mot.inliers, T_rel, mot.cost, m.sigma,
                                                  ref.sigma, mot.covariance))
        # landmarks of the new reference: inlier tracks (ids kept) + new ones
        keep = np.zeros(len(m), bool)
        keep[np.flatnonzero(is_tracked)[mot.inliers]] = True
        new = ~is_tracked
        ids = np.empty(len(m), np.int64)
        ids[np.flatnonzero(is_tracked)] = ref.ids[ref_rows]
        ids[new] = np.arange(eng.next_id, eng.next_id + int(new.sum()))
        eng.next_id += int(new.sum())
        keep |= new
        self.ref = ref = _Ref(i, left, m.x_left[keep], ids[keep], m.points[keep], m.covariances[keep], m.sigma,
                              m.stereo[keep])
        if window is not None:
            t0 = time.perf_counter()
            window.add(i, pose, ref.ids, *self.landmarks(ref))
            self.backend_times.append(time.perf_counter() - t0)
            self.tm["backend"] += self.backend_times[-1]
            if not window.last_converged:
                r = self.reports[-1]
                self.reports[-1] = FrameReport(r.index, r.converged, r.lost, r.inliers, r.matches, r.sigma,
                                               r.message + "; " + window.last_message)


def _smoothed_poses(f2f, window, carried):
    """The run's poses: the back-end's where it holds them, carried ones by
    their constant velocity, re-anchored at the first frame (without a
    back-end: the frame-to-frame chain)."""
    if window is None:
        return f2f.copy()
    est = window.poses()
    poses = f2f.copy()
    for k in range(len(f2f)):
        if k in est:
            poses[k] = est[k]
        elif k in carried and carried[k] is not None:
            prev, vel = carried[k]
            poses[k] = poses[prev] @ vel
    # re-anchor at the first frame (the back-end holds its first pose)
    return np.einsum("ij,fjk->fik", invert_rigid(poses[0]), poses)


def _run_sigma(cfg, residuals) -> float:
    """The pixel noise of the run: the configured one, or estimated from all
    frames' stereo residuals (nan without any)."""
    if cfg.sigma is not None:
        return float(cfg.sigma)
    if residuals:
        return estimate_noise_level(np.concatenate(residuals), flag_probability=cfg.flag_probability).sigma
    return float("nan")
