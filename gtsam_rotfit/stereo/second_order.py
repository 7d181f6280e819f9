"""Second-order bias of stereo triangulation and the covariance as a function of the point.

The first-order stereo model (eq. 37-47) gives each triangulated point r^ a
covariance sigma^2 V0[r^] evaluated at r^ itself. Two effects of order
sigma^2 follow (``docs/derivations.md``, section "Second order"):

1. the point is biased: E[r^] - r = b(r) sigma^2 + O(sigma^4), away from the
   rig (the depth ~ 1 / disparity is convex in the disparity);
2. a covariance evaluated at the noisy point is correlated with that point's
   noise (a point whose noise put it nearer gets a smaller covariance), which
   biases every weighted fit that uses it, by an amount that does not shrink
   with the number of points.

This module gives the bias b in closed form and the covariance at any point,
for the two measurement models of the stereo layer:

``"two-view"``
    Two general pinhole cameras, four pixel coordinates (x, y, x', y') with
    independent noise of sigma each (relative covariance ``metric`` per camera
    with lens distortion), the point by the optimal correction =
    the ML (Hartley-Sturm) triangulation. Bias by Box's formula for nonlinear
    least squares:  b = -1/2 sigma^2 C J^T W^-1 d,  C = (J^T W^-1 J)^-1,
    d_i = tr(C H_i), J = d(pixels)/dr, H_i the Hessian of pixel coordinate i.
    Covariance sigma^2 C (= eq. 47 at the same point).
``"rectified"``
    A rectified pair observed as (uL, uR, v): GTSAM's ``StereoPoint2``, one
    row. Closed form X = b (uL - cx) / d, Y = b fx (v - cy) / (fy d),
    Z = fx b / d, d = uL - uR; covariance sigma^2 J J^T with J = dr/d(uL, uR, v),
    and bias 2 sigma^2 / d^2 (r - c), c = (b/2, 0, 0) the middle of the
    baseline.

References
----------
M. J. Box, "Bias in nonlinear estimation", J. R. Statist. Soc. B 33(2), 1971.
K. Kanatani, Y. Sugaya, H. Niitsuma, "Hyperaccurate correction of maximum
likelihood for geometric estimation", IPSJ Trans. CVA 5, 2013.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MODELS", "rectified_parameters", "triangulation_bias", "covariances_at"]

#: the measurement models of the stereo layer
MODELS = ("two-view", "rectified")


def rectified_parameters(rig, *, rtol: float = 1e-9):
    """(fx, fy, cx, cy, baseline) of a rectified left-right rig, or a ValueError saying why it is not.

    Rectified: equal intrinsics without skew, equal orientations, no distortion,
    the second camera at +baseline along the first camera's x axis.
    """
    c1, c2 = rig.camera1, rig.camera2
    if c1.dist is not None or c2.dist is not None:
        raise ValueError("Expected a rectified rig without distortion, got distortion coefficients")
    K = c1.K
    if not (np.allclose(K, c2.K, rtol=rtol, atol=0) and np.allclose(c1.R, c2.R, rtol=0, atol=rtol)):
        raise ValueError("Expected a rectified rig (equal intrinsics and orientations), got different ones")
    if K[0, 1] != 0.0 or K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0:
        raise ValueError(f"Expected intrinsics without skew, got K = {K.tolist()}")
    s = c1.R.T @ (c2.t - c1.t)
    if not (s[0] > 0 and abs(s[1]) <= rtol * s[0] and abs(s[2]) <= rtol * s[0]):
        raise ValueError(f"Expected the second camera along +x of the first, got the offset {s.tolist()}")
    return float(K[0, 0] / K[2, 2]), float(K[1, 1] / K[2, 2]), float(K[0, 2] / K[2, 2]), float(K[1, 2] / K[2, 2]), \
        float(s[0])


def _to_camera(rig, points):
    c1 = rig.camera1
    return (points - c1.t) @ c1.R


def rectified_jacobian(pc: np.ndarray, fx: float, fy: float, b: float) -> np.ndarray:
    """d(X, Y, Z)/d(uL, uR, v) at camera points ``pc`` (N, 3), shape (N, 3, 3).

    With 1/d = Z / (fx b): dX/duL = (b - X)/d, dX/duR = X/d, dY/duL = -Y/d,
    dY/duR = Y/d, dY/dv = Z/fy, dZ/duL = -Z/d, dZ/duR = Z/d.
    """
    X, Y, Z = pc[:, 0], pc[:, 1], pc[:, 2]
    inv_d = Z / (fx * b)
    J = np.zeros((pc.shape[0], 3, 3))
    J[:, 0, 0], J[:, 0, 1] = (b - X) * inv_d, X * inv_d
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = -Y * inv_d, Y * inv_d, Z / fy
    J[:, 2, 0], J[:, 2, 1] = -Z * inv_d, Z * inv_d
    return J


def _projections(rig, points):
    """Pixel Jacobians J (N, 4, 3) and the rows p3 / w (N, 4, 3) of the Hessians H_i = -(g_i q_i^T + q_i g_i^T)."""
    n = points.shape[0]
    Xh = np.hstack([points, np.ones((n, 1))])
    J = np.empty((n, 4, 3))
    Q = np.empty((n, 4, 3))
    for c, cam in enumerate((rig.camera1, rig.camera2)):
        P = cam.projection_matrix()
        w = Xh @ P[2]
        for r in range(2):
            u = (Xh @ P[r]) / w
            J[:, 2 * c + r] = (P[r, :3][None, :] - u[:, None] * P[2, :3][None, :]) / w[:, None]
            Q[:, 2 * c + r] = P[2, :3][None, :] / w[:, None]
    return J, Q


def _metric_inverse(metric, n):
    if metric is None:
        return None
    return np.linalg.inv(np.asarray(metric, dtype=np.float64).reshape(n, 4, 4))


def triangulation_bias(rig, points, sigma, *, model: str = "two-view", metric=None) -> np.ndarray:
    """Second-order bias E[r^] - r of the ML triangulation at ``points``.

    Parameters
    ----------
    rig : StereoRig
    points : array-like, shape (N, 3)
        World points (the true ones; the triangulated ones give the bias to
        O(sigma^3)).
    sigma : float or array-like, shape (N,)
        Pixel noise (standard deviation per coordinate).
    model : {"two-view", "rectified"}
        The measurement model (module docstring).
    metric : array-like, shape (N, 4, 4), or None
        "two-view" only: relative covariance of (x, y, x', y') (lens
        distortion, see :func:`~gtsam_rotfit.stereo.triangulate`); None: the
        identity.

    Returns
    -------
    bias : ndarray, shape (N, 3)
        In the world frame; subtract it from r^ for a point unbiased to
        O(sigma^2).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = points.shape[0]
    s2 = np.broadcast_to(np.square(np.asarray(sigma, dtype=np.float64)), (n,))
    if model == "rectified":
        fx, _, _, _, b = rectified_parameters(rig)
        pc = _to_camera(rig, points)
        d = fx * b / pc[:, 2]
        rel = pc - np.array([0.5 * b, 0.0, 0.0])
        return ((2.0 * s2 / d**2)[:, None] * rel) @ rig.camera1.R.T      # 2 sigma^2 / d^2 (r - c)
    if model != "two-view":
        raise ValueError(f"Expected `model` in {MODELS}, got {model!r}")
    J, Q = _projections(rig, points)
    Winv = _metric_inverse(metric, n)
    JtW = np.swapaxes(J, 1, 2) if Winv is None else np.einsum("nki,nkl->nil", J, Winv)
    C = np.linalg.inv(JtW @ J)                                          # (J^T W^-1 J)^-1
    # d_i = tr(C H_i) = -2 g_i^T C q_i (H_i = -(g_i q_i^T + q_i g_i^T))
    d = -2.0 * np.einsum("nki,nij,nkj->nk", J, C, Q)
    b = -0.5 * np.einsum("nij,njk,nk->ni", C, JtW, d)                   # Box (1971)
    return s2[:, None] * b


