"""The temporal correspondences of one frame of :func:`~gtsam_rotfit.odometry.pipeline.run_odometry`,
kept for benchmarks on the same features (``keep_correspondences``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FrameCorrespondences"]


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
