"""Exact maximum-likelihood rotation by FNS (section 5).

Symbols (besides those of :mod:`gtsam_rotfit._quaternion_form`):

======  =================================================================
p_a     W_a X_a q                                              (eq. 25)
b_a     p_a x ((V0' - V0) p_a)
L       sum_a [[p^T (V0'+V0) p, b^T], [b, [p]x (V0'+V0) [p]x^T]]  (eq. 31)
        grad J = M q - L q                                      (eq. 32)
======  =================================================================

The iteration solves (M - L) q' = lambda q' for the eigenvalue nearest zero
(eq. 33; NOTES.md: not the algebraically smallest). It runs in the frame of an
anchor rotation R0 (q0 near 1, see ``_quaternion_form``), re-anchoring if the
residual rotation exceeds 60 degrees, and is guarded: J must not grow, and at
the end the exact rotation-form gradient must vanish. If either fails, a
safeguarded Newton iteration (``_newton``) takes over from the best point.

References
----------
H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D rotation from
space data with inhomogeneous noise distributions", IPSJ (Okayama Univ.).
W. Chojnacki, M. J. Brooks, A. van den Hengel, D. Gawley, "On the fitting of
surfaces to data with covariances", IEEE PAMI 22(11), 2000.
"""

from __future__ import annotations

import warnings

import numpy as np

from . import _linalg as la
from . import _newton
from ._cost import INFO_RTOL, SingularCovarianceError, cost_terms, gradient_left, information_eigh, right_covariance
from ._quaternion_form import anchor, moment, moment_unweighted, residual, weights
from ._rotation import matrix_to_quat, quat_to_matrix
from ._validation import as_rotation_matrix, validate_pairs, PairData
from .exceptions import ConvergenceWarning
from .result import RotationEstimate
from ._svd import _svd_R

__all__ = ["fns"]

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


def _unweighted_start(data: PairData) -> np.ndarray:
    """Eq. (34): the smallest eigenvector of M0 = sum X_a^T X_a (original frame)."""
    _, U = np.linalg.eigh(moment_unweighted(anchor(data, np.eye(3))))
    return quat_to_matrix(U[:, 0])


# Below this ratio of the points' RMS spread to their distance from the
# origin, the SVD start of sum_a r'_a r_a^T is blind to the rotation about
# the centroid's direction (the matrix is N c' c^T + O(|c| spread), and its
# small singular values are lost at ~eps N |c|^2: measured 28-42 degrees off
# for 50 points within +-1 at 1e8 (1, 1, 1)); the SVD of the centred points
# determines that axis, and the start with the lower J is used.
_FAR_FROM_ORIGIN = 1e-3


def _svd_start(data: PairData) -> np.ndarray:
    R = _svd_R(data.r, data.rp)
    c, cp = data.r.mean(axis=1, keepdims=True), data.rp.mean(axis=1, keepdims=True)
    spread = np.sqrt(np.mean(np.sum((data.r - c) ** 2, axis=0)))
    if not spread < _FAR_FROM_ORIGIN * np.linalg.norm(c):
        return R
    R_c = _svd_R(data.r - c, data.rp - cp)
    try:
        return R_c if cost_terms(data, R_c).J < cost_terms(data, R).J else R
    except (SingularCovarianceError, FloatingPointError):
        return R


def _initial_rotation(data: PairData, initial) -> tuple[np.ndarray, str]:
    if initial is None or (isinstance(initial, str) and initial == "svd"):
        return _svd_start(data), "svd"
    if isinstance(initial, str):
        if initial == "unweighted":
            return _unweighted_start(data), "unweighted (eq. 34)"
        raise ValueError(f"Expected `initial` to be None, 'svd', 'unweighted' or a rotation, got {initial!r}")
    return as_rotation_matrix(initial, "initial"), "given"


