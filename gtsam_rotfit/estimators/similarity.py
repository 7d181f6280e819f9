r"""3-D similarity r' = s R r + t (7-parameter Helmert) from point pairs with
inhomogeneous anisotropic noise: the isotropic Umeyama baseline, the exact
ML estimate and its KCR bound.

The ML cost with the true points eliminated (the similarity form of eq. 18;
Kanatani and Niitsuma's similarity extension of the rotation paper):

.. math:: J(R, s, t) = \frac12 \sum_a e_a^T (V_0[r'_a] + s^2 R V_0[r_a] R^T)^{-1} e_a,
          \qquad e_a = r'_a - s R r_a - t.

It is evaluated in a centred, scaled frame (symbols, gradient and
information in :mod:`gtsam_rotfit.estimators.similarity_cost`), where the coordinates
are O(1) whatever the user's origin and units: Earth-centred coordinates
(~6.4e6 m) with mm covariances keep full accuracy.

For given (R, s) the translation is eliminated in closed form and the
reduced J(R, sigma = log s_n) is minimized by a safeguarded Newton iteration
in the left increment R -> Exp(w) R, sigma -> sigma + d (the loop of
:mod:`gtsam_rotfit.estimators.safeguarded_newton`, as for a rotation): the exact gradient, the
Hessian by forward differences of it (Fisher information where that is not
positive definite), a backtracking line search. Each step is taken about the
current rotation (the anchor), so no angle, 180 degrees included, is
special; the scale stays positive (it is exp(sigma)).

References
----------
K. Kanatani, H. Niitsuma, "Optimal computation of 3-D similarity:
Gauss-Newton vs. Gauss-Helmert", Computational Statistics & Data Analysis
56(12), 2012. H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D
rotation from space data with inhomogeneous noise distributions".
S. Umeyama, "Least-squares estimation of transformation parameters between
two point patterns", IEEE PAMI 13(4), 1991.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from ..core import linalg as la
from ..core.alignment import umeyama_alignment
from .cost import SingularCovarianceError
from .iteration import check_params
from . import safeguarded_newton as newton_loop
from ..core.rotation import expmap
from .similarity_cost import (
    Normalized,
    check_similarity_observable,
    covariance_from_information,
    describe_unobservable,
    gradient,
    information,
    reduced_information,
    terms,
    validate_similarity_pairs,
)
from ..core.validation import PairData, as_points, as_rotation_matrix, validate_pairs
from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError
from ..core.results import SimilarityBound, SimilarityEstimate

__all__ = ["umeyama_similarity", "similarity_ml", "similarity_ml_from_data", "similarity_kcr_bound"]

# Newton settings for the 4 parameters (w, sigma): the difference step as a
# fraction of each parameter's standard deviation, the largest log-scale per
# step (the rotation's: safeguarded_newton.QUARTER_TURN).
_FD_STEP = 1e-4
_MAX_LOG_SCALE = 1.0


# ------------------------------------------------------------------ Newton
def _move(R, sigma, step):
    return expmap(step[:3]) @ R, sigma + float(step[3])


def _newton_step(P, R, sigma, T):
    """(step, F4): the Newton step of (w, sigma) and the reduced information.
    Raises LinAlgError when the information is numerically singular."""
    g = gradient(T)
    F4 = reduced_information(information(T))
    with np.errstate(invalid="ignore"):
        sd = np.sqrt(np.diag(np.linalg.inv(F4)))
    if not (np.isfinite(sd).all() and np.isfinite(g).all() and (sd > 0).all()):
        raise np.linalg.LinAlgError("information matrix numerically singular")
    try:
        # forward differences of the exact gradient (4 evaluations): their
        # O(h / sd) = 1e-4 relative truncation error only slows the quadratic
        # convergence to a linear rate of ~1e-4 near the optimum, never moves
        # the fixed point (the gradient is exact)
        H = np.empty((4, 4))
        for k in range(4):
            e = np.zeros(4)
            e[k] = _FD_STEP * sd[k]
            H[:, k] = (gradient(terms(P, *_move(R, sigma, e))) - g) / e[k]
        H = 0.5 * (H + H.T)
        np.linalg.cholesky(H)  # positive definite, else use F4
    except np.linalg.LinAlgError:
        H = F4
    step = -np.linalg.solve(H, g)
    if not np.isfinite(step).all():
        raise np.linalg.LinAlgError("Newton step not finite")
    return step, F4


class _SimilarityNewton:
    """J(R, sigma) with t eliminated as a
    :class:`.safeguarded_newton.NewtonProblem`: state (R, sigma), terms
    :func:`.similarity_cost.terms`; trusted below TRUST_FRACTION standard
    deviations (sqrt(step^T F4 step)); converged after a step whose largest
    component (rad and log-scale) is below ``tol``."""

    def __init__(self, P, tol: float):
        self.P, self.tol = P, tol

    def evaluate(self, x):
        return terms(self.P, *x)

    def retract(self, x, v):
        return _move(x[0], x[1], v)

    def step(self, x, T) -> newton_loop.Step:
        step, F4 = _newton_step(self.P, x[0], x[1], T)
        size = float(np.abs(step).max())
        trusted = float(np.sqrt(max(step @ F4 @ step, 0.0))) < newton_loop.TRUST_FRACTION
        nw, ns = float(np.linalg.norm(step[:3])), abs(float(step[3]))
        alpha = min(newton_loop.step_cap(nw), newton_loop.step_cap(ns, _MAX_LOG_SCALE))
        return newton_loop.Step(step, size, trusted, alpha, final=size < self.tol)

    def accepted(self, step, alpha) -> None:
        pass


def _newton(P, R, sigma, tol, max_iter):
    """Returns (R, sigma, terms, iterations, converged) of the safeguarded
    Newton (:func:`.safeguarded_newton.minimize`) from (R, sigma).
    Convergence: the full Newton step below ``tol`` (rad and log-scale)."""
    out = newton_loop.minimize(_SimilarityNewton(P, tol), (R, sigma), tol=tol, max_iter=max_iter)
    return out.x[0], out.x[1], out.terms, out.iterations, out.converged


# --------------------------------------------------------------- Umeyama
def _umeyama(x: np.ndarray, xp: np.ndarray):
    """(R, s, t) minimizing sum |x'_a - s R x_a - t|^2 for (3, N) points
    (Umeyama 1991, eq. 34-43)."""
    R, t, s = umeyama_alignment(x.T, xp.T, with_scale=True)
    return R, s, t


def umeyama_similarity(r, r_prime, cov=None, cov_prime=None) -> SimilarityEstimate:
    r"""Similarity r' = s R r + t by Umeyama's closed form (isotropic noise).

    Minimizes :math:`\sum_a \|r'_a - s R r_a - t\|^2`; optimal only when all
    points have identical isotropic noise and r is noise-free. The same
    estimate as ``gtsam.Similarity3.Align``.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        Points before and after the similarity, N >= 3, not all on one line.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3), optional
        Covariances; not used by the estimate, only to report its ML cost J
        so that it is comparable with :func:`similarity_ml`.

    Returns
    -------
    SimilarityEstimate
        ``method="umeyama"``, no covariance; ``cost`` is J when covariances
        are given, else 0.5 * sum |e_a|^2.

    Raises
    ------
    ValueError
        Bad input.
    DegenerateGeometryError
        All points of a side coincide or lie on one line.
    """
    if (cov is None) != (cov_prime is None):
        raise ValueError("Expected both `cov` and `cov_prime` or neither, got only one")
    if cov is not None:
        data = validate_similarity_pairs(r, r_prime, cov, cov_prime)
    else:
        a = as_points(r, "r")
        b = as_points(r_prime, "r_prime", a.shape[0])
        if a.shape[0] < 3:
            raise ValueError(f"Expected at least 3 point pairs, got {a.shape[0]}")
        z = np.zeros((6, a.shape[0]))
        data = PairData(np.ascontiguousarray(a.T), np.ascontiguousarray(b.T), z, z)
        check_similarity_observable(data)
    P = Normalized.of(data)
    R, sn, t_n = _umeyama(P.x, P.xp)
    if not sn > 0:
        raise DegenerateGeometryError(
            f"The isotropic fit gives a scale of {sn:.3g} <= 0: the point sets are not related by a "
            "similarity (wrong correspondences?)"
        )
    s = P.scale_of(math.log(sn))
    t = P.t_of(R, s, t_n)
    if cov is not None:
        try:
            J = terms(P, R, math.log(sn), t_n).J
        except SingularCovarianceError as exc:
            raise ValueError(str(exc)) from None
    else:
        e = data.rp - s * (R @ data.r) - t[:, None]
        J = 0.5 * la.dot_sum(e, e)
    return SimilarityEstimate(R=R, s=s, t=t, cost=J, iterations=0, converged=True, method="umeyama")


# ------------------------------------------------------------------- ML
def _initial(P: Normalized, initial):
    """(R, sigma, description) of the start."""
    if initial is None or (isinstance(initial, str) and initial == "umeyama"):
        R, sn, _ = _umeyama(P.x, P.xp)
        if not (np.isfinite(sn) and sn > 0):
            sn = 1.0  # the spreads are normalized to 1: the RMS-ratio scale
        return R, math.log(sn), "umeyama"
    if isinstance(initial, str):
        raise ValueError(f"Expected `initial` to be None, 'umeyama', a gtsam.Similarity3 or a 4x4 matrix, got {initial!r}")
    if hasattr(initial, "rotation") and hasattr(initial, "scale"):  # gtsam.Similarity3
        R, s = initial.rotation().matrix(), float(initial.scale())
    elif isinstance(initial, SimilarityEstimate):
        R, s = np.array(initial.R), initial.s
    else:
        a = np.array(initial, dtype=float)
        if a.shape != (4, 4):
            raise ValueError(
                "Expected `initial` to be None, 'umeyama', a gtsam.Similarity3, a SimilarityEstimate or a 4x4 "
                f"matrix [[s R, t], [0, 1]], got shape {a.shape}"
            )
        s = float(np.cbrt(np.linalg.det(a[:3, :3])))
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"Expected `initial` with a positive scale (det of its 3x3 block > 0), got {s:.6g}")
        R = a[:3, :3] / s
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"Expected `initial` with a finite positive scale, got {s!r}")
    return as_rotation_matrix(R, "initial"), P.sigma_of(s), "given"


def _second_start(P, sigma0, tol, max_iter, notes):
    """Safeguard: Newton from FNS's rotation on the centred points with r
    scaled by the start's scale (the rotation-only ML problem at fixed
    scale, whose rotation can be far better than Umeyama's under strongly
    unequal covariances)."""
    from .fns import fns_from_data

    sn = math.exp(sigma0)
    data = PairData(sn * P.x, P.xp, (sn * sn) * P.V, P.Vp)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            R1 = np.array(fns_from_data(data, tol=tol, max_iter=max_iter).R)
        out = _newton(P, R1, sigma0, tol, max_iter)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError):
        notes.append("second start from FNS failed")
        return None
    notes.append(f"second start from FNS: Newton {'converged' if out[4] else 'did not converge'} in {out[3]} iterations")
    return out


def similarity_ml(r, r_prime, cov, cov_prime, *, initial=None, tol: float = 1e-10, max_iter: int = 100) -> SimilarityEstimate:
    r"""Maximum-likelihood similarity r' = s R r + t under inhomogeneous
    anisotropic noise on both sides (weighted total least squares Helmert).

    Minimizes

    .. math:: J = \frac12 \sum_a e_a^T (V_0[r'_a] + s^2 R V_0[r_a] R^T)^{-1} e_a,
              \qquad e_a = r'_a - s R r_a - t,

    over R, s > 0 (as log s) and t (eliminated in closed form), the exact ML
    cost with the true points eliminated.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        Points before and after the similarity, N >= 3, each side not all on
        one line. Any origin and units: the problem is centred and scaled
        internally (Earth-centred coordinates with mm covariances are fine).
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Absolute covariances of r and r' (one side may be zero).
    initial : None, 'umeyama', gtsam.Similarity3, SimilarityEstimate or (4, 4) array
        Start (its R and s; t is eliminated). Default: the Umeyama estimate.
    tol : float
        Stop when the Newton step is below ``tol`` in rotation (rad) and in
        log-scale. Default 1e-10.
    max_iter : int
        Maximum Newton iterations (per start), default 100.

    Returns
    -------
    SimilarityEstimate
        ``method="ml"``; ``covariance`` the 7x7 covariance in the
        ``gtsam.Similarity3`` tangent (omega, u, lambda) at the estimate (the
        KCR bound evaluated there); None, with ``converged=False``, if the
        information is numerically singular.

    Raises
    ------
    ValueError
        Bad input ("Expected ..., got ...").
    DegenerateGeometryError
        All points of a side coincide (scale and rotation unobservable) or
        lie on one line (rotation about it unobservable).

    Warns
    -----
    ConvergenceWarning
        If the Newton iteration did not meet ``tol`` (``converged=False``).
    """
    return similarity_ml_from_data(validate_similarity_pairs(r, r_prime, cov, cov_prime), initial=initial, tol=tol,
                                   max_iter=max_iter)


def similarity_ml_from_data(data: PairData, *, initial=None, tol: float = 1e-10, max_iter: int = 100) -> SimilarityEstimate:
    """:func:`similarity_ml` on already validated pairs (no second validation)."""
    check_params(tol, max_iter)
    P = Normalized.of(data)
    R0, sigma0, how = _initial(P, initial)
    notes = []
    try:
        R, sigma, T, iters, converged = _newton(P, R0, sigma0, tol, int(max_iter))
        notes.append(f"newton from the {how} start: {'converged' if converged else 'did not converge'} "
                     f"after {iters} iterations")
        if not converged:
            out = _second_start(P, sigma0, tol, int(max_iter), notes)
            if out is not None:
                iters += out[3]
                if out[4] and (not np.isfinite(T.J) or out[2].J <= T.J * (1.0 + 1e-12)):
                    R, sigma, T, _, converged = out
        s = P.scale_of(sigma)
        F = information(T)
    except SingularCovarianceError as exc:
        raise ValueError(str(exc)) from None
    t = P.t_of(R, s, T.t_n)
    cov = None
    if not (np.isfinite(s) and s > 0 and np.isfinite(t).all() and np.isfinite(T.J)):
        raise DegenerateGeometryError(f"The estimate is not finite (s = {s!r}, t = {t.tolist()}): {'; '.join(notes)}")
    if np.isfinite(F).all():
        cov, w, U = covariance_from_information(P, R, s, F)
        if cov is None:
            notes.append(
                f"the information matrix is numerically singular (eigenvalue ratio {max(w[0], 0.0) / w[-1]:.2g}): "
                f"{describe_unobservable(P, R, U[:, 0])} is not determined in floating point; no covariance"
            )
    else:
        notes.append("the information matrix is not finite; no covariance")
    if cov is None:
        converged = False
    message = "; ".join(notes)
    if not converged:
        warnings.warn(f"{message}; the result may be inaccurate", ConvergenceWarning, stacklevel=3)
    return SimilarityEstimate(R=R, s=s, t=t, cost=T.J, iterations=iters, converged=converged, method="ml",
                              covariance=cov, message=message)


# ------------------------------------------------------------------ KCR
def similarity_kcr_bound(r, r_prime, cov, cov_prime, R, s, t) -> SimilarityBound:
    r"""KCR lower bound (7x7 Fisher bound) of the similarity r' = s R r + t.

    At the true points and similarity this bounds the covariance of any
    unbiased estimator; at data and an estimate it is that estimate's
    covariance (what :func:`similarity_ml` reports).

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        Points (true values for the bound; data for the evaluation at an estimate).
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Absolute covariances of r and r'.
    R : array-like (3, 3), gtsam.Rot3 or quaternion (w, x, y, z)
    s : float
        Scale, > 0.
    t : array-like, shape (3,)

    Returns
    -------
    SimilarityBound

    Notes
    -----
    :math:`F = \sum_a A_a^T W_a A_a` with :math:`A_a = \partial e_a / \partial(w, \log s, t)
    = [[m_a]_\times, -m_a, -I]`, m_a = s R r-bar_a (the corrected point at
    data), W_a = (V0[r'_a] + s^2 R V0[r_a] R^T)^-1; the bound is F^-1
    transformed to the Similarity3 tangent.
    """
    data = validate_pairs(r, r_prime, cov, cov_prime, check_geometry=False)
    check_similarity_observable(data)
    R = as_rotation_matrix(R)
    s = float(s)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"Expected `s` to be a finite positive scale, got {s!r}")
    t = np.asarray(t, dtype=float)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise ValueError(f"Expected `t` to be a finite vector of shape (3,), got {np.shape(t)}")
    P = Normalized.of(data)
    try:
        T = terms(P, R, P.sigma_of(s), P.t_n_of(R, s, t))
    except SingularCovarianceError as exc:
        raise ValueError(str(exc)) from None
    C, w, U = covariance_from_information(P, R, s, information(T))
    if C is None:
        raise DegenerateGeometryError(
            f"The similarity is unobservable: the information matrix is singular ({describe_unobservable(P, R, U[:, 0])} "
            "is not determined). Add points off that axis.",
        )
    A = s * R
    Ct = A @ C[3:6, 3:6] @ A.T
    for a in (C, Ct):
        a.setflags(write=False)
    return SimilarityBound(covariance=C, rms_angle=float(np.sqrt(np.trace(C[:3, :3]))),
                           rms_log_scale=float(np.sqrt(C[6, 6])), translation_covariance=Ct)
