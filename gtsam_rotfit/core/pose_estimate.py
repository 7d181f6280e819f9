"""The result type of pose estimation (r' = R r + t)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .rotation import logmap, matrix_to_quat
from .results import freeze_estimate

__all__ = ["PoseEstimate"]


@dataclass(frozen=True)
class PoseEstimate:
    """An estimated rigid motion r' = R r + t.

    Attributes
    ----------
    R : ndarray, shape (3, 3)
        Rotation matrix (read-only).
    t : ndarray, shape (3,)
        Translation, in the units of the points.
    cost : float
        The minimized ML cost, 0.5 * sum_a e_a^T (V0'[a] + R V0[a] R^T)^-1 e_a
        with e_a = r'_a - R r_a - t (2 * cost is chi-square with 3N - 6
        degrees of freedom for absolute covariances).
    iterations : int
        Levenberg-Marquardt iterations (summed over GNC rounds when robust).
    converged : bool
        Whether the optimizer reached a stationary point (and, for GNC, the
        weights settled). A non-converged result is also announced with a
        :class:`~gtsam_rotfit.exceptions.ConvergenceWarning`.
    method : str
        ``"gtsam-lm"``, ``"gtsam-lm+gnc-tls"``, ``"gtsam-lm+robust"``.
    covariance : ndarray, shape (6, 6) or None
        Covariance in GTSAM's Pose3 tangent (omega, v), T_hat = T Exp(xi), from
        ``gtsam.Marginals`` at the estimate.
    message : str
        Human-readable detail.
    inliers : ndarray of bool, shape (N,), or None
        For robust estimation: which pairs were judged inliers.
    """

    R: np.ndarray
    t: np.ndarray
    cost: float
    iterations: int
    converged: bool
    method: str
    covariance: np.ndarray | None = None
    message: str = ""
    inliers: np.ndarray | None = field(default=None)

    def __post_init__(self):
        freeze_estimate(self, R=self.R, t=np.reshape(self.t, 3))

    @property
    def q(self) -> np.ndarray:
        """Unit quaternion of R, scalar first, q0 >= 0."""
        return matrix_to_quat(self.R)

    @property
    def pose3(self):
        """The motion as a ``gtsam.Pose3``."""
        import gtsam

        return gtsam.Pose3(gtsam.Rot3(np.array(self.R)), np.array(self.t))

    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def rotvec(self) -> np.ndarray:
        """Axis times angle of R (radians)."""
        return logmap(self.R)
