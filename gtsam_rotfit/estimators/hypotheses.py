"""Batched geometry of many point-pair models at once, for the consensus
(:mod:`.consensus`): the closed forms from minimal samples, Gauss-Newton
refinement with the covariances, and the squared Mahalanobis distances of
every pair under every model.

The models: r' = s R r + t, ``"rotation"`` (t = 0, s = 1), ``"pose"``
(s = 1), ``"similarity"``; ``MODELS`` maps each to (parameters, minimal
sample). Shapes: H models, N pairs, m pairs per sample.

References
----------
K. S. Arun, T. S. Huang, S. D. Blostein, "Least-squares fitting of two 3-D
point sets", IEEE TPAMI 9(5), 1987. S. Umeyama, "Least-squares estimation of
transformation parameters between two point patterns", IEEE TPAMI 13(4),
1991 (the equation numbers below).
"""

from __future__ import annotations

import numpy as np

from ..core.alignment import rotation_from_cross_covariance, umeyama_alignment
from ..core.rotation import expmap, skew

__all__ = ["MODELS", "align_batch", "refine_batch", "mahalanobis2", "mahalanobis2_batch", "mahalanobis2_stacked",
           "sym6_stack"]

# model -> (parameters, minimal sample)
MODELS = {"rotation": (3, 2), "pose": (6, 3), "similarity": (7, 3)}


def align_batch(A, B, model: str = "pose", w=None):
    """Batched least-squares closed forms B ~ s R A + t (Arun, Umeyama), by
    :func:`gtsam_rotfit.core.alignment.umeyama_alignment` (and its rotation
    step alone for the rotation about the origin), without the rank check: a
    collinear sample gives the SVD's choice, a hypothesis scored like any
    other.

    Parameters
    ----------
    A, B : ndarray, shape (..., m, 3)
    model : 'rotation', 'pose' or 'similarity'
        t = 0, s = 1 (no centring); s = 1; or all of (R, t, s).
    w : ndarray, shape (..., m), optional
        Non-negative weights.

    Returns
    -------
    R : ndarray (..., 3, 3)
    t : ndarray (..., 3)
    s : ndarray (...)
    """
    A, B = np.asarray(A, float), np.asarray(B, float)
    if model == "rotation":
        ww = np.ones(A.shape[:-1]) if w is None else np.asarray(w, float)
        M = np.einsum("...m,...mi,...mj->...ij", ww, B, A)  # Umeyama's Sigma_xy about the origin, eq. (38)
        R = rotation_from_cross_covariance(M, check_rank=False)[0]
        return R, np.zeros(A.shape[:-2] + (3,)), np.ones(A.shape[:-2])
    if model == "pose":
        R, t, _ = umeyama_alignment(A, B, weights=w, check_rank=False)
        return R, t, np.ones(A.shape[:-2])
    # similarity: a sample at one place has no scale; it keeps s = 1 (and scores as badly as it fits)
    if A.ndim == 2:
        R, t, s = align_batch(A[None], B[None], model, None if w is None else np.asarray(w, float)[None])
        return R[0], t[0], s[0]
    ww = np.ones(A.shape[:-1]) if w is None else np.asarray(w, float)
    c = np.einsum("...m,...mi->...i", ww, A) / ww.sum(axis=-1)[..., None]
    spread = np.einsum("...m,...mi,...mi->...", ww, A - c[..., None, :], A - c[..., None, :]) > 0
    R, t, _ = umeyama_alignment(A, B, weights=w, check_rank=False)
    s = np.ones(A.shape[:-2])
    if np.any(spread):
        Rs, ts, ss = umeyama_alignment(A[spread], B[spread], True, weights=None if w is None else ww[spread],
                                       check_rank=False)
        R, t, s = R.copy(), t.copy(), s.copy()
        R[spread], t[spread], s[spread] = Rs, ts, ss
    return R, t, s


# sym6 layout (xx, yy, zz, xy, xz, yz) of a symmetric 3x3 matrix
_I = np.array([0, 1, 2, 0, 0, 1])
_J = np.array([0, 1, 2, 1, 2, 2])
_OFF = (_I != _J).astype(float)


def sym6_stack(V) -> np.ndarray:
    """(N, 3, 3) -> (6, N)."""
    V = np.asarray(V, float)
    return np.ascontiguousarray(0.5 * (V[:, _I, _J] + V[:, _J, _I]).T)


def _congruence6(R) -> np.ndarray:
    """(H, 6, 6) maps of V -> R V R^T in sym6: (R V R^T)_ij = sum_kl R_ik R_jl V_kl."""
    i, j = _I[:, None], _J[:, None]
    k, l = _I[None, :], _J[None, :]
    return R[:, i, k] * R[:, j, l] + _OFF * (R[:, i, l] * R[:, j, k])


