r"""The least-squares alignment of two point sets (Umeyama 1991): the one
implementation that every caller uses.

:func:`umeyama_alignment` minimizes, for each problem of a stack,

.. math:: e^2(R, t, s) = \frac{1}{\sum_a w_a} \sum_a w_a \|y_a - (s R x_a + t)\|^2

over rotations R, translations t and (optionally) scales s > 0;
:func:`rotation_from_cross_covariance` is its rotation step alone, the
rotation R maximizing tr(R^T M) for a given cross-covariance M (also the
paper's eq. (51)-(53) for the rotation about the origin, and the nearest
rotation to a matrix).

Symbols (Umeyama's):

=================  ==========================================================
mu_x, mu_y         the (weighted) centroids, eq. (34)-(35)
sigma_x^2          the variance of x about mu_x, eq. (36)
Sigma_xy           the cross-covariance sum_a w_a (y_a - mu_y)(x_a - mu_x)^T / sum_a w_a, eq. (38)
U D V^T            its singular value decomposition
S                  diag(1, 1, det(U) det(V)), eq. (43)
=================  ==========================================================

The reflection rule. Umeyama's eq. (39) picks S from the sign of
det(Sigma_xy), eq. (43) from det(U) det(V); they agree whenever Sigma_xy is
nonsingular (det Sigma_xy = det U det D det V with D > 0), and only eq. (43)
is right when rank(Sigma_xy) = 2 (coplanar points, det Sigma_xy = 0). This
module uses eq. (43), as sign(det(U V^T)): U V^T is orthogonal, so its
determinant is +-1 up to round-off, never near 0.

The rank check. The rotation is unique if and only if rank(Sigma_xy) >= 2
(Umeyama's Theorem); below that (all points on one line, or at one place)
the rotation about the line is undetermined and :func:`umeyama_alignment`
raises :class:`~gtsam_rotfit.core.exceptions.DegenerateGeometryError`, as
``evo``'s ``umeyama_alignment`` does. The numerical rank counts the singular
values above 3 eps d_1 (``numpy.linalg.matrix_rank``'s default for a 3x3
matrix).

References
----------
S. Umeyama, "Least-squares estimation of transformation parameters between
two point patterns", IEEE PAMI 13(4), 376-380, 1991.
K. S. Arun, T. S. Huang, S. D. Blostein, "Least-squares fitting of two 3-D
point sets", IEEE PAMI 9(5), 1987.
"""

from __future__ import annotations

import numpy as np

from . import linalg as la
from .exceptions import DegenerateGeometryError

__all__ = ["umeyama_alignment", "rotation_from_cross_covariance", "RANK_RTOL"]

# A singular value of Sigma_xy at or below RANK_RTOL d_1 counts as zero
# (numpy.linalg.matrix_rank's tolerance max(shape) eps d_1 for 3x3).
RANK_RTOL = 3.0 * np.finfo(float).eps


def _degenerate(d: np.ndarray) -> np.ndarray:
    """Rank of Sigma_xy below 2, from its singular values d (..., 3)."""
    return ~(d[..., 1] > RANK_RTOL * d[..., 0])


def rotation_from_cross_covariance(M, *, check_rank: bool = True, what: str = "the point sets"):
    r"""The rotation R maximizing tr(R^T M): U S V^T from the SVD M = U D V^T.

    Parameters
    ----------
    M : ndarray, shape (..., 3, 3)
        Cross-covariances sum_a w_a y_a x_a^T (any positive factor).
    check_rank : bool, default True
        Raise when rank(M) < 2 (the rotation is then not unique). False
        returns the SVD's choice for such M (a start, a RANSAC hypothesis,
        the nearest rotation to a matrix).
    what : str
        What the points are, for the error message.

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
        Proper rotations.
    d : ndarray, shape (..., 3)
        The singular values D of M, descending.
    S : ndarray, shape (..., 3)
        The diagonal of S, eq. (43): (1, 1, +-1).

    Raises
    ------
    DegenerateGeometryError
        ``check_rank`` and rank(M) < 2 for some M of the stack.
    """
    U, d, Vt = np.linalg.svd(M)
    if check_rank and np.any(_degenerate(d)):
        bad = np.flatnonzero(_degenerate(np.reshape(d, (-1, 3))))
        where = f" (problem {int(bad[0])} of the stack)" if np.ndim(d) > 1 else ""
        raise DegenerateGeometryError(
            f"Expected {what} to span at least a plane, got a cross-covariance of rank < 2{where} (singular values "
            f"{np.reshape(d, (-1, 3))[bad[0]].tolist()}): the points lie on one line or at one place, so the rotation "
            "about that line is undetermined. Add points off the line."
        )
    S = np.ones(d.shape)
    S[..., 2] = np.sign(np.linalg.det(U @ Vt))  # eq. (43); U V^T is orthogonal: det = +-1, never 0
    if U.ndim == 2:
        R = U @ np.diag(S) @ Vt  # eq. (40)
    else:
        R = (U * S[..., None, :]) @ Vt  # eq. (40)
    return R, d, S


