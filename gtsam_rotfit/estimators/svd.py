"""The isotropic method: SVD / Arun / Horn / Umeyama (appendix A.1)."""

from __future__ import annotations

import numpy as np

from .cost import cost
from ..core import linalg as la
from ..core.alignment import rotation_from_cross_covariance
from ..core.rotation import matrix_to_quat
from ..core.validation import as_points, validate_pairs, check_observable, PairData
from ..core.results import RotationEstimate

__all__ = ["svd_rotation", "svd_rotation_matrix"]


def svd_rotation_matrix(r: np.ndarray, rp: np.ndarray) -> np.ndarray:
    """The isotropic estimate from (3, N) points r, rp: the rotation nearest to
    N = sum_a r'_a r_a^T (eq. 51), U diag(1, 1, det(U V^T)) V^T from the SVD
    N = U S V^T (eq. 52-53), the alignment's rotation step about the origin.

    No rank check: the callers check observability first (or use it as a
    start that is judged by its cost)."""
    return rotation_from_cross_covariance(la.gram(rp, r), check_rank=False)[0]  # eq. (51)-(53); la.gram: no threaded BLAS


def svd_rotation(r, r_prime, cov=None, cov_prime=None) -> RotationEstimate:
    r"""Rotation by the isotropic (SVD) method of appendix A.1.

    Minimizes :math:`\sum_a \|r'_a - R r_a\|^2` in closed form; optimal only when
    all points have identical isotropic noise.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        Points before and after the rotation, r' = R r, N >= 3.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3), optional
        Covariances; not used by the estimate, only to report its cost J
        (eq. 7) so that it is comparable with the optimal methods.
    r, r_prime (B, N, 3), covariances (B, N, 3, 3) or (3, 3): B problems at
        once, a :class:`~gtsam_rotfit.core.batch_results.RotationBatch`.

    Returns
    -------
    RotationEstimate
        ``cost`` is J when covariances are given, else 0.5 * sum |e_a|^2.

    References
    ----------
    K. S. Arun, T. S. Huang, S. D. Blostein, "Least-squares fitting of two 3-D
    point sets", IEEE PAMI 9(5), 1987. S. Umeyama, IEEE PAMI 13(4), 1991.
    """
    if np.ndim(r) == 3:  # B problems at once (estimators.batch)
        from .batch import svd_rotation_batch

        return svd_rotation_batch(r, r_prime, cov, cov_prime)
    if (cov is None) != (cov_prime is None):
        raise ValueError("Expected both `cov` and `cov_prime` or neither, got only one")
    if cov is not None:
        data = validate_pairs(r, r_prime, cov, cov_prime)
        R = svd_rotation_matrix(data.r, data.rp)
        J = cost(data, R)
    else:
        a = as_points(r, "r")
        b = as_points(r_prime, "r_prime", a.shape[0])
        if a.shape[0] < 3:
            raise ValueError(f"Expected at least 3 point pairs, got {a.shape[0]}")
        z = np.zeros((6, a.shape[0]))
        check_observable(PairData(a.T, b.T, z, z))
        R = svd_rotation_matrix(a.T, b.T)
        J = 0.5 * float(((b.T - R @ a.T) ** 2).sum())
    return RotationEstimate(R=R, q=matrix_to_quat(R), cost=J, iterations=0, converged=True, method="svd")