def _fns_iterations(data, R0, tol, max_iter):
    """Plain FNS from R0. Returns (R_best, J_best, iterations, status) where
    status is 'converged', 'max_iter' or 'cost increased'."""
    a = anchor(data, R0)
    q = _IDENTITY_Q.copy()
    J_best, R_best = np.inf, R0
    for it in range(1, max_iter + 1):
        W = weights(a, q)
        Xq = residual(a, q)
        p = la.matvec(W, Xq)  # eq. (25)
        J = 0.5 * la.dot_sum(p, Xq)  # eq. (18)
        if J > J_best * (1.0 + 1e-10) + 1e-300:
            return R_best, J_best, it, "cost increased"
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
            return quat_to_matrix(q) @ a.R0, J, it, "converged"
        if np.linalg.norm(q[1:]) > _REANCHOR:
            a = anchor(data, quat_to_matrix(q) @ a.R0)
            q = _IDENTITY_Q.copy()
    return quat_to_matrix(q) @ a.R0, J_best, max_iter, "max_iter"


def _second_start(data, R0, R, t, tol, max_iter, notes):
    """Second safeguard start, from the renormalization estimate: in the
    hardest corner of the property tests (N = 3-4, covariance condition
    > 4e5, noise ~1% of the extent) the Newton safeguard from FNS's best point
    fails in ~2 of 1000 draws, and from renormalization's answer it converges
    to the ML optimum. The lower-cost result is kept."""
    from ._renormalization import _renorm_iterations

    try:
        R2, _, it_r, _ = _renorm_iterations(data, R0, tol, max_iter)
        R2, t2, it_n, ok = _newton.minimize(data, R2, tol=min(tol, 1e-10), max_iter=max_iter)
    except (FloatingPointError, SingularCovarianceError, np.linalg.LinAlgError):
        notes.append("second start from renormalization failed (singular weights)")
        return R, t, False
    notes.append(
        f"second start from renormalization ({it_r} iterations): Newton "
        f"{'converged' if ok else 'did not converge'} in {it_n} iterations"
    )
    if ok and t2.J <= t.J * (1.0 + 1e-12):
        return R2, t2, True
    return R, t, False


def _solve(data: PairData, R0: np.ndarray, tol: float, max_iter: int, method: str, iterate,
           safeguard: bool) -> RotationEstimate:
    """Run an iterative quaternion-form estimator with the shared guards.

    With ``safeguard`` (FNS, whose fixed point is the ML solution) the result
    must be a stationary point of J, else the Newton safeguard finishes; without it
    (renormalization, whose fixed point is not exactly ML) the estimator's own
    answer and convergence status are reported as they are."""
    try:
        R, _, iters, status = iterate(data, R0, tol, max_iter)
    except FloatingPointError:
        R, iters, status = R0, 0, "singular weights"
    notes = [f"{method}: {status} after {iters} iterations"]
    t = cost_terms(data, R)
    g = gradient_left(t)
    F, eig = information_eigh(data, t, _fisher_point(data, t))
    if eig is None:
        try:
            step = float(np.linalg.norm(np.linalg.solve(F, g)))
        except np.linalg.LinAlgError:
            step = np.inf
    else:  # far from the origin: the eigen-decomposition from the square root
        w_F, U_F, _ = eig
        step = float(np.linalg.norm(U_F @ ((U_F.T @ g) / w_F))) if w_F[0] > 0 else np.inf
    # The Newton step |F^-1 grad J| measures the distance (rad) to the stationary
    # point; FNS's |dq| < tol corresponds to ~2 tol rad. Allow 100x that.
    converged = status == "converged"
    if safeguard and not (converged and step < 100.0 * tol + 1e-12):
        R, t, it2, converged = _newton.minimize(data, R, tol=min(tol, 1e-10), max_iter=max_iter)
        iters += it2
        notes.append(
            f"safeguard: Newton with line search {'converged' if converged else 'did not converge'} "
            f"in {it2} iterations"
        )
        if not converged:
            R, t, converged = _second_start(data, R0, R, t, tol, max_iter, notes)
        F, eig = information_eigh(data, t, _fisher_point(data, t))
    cov = None
    if np.isfinite(F).all():
        cov, w_F, U_F = right_covariance(F, R, eig)  # right (body-frame) tangent, as gtsam.Rot3
        note = poorly_determined_note(data, R, w_F, U_F, singular=cov is None)
        if note:
            notes.append(note)
    else:
        notes.append("the information matrix is not finite; no covariance")
    if cov is None:
        converged = False
    message = "; ".join(notes)
    if not converged:
        warnings.warn(f"{message}; the result may be inaccurate", ConvergenceWarning, stacklevel=3)
    return RotationEstimate(
        R=R, q=matrix_to_quat(R), cost=t.J, iterations=iters, converged=converged,
        method=method, covariance=cov, message=message,
    )


