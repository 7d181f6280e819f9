"""The results of :func:`gtsam_rotfit.odometry.pipeline.run_odometry`: the
run (:class:`OdometryResult`) and, per frame, its report
(:class:`FrameReport`) and optionally the correspondences it used
(:class:`FrameCorrespondences`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["OdometryResult", "FrameReport", "FrameCorrespondences"]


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
class FrameCorrespondences:
    """The temporal correspondences of one frame (``keep_correspondences``).

    ``r_ref``/``cov_ref``: landmarks in the reference frame ``ref_index``;
    ``r``/``cov``: in this frame; ``x_left``: their left pixels in this frame;
    ``inliers``: of the frame-to-frame fit; ``T``: the fitted motion (pose of
    this frame in the reference frame); ``sigma``, ``sigma_ref``: the pixel
    noise of the covariances of this frame and of the reference;
    ``covariance``: the 6x6 ML covariance of ``T`` (GTSAM Pose3 tangent).
    """

    index: int
    ref_index: int
    r_ref: np.ndarray
    cov_ref: np.ndarray
    r: np.ndarray
    cov: np.ndarray
    x_left: np.ndarray
    inliers: np.ndarray
    T: np.ndarray
    cost: float
    sigma: float = float("nan")
    sigma_ref: float = float("nan")
    covariance: np.ndarray | None = None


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
