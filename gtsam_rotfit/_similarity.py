r"""3-D similarity r' = s R r + t (7-parameter Helmert) from point pairs with
inhomogeneous anisotropic noise: the isotropic Umeyama baseline, the exact
ML estimate and its KCR bound.

The ML cost with the true points eliminated (the similarity form of eq. 18;
Kanatani and Niitsuma's similarity extension of the rotation paper):

.. math:: J(R, s, t) = \frac12 \sum_a e_a^T (V_0[r'_a] + s^2 R V_0[r_a] R^T)^{-1} e_a,
          \qquad e_a = r'_a - s R r_a - t.

Symbols:

==========  ===============================================================
c, c'       centroids of r and r'; L, L' their RMS spreads
x, x'       (r - c) / L and (r' - c') / L', the normalized points
V, V'       V0[r] / L^2 and V0[r'] / L'^2, their covariances
s_n         s L / L', the scale in the normalized frame; sigma = log s_n
t_n         (s R c + t - c') / L', the translation in the normalized frame
y_a         s_n R x_a
U_a         s_n^2 R V_a R^T
Sigma_a     V'_a + U_a, the covariance of e_a = x'_a - y_a - t_n
W_a         Sigma_a^-1; p_a = W_a e_a
m_a         y_a + U_a p_a = s_n R x^_a, with x^_a = x_a + s_n V_a R^T p_a the
            ML estimate of the true point (the correction of eq. 44 for a
            similarity); m_a = s_n R x_a-bar at the true values
==========  ===============================================================

Everything is computed in the normalized frame, where the coordinates are
O(1) whatever the user's origin and units: Earth-centred coordinates
(~6.4e6 m) with mm covariances keep full accuracy (the translation would
otherwise be the difference of two 1e7-sized terms in every residual and the
information matrix would mix entries 1e13 apart). J is invariant under the
normalization.

For given (R, s) the translation is eliminated in closed form,
t_n = (sum W_a)^-1 sum W_a (x'_a - y_a) (dJ/dt = -sum p_a = 0), and the
reduced J(R, sigma) is minimized by a safeguarded Newton iteration in the
left increment R -> Exp(w) R, sigma -> sigma + d: the exact gradient (by the
envelope theorem the partial derivative at t_n), the Hessian by forward
differences of it (Fisher information where that is not positive definite),
a backtracking line search. Each step is taken about the current rotation
(the anchor), so no angle, 180 degrees included, is special. Derivation of
the gradient (dJ = p^T de - (1/2) p^T dSigma p):

* w:     de = [y]x w, dSigma = [w]x U - U [w]x  ->  dJ/dw = sum p x (y + U p)
* sigma: de = -y d, dSigma = 2 U d              ->  dJ/dsigma = -sum (p.y + p^T U p)

The information (the KCR bound at the true values; at an estimate its
covariance) of (w, sigma, t_n) is F = sum A_a^T W_a A_a with
A_a = de_a/d(w, sigma, t_n) = [[m_a]x, -m_a, -I].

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
from dataclasses import dataclass

import numpy as np

from . import _linalg as la
from ._cost import INFO_RTOL, SingularCovarianceError
from ._fns import _check_params
from ._rotation import expmap, skew
from ._validation import (
    SINGULAR_RTOL,
    PairData,
    as_points,
    as_rotation_matrix,
    check_sides_not_collinear,
    validate_pairs,
)
from .exceptions import ConvergenceWarning, DegenerateGeometryError
from .similarity_estimate import SimilarityEstimate

__all__ = ["umeyama_similarity", "similarity_ml", "similarity_kcr_bound", "SimilarityBound"]

# All points of one side "coincide" when their spread about the centroid is
# below this fraction of their largest coordinate: the centring itself
# leaves a round-off of ~eps * log2(N) * max|r| (numpy's pairwise sum), far
# below it, and any usable network is many orders above it.
COINCIDE_RTOL = 1e-10

# Newton settings (as in _newton, which they mirror for the 4 parameters
# (w, sigma)): difference step and trust region as fractions of each
# parameter's standard deviation, largest rotation and log-scale per step.
_FD_STEP = 1e-4
_TRUST_FRACTION = 1e-3
_MAX_ROTATION = np.pi / 4
_MAX_LOG_SCALE = 1.0


# ----------------------------------------------------------------- problem
@dataclass(frozen=True)
class _Normalized:
    """The pairs in the normalized frame (see the module docstring)."""

    x: np.ndarray  # (3, N)
    xp: np.ndarray  # (3, N)
    V: np.ndarray  # (6, N)
    Vp: np.ndarray  # (6, N)
    c: np.ndarray  # (3,)
    cp: np.ndarray  # (3,)
    L: float
    Lp: float

    @classmethod
    def of(cls, data: PairData) -> "_Normalized":
        c = data.r.mean(axis=1)
        cp = data.rp.mean(axis=1)
        x = data.r - c[:, None]
        xp = data.rp - cp[:, None]
        L = math.sqrt(la.dot_sum(x, x) / data.n)
        Lp = math.sqrt(la.dot_sum(xp, xp) / data.n)
        return cls(x / L, xp / Lp, data.V / L**2, data.Vp / Lp**2, c, cp, L, Lp)

    def sigma_of(self, s: float) -> float:
        return math.log(s) + math.log(self.L) - math.log(self.Lp)

    def scale_of(self, sigma: float) -> float:
        return math.exp(sigma + math.log(self.Lp) - math.log(self.L))

    def t_n_of(self, R, s, t) -> np.ndarray:
        return (s * (R @ self.c) + t - self.cp) / self.Lp

    def t_of(self, R, s, t_n) -> np.ndarray:
        return self.Lp * t_n + self.cp - s * (R @ self.c)


@dataclass(frozen=True)
class _Terms:
    J: float
    t_n: np.ndarray  # (3,)
    y: np.ndarray  # (3, N)
    U: np.ndarray  # (6, N)
    W: np.ndarray  # (6, N)
    p: np.ndarray  # (3, N)


def _terms(P: _Normalized, R: np.ndarray, sigma: float, t_n: np.ndarray | None = None) -> _Terms:
    """J and its parts at (R, sigma), with t_n eliminated unless given."""
    sn = math.exp(sigma)
    y = sn * (R @ P.x)
    U = (sn * sn) * (la.congruence_matrix(R) @ P.V)
    Sigma = P.Vp + U
    bad = ~(la.relative_min_eigenvalue(Sigma) > SINGULAR_RTOL)
    if bad.any():
        i = int(np.argmax(bad))
        raise SingularCovarianceError(
            f"Expected V0[r'_a] + s^2 R V0[r_a] R^T to be positive definite, got a singular one at index {i} "
            "for the current estimate (both sides of that pair are singular along the same direction)"
        )
    W, _ = la.inv(Sigma)
    d = P.xp - y
    if t_n is None:
        t_n = np.linalg.solve(la.sum_full(W), la.matvec(W, d).sum(axis=1))  # dJ/dt = 0
    e = d - t_n[:, None]
    p = la.matvec(W, e)
    return _Terms(0.5 * la.dot_sum(p, e), t_n, y, U, W, p)


def _gradient(T: _Terms) -> np.ndarray:
    """dJ/d(w, sigma) at the eliminated t_n (module docstring)."""
    Up = la.matvec(T.U, T.p)
    g = np.empty(4)
    g[:3] = la.cross_sum(T.p, T.y + Up)
    g[3] = -(la.dot_sum(T.p, T.y) + la.dot_sum(T.p, Up))
    return g


def _information(T: _Terms) -> np.ndarray:
    """F = sum A^T W A of (w, sigma, t_n), 7x7, with m_a = y_a + U_a p_a."""
    m = T.y + la.matvec(T.U, T.p)
    n = m.shape[1]
    A = np.zeros((3, 7, n))
    A[:, :3] = -np.einsum("ijk,kn->ijn", _EPS3, m)  # [m]x, with [m]x_ij = -eps_ijk m_k
    A[:, 3] = -m
    A[0, 4], A[1, 5], A[2, 6] = -1.0, -1.0, -1.0
    WA = np.einsum("ijn,jqn->iqn", T.W[la._FULL], A)
    F = np.einsum("ipn,iqn->pq", A, WA)
    return 0.5 * (F + F.T)


_EPS3 = np.zeros((3, 3, 3))
_EPS3[0, 1, 2] = _EPS3[1, 2, 0] = _EPS3[2, 0, 1] = 1.0
_EPS3[0, 2, 1] = _EPS3[2, 1, 0] = _EPS3[1, 0, 2] = -1.0


def _reduced(F: np.ndarray) -> np.ndarray:
    """Information of (w, sigma) with t_n eliminated (Schur complement)."""
    return F[:4, :4] - F[:4, 4:] @ np.linalg.solve(F[4:, 4:], F[4:, :4])


# ------------------------------------------------------------------ Newton
def _move(R, sigma, step):
    return expmap(step[:3]) @ R, sigma + float(step[3])


def _newton_step(P, R, sigma, T):
    """(step, F4): the Newton step of (w, sigma) and the reduced information.
    Raises LinAlgError when the information is numerically singular."""
    g = _gradient(T)
    F4 = _reduced(_information(T))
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
            H[:, k] = (_gradient(_terms(P, *_move(R, sigma, e))) - g) / e[k]
        H = 0.5 * (H + H.T)
        np.linalg.cholesky(H)  # positive definite, else use F4
    except np.linalg.LinAlgError:
        H = F4
    step = -np.linalg.solve(H, g)
    if not np.isfinite(step).all():
        raise np.linalg.LinAlgError("Newton step not finite")
    return step, F4


def _newton(P, R, sigma, tol, max_iter):
    """Returns (R, sigma, terms, iterations, converged). Convergence: the
    full Newton step below ``tol`` (rad and log-scale)."""
    T = _terms(P, R, sigma)
    for it in range(1, max_iter + 1):
        try:
            step, F4 = _newton_step(P, R, sigma, T)
        except np.linalg.LinAlgError:
            return R, sigma, T, it, False
        size = float(np.abs(step).max())
        # within a small fraction of the standard deviation J cannot resolve
        # the decrease in floating point: take the step (as _newton)
        trusted = float(np.sqrt(max(step @ F4 @ step, 0.0))) < _TRUST_FRACTION
        nw, ns = float(np.linalg.norm(step[:3])), abs(float(step[3]))
        alpha = min(1.0, _MAX_ROTATION / nw if nw > 0 else 1.0, _MAX_LOG_SCALE / ns if ns > 0 else 1.0)
        while True:
            R_new, sigma_new = _move(R, sigma, alpha * step)
            T_new = _terms(P, R_new, sigma_new)
            if trusted or T_new.J <= T.J + 1e-13 * abs(T.J):
                break
            alpha *= 0.5
            if alpha * size < 1e-3 * tol:
                return R, sigma, T, it, False
        R, sigma, T = R_new, sigma_new, T_new
        if size < tol:
            return R, sigma, T, it, True
    return R, sigma, T, max_iter, False


# ------------------------------------------------------------ conventions
def _to_similarity3_tangent(P: _Normalized, R: np.ndarray, s: float) -> np.ndarray:
    """K (7x7) with xi = K (w, sigma, t_n): the GTSAM Similarity3 tangent
    (omega, u, lambda) from the internal parameters.

    t = L' t_n + c' - s R c gives dt = L' dt_n - s R c dsigma + s [R c]x w;
    Similarity3 has omega = R^T w, lambda = dsigma and dt = s R u
    (similarity_estimate's docstring), so u = [c]x R^T w - c dsigma + (L'/s) R^T dt_n.
    """
    K = np.zeros((7, 7))
    K[:3, :3] = R.T
    K[3:6, :3] = skew(P.c) @ R.T
    K[3:6, 3] = -P.c
    K[3:6, 4:] = (P.Lp / s) * R.T
    K[6, 3] = 1.0
    return K


def _covariance(P, R, s, F):
    """(C or None, w, U): the Similarity3-tangent covariance from the
    internal information F (None when F is numerically singular, judged in
    the normalized frame where it is well scaled)."""
    w, U = np.linalg.eigh(F)
    if not (w[0] > INFO_RTOL * w[-1]):
        return None, w, U
    K = _to_similarity3_tangent(P, R, s)
    C = K @ ((U / w) @ U.T) @ K.T
    return 0.5 * (C + C.T), w, U


def _describe_null(P, R, U0) -> str:
    """Words for the unobservable direction U0 of F (7,)."""
    names = ("rotation", "scale", "translation")
    k = int(np.argmax([np.linalg.norm(U0[:3]), abs(U0[3]), np.linalg.norm(U0[4:])]))
    if k == 0:
        return f"the rotation about the axis {np.array2string(R.T @ (U0[:3] / np.linalg.norm(U0[:3])), precision=6)} (body frame)"
    return f"the {names[k]}"


# ------------------------------------------------------------- geometry
def check_similarity_observable(data: PairData) -> None:
    """Raise DegenerateGeometryError when a side's points coincide (scale
    and rotation unobservable) or lie on one line (any line: the rotation
    about it is unobservable)."""
    centred = []
    for P, name in ((data.r, "`r`"), (data.rp, "`r_prime`")):
        D = P - P.mean(axis=1, keepdims=True)
        size = float(np.abs(P).max())
        if not float(np.abs(D).max()) > COINCIDE_RTOL * size:
            raise DegenerateGeometryError(
                f"All points of {name} coincide: the scale and the rotation are unobservable. "
                "Use points spread in at least two directions.",
                axis=None,
            )
        centred.append(D)
    check_sides_not_collinear(*centred, centred=True)


def validate_similarity_pairs(r, r_prime, cov, cov_prime) -> PairData:
    """:func:`~gtsam_rotfit._validation.validate_pairs` plus the similarity's
    observability check (:func:`check_similarity_observable`)."""
    data = validate_pairs(r, r_prime, cov, cov_prime, check_geometry=False)
    check_similarity_observable(data)
    return data


# --------------------------------------------------------------- Umeyama
def _umeyama(x: np.ndarray, xp: np.ndarray):
    """(R, s, t) minimizing sum |x'_a - s R x_a - t|^2 for (3, N) points
    (Umeyama 1991, eq. 40-42)."""
    mu, mup = x.mean(axis=1, keepdims=True), xp.mean(axis=1, keepdims=True)
    X, Y = x - mu, xp - mup
    n = x.shape[1]
    Sxy = (Y @ X.T) / n  # eq. (38)
    U, D, Vt = np.linalg.svd(Sxy)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])  # eq. (39)
    R = U @ S @ Vt  # eq. (40)
    var = la.dot_sum(X, X) / n  # eq. (36)
    s = float(np.trace(np.diag(D) @ S) / var)  # eq. (42)
    t = mup[:, 0] - s * (R @ mu[:, 0])  # eq. (41)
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
    P = _Normalized.of(data)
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
            J = _terms(P, R, math.log(sn), t_n).J
        except SingularCovarianceError as exc:
            raise ValueError(str(exc)) from None
    else:
        e = data.rp - s * (R @ data.r) - t[:, None]
        J = 0.5 * la.dot_sum(e, e)
    return SimilarityEstimate(R=R, s=s, t=t, cost=J, iterations=0, converged=True, method="umeyama")


# ------------------------------------------------------------------- ML
def _initial(P: _Normalized, initial):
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
    from ._fns import fns_from_data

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
    _check_params(tol, max_iter)
    P = _Normalized.of(data)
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
        F = _information(T)
    except SingularCovarianceError as exc:
        raise ValueError(str(exc)) from None
    t = P.t_of(R, s, T.t_n)
    cov = None
    if not (np.isfinite(s) and s > 0 and np.isfinite(t).all() and np.isfinite(T.J)):
        raise DegenerateGeometryError(f"The estimate is not finite (s = {s!r}, t = {t.tolist()}): {'; '.join(notes)}")
    if np.isfinite(F).all():
        cov, w, U = _covariance(P, R, s, F)
        if cov is None:
            notes.append(
                f"the information matrix is numerically singular (eigenvalue ratio {max(w[0], 0.0) / w[-1]:.2g}): "
                f"{_describe_null(P, R, U[:, 0])} is not determined in floating point; no covariance"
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
    P = _Normalized.of(data)
    try:
        T = _terms(P, R, P.sigma_of(s), P.t_n_of(R, s, t))
    except SingularCovarianceError as exc:
        raise ValueError(str(exc)) from None
    C, w, U = _covariance(P, R, s, _information(T))
    if C is None:
        raise DegenerateGeometryError(
            f"The similarity is unobservable: the information matrix is singular ({_describe_null(P, R, U[:, 0])} "
            "is not determined). Add points off that axis.",
        )
    A = s * R
    Ct = A @ C[3:6, 3:6] @ A.T
    for a in (C, Ct):
        a.setflags(write=False)
    return SimilarityBound(covariance=C, rms_angle=float(np.sqrt(np.trace(C[:3, :3]))),
                           rms_log_scale=float(np.sqrt(C[6, 6])), translation_covariance=Ct)
