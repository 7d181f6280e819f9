"""Round-off floors of the estimates: below what step a solver must stop.

One model, used by every solver that stops on a step size (the Newton
safeguard of FNS, :mod:`.newton`; GTSAM's LM and its Gauss-Newton polish,
:mod:`gtsam_rotfit.factors.lm`; the similarity fit): in floating point the
stationarity measure -- the Newton step in standard deviations of the
estimate, sqrt(delta^T H delta) -- cannot be computed more accurately than
its round-off, so a stopping rule below it can never be met. Far from the
origin it is the issue that matters (coordinates 1e8 times the noise sd give
~1e-7 sd), and a rule in radians (FNS's ``tol``) sits below it along the
poorly determined axis.

* :func:`roundoff_floor`: the RMS round-off of the stationarity measure and
  a bound of the round-off of J, from a first-order model of every float64
  operation on the residuals (derivation in its docstring);
* :func:`residual_roundoff_bound`: for a rotation far from the origin, a
  bound (not an RMS value) of the same step's round-off from the whitened
  residuals' error;
* :func:`step_floor`: what a solver accepts as converged: FLOOR_FACTOR times
  the floor, or the bound, whichever is larger.
"""

from __future__ import annotations

import numpy as np

from ..core import linalg as la
from ..core.validation import PairData
from .cost import DENSE_INFO_RTOL, FACTOR_INFO_RTOL, far_from_origin

__all__ = ["FLOOR_FACTOR", "STATIONARITY_TOL", "roundoff_floor",
           "residual_roundoff_bound", "step_floor", "step_floor_from"]

# The floor is an RMS value; the step's round-off is a sum of many terms, so
# nearly Gaussian: 10 RMS is never exceeded in practice (and covers the unit
# constants of the first-order model).
FLOOR_FACTOR = 10.0

# The convergence criterion of every fit that measures its step in standard
# deviations of the estimate (GTSAM's LM and its polish, pose_ml at its
# round-off floor): the estimate counts as converged when the remaining
# Gauss-Newton step sqrt(delta^T H delta) is below this, far below any
# statistical meaning -- or below the round-off floor of the step where that
# is larger (:func:`roundoff_floor`: ~eps |r| / sigma, i.e. 1e-7 standard
# deviations already for coordinates 1e8 times the noise sd).
STATIONARITY_TOL = 1e-6


def roundoff_floor(data: PairData, R: np.ndarray, t=None, weights=None) -> tuple[float, float]:
    """Round-off floors of the stationarity measure and of the cost.

    The Gauss-Newton step is computed from the whitened residuals
    z_a = L_a^-1 e_a, e_a = r'_a - R r_a - t (eq. 13), Sigma_a = L_a L_a^T =
    V0[r'_a] + R V0[r_a] R^T (eq. 14). In float64, by the standard model:

    - e_a carries an absolute error ~eps (|r_a| + |r'_a| + |t|) per component
      (a difference of numbers of that size; the data are only defined to
      that precision);
    - a backward-stable whitening or solve is exact for Sigma_a + dSigma_a
      with |dSigma_a| ~ eps lambda_max(Sigma_a), the same as an error
      eps lambda_max(Sigma_a) |p_a| in e_a, p_a = Sigma_a^-1 e_a.

    So e_a has an effective error of size c_a = eps (|r_a| + |r'_a| + |t| +
    lambda_max(Sigma_a) |p_a|). Taken independent between pairs, isotropic
    with covariance c_a^2 I / 3, it moves the gradient by
    dg = sum_a w_a D_a^T Sigma_a^-1 de_a (D_a = de_a/dx, w_a the pair's
    weight), and the stationarity measure sqrt(delta^T H delta) =
    sqrt(dg^T H^-1 dg) by

        floor^2 = E[dg^T H^-1 dg] = tr(H^-1 sum_a w_a^2 c_a^2 / 3 D_a^T Sigma_a^-2 D_a),

    H = sum_a w_a D_a^T Sigma_a^-1 D_a; invariant to the choice of tangent
    coordinates, so D_a = [[R r_a]x] (rotation) or [[R r_a]x, -I] (pose)
    serves for GTSAM's right tangent too. With coordinates much larger than
    the noise this is ~sqrt(dim / 3) eps |r| / sigma standard deviations,
    independent of N; with covariances spanning orders of magnitude it grows
    with their condition numbers through lambda_max |p_a|.

    Where the dense H is too ill-conditioned to solve with (eigenvalue ratio
    below DENSE_INFO_RTOL: points far from the origin, whose rotation about
    the centroid's direction is determined |c| / spread times worse), the
    trace is taken in the basis of the SVD of a square root B of H (B^T B =
    H), sum_i |C v_i|^2 / s_i^2 with C^T C the matrix in the trace: the
    singular values and vectors of B carry errors ~eps sqrt(cond H) and eps,
    where those of the dense H would carry eps cond H.

    The rotation matrix itself is stored to ~eps rad about each axis, so the
    optimum lies up to that far from every representable rotation: eps^2 tr
    H_ww is added to floor^2 (H_ww the rotation block of H); it matters only
    where the best determined axis has a standard deviation near eps rad
    (points far from the origin with small noise).

    The cost J = 1/2 sum_a w_a e_a^T Sigma_a^-1 e_a moves by at most
    sum_a w_a |p_a| c_a (first order; a bound, summed linearly).

    Parameters
    ----------
    data : PairData
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,), optional
        Translation (pose problems); None for a rotation.
    weights : ndarray, shape (N,), optional
        Per-pair weights (GNC inliers, robust-kernel weights); default 1.

    Returns
    -------
    (float, float)
        The RMS round-off of the stationarity measure (standard deviations)
        and the round-off bound of J (chi-square units); (0, 0) -- no floor
        claimed -- where they cannot be evaluated (a numerically singular
        Sigma_a or information), so that such an estimate is never accepted
        on the strength of an infinite floor.
    """
    try:
        with np.errstate(all="ignore"):
            floor, J_slack = _roundoff_floor(data, R, t, weights)
    except np.linalg.LinAlgError:
        return 0.0, 0.0
    if not (np.isfinite(floor) and np.isfinite(J_slack)):
        return 0.0, 0.0
    return floor, J_slack