def _fisher_point(data, t):
    """m_a of :func:`~gtsam_rotfit._cost.fisher_left`."""
    return 0.5 * (data.rp + t.s)


# An axis is reported as poorly determined when its standard deviation is
# this many times that of the best determined axis (and always when the
# information is numerically singular).
_POOR_AXIS_RATIO = 1e5


def poorly_determined_note(data: PairData, R: np.ndarray, w: np.ndarray, U: np.ndarray, singular: bool) -> str:
    """The cause of an ill-conditioned (or singular) rotation information,
    in words: points far from the origin relative to their spread (the usual
    cause: the rotation about the direction of their centroid is then
    determined |c| / spread times worse), else very unequal covariances."""
    ratio = max(w[0], 0.0) / w[-1]
    if not singular and ratio * _POOR_AXIS_RATIO**2 >= 1.0:
        return ""
    axis = np.array2string(R.T @ U[:, 0], precision=6)
    worse = f"{np.sqrt(w[-1] / w[0]):.2g} times" if w[0] > 0 else "infinitely"
    c = data.r.mean(axis=1)
    dist = float(np.linalg.norm(c))
    spread = float(np.sqrt(np.mean(np.sum((data.r - c[:, None]) ** 2, axis=0))))
    if dist > 0 and spread < 1e-3 * dist:
        cause = (
            f"the points lie within {spread:.3g} (RMS) of their centroid at {dist:.3g} from the origin (spread / "
            f"distance {spread / dist:.2g}), so the rotation about the direction of the centroid is poorly "
            "determined; for data far from the origin consider the rigid motion r' = R r + t "
            "(fit_pose, gtsam-rotfit fit --pose), which does not depend on the origin"
        )
    else:
        cause = "the pair covariances differ by many orders of magnitude in size or shape"
    what = ("the information matrix is numerically singular" if singular else "the information matrix is ill-conditioned")
    return (
        f"{what} (eigenvalue ratio {ratio:.2g}): the rotation about the axis {axis} (body frame) is determined "
        f"{worse} worse than about the best determined axis: {cause}" + ("; no covariance" if singular else "")
    )


def rotation_note(data: PairData, R: np.ndarray) -> str:
    """:func:`poorly_determined_note` at R from the Fisher information (for
    estimators that compute their covariance otherwise, e.g. GTSAM)."""
    t = cost_terms(data, R)
    F, eig = information_eigh(data, t, _fisher_point(data, t))
    if not np.isfinite(F).all():
        return ""
    w, U, rtol = eig if eig is not None else (*np.linalg.eigh(F), INFO_RTOL)
    return poorly_determined_note(data, R, w, U, singular=not (w[0] > rtol * w[-1]))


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
    _check_params(tol, max_iter)
    R0, _ = _initial_rotation(data, initial)
    return _run(data, R0, tol, max_iter, "fns", _fns_iterations)


def _run(data, R0, tol, max_iter, method, iterate, safeguard=True):
    try:
        return _solve(data, R0, tol, max_iter, method, iterate, safeguard)
    except SingularCovarianceError as exc:
        raise ValueError(str(exc)) from None


def _check_params(tol, max_iter):
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"Expected `tol` > 0, got {tol!r}")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"Expected `max_iter` to be a positive integer, got {max_iter!r}")
