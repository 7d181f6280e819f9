"""Triangulation of rectified stereo observations (uL, uR, v): one row per observation.

A rectified rig observes a point as its left and right columns and one common
row -- GTSAM's ``StereoPoint2``, with independent noise sigma on each of uL,
uR and v. Passing (uL, v) and (uR, v) to :func:`triangulate` would count the
row twice (its optimal correction averages two copies of one measurement):
the vertical variance of the points would come out half the truth. Here the
three measurements determine the point exactly (no correction):

    X = b (uL - cx) / d,   Y = b fx (v - cy) / (fy d),   Z = fx b / d,   d = uL - uR,

with the exact first-order covariance sigma^2 J J^T, J = d(X, Y, Z)/d(uL, uR, v),
and (by default) less the second-order bias 2 sigma^2 / d^2 (r - c), c the
middle of the baseline (:mod:`gtsam_rotfit.stereo.second_order`).
"""

from __future__ import annotations

import numpy as np

from ._inputs import as_sigma
from .camera import StereoRig
from .second_order import covariances_at, rectified_parameters, triangulation_bias
from .triangulation import StereoPoints, TriangulationError

__all__ = ["triangulate_rectified"]


def triangulate_rectified(rig: StereoRig, pixels, sigma=1.0, *, second_order: bool = True,
                          min_disparity: float = 0.0) -> StereoPoints:
    """3-D points and covariances from rectified observations (uL, uR, v).

    Parameters
    ----------
    rig : StereoRig
        A rectified left-right rig (equal intrinsics and orientations, no
        distortion, camera 2 at +baseline along camera 1's x axis), e.g.
        ``StereoTracks.rig()`` or :meth:`StereoRig.from_projection_matrices`
        of KITTI's ``P0``, ``P1``.
    pixels : array-like, shape (N, 3)
        Left column, right column and row of each observation (pixels).
    sigma : float or array-like, shape (N,), default 1
        Pixel noise, the standard deviation of each of uL, uR and v.
    second_order : bool, default True
        Subtract the second-order bias of the point (unbiased to O(sigma^2));
        False: the closed form itself (the first-order model).
    min_disparity : float, default 0
        Observations with a disparity uL - uR at or below it raise
        :class:`TriangulationError` (at infinity or behind the rig).

    Returns
    -------
    StereoPoints
        ``model == "rectified"``; ``x1``, ``x2`` are (uL, v) and (uR, v),
        ``pixel_covariances`` the (rank 3) covariance of (uL, v, uR, v),
        ``squared_error`` zeros (three measurements, three unknowns).

    Raises
    ------
    ValueError
        On a rig that is not rectified, wrong shapes, non-finite pixels or a bad sigma.
    TriangulationError
        For disparities at or below ``min_disparity``; ``indices`` lists them.
    """
    if not isinstance(rig, StereoRig):
        raise ValueError(f"Expected `rig` to be a StereoRig, got {type(rig).__name__}")
    fx, fy, cx, cy, b = rectified_parameters(rig)
    px = np.asarray(pixels, dtype=np.float64)
    if px.ndim != 2 or px.shape[1] != 3:
        raise ValueError(f"Expected `pixels` of shape (N, 3) (uL, uR, v), got {px.shape}")
    if not np.isfinite(px).all():
        raise ValueError("Expected finite pixels, got NaN or infinity")
    n = px.shape[0]
    sigma = as_sigma(sigma, n)
    d = px[:, 0] - px[:, 1]
    bad = ~(d > max(float(min_disparity), 0.0))
    if bad.any():
        idx = np.flatnonzero(bad)
        raise TriangulationError(
            f"Expected disparities uL - uR above {max(float(min_disparity), 0.0):g} px, got {idx.size} at or below "
            f"(indices {idx[:10].tolist()}{' ...' if idx.size > 10 else ''}): at infinity or behind the rig; "
            "drop them", idx)
    pc = np.stack([b * (px[:, 0] - cx) / d, b * fx * (px[:, 2] - cy) / (fy * d), fx * b / d], axis=1)
    c1 = rig.camera1
    r_hat = pc @ c1.R.T + c1.t
    cov = covariances_at(rig, r_hat, sigma, model="rectified")
    bias = triangulation_bias(rig, r_hat, sigma, model="rectified") if second_order else np.zeros_like(r_hat)
    points = r_hat - bias
    s2 = np.broadcast_to(np.square(sigma), (n,))
    pcov = np.zeros((n, 4, 4))
    for i, j in ((0, 0), (1, 1), (2, 2), (3, 3), (1, 3), (3, 1)):   # (uL, v, uR, v): v shared
        pcov[:, i, j] = s2
    z = np.zeros(n)
    arrays = (points, cov, np.stack([px[:, 0], px[:, 2]], 1), np.stack([px[:, 1], px[:, 2]], 1), pcov,
              np.stack([pc[:, 2], pc[:, 2]], 1), z, np.zeros(n, np.int64), np.ones(n, bool))
    out = [np.ascontiguousarray(a) for a in arrays] + [sigma, bias]
    for a in out:
        if isinstance(a, np.ndarray):
            a.setflags(write=False)
    return StereoPoints(*out, rig, "rectified", None, bool(second_order))
