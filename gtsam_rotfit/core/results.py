"""The result types of the estimators and fits: :class:`RotationEstimate`
(r' = R r), :class:`PoseEstimate` (r' = R r + t), :class:`KCRBound`,
:class:`SimilarityEstimate` (r' = s R r + t) and :class:`SimilarityBound`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .rotation import logmap, matrix_to_quat

__all__ = ["RotationEstimate", "PoseEstimate", "KCRBound", "SimilarityEstimate", "SimilarityBound", "RobustDiagnostics"]


def frozen_array(a, dtype=float):
    """A read-only copy of ``a`` as an array of ``dtype`` (None stays None)."""
    if a is None:
        return None
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


def freeze_estimate(obj, **arrays) -> None:
    """__post_init__ of the frozen estimate types: read-only float copies of
    ``arrays`` and of ``covariance``, a read-only bool ``inliers``, plain
    Python scalars for cost, iterations and converged."""
    for name, value in arrays.items():
        object.__setattr__(obj, name, frozen_array(value))
    object.__setattr__(obj, "covariance", frozen_array(obj.covariance))
    object.__setattr__(obj, "inliers", frozen_array(obj.inliers, dtype=bool))
    object.__setattr__(obj, "cost", float(obj.cost))
    object.__setattr__(obj, "iterations", int(obj.iterations))
    object.__setattr__(obj, "converged", bool(obj.converged))


@dataclass(frozen=True)
class RotationEstimate:
    """An estimated rotation r' = R r.

    Attributes
    ----------
    R : ndarray, shape (3, 3)
        Rotation matrix (read-only).
    q : ndarray, shape (4,)
        Unit quaternion, scalar first (the paper's (q0, q_l)), with q0 >= 0.
    cost : float
        The minimized cost J of eq. (7)/(18), ``0.5 * sum_a e_a^T (V0'[a] + R V0[a] R^T)^-1 e_a``
        with e_a = r'_a - R r_a, in the units of the given covariances (so 2J is
        chi-square with 3N - 3 degrees of freedom when the covariances are
        absolute). For the isotropic method without covariances: 0.5 sum |e_a|^2.
    iterations : int
        Iterations used, summed over the estimator's stages (FNS or
        renormalization, then its Newton safeguard where it runs; LM for the
        GTSAM fits); 0 for closed forms.
    converged : bool
        Whether the tolerance was met. A non-converged result is also announced
        with a :class:`~gtsam_rotfit.core.exceptions.ConvergenceWarning`.
    method : str
        ``"svd"``, ``"renormalization"``, ``"fns"``, ``"gtsam-lm"``, ...
    covariance : ndarray, shape (3, 3) or None
        Covariance of the rotation in GTSAM's Rot3 tangent convention (right
        perturbation R Exp(delta)), rad^2, when the estimator provides one.
    message : str
        Human-readable detail (e.g. which safeguard was used, why it stopped).
    inliers : ndarray of bool, shape (N,), or None
        For robust estimators: which pairs were judged inliers.
    diagnostics : RobustDiagnostics or None
        For the consensus options (``robust="ransac"``, ``"gnc-tls"``): the
        support, the second consensus and the tests behind ``converged``.
    """

    R: np.ndarray
    q: np.ndarray
    cost: float
    iterations: int
    converged: bool
    method: str
    covariance: np.ndarray | None = None
    message: str = ""
    inliers: np.ndarray | None = field(default=None)
    diagnostics: "RobustDiagnostics | None" = None

    def __post_init__(self):
        freeze_estimate(self, R=self.R, q=self.q)

    @property
    def rot3(self):
        """The rotation as a ``gtsam.Rot3``."""
        import gtsam

        return gtsam.Rot3(np.array(self.R))

    @property
    def rotvec(self) -> np.ndarray:
        """Axis times angle (radians), |rotvec| <= pi."""
        return logmap(self.R)

    @property
    def angle(self) -> float:
        """Rotation angle in radians, in [0, pi]."""
        return float(np.linalg.norm(self.rotvec))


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
        Levenberg-Marquardt iterations (summed over GNC rounds when robust;
        0 when LM only verified the numpy optimum), or Newton iterations
        for :func:`~gtsam_rotfit.pose_ml`.
    converged : bool
        Whether the optimizer reached a stationary point (and, for GNC, the
        weights settled). A non-converged result is also announced with a
        :class:`~gtsam_rotfit.core.exceptions.ConvergenceWarning`.
    method : str
        ``"gtsam-lm"``, ``"gtsam-lm+gnc-tls"``, ``"gtsam-lm+robust"``,
        ``"pose-ml"``.
    covariance : ndarray, shape (6, 6) or None
        Covariance in GTSAM's Pose3 tangent (omega, v), T_hat = T Exp(xi)
        (rad^2 for omega, the points' units squared for v, which is t's
        perturbation in the body frame), from ``gtsam.Marginals`` at the
        estimate (for ``"pose-ml"``: the inverse Fisher information at the
        estimate).
    message : str
        Human-readable detail.
    inliers : ndarray of bool, shape (N,), or None
        For robust estimation: which pairs were judged inliers.
    diagnostics : RobustDiagnostics or None
        For the consensus options (``robust="ransac"``, ``"gnc-tls"``): the
        support, the second consensus and the tests behind ``converged``.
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
    diagnostics: "RobustDiagnostics | None" = None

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


@dataclass(frozen=True)
class KCRBound:
    """The KCR lower bound at given values.

    Attributes
    ----------
    rms : float
        Bound on the RMS of |Delta q| (eq. 48-50): sqrt(tr M^-) (a quaternion
        difference, dimensionless; about half the angle in radians).
    covariance : ndarray, shape (3, 3)
        Lower bound on the covariance of the rotation error delta in GTSAM's
        Rot3 tangent (R_hat = R Exp(delta)), radians^2.
    rms_angle : float
        sqrt(tr(covariance)), the bound on the RMS rotation angle error (rad);
        equal to 2 * rms to first order.
    """

    rms: float
    covariance: np.ndarray
    rms_angle: float


# ---------------------------------------------------------------- similarity
# GTSAM's Similarity3 conventions, determined numerically (see
# tests/factors/test_similarity.py::test_similarity3_tangent_convention):
#
# * a ``Similarity3(R, t_g, s)`` maps p to ``s (R p + t_g)``, so the
#   translation of this package's model r' = s R r + t is t = s t_g;
# * its tangent is xi = (omega, u, lambda) (rotation, translation, log-scale),
#   with ``S.retract(xi) == S * Similarity3.Expmap(xi)``; to first order
#   R -> R Exp(omega) (body-frame rotation), log s -> log s + lambda and
#   t -> t + s R u (the lambda part of t_g -> t_g + R u - lambda t_g cancels
#   in t = s t_g).


@dataclass(frozen=True)
class SimilarityEstimate:
    """An estimated similarity r' = s R r + t (a 7-parameter Helmert transformation).

    Attributes
    ----------
    R : ndarray, shape (3, 3)
        Rotation matrix (read-only).
    s : float
        Scale, > 0.
    t : ndarray, shape (3,)
        Translation, in the units of r'.
    cost : float
        The minimized ML cost 0.5 * sum_a e_a^T (V0'[a] + s^2 R V0[a] R^T)^-1 e_a
        with e_a = r'_a - s R r_a - t (2 * cost is chi-square with 3N - 7
        degrees of freedom for absolute covariances). For the isotropic
        method without covariances: 0.5 sum |e_a|^2.
    iterations : int
        Iterations used (0 for the closed form).
    converged : bool
        Whether the tolerance was met. A non-converged result is also
        announced with a :class:`~gtsam_rotfit.core.exceptions.ConvergenceWarning`.
    method : str
        ``"umeyama"``, ``"ml"`` (numpy exact ML), ``"gtsam-lm"``, ``"gtsam-lm+gnc-tls"``,
        ``"gtsam-lm+robust"``.
    covariance : ndarray, shape (7, 7) or None
        Covariance in GTSAM's ``Similarity3`` tangent (omega, u, lambda) at the
        estimate, S_hat = S Exp(xi) (see the module docstring), when the
        estimator provides one.
    message : str
        Human-readable detail.
    inliers : ndarray of bool, shape (N,), or None
        For robust estimation: which pairs were judged inliers.
    diagnostics : RobustDiagnostics or None
        For the consensus options (``robust="ransac"``, ``"gnc-tls"``): the
        support, the second consensus and the tests behind ``converged``.
    """

    R: np.ndarray
    s: float
    t: np.ndarray
    cost: float
    iterations: int
    converged: bool
    method: str
    covariance: np.ndarray | None = None
    message: str = ""
    inliers: np.ndarray | None = field(default=None)
    diagnostics: "RobustDiagnostics | None" = None

    def __post_init__(self):
        freeze_estimate(self, R=self.R, t=np.reshape(self.t, 3))
        object.__setattr__(self, "s", float(self.s))

    @property
    def q(self) -> np.ndarray:
        """Unit quaternion of R, scalar first, q0 >= 0."""
        return matrix_to_quat(self.R)

    @property
    def similarity3(self):
        """The similarity as a ``gtsam.Similarity3`` (translation t / s, see the module docstring)."""
        import gtsam

        return gtsam.Similarity3(gtsam.Rot3(np.array(self.R)), np.array(self.t) / self.s, self.s)

    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix [[s R, t], [0, 1]]."""
        T = np.eye(4)
        T[:3, :3] = self.s * self.R
        T[:3, 3] = self.t
        return T

    @property
    def rotvec(self) -> np.ndarray:
        """Axis times angle of R (radians)."""
        return logmap(self.R)

    @property
    def translation_covariance(self) -> np.ndarray | None:
        """Covariance (3, 3) of t (world frame of r'), s^2 R C_uu R^T, or None."""
        if self.covariance is None:
            return None
        A = self.s * self.R
        return A @ self.covariance[3:6, 3:6] @ A.T

    def transform(self, points) -> np.ndarray:
        """s R p + t for points of shape (N, 3) or (3,)."""
        p = np.asarray(points, dtype=float)
        return self.s * (p @ self.R.T) + self.t


