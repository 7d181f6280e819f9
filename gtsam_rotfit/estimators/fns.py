"""Exact maximum-likelihood rotation by FNS (section 5).

Symbols (besides those of :mod:`.quaternion_form`):

======  =================================================================
p_a     W_a X_a q                                              (eq. 25)
b_a     p_a x ((V0' - V0) p_a)
L       sum_a [[p^T (V0'+V0) p, b^T], [b, [p]x (V0'+V0) [p]x^T]]  (eq. 31)
        grad J = M q - L q                                      (eq. 32)
======  =================================================================

The iteration solves (M - L) q' = lambda q' for the eigenvalue nearest zero
(eq. 33; not the algebraically smallest, see ``docs/derivations.md``). It runs
in the frame of an anchor rotation R0 (q0 near 1, see :mod:`.quaternion_form`),
re-anchoring if the residual rotation exceeds 60 degrees, and is guarded by
:func:`.iteration.run`: J must not grow, and at the end the exact rotation-form
gradient must vanish. If either fails, a safeguarded Newton iteration
(:mod:`.newton`) takes over from the best point, and if that fails a second
start from renormalization.

References
----------
H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D rotation from
space data with inhomogeneous noise distributions", IPSJ (Okayama Univ.).
W. Chojnacki, M. J. Brooks, A. van den Hengel, D. Gawley, "On the fitting of
surfaces to data with covariances", IEEE PAMI 22(11), 2000.
"""

from __future__ import annotations

import numpy as np

from ..core import linalg as la
from ..core.results import RotationEstimate
from ..core.rotation import quat_to_matrix
from ..core.validation import PairData, validate_pairs
from .iteration import Iteration, IterationOutcome, check_params, initial_rotation, run
from .quaternion_form import anchor, moment, residual, weights
from .renormalization import RENORMALIZATION

__all__ = ["fns", "fns_from_data", "fns_iterations"]

_IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])
# Re-anchor when |q_l| = sin(Omega/2) exceeds sin(30 deg): residual rotation > 60 deg.
_REANCHOR = 0.5


def _L_matrix(a, W, p) -> np.ndarray:
    """L of eq. (31)."""
    L = np.empty((4, 4))
    L[0, 0] = la.quad_sum(a.Vplus, p)
    b = la.cross_sum(p, la.matvec(a.Vminus, p))
    L[0, 1:] = b
    L[1:, 0] = b
    L[1:, 1:] = la.skew_congruence_sum(p, a.Vplus)
    return L


def fns_iterations(data: PairData, R0: np.ndarray, tol: float, max_iter: int) -> IterationOutcome:
    """Plain FNS from R0: the lowest-cost point visited, its J, the
    iterations and the status ('converged', 'max_iter' or 'cost increased')."""
    a = anchor(data, R0)
    q = _IDENTITY_Q.copy()
    J_best, R_best = np.inf, R0
    for it in range(1, max_iter + 1):
        W = weights(a, q)
        Xq = residual(a, q)
        p = la.matvec(W, Xq)  # eq. (25)
        J = 0.5 * la.dot_sum(p, Xq)  # eq. (18)
        if J > J_best * (1.0 + 1e-10) + 1e-300:
            return IterationOutcome(R_best, J_best, it, "cost increased")
        J_best, R_best = J, quat_to_matrix(q) @ a.R0
        M = moment(a, W)  # eq. (19)
        L = _L_matrix(a, W, p)  # eq. (31)
        lam, U = np.linalg.eigh(M - L)  # eq. (33)
        q_new = U[:, int(np.argmin(np.abs(lam)))]
        if q_new @ q < 0:
            q_new = -q_new
        dq = float(np.linalg.norm(q_new - q))
        q = q_new
        if dq < tol:
            return IterationOutcome(quat_to_matrix(q) @ a.R0, J, it, "converged")
        if np.linalg.norm(q[1:]) > _REANCHOR:
            a = anchor(data, quat_to_matrix(q) @ a.R0)
            q = _IDENTITY_Q.copy()
    return IterationOutcome(quat_to_matrix(q) @ a.R0, J_best, max_iter, "max_iter")


FNS = Iteration("fns", fns_iterations)


def fns(r, r_prime, cov, cov_prime, *, initial=None, tol: float = 1e-10, max_iter: int = 100) -> RotationEstimate:
    r"""Maximum-likelihood rotation under inhomogeneous anisotropic noise (FNS).

    Minimizes

    .. math:: J = \frac12 \sum_a (r'_a - R r_a)^T (V_0[r'_a] + R V_0[r_a] R^T)^{-1} (r'_a - R r_a),

    the Mahalanobis cost of eq. (7) with the true points eliminated (eq. 18).

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        Points before and after the rotation, r' = R r, N >= 3.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Covariances of r and r' (absolute units; one side may be zero).
    initial : None, 'svd', 'unweighted', (3, 3) array, gtsam.Rot3 or quaternion
        Start. Default (None, 'svd'): the SVD estimate. 'unweighted' is the
        paper's eq. (34), which can be far off for very unequal covariances.
    tol : float
        Stop when the quaternion update |q' - q| is below ``tol`` (the rotation
        then changes by about 2 tol rad). Default 1e-10.
    max_iter : int
        Maximum FNS iterations (and safeguard iterations), default 100.

    Returns
    -------
    RotationEstimate
        With ``covariance``: the 3x3 covariance of the rotation in the Rot3
        right tangent, evaluated at the estimate (Ohta-Kanatani's reliability
        evaluation, eq. 50 at the estimate); None, with ``converged=False``,
        if the information matrix is numerically singular there.

    Raises
    ------
    ValueError
        Bad input (see :func:`gtsam_rotfit.kcr_bound` for the rules).
    DegenerateGeometryError
        All points on one line through the origin.
    """
    return fns_from_data(validate_pairs(r, r_prime, cov, cov_prime), initial=initial, tol=tol, max_iter=max_iter)


def fns_from_data(data: PairData, *, initial=None, tol: float = 1e-10, max_iter: int = 100) -> RotationEstimate:
    """:func:`fns` on already validated pairs (no second validation)."""
    check_params(tol, max_iter)
    R0, _ = initial_rotation(data, initial)
    return run(data, R0, tol, max_iter, FNS, restart=RENORMALIZATION)