def covariances_at(rig, points, sigma, *, model: str = "two-view", metric=None) -> np.ndarray:
    """First-order covariances of the triangulated point, evaluated at ``points`` (N, 3): (N, 3, 3).

    "two-view": sigma^2 (J^T W^-1 J)^-1 (eq. 47, the Cramer-Rao bound);
    "rectified": sigma^2 J J^T with J = dr/d(uL, uR, v). Parameters as in
    :func:`triangulation_bias`.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = points.shape[0]
    s2 = np.broadcast_to(np.square(np.asarray(sigma, dtype=np.float64)), (n,))
    if model == "rectified":
        fx, fy, _, _, b = rectified_parameters(rig)
        J = rectified_jacobian(_to_camera(rig, points), fx, fy, b)
        C = np.empty((n, 3, 3))
        for i in range(3):  # J J^T entry by entry (no stack of 3x3 products)
            for j in range(i, 3):
                C[:, i, j] = J[:, i, 0] * J[:, j, 0] + J[:, i, 1] * J[:, j, 1] + J[:, i, 2] * J[:, j, 2]
                C[:, j, i] = C[:, i, j]
        R = rig.camera1.R
        if not np.array_equal(R, np.eye(3)):  # into the world frame
            C = R @ C @ R.T
        return s2[:, None, None] * C
    if model != "two-view":
        raise ValueError(f"Expected `model` in {MODELS}, got {model!r}")
    J, _ = _projections(rig, points)
    Winv = _metric_inverse(metric, n)
    JtW = np.swapaxes(J, 1, 2) if Winv is None else np.einsum("nki,nkl->nil", J, Winv)
    C = np.linalg.inv(JtW @ J)
    return s2[:, None, None] * 0.5 * (C + np.swapaxes(C, 1, 2))
