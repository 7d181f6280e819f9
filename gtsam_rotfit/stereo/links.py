"""Covariances of stereo points seen from two frames, evaluated at the fused points.

A covariance evaluated at a noisy triangulated point is correlated with that
point's noise; a weighted fit of the motion between two frames then carries a
bias of order sigma^2 that does not shrink with the number of points
(``docs/derivations.md``, section "Second order"). The ML estimate of the
true point from both observations (the fused point x^, eq. below) is, to
first order, uncorrelated with the pair's residual e = r_j - R r_i - t
(cov(x^, e) = 0 exactly for linear Gaussian data); re-evaluating both
covariances there removes the bias.

    x^ = (V_i^-1 + R^T V_j^-1 R)^-1 (V_i^-1 r_i + R^T V_j^-1 (r_j - t))

with (R, t) the link's exact-ML motion r_j = R r_i + t (:func:`pose_ml`),
iterated: motion, fused points, covariances, motion, ...
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.results import PoseEstimate
from ..estimators.pose import pose_ml
from .triangulation import StereoPoints

__all__ = ["LinkCovariances", "link_covariances"]


@dataclass(frozen=True, eq=False)
class LinkCovariances:
    """Covariances of matched stereo points of two frames, at their fused points.

    Attributes
    ----------
    cov_i, cov_j : ndarray, shape (N, 3, 3)
        The covariances of the points of frame i and of frame j, evaluated at
        the fused points (in each frame's coordinates).
    fused : ndarray, shape (N, 3)
        The fused points in frame i's coordinates.
    pose : PoseEstimate
        The exact-ML motion r_j = R r_i + t with these covariances.
    iterations : int
        Re-evaluations done.
    """

    cov_i: np.ndarray
    cov_j: np.ndarray
    fused: np.ndarray
    pose: PoseEstimate
    iterations: int


def _fuse(ri, rj, Vi, Vj, R, t):
    Wi = np.linalg.inv(Vi)
    RtWj = np.einsum("ki,nkl->nil", R, np.linalg.inv(Vj))
    A = Wi + RtWj @ R
    rhs = np.einsum("nij,nj->ni", Wi, ri) + np.einsum("nij,nj->ni", RtWj, rj - t)
    return np.linalg.solve(A, rhs[..., None])[..., 0]


def link_covariances(a: StereoPoints, b: StereoPoints, *, iterations: int = 2) -> LinkCovariances:
    """Covariances of ``a`` (frame i) and ``b`` (frame j), matched row by row, at their fused points.

    Parameters
    ----------
    a, b : StereoPoints
        The same N landmarks triangulated in frame i and in frame j (from
        :func:`triangulate` or :func:`triangulate_rectified`, indexed to the
        matches: ``a[ia]``, ``b[ib]``).
    iterations : int, default 2
        Re-evaluations (motion -> fused points -> covariances). Measured (400
        points at 5-50 m, 0.5 px): after one, a third moves the motion by up
        to 0.07 of its standard deviation; after two, by up to 3e-3.

    Returns
    -------
    LinkCovariances
    """
    for name, s in (("a", a), ("b", b)):
        if not isinstance(s, StereoPoints):
            raise ValueError(f"Expected `{name}` to be StereoPoints, got {type(s).__name__}")
    if len(a) != len(b):
        raise ValueError(f"Expected `a` and `b` of the same length (matched rows), got {len(a)} and {len(b)}")
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"Expected a positive integer `iterations`, got {iterations!r}")
    Vi, Vj = np.asarray(a.covariances), np.asarray(b.covariances)
    est = pose_ml(a.points, b.points, Vi, Vj)
    for _ in range(int(iterations)):
        x = _fuse(a.points, b.points, Vi, Vj, est.R, est.t)
        Vi = a.covariances_at(x)
        Vj = b.covariances_at(x @ est.R.T + est.t)
        est = pose_ml(a.points, b.points, Vi, Vj, initial=est.R)
    for v in (Vi, Vj, x):
        v.setflags(write=False)
    return LinkCovariances(Vi, Vj, x, est, int(iterations))
