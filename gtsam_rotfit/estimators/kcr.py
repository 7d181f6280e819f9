"""The KCR lower bound (eq. 50) and the covariance of a rotation estimate."""

from __future__ import annotations

import numpy as np

from .cost import SingularCovarianceError, cost_terms, fisher_left, right_covariance
from ..core.validation import as_rotation_matrix, validate_pairs
from ..core.exceptions import DegenerateGeometryError
from ..core.results import KCRBound

__all__ = ["kcr_bound", "KCRBound"]


def kcr_bound(r, r_prime, cov, cov_prime, R) -> KCRBound:
    r"""KCR lower bound of eq. (50), evaluated at the given values.

    At the true points and rotation this bounds the accuracy of any unbiased
    estimator; evaluated at data and an estimate it gives that estimate's
    covariance (Ohta-Kanatani's reliability evaluation).

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        Points (true values for the bound; data for the reliability evaluation).
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Absolute covariances of r and r'. The bound scales with them.
    R : array-like (3, 3), gtsam.Rot3 or quaternion (w, x, y, z)
        The rotation at which to evaluate.
        With points (B, N, 3) (covariances (B, N, 3, 3) or (3, 3)) and R
        (B, 3, 3) or one rotation: B bounds at once, ``rms`` and
        ``rms_angle`` (B,), ``covariance`` (B, 3, 3).

    Returns
    -------
    KCRBound

    Notes
    -----
    :math:`\bar M = \sum_a \bar X_a^T \bar W_a \bar X_a` (eq. 19) restricted to
    the tangent of the unit sphere at q is, in the frame where q = (1, 0, 0, 0),
    :math:`\sum_a [c_a]_\times^T W_a [c_a]_\times` with c_a = r'_a + R r_a, and
    delta q_l = w / 2 for the left rotation increment w. So the information of
    w is :math:`F = \sum_a [m_a]_\times^T W_a [m_a]_\times`, m_a = (r'_a + R r_a)/2,
    and tr(M^-) = tr(F^-1) / 4. The covariance is returned in the right
    tangent, :math:`R^T F^{-1} R` (``docs/derivations.md``, section 6).
    """
    if np.ndim(r) == 3:  # B problems at once (estimators.batch)
        from .batch import kcr_bound_batch

        return kcr_bound_batch(r, r_prime, cov, cov_prime, R, single=kcr_bound)
    data = validate_pairs(r, r_prime, cov, cov_prime, check_geometry=False)
    R = as_rotation_matrix(R)
    try:
        t = cost_terms(data, R)
    except SingularCovarianceError as exc:
        raise ValueError(str(exc)) from None
    F = fisher_left(data, t)
    C, w, U = right_covariance(F, R)
    if C is None:
        axis = R.T @ U[:, 0]
        raise DegenerateGeometryError(
            "The rotation is unobservable about the axis "
            f"{np.array2string(axis, precision=6)} (body frame): the information matrix is singular. "
            "Add points off that axis.",
            axis=axis,
        )
    C.setflags(write=False)
    tr = float(np.trace(C))
    return KCRBound(rms=float(np.sqrt(tr / 4.0)), covariance=C, rms_angle=float(np.sqrt(tr)))