@dataclass(frozen=True)
class SimilarityBound:
    """The KCR lower bound of a similarity at given values.

    Attributes
    ----------
    covariance : ndarray, shape (7, 7)
        Lower bound on the covariance of the error xi in GTSAM's Similarity3
        tangent (omega, u, lambda), S_hat = S Exp(xi).
    rms_angle : float
        sqrt(tr C_omega), the bound on the RMS rotation angle error (rad).
    rms_log_scale : float
        sqrt(C_lambda), the bound on the RMS of log(s_hat / s), i.e. the
        relative scale error.
    translation_covariance : ndarray, shape (3, 3)
        Bound on the covariance of t (world frame of r'), s^2 R C_u R^T.
    """

    covariance: np.ndarray
    rms_angle: float
    rms_log_scale: float
    translation_covariance: np.ndarray


@dataclass(frozen=True, eq=False)
class RobustDiagnostics:
    """Why a consensus fit is (or is not) trusted.

    Attributes
    ----------
    option : str
        ``"ransac"`` or ``"gnc-tls"``.
    pairs : int
        N, the pairs given.
    support : int
        The inliers of the result.
    min_support : int
        The least support whose chi-square test can reject a chance
        consensus (fewer: ``converged=False``).
    threshold : float
        c^2, the inlier bound on the squared Mahalanobis distance.
    hypotheses : int
        Minimal-sample hypotheses drawn (both searches).
    rounds : int
        ML fits on the consensus before its inlier set was stable.
    stable : bool
        The final ML fit classifies exactly the pairs it was fitted on.
    kept_chi2 : float
        2J over the inliers at the result.
    kept_range : (float, float)
        Its range under the model (nan, nan when there are too few dof).
    second_support : int
        Support of the best consensus disjoint from the result's inliers
        (0 when none was found).
    second_inliers : ndarray of bool, shape (N,), or None
    second_angle : float
        Rotation angle between the second consensus' model and the result (deg).
    start : str
        Where the reported fit came from (e.g. ``"consensus"``, ``"gnc-tls
        from the consensus"``).
    reasons : tuple of str
        The failed tests; empty when the result is trusted.
    failed : tuple of str
        Their keys, one per reason: ``"support"``, ``"second"`` (a second
        consensus), ``"chi2"`` (the kept pairs' chi-square), ``"unstable"``,
        ``"gnc"`` (GNC did not settle), ``"stationary"`` (the final LM).
    """

    option: str
    pairs: int
    support: int
    min_support: int
    threshold: float
    hypotheses: int
    rounds: int
    stable: bool
    kept_chi2: float
    kept_range: tuple
    second_support: int = 0
    second_inliers: np.ndarray | None = None
    second_angle: float = float("nan")
    start: str = "consensus"
    reasons: tuple = ()
    failed: tuple = ()

    @property
    def share(self) -> float:
        """support / pairs."""
        return self.support / self.pairs if self.pairs else float("nan")

    @property
    def second_share(self) -> float:
        """second_support / pairs."""
        return self.second_support / self.pairs if self.pairs else float("nan")
