"""Stereo-like point pairs, rotations, Gaussian samples and an independent ML solve."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return Rotation.random(random_state=rng.integers(2**31)).as_matrix()


def rotation_about(axis, degrees) -> np.ndarray:
    axis = np.asarray(axis, float)
    return Rotation.from_rotvec(np.deg2rad(degrees) * axis / np.linalg.norm(axis)).as_matrix()


def angle_between(Ra, Rb) -> float:
    """Geodesic distance between two rotation matrices (rad)."""
    return float(np.linalg.norm(Rotation.from_matrix(np.asarray(Ra).T @ np.asarray(Rb)).as_rotvec()))


def ray_covariances(points, center, lateral, depth_ratio):
    """Stereo-like covariances: standard deviation ``lateral`` across the ray
    from ``center`` and ``depth_ratio * lateral`` along it, growing with the
    square of the distance (as stereo depth error does), normalized so that
    the mean distance gives ``lateral``."""
    d = points - center
    dist = np.linalg.norm(d, axis=1)
    u = d / dist[:, None]
    scale = (dist / dist.mean()) ** 2
    sl = lateral * scale
    sd = depth_ratio * sl
    return sl[:, None, None] ** 2 * np.eye(3) + (sd**2 - sl**2)[:, None, None] * np.einsum("ni,nj->nij", u, u)


def sample(rng, cov):
    """Gaussian samples with the given (N, 3, 3) PSD covariances.

    By the Cholesky factor, which is unique and continuous in the matrix, so
    that the same seed gives the same data (to round-off) under every BLAS
    kernel; an eigen-decomposition (the first version) is not: the signs of
    the eigenvectors, and the basis of a repeated eigenvalue (isotropic
    covariances, stereo rays' lateral plane), are arbitrary and differed
    between OpenBLAS kernels, so each kernel tested different data. Only
    matrices without a Cholesky factor (singular, or numerically so) fall
    back to eigh, clipping negative round-off eigenvalues."""
    cov = np.asarray(cov, dtype=float)
    z = rng.standard_normal(cov.shape[:2])
    try:
        return np.einsum("nij,nj->ni", np.linalg.cholesky(cov), z)
    except np.linalg.LinAlgError:
        pass
    out = np.empty(cov.shape[:2])
    for a, (C, za) in enumerate(zip(cov, z)):
        try:
            out[a] = np.linalg.cholesky(C) @ za
        except np.linalg.LinAlgError:
            w, U = np.linalg.eigh(C)
            out[a] = U @ (za * np.sqrt(np.clip(w, 0.0, None)))
    return out


def make_problem(rng, n=30, R=None, lateral=0.01, depth_ratio=5.0, noise=True):
    """Points on a bumpy patch ~3 units in front of a 'camera' at the origin,
    observed before and after the rotation R about the patch centre's origin
    frame; each side has its own stereo-like covariances (the second 'camera'
    sees the rotated points from another place)."""
    if R is None:
        R = random_rotation(rng)
    X = rng.uniform(-1, 1, (n, 3)) * [1.0, 0.7, 0.3]
    cam1 = np.array([0.3, -0.2, -3.0])
    cam2 = R @ np.array([-0.4, 0.3, -3.2])
    V = ray_covariances(X, cam1, lateral, depth_ratio)
    Xp = X @ R.T
    Vp = ray_covariances(Xp, cam2, lateral, depth_ratio)
    r, rp = X.copy(), Xp.copy()
    if noise:
        r = r + sample(rng, V)
        rp = rp + sample(rng, Vp)
    return dict(R=R, X=X, Xp=Xp, r=r, rp=rp, V=V, Vp=Vp)


def ml_reference(r, rp, V, Vp, R0):
    """Independent ML solve of eq. (7): scipy least squares over the rotation
    (rotation vector) and all N true points, residuals whitened by the inverse
    Cholesky factors of both covariances (both must be positive definite)."""
    n = len(r)
    # whiten by the inverse Cholesky factor L^-1 (V = L L^T): |L^-1 x|^2 =
    # x^T V^-1 x, better conditioned than factoring inv(V)
    Li = np.linalg.inv(np.linalg.cholesky(V))
    Lpi = np.linalg.inv(np.linalg.cholesky(Vp))
    R0 = np.asarray(R0)

    def res(x):
        Rm = Rotation.from_rotvec(x[:3]).as_matrix() @ R0
        P = x[3:].reshape(n, 3)
        a = np.einsum("nij,nj->ni", Li, r - P)
        b = np.einsum("nij,nj->ni", Lpi, rp - P @ Rm.T)
        return np.concatenate([a.ravel(), b.ravel()])

    # start the points at their ML values given R0 (closed form), so that
    # ill-conditioned covariances do not stall the solver far from the optimum
    Vi, Vpi = np.linalg.inv(V), np.linalg.inv(Vp)
    A = Vi + R0.T @ Vpi @ R0
    b = np.einsum("nij,nj->ni", Vi, r) + np.einsum("ij,njk,nk->ni", R0.T, Vpi, rp)
    P0 = np.linalg.solve(A, b[..., None])[..., 0]
    x0 = np.concatenate([np.zeros(3), P0.ravel()])
    sol = least_squares(res, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm", x_scale="jac")
    return Rotation.from_rotvec(sol.x[:3]).as_matrix() @ R0, 0.5 * float(sol.fun @ sol.fun)