def residual_roundoff_bound(data: PairData, R: np.ndarray) -> float:
    """The size, in standard deviations, below which the Gauss-Newton step of
    a rotation far from the origin is round-off, as a bound: each residual
    e_a = r'_a - R r_a is computed with an error <= 3 eps (|r_a| + |r'_a|)
    (3-term dot products), i.e. in whitened units <= that /
    sqrt(lambda_min(Sigma_a)); the step, the projection of the whitened
    residual onto the 3 columns of the Jacobian, moves by at most the norm
    of that error. It exceeds 1e-6 sd for points far from the origin with
    small noise (e.g. 1.7e8 from the origin with 1 cm noise: ~2e-5 sd), and
    is applied only there (0 otherwise: near the origin :func:`roundoff_floor`
    alone is the floor, and the pose is solved around the centroids)."""
    if not far_from_origin(data):
        return 0.0
    Sigma = data.Vp + la.apply(la.congruence_matrix(np.asarray(R, dtype=float)), data.V)
    lam = np.linalg.eigvalsh(la.from_sym6(Sigma))[:, 0]
    mag = np.linalg.norm(data.r, axis=0) + np.linalg.norm(data.rp, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = 3.0 * np.finfo(float).eps * np.sqrt(np.sum(mag**2 / lam))
    return float(bound) if np.isfinite(bound) else 0.0


def step_floor(data: PairData, R: np.ndarray, t=None, weights=None) -> tuple[float, float]:
    """The step (standard deviations) below which a solver stops at R: the
    round-off is all that is left of it. FLOOR_FACTOR times
    :func:`roundoff_floor`, or for a rotation :func:`residual_roundoff_bound`
    where larger. Returns (that step, the round-off bound of J)."""
    floor, J_slack = roundoff_floor(data, R, t, weights)
    return step_floor_from(data, R, floor, pose=t is not None), J_slack


def step_floor_from(data: PairData, R: np.ndarray, floor: float, pose: bool) -> float:
    """:func:`step_floor`'s step from an already evaluated
    :func:`roundoff_floor` (e.g. with a robust option's weights):
    FLOOR_FACTOR times it, or for a rotation :func:`residual_roundoff_bound`
    where larger."""
    bound = 0.0 if pose else residual_roundoff_bound(data, R)
    return max(FLOOR_FACTOR * floor, bound)


def _lam_max(S: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of each symmetric 3x3 (6, N), closed form (the
    trigonometric solution of the characteristic cubic; accurate to ~1e-15
    relative for the largest eigenvalue, which is all the floor needs)."""
    xx, yy, zz, xy, xz, yz = S
    q = (xx + yy + zz) / 3.0
    a, b, c = xx - q, yy - q, zz - q
    p = np.sqrt((a * a + b * b + c * c + 2.0 * (xy * xy + xz * xz + yz * yz)) / 6.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = a * (b * c - yz * yz) - xy * (xy * c - yz * xz) + xz * (xy * yz - b * xz)
        cos3 = np.where(p > 0, np.clip(det / (2.0 * p**3), -1.0, 1.0), 0.0)
    return q + 2.0 * p * np.cos(np.arccos(cos3) / 3.0)


def _information(x: np.ndarray, S: np.ndarray, pose: bool) -> np.ndarray:
    """sum_a D_a^T S_a D_a with D_a = [[x_a]x] (rotation) or [[x_a]x, -I]
    (pose), for a symmetric stack S (6, N)."""
    F_ww = la.skew_congruence_sum(x, S)
    if not pose:
        return F_ww
    Sf = S[la.FULL_INDEX]
    F_wt = np.stack([la.cross_sum(x, Sf[:, j]) for j in range(3)], axis=1)  # sum [x]x S
    return np.block([[F_ww, F_wt], [F_wt.T, S.sum(axis=1)[la.FULL_INDEX]]])


def _jacobians(x: np.ndarray, pose: bool) -> np.ndarray:
    """D_a of :func:`_information`, shape (N, 3, dim)."""
    n = x.shape[1]
    D = np.zeros((n, 3, 6 if pose else 3))
    D[:, 0, 1], D[:, 0, 2], D[:, 1, 2] = -x[2], x[1], -x[0]
    D[:, 1, 0], D[:, 2, 0], D[:, 2, 1] = x[2], -x[1], x[0]
    if pose:
        D[:, :, 3:] = -np.eye(3)
    return D


def _trace_by_factor(s: np.ndarray, W: np.ndarray, w: np.ndarray, scale: np.ndarray, pose: bool) -> float:
    """tr(H^-1 G) with H = sum_a w_a D_a^T W_a D_a and
    G = sum_a scale_a^2 D_a^T W_a^2 D_a, from the SVD of B (B^T B = H; B_a =
    sqrt(w_a) Lambda_a^(1/2) Q_a^T D_a for W_a = Q_a Lambda_a Q_a^T) and
    C_a = scale_a W_a D_a (C^T C = G). Raises LinAlgError when B is
    numerically rank deficient."""
    D = _jacobians(s, pose)
    Wm = la.from_sym6(W)
    lam, Q = np.linalg.eigh(Wm)
    Gh = Q * np.sqrt(np.maximum(lam, 0.0) * w[:, None])[:, None, :]  # w_a W_a = Gh_a Gh_a^T
    B = np.einsum("nji,njk->nik", Gh, D).reshape(-1, D.shape[2])
    C = (scale[:, None, None] * (Wm @ D)).reshape(-1, D.shape[2])
    _, sv, Vt = np.linalg.svd(B, full_matrices=False)
    if not (sv[-1] > 0 and sv[-1] ** 2 > FACTOR_INFO_RTOL * sv[0] ** 2):
        raise np.linalg.LinAlgError("information numerically singular")
    return float(np.sum(np.sum((C @ Vt.T) ** 2, axis=0) / sv**2))


def _roundoff_floor(data, R, t, weights):
    # structure-of-arrays form of the docstring's model (as fast as one
    # evaluation of the cost; the (N, 3, 3) form took 4x the whole numpy pose
    # estimate at N = 1e4)
    eps = np.finfo(float).eps
    R = np.asarray(R, dtype=float)
    Sigma = data.Vp + la.apply(la.congruence_matrix(R), data.V)
    s = la.apply(R, data.r)
    e = data.rp - s if t is None else data.rp - s - np.asarray(t, dtype=float)[:, None]
    W, _ = la.inv(Sigma)
    p = la.matvec(W, e)
    t_size = 0.0 if t is None else float(np.linalg.norm(t))
    norm = lambda v: np.sqrt(np.einsum("in,in->n", v, v))  # noqa: E731
    p_size = norm(p)
    c = eps * (norm(data.r) + norm(data.rp) + t_size + _lam_max(Sigma) * p_size)
    w = np.ones(data.n) if weights is None else np.asarray(weights, dtype=float)
    pose = t is not None
    # sum_a w_a^2 c_a^2 / 3 D_a^T Sigma_a^-2 D_a: the information with W^2 w^2 c^2 / 3 for W
    Wf = W[la.FULL_INDEX]
    W2 = np.stack([np.einsum("kn,kn->n", Wf[i], Wf[:, j]) for i, j in la.SYM_INDEX])
    W2 *= w * w * c * c / 3.0
    H = _information(s, W * w, pose)
    G = _information(s, W2, pose)
    h = np.linalg.eigvalsh(H)
    if np.isfinite(h).all() and h[0] > DENSE_INFO_RTOL * h[-1]:
        trace = float(np.trace(np.linalg.solve(H, G)))
    else:
        trace = _trace_by_factor(s, W, w, w * c / np.sqrt(3.0), pose)
    # the rotation itself is stored to ~eps rad about each axis: eps^2 tr H_ww
    # in squared standard deviations (the step cannot resolve the optimum
    # between two representable rotations)
    trace += eps * eps * float(np.trace(H[:3, :3]))
    return float(np.sqrt(max(trace, 0.0))), float(np.sum(w * p_size * c))
