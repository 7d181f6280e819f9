"""The iteration machinery shared by FNS and renormalization.

Both estimators iterate on the quaternion form of the problem in the frame of
an anchor rotation R0 (:mod:`.quaternion_form`); everything around their
plain iteration is the same and lives here:

* :func:`check_params` and :func:`initial_rotation`: the ``tol``/``max_iter``
  rules and the anchor (the SVD estimate, the unweighted eq. (34), or a given
  rotation), shared so that both estimators accept the same arguments;
* :func:`run`: the guards. The plain iteration (an :class:`Iteration`) runs
  from R0 and returns an :class:`IterationOutcome`; with ``safeguard`` (FNS,
  whose fixed point is the ML solution) the result must then be a stationary
  point of the rotation-form cost J (:mod:`.cost`), else the safeguarded
  Newton iteration (:mod:`.newton`) finishes, and if that fails too a second
  start (``restart``, e.g. renormalization) is tried. Without ``safeguard``
  (renormalization, whose fixed point is not exactly ML) the estimator's own
  answer and status are reported as they are. The covariance comes from the
  Fisher information at the end point, in the Rot3 right tangent.

Why the anchored solve makes 180 degrees safe, and why the stationarity test
uses the rotation form: ``docs/derivations.md``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..core.exceptions import ConvergenceWarning
from ..core.results import RotationEstimate
from ..core.rotation import matrix_to_quat, quat_to_matrix
from ..core.validation import PairData, as_rotation_matrix
from . import newton
from .cost import _POOR_AXIS_RATIO, INFO_RTOL, SingularCovarianceError, cost, cost_summary, far_from_origin, information_eigh, right_covariance
from .quaternion_form import anchor, moment_unweighted
from .roundoff import FLOOR_FACTOR, roundoff_floor
from .svd import svd_rotation_matrix

__all__ = ["IterationOutcome", "Iteration", "check_params", "initial_rotation", "unweighted_start", "run",
           "poorly_determined_note", "rotation_note"]


@dataclass(frozen=True)
class IterationOutcome:
    """The end of a plain iteration.

    Attributes
    ----------
    R : ndarray, shape (3, 3)
        The rotation it ended at (for FNS: the lowest-cost point visited).
    cost : float or None
        J there, when the iteration computed it (FNS), else None.
    iterations : int
    status : str
        ``"converged"``, ``"max_iter"`` or ``"cost increased"``.
    """

    R: np.ndarray
    cost: float | None
    iterations: int
    status: str


@dataclass(frozen=True)
class Iteration:
    """A plain quaternion-form iteration and how :func:`run` treats it.

    Attributes
    ----------
    method : str
        Its name in the result and the messages.
    iterate : callable (data, R0, tol, max_iter) -> IterationOutcome
    safeguard : bool
        Whether the result must be a stationary point of J (Newton finishes
        otherwise); True for FNS, False for renormalization.
    """

    method: str
    iterate: Callable
    safeguard: bool = True


def check_params(tol, max_iter) -> None:
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"Expected `tol` > 0, got {tol!r}")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"Expected `max_iter` to be a positive integer, got {max_iter!r}")


def unweighted_start(data: PairData) -> np.ndarray:
    """Eq. (34): the smallest eigenvector of M0 = sum X_a^T X_a (original frame)."""
    _, U = np.linalg.eigh(moment_unweighted(anchor(data, np.eye(3))))
    return quat_to_matrix(U[:, 0])


# Below a ratio of 1e-3 of the points' RMS spread to their distance from
# the origin (cost.far_from_origin), the SVD start of sum_a r'_a r_a^T is
# blind to the rotation about the centroid's direction (the matrix is
# N c' c^T + O(|c| spread), and its small singular values are lost at
# ~eps N |c|^2: measured 28-42 degrees off for 50 points within +-1 at
# 1e8 (1, 1, 1)); the SVD of the centred points determines that axis, and
# the start with the lower J is used.


def _svd_start(data: PairData) -> np.ndarray:
    R = svd_rotation_matrix(data.r, data.rp)
    if not far_from_origin(data):
        return R
    c, cp = data.r.mean(axis=1, keepdims=True), data.rp.mean(axis=1, keepdims=True)
    R_c = svd_rotation_matrix(data.r - c, data.rp - cp)
    try:
        return R_c if cost(data, R_c) < cost(data, R) else R
    except (SingularCovarianceError, FloatingPointError):
        return R


def initial_rotation(data: PairData, initial) -> tuple[np.ndarray, str]:
    """The anchor R0 and how it was chosen: None or 'svd' (the SVD estimate),
    'unweighted' (eq. 34) or a rotation (3x3, gtsam.Rot3, quaternion)."""
    if initial is None or (isinstance(initial, str) and initial == "svd"):
        return _svd_start(data), "svd"
    if isinstance(initial, str):
        if initial == "unweighted":
            return unweighted_start(data), "unweighted (eq. 34)"
        raise ValueError(f"Expected `initial` to be None, 'svd', 'unweighted' or a rotation, got {initial!r}")
    return as_rotation_matrix(initial, "initial"), "given"


def _second_start(data, R0, R, J, tol, max_iter, notes, restart: Iteration, first_converged: bool = True):
    """Second safeguard start, from the ``restart`` estimate (renormalization
    for FNS): in the hardest corner of the property tests (N = 3-4,
    covariance condition > 4e5, noise ~1% of the extent) the Newton safeguard
    from FNS's best point fails in ~2 of 1000 draws, and from
    renormalization's answer it converges to the ML optimum. The lower-cost
    result is kept; where only the second converged, it is kept unless its
    J exceeds the first's by more than J's round-off (far from the origin J
    carries ~1e-5 relative round-off, and the two ends differ by that)."""
    try:
        out = restart.iterate(data, R0, tol, max_iter)
        nr = newton.minimize(data, out.R, tol=min(tol, 1e-10), max_iter=max_iter)
    except (FloatingPointError, SingularCovarianceError, np.linalg.LinAlgError):
        notes.append(f"second start from {restart.method} failed (singular weights)")
        return R, J, False
    notes.append(
        f"second start from {restart.method} ({out.iterations} iterations): Newton "
        f"{'converged' if nr.converged else 'did not converge'} in {nr.iterations} iterations{nr.note}"
    )
    if nr.converged and nr.terms.J <= J * (1.0 + 1e-12):
        return nr.R, nr.terms.J, True
    if nr.converged and not first_converged and nr.terms.J <= J + FLOOR_FACTOR * roundoff_floor(data, nr.R)[1]:
        return nr.R, nr.terms.J, True
    return R, J, False


def _solve(data: PairData, R0: np.ndarray, tol: float, max_iter: int, it: Iteration,
           restart: Iteration | None) -> RotationEstimate:
    """Run an iterative quaternion-form estimator with the shared guards.

    With ``it.safeguard`` (FNS, whose fixed point is the ML solution) the result
    must be a stationary point of J, else the Newton safeguard finishes; without it
    (renormalization, whose fixed point is not exactly ML) the estimator's own
    answer and convergence status are reported as they are."""
    method = it.method
    try:
        out = it.iterate(data, R0, tol, max_iter)
        R, iters, status = out.R, out.iterations, out.status
    except FloatingPointError:
        R, iters, status = R0, 0, "singular weights"
    notes = [f"{method}: {status} after {iters} iterations"]
    summary = cost_summary(data, R)
    J, g, F = summary.J, summary.gradient, summary.fisher
    eig = information_eigh(data, R, F)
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
    if it.safeguard and not (converged and step < 100.0 * tol + 1e-12):
        nr = newton.minimize(data, R, tol=min(tol, 1e-10), max_iter=max_iter)
        R, J, it2, converged = nr.R, nr.terms.J, nr.iterations, nr.converged
        iters += it2
        notes.append(
            f"safeguard: Newton with line search {'converged' if converged else 'did not converge'} "
            f"in {it2} iterations{nr.note}"
        )
        if restart is not None:
            # FNS's own iteration failed, so the problem is hard, and Newton
            # from FNS's best point may settle in another basin: a spurious
            # minimum was seen with J = 207 against the optimum's 14.4 (N = 11
            # on a plane, shared covariance of condition 6.5e7, 1% noise;
            # tests/estimators/test_regressions.py). The second start is
            # tried whenever the safeguard ran; the lower J is kept.
            R2, J2, converged2 = _second_start(data, R0, R, J, tol, max_iter, notes, restart, converged)
            if converged2:
                R, J, converged = R2, J2, True
        F = cost_summary(data, R).fisher
        eig = information_eigh(data, R, F)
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
        R=R, q=matrix_to_quat(R), cost=J, iterations=iters, converged=converged,
        method=method, covariance=cov, message=message,
    )


def run(data: PairData, R0: np.ndarray, tol: float, max_iter: int, it: Iteration, *,
        restart: Iteration | None = None) -> RotationEstimate:
    """:func:`_solve` with a rotation-dependent singular covariance reported
    as the ``ValueError`` of bad input."""
    try:
        return _solve(data, R0, tol, max_iter, it, restart)
    except SingularCovarianceError as exc:
        raise ValueError(str(exc)) from None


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
    F = cost_summary(data, R).fisher
    eig = information_eigh(data, R, F)
    if not np.isfinite(F).all():
        return ""
    w, U, rtol = eig if eig is not None else (*np.linalg.eigh(F), INFO_RTOL)
    return poorly_determined_note(data, R, w, U, singular=not (w[0] > rtol * w[-1]))
