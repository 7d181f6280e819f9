"""Stereo visual odometry: :func:`run_odometry`.

Per frame: KLT tracks of the reference frame's landmarks into the new left
image (started from the constant-velocity prediction), new sub-pixel corners
where the image has none, KLT stereo matches on the rows of the rectified
pair, triangulation with covariances at the noise level estimated from the
frame's own stereo residuals (:mod:`gtsam_rotfit.stereo.noise_level`), the
frame-to-frame motion by RANSAC + the exact ML fit
(:func:`gtsam_rotfit.odometry.motion.estimate_motion`), and the back-end on
the inlier tracks (:class:`gtsam_rotfit.odometry.backend.SlidingWindow`, or
ISAM2 on landmark tracks: :mod:`gtsam_rotfit.odometry.isam2`).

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
from dataclasses import dataclass, field

import numpy as np

from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError
from ..stereo import StereoRig
from ..stereo.noise_level import estimate_noise_level
from . import frontend as fe
from .backend import make_backend
from .correspondences import FrameCorrespondences
from .motion import MotionEstimate, estimate_motion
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
        ``ransac_iterations`` (200); ``min_inliers`` (12); ``seed`` (0) of
        the RANSAC generator; ``robust`` ("ransac": RANSAC inliers then
        ML refits until the inlier set is stable; "gnc-tls": ``fit_pose(...,
        robust="gnc-tls")`` from the RANSAC motion), see
        :func:`~gtsam_rotfit.odometry.motion.estimate_motion`.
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
    ransac_iterations: int = 200
    min_inliers: int = 12
    robust: str = "ransac"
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
        if self.sigma is not None and not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"Expected `sigma` to be None or a positive number (px), got {self.sigma!r}")
        for name in ("flag_probability", "inlier_probability"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"Expected `{name}` in (0, 1), got {getattr(self, name)!r}")


@dataclass(frozen=True)
class FrameReport:
    """What happened at one frame.

    Attributes
    ----------
    index : int
    converged : bool
        The frame-to-frame ML fit converged (True for the first frame and for
        a tracking restart, which have nothing to fit; False for lost frames).
    lost : bool
        No motion could be estimated; the pose was carried (constant velocity).
    inliers : int
        Correspondences kept by the robust fit.
    matches : int
        Temporal correspondences (tracked landmarks with a stereo point in both frames).
    sigma : float
        Pixel noise used for this frame's covariances (estimated or given).
    message : str
    """

    index: int
    converged: bool
    lost: bool
    inliers: int
    matches: int
    sigma: float
    message: str


@dataclass(frozen=True, eq=False)
class OdometryResult:
    """Result of :func:`run_odometry`.

    Attributes
    ----------
    poses : ndarray (F, 4, 4)
        Camera-to-world poses of the left camera, ``poses[0]`` = identity,
        after the windowed back-end (= ``frame_to_frame`` when ``window`` < 2).
    frame_to_frame : ndarray (F, 4, 4)
        The poses chained from the frame-to-frame estimates alone.
    frames : tuple of FrameReport
    sigma : float
        The pixel noise estimated from every frame's stereo residuals pooled
        (px); the given ``config.sigma`` if fixed.
    time : float
        Wall-clock seconds.
    timings : dict
        Seconds spent in the ``"frontend"`` (features, matching,
        triangulation), ``"motion"`` (frame-to-frame fits) and ``"backend"``.
    correspondences : tuple of FrameCorrespondences or None
    backend_times : tuple of float
        Seconds of each frame's back-end update (empty without a back-end).
    """

    poses: np.ndarray
    frame_to_frame: np.ndarray
    frames: tuple
    sigma: float
    time: float = 0.0
    timings: dict = field(default_factory=dict)
    correspondences: tuple | None = field(default=None)
    backend_times: tuple = ()

    @property
    def lost(self) -> np.ndarray:
        """Indices of the lost frames."""
        return np.array([f.index for f in self.frames if f.lost], dtype=np.int64)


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


def _invert(T):
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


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
                                   trend_degree=c.trend_degree, fallback_sigma=self.last_sigma)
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
        m, _ = self.stereo(left, right, x) if len(x) else (fe.triangulate_matches(self.rig, x, x), None)
        ids = np.arange(self.next_id, self.next_id + len(m))
        self.next_id += len(m)
        return _Ref(index, left, m.x_left, ids, m.points, m.covariances, m.sigma), m.sigma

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
    cfg = OdometryConfig() if config is None else config
    if not isinstance(cfg, OdometryConfig):
        raise ValueError(f"Expected `config` to be an OdometryConfig or None, got {type(cfg).__name__}")
    if not isinstance(rig, StereoRig):
        raise ValueError(f"Expected `rig` to be a StereoRig, got {type(rig).__name__}")
    check_rectified(rig, "`rig`")   # camera 1 at the origin: points in its frame
    total = len(frames) if hasattr(frames, "__len__") else None
    t_start = time.perf_counter()
    eng = _Engine(rig, cfg)
    window = make_backend(cfg.backend, cfg.window, cfg.backend_iterations)
    backend_times = []

    f2f = []          # chained frame-to-frame poses
    reports = []
    corr = []
    carried = {}      # lost frame -> (predecessor index, relative motion)
    ref = None
    velocity = np.eye(4)   # last frame-to-frame motion (one frame)
    have_velocity = False
    shape = None
    tm = {"frontend": 0.0, "motion": 0.0, "backend": 0.0}
    clock = time.perf_counter
    for i, left, right in _frames_iter(frames):
        t0 = clock()
        if shape is None:
            shape = left.shape
        if left.shape != shape or right.shape != shape:
            raise ValueError(f"Expected every image of size {shape}, got {left.shape} / {right.shape} at frame {i}")
        if ref is None:
            pose = np.eye(4) if i == 0 else f2f[-1] @ velocity
            ref, s = eng.new_ref(i, left, right)
            tm["frontend"] += clock() - t0
            f2f.append(pose)
            ok = len(ref.ids) >= cfg.min_inliers
            if i == 0 and ok:
                reports.append(FrameReport(i, True, False, 0, 0, s, f"first frame: {len(ref.ids)} stereo landmarks"))
            elif i == 0:
                reports.append(FrameReport(i, False, True, 0, 0, s,
                                           f"first frame: only {len(ref.ids)} stereo landmarks; identity pose"))
            else:
                reports.append(FrameReport(i, False, True, 0, 0, s, f"tracking restart ({len(ref.ids)} landmarks); "
                                           "pose carried by constant velocity"))
            if ok:
                if window is not None:
                    t0 = clock()
                    window.reset()
                    window.add(i, pose, ref.ids, ref.points, ref.cov)
                    tm["backend"] += clock() - t0
            else:
                carried[i] = (i - 1, velocity) if i > 0 else None
                ref = None
            if progress is not None:
                progress(i + 1, total)
            continue

        gap = i - ref.index
        T_pred = np.linalg.matrix_power(velocity, gap)   # pose of frame i in ref, predicted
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
        n_match = int(is_tracked.sum())
        t1 = clock()
        tm["frontend"] += t1 - t0
        try:
            if n_match < max(cfg.min_inliers, 3):
                raise DegenerateGeometryError(f"only {n_match} tracked landmarks with stereo (min {cfg.min_inliers})")
            mot: MotionEstimate = estimate_motion(
                m.points[is_tracked], ref.points[ref_rows], m.covariances[is_tracked], ref.cov[ref_rows],
                inlier_probability=cfg.inlier_probability, ransac_iterations=cfg.ransac_iterations, rng=eng.rng,
                R0=T_pred[:3, :3], t0=T_pred[:3, 3], min_inliers=cfg.min_inliers, robust=cfg.robust)
        except (DegenerateGeometryError, np.linalg.LinAlgError, ValueError) as exc:
            # (a ValueError: data the fit refuses, e.g. covariances not numerically
            # positive definite; reported with its message, the run goes on)
            mot = None
            why = f"{type(exc).__name__}: {exc}"
        tm["motion"] += clock() - t1
        if mot is None:
            # lost: carry the pose by constant velocity; keep the reference
            f2f.append(f2f[-1] @ velocity)
            carried[i] = (i - 1, velocity)
            reports.append(FrameReport(i, False, True, 0, n_match, m.sigma,
                                       f"lost ({why}); pose carried by constant velocity"
                                       + ("" if have_velocity else " (no motion yet: identity)")))
            if gap >= cfg.max_gap:
                ref = None   # restart tracking at the next frame
                if window is not None:
                    window.reset()
            if progress is not None:
                progress(i + 1, total)
            continue

        T_rel = mot.T
        pose = f2f[ref.index] @ T_rel
        f2f.append(pose)
        if gap == 1:
            velocity, have_velocity = T_rel, True
        reports.append(FrameReport(i, mot.converged, False, mot.n_inliers, n_match, m.sigma,
                                   f"{mot.message}; 2J/(3n-6) = {mot.consistency:.3g}"
                                   + (f"; tracked across {gap - 1} lost frame(s)" if gap > 1 else "")))
        if cfg.keep_correspondences:
            corr.append(FrameCorrespondences(i, ref.index, ref.points[ref_rows], ref.cov[ref_rows],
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
        ref = _Ref(i, left, m.x_left[keep], ids[keep], m.points[keep], m.covariances[keep], m.sigma)
        if window is not None:
            t0 = clock()
            window.add(i, pose, ref.ids, ref.points, ref.cov)
            backend_times.append(clock() - t0)
            tm["backend"] += backend_times[-1]
            if not window.last_converged:
                r = reports[-1]
                reports[-1] = FrameReport(r.index, r.converged, r.lost, r.inliers, r.matches, r.sigma,
                                          r.message + "; " + window.last_message)
        if progress is not None:
            progress(i + 1, total)

    if not f2f:
        raise ValueError("Expected at least one (left, right) frame, got none")
    f2f = np.array(f2f)
    if window is not None:
        est = window.poses()
        poses = f2f.copy()
        for k in range(len(f2f)):
            if k in est:
                poses[k] = est[k]
            elif k in carried and carried[k] is not None:
                prev, vel = carried[k]
                poses[k] = poses[prev] @ vel
        # re-anchor at the first frame (the back-end holds its first pose)
        poses = np.einsum("ij,fjk->fik", _invert(poses[0]), poses)
    else:
        poses = f2f.copy()
    if cfg.sigma is not None:
        sigma = float(cfg.sigma)
    elif eng.residuals:
        sigma = estimate_noise_level(np.concatenate(eng.residuals), flag_probability=cfg.flag_probability).sigma
    else:
        sigma = float("nan")
    bad = [r.index for r in reports if r.lost or not r.converged]
    if bad:
        warnings.warn(f"run_odometry: {len(bad)} frames lost or not converged (frames {bad[:10]}); see `frames`",
                      ConvergenceWarning, stacklevel=2)
    return OdometryResult(poses, f2f, tuple(reports), sigma, time.perf_counter() - t_start, tm,
                          tuple(corr) if cfg.keep_correspondences else None, tuple(backend_times))