def umeyama_alignment(source, target, with_scale: bool = False, *, weights=None, check_rank: bool = True):
    r"""Least-squares similarity (or rigid motion) y ~ s R x + t (Umeyama 1991).

    Minimizes :math:`\sum_a w_a \|y_a - (s R x_a + t)\|^2` in closed form,
    for one problem or a stack of them.

    Parameters
    ----------
    source, target : array-like, shape (..., N, 3)
        The points x_a and y_a (a stack over the leading axes).
    with_scale : bool, default False
        Estimate s too (else s = 1).
    weights : array-like, shape (..., N), optional
        Non-negative weights w_a (default 1).
    check_rank : bool, default True
        Raise :class:`DegenerateGeometryError` when the rotation is not
        unique (rank(Sigma_xy) < 2: the points on one line or at one place).
        False returns the SVD's choice for those (e.g. for RANSAC
        hypotheses, scored afterwards like any other).

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
    t : ndarray, shape (..., 3)
    s : float or ndarray, shape (...)
        1.0 without ``with_scale``.

    Raises
    ------
    ValueError
        Bad shapes, or ``with_scale`` with all source points at one place.
    DegenerateGeometryError
        ``check_rank`` and the rotation is not determined.
    """
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    if x.ndim < 2 or x.shape[-1] != 3 or x.shape != y.shape or x.shape[-2] < 2:
        raise ValueError(f"Expected `source` and `target` of the same shape (..., N, 3), N >= 2, got {x.shape} and "
                         f"{y.shape}")
    n = x.shape[-2]
    if weights is None:
        mu_x, mu_y = x.mean(axis=-2), y.mean(axis=-2)  # eq. (34)-(35)
        xc, yc = x - mu_x[..., None, :], y - mu_y[..., None, :]
        if x.ndim == 2:
            Sigma = la.gram(yc.T, xc.T) / n  # eq. (38)
        else:
            Sigma = (np.swapaxes(yc, -1, -2) @ xc) / n  # eq. (38)
        var_x = (la.dot_sum(xc.T, xc.T) if x.ndim == 2 else np.einsum("...ai,...ai->...", xc, xc)) / n  # eq. (36)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != x.shape[:-1] or not (np.isfinite(w).all() and (w >= 0).all()):
            raise ValueError(f"Expected finite non-negative `weights` of shape {x.shape[:-1]}, got {w.shape}")
        sw = w.sum(axis=-1)
        if not (sw > 0).all():
            raise ValueError("Expected `weights` with a positive sum, got all zero")
        mu_x = np.einsum("...a,...ai->...i", w, x) / sw[..., None]  # eq. (34), weighted
        mu_y = np.einsum("...a,...ai->...i", w, y) / sw[..., None]  # eq. (35), weighted
        xc, yc = x - mu_x[..., None, :], y - mu_y[..., None, :]
        Sigma = np.einsum("...a,...ai,...aj->...ij", w, yc, xc) / sw[..., None, None]  # eq. (38), weighted
        var_x = np.einsum("...a,...ai,...ai->...", w, xc, xc) / sw  # eq. (36), weighted
    R, d, S = rotation_from_cross_covariance(Sigma, check_rank=check_rank)  # eq. (39)-(40), (43)
    if with_scale:
        if not np.all(var_x > 0):
            raise ValueError("Expected source points at more than one place to estimate a scale, got one point")
        s = (d * S).sum(axis=-1) / var_x  # eq. (42): tr(D S) / sigma_x^2
        s = float(s) if np.ndim(s) == 0 else s
    else:
        s = 1.0
    if R.ndim == 2:
        t = mu_y - s * (R @ mu_x)  # eq. (41)
    else:
        t = mu_y - np.asarray(s)[..., None] * (R @ mu_x[..., None])[..., 0]  # eq. (41)
    return R, t, s