def _quad_inv6(S, e):
    """e^T S^-1 e for symmetric S in sym6 (..., 6, N) and e (..., 3, N), by
    the adjugate (inf where S is not positive definite)."""
    a, b, c, d, f, g = (S[..., k, :] for k in range(6))
    A00, A11, A22 = b * c - g * g, a * c - f * f, a * b - d * d
    A01, A02, A12 = f * g - d * c, d * g - b * f, d * f - a * g
    det = a * A00 + d * A01 + f * A02
    x, y, z = e[..., 0, :], e[..., 1, :], e[..., 2, :]
    q = A00 * x * x + A11 * y * y + A22 * z * z + 2.0 * (A01 * x * y + A02 * x * z + A12 * y * z)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = q / det
    return np.where(np.isfinite(out) & (det > 0) & (a > 0), out, np.inf)


def mahalanobis2_stacked(R, t, s, r3, rp3, V6, Vp6):
    """(H, N) d_a^2 of H models, pairs in the (3, N) / (6, N) layout."""
    e = rp3[None] - s[:, None, None] * np.matmul(R, r3) - t[:, :, None]
    S = Vp6[None] + (s * s)[:, None, None] * np.matmul(_congruence6(R), V6)
    return _quad_inv6(S, e)


def mahalanobis2_batch(R, t, s, r, rp, V, Vp) -> np.ndarray:
    """d_a^2 of H models at once on N pairs, shape (H, N), with the exact
    covariance V0[r'_a] + s^2 R V0[r_a] R^T of each model (inf where it is
    singular).

    R (H, 3, 3), t (H, 3), s (H,); r, rp (N, 3); V, Vp (N, 3, 3).
    """
    return mahalanobis2_stacked(np.asarray(R, float), np.asarray(t, float), np.asarray(s, float), np.asarray(r, float).T,
               np.asarray(rp, float).T, sym6_stack(V), sym6_stack(Vp))


def mahalanobis2(R, t, r, rp, cov, covp, s: float = 1.0) -> np.ndarray:
    """d_a^2 at one model (R, t, s) for all pairs, shape (N,)."""
    return mahalanobis2_batch(np.asarray(R, float)[None], np.asarray(t, float)[None], np.array([float(s)]),
                              r, rp, cov, covp)[0]


def refine_batch(R, t, s, r, rp, V, Vp, model: str = "pose", iterations: int = 2):
    """Batched Gauss-Newton steps of H models, each on its own m pairs.

    Minimizes sum_a e_a^T W_a e_a, W_a = (V0[r'_a] + s^2 R V0[r_a] R^T)^-1,
    with the weights frozen at each step's (R, s) (their derivative is
    dropped: the steps are for hypotheses; the exact ML fit comes after).
    Perturbation R <- Exp(omega) R, t <- t + dt, s <- s exp(lambda), so with
    y = s R r: de/domega = [y]x, de/dt = -I, de/dlambda = -y; the model's
    columns only (rotation: omega; pose: omega, t; similarity: all).

    Parameters
    ----------
    R, t, s : ndarray (H, 3, 3), (H, 3), (H,)
    r, rp : ndarray (H, m, 3)
    V, Vp : ndarray (H, m, 3, 3)

    Returns
    -------
    R, t, s : refined, same shapes.
    """
    dim = MODELS[model][0]
    for _ in range(int(iterations)):
        y = s[:, None, None] * np.einsum("hij,haj->hai", R, r)
        e = rp - y - t[:, None]
        W = np.linalg.inv(Vp + (s * s)[:, None, None, None] * np.matmul(np.matmul(R[:, None], V),
                                                                          np.swapaxes(R, -1, -2)[:, None]))
        cols = [skew(y)]
        if dim >= 6:
            cols.append(np.broadcast_to(-np.eye(3), y.shape + (3,)))
        if dim == 7:
            cols.append(-y[..., None])
        J = np.concatenate(cols, axis=-1)  # (H, m, 3, dim)
        JW = np.einsum("haki,hakl->hail", J, W)  # J^T W, (H, m, dim, 3)
        A = np.einsum("haik,hakj->hij", JW, J)
        g = np.einsum("haik,hak->hi", JW, e)
        A = A + 1e-12 * np.trace(A, axis1=1, axis2=2)[:, None, None] * np.eye(dim)
        try:
            d = -np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        d = np.where(np.isfinite(d), d, 0.0)
        R = expmap(d[:, :3]) @ R
        if dim >= 6:
            t = t + d[:, 3:6]
        if dim == 7:
            s = s * np.exp(d[:, 6])
    return R, t, s
