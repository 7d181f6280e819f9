"""Test data for the similarity (Sim3 / Helmert) estimators and an independent
ML solve that keeps every true point as an unknown."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .problems import ray_covariances, sample


def random_covariances(rng, n, sigma, anisotropy=4.0):
    """Correlated covariances of random orientation, axis standard deviations
    sigma * (1, u, anisotropy) with u in [1, anisotropy] (station-dependent)."""
    Q = Rotation.random(n, random_state=rng.integers(2**31)).as_matrix()
    sd = sigma * np.stack([np.ones(n), rng.uniform(1.0, anisotropy, n), np.full(n, anisotropy)], axis=1)
    return np.einsum("nij,nj,nkj->nik", Q, sd**2, Q)


def make_similarity(rng, n=20, R=None, s=2.0, t=(0.3, -0.5, 1.2), lateral=0.01, depth_ratio=5.0, noise=True,
                    spread=1.0):
    """Points on a bumpy patch seen by a 'stereo camera' before and after
    r' = s R r + t; each side has its own ray-like covariances (depth error
    ``depth_ratio`` times the lateral one), those of r' scaled by s^2 (the
    second map is s times larger); with ``spread`` > 1 each point's
    standard deviations are further multiplied by a log-uniform factor in
    [1, spread] (inhomogeneous precision)."""
    if R is None:
        R = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    t = np.asarray(t, float)
    X = rng.uniform(-1, 1, (n, 3)) * [1.0, 0.7, 0.3]
    V = ray_covariances(X, np.array([0.3, -0.2, -3.0]), lateral, depth_ratio)
    Xp = s * X @ R.T + t
    cam2 = s * (R @ np.array([-0.4, 0.3, -3.2])) + t
    Vp = s**2 * ray_covariances(Xp / s, cam2 / s, lateral, depth_ratio)
    if spread > 1.0:
        V = V * (spread ** rng.uniform(0, 2, n))[:, None, None]
        Vp = Vp * (spread ** rng.uniform(0, 2, n))[:, None, None]
    r, rp = X.copy(), Xp.copy()
    if noise:
        r = r + sample(rng, V)
        rp = rp + sample(rng, Vp)
    return dict(R=R, s=s, t=t, X=X, Xp=Xp, r=r, rp=rp, V=V, Vp=Vp)


def geodetic_network(rng, n=12, extent=100e3, sigma=3e-3, noise=True):
    """Stations spread over ~``extent`` m near 47 N 8 E, Earth-centred
    (ECEF, ~6.4e6 m) in two datums related by a Helmert transformation with
    scale 1 + 1.7e-6, rotations of a few arc-seconds and a translation of
    ~100 m; few-mm covariances, correlated, station-dependent, on both sides."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    lat = np.deg2rad(47.0) + rng.uniform(-0.5, 0.5, n) * extent / 6.37e6
    lon = np.deg2rad(8.0) + rng.uniform(-0.5, 0.5, n) * extent / (6.37e6 * np.cos(np.deg2rad(47.0)))
    h = rng.uniform(300.0, 2500.0, n)
    Nn = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    X = np.stack([(Nn + h) * np.cos(lat) * np.cos(lon), (Nn + h) * np.cos(lat) * np.sin(lon),
                  (Nn * (1 - e2) + h) * np.sin(lat)], axis=1)
    arcsec = np.deg2rad(1 / 3600)
    R = Rotation.from_rotvec(np.array([1.2, -0.8, 2.1]) * arcsec).as_matrix()
    s = 1.0 + 1.7e-6
    t = np.array([85.2, -42.7, 110.9])
    Xp = s * X @ R.T + t
    V = random_covariances(rng, n, sigma)
    Vp = random_covariances(rng, n, sigma)
    r, rp = X.copy(), Xp.copy()
    if noise:
        r = r + sample(rng, V)
        rp = rp + sample(rng, Vp)
    return dict(R=R, s=s, t=t, X=X, Xp=Xp, r=r, rp=rp, V=V, Vp=Vp)


def similarity_reference(r, rp, V, Vp, R0, s0, t0):
    """Independent ML solve: scipy least squares over the rotation (rotation
    vector about R0), log s, t and all N true points (as offsets from r),
    residuals whitened by the inverse Cholesky factors of both covariances
    (both must be positive definite). Returns (R, s, t, J).

    scipy's MINPACK LM, then Gauss-Newton steps on an analytic Jacobian
    (see the comment there)."""
    n = len(r)
    Li = np.linalg.inv(np.linalg.cholesky(V))
    Lpi = np.linalg.inv(np.linalg.cholesky(Vp))
    R0 = np.asarray(R0, float)
    t0 = np.asarray(t0, float)

    def unpack(x):
        Rm = Rotation.from_rotvec(x[:3]).as_matrix() @ R0
        return Rm, s0 * np.exp(x[3]), t0 + x[4:7], x[7:].reshape(n, 3)

    def res(x):
        Rm, s, t, d = unpack(x)
        a = np.einsum("nij,nj->ni", Li, -d)  # r - (r + d)
        b = np.einsum("nij,nj->ni", Lpi, rp - s * (r + d) @ Rm.T - t)
        return np.concatenate([a.ravel(), b.ravel()])

    # the points start at their ML values given the start (closed form)
    e = rp - s0 * r @ R0.T - t0
    Sig = Vp + s0**2 * np.einsum("ij,njk,lk->nil", R0, V, R0)
    d0 = s0 * np.einsum("nij,kj,nkl,nl->ni", V, R0, np.linalg.inv(Sig), e)
    x0 = np.concatenate([np.zeros(7), d0.ravel()])
    sol = least_squares(res, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm", x_scale="jac")
    Rm, s, t, d = unpack(sol.x)
    # MINPACK stops on its cost-reduction test, which has no digits left
    # within ~1e-7 standard deviations of the optimum (measured: 1e-11 to
    # 1e-8 rad short). Finish with Gauss-Newton steps on the analytic
    # Jacobian, re-anchored at every step (rotation vector 0), which resolve
    # the gradient instead of the cost: the residuals are small, so GN
    # converges at a rate ~ the noise level.
    for _ in range(3):
        p = r + d
        y = s * p @ Rm.T
        b = np.einsum("nij,nj->ni", Lpi, rp - y - t)
        f = np.concatenate([np.einsum("nij,nj->ni", Li, -d).ravel(), b.ravel()])
        A = np.zeros((6 * n, 7 + 3 * n))
        for a in range(n):
            Ya = np.array([[0.0, -y[a, 2], y[a, 1]], [y[a, 2], 0.0, -y[a, 0]], [-y[a, 1], y[a, 0], 0.0]])
            rows = slice(3 * n + 3 * a, 3 * n + 3 * a + 3)
            A[3 * a : 3 * a + 3, 7 + 3 * a : 10 + 3 * a] = -Li[a]  # da/dd
            A[rows, 0:3] = Lpi[a] @ Ya  # d(-s Exp(w) R p)/dw = [y]x
            A[rows, 3] = -Lpi[a] @ y[a]  # d/dlog s
            A[rows, 4:7] = -Lpi[a]  # d/dt
            A[rows, 7 + 3 * a : 10 + 3 * a] = -s * Lpi[a] @ Rm  # d/dd
        cn = np.linalg.norm(A, axis=0)
        step = np.linalg.lstsq(A / cn, -f, rcond=None)[0] / cn
        Rm = Rotation.from_rotvec(step[:3]).as_matrix() @ Rm
        s, t, d = s * np.exp(step[3]), t + step[4:7], d + step[7:].reshape(n, 3)
    b = np.einsum("nij,nj->ni", Lpi, rp - s * (r + d) @ Rm.T - t)
    a = np.einsum("nij,nj->ni", Li, -d)
    return Rm, s, t, 0.5 * float((a * a).sum() + (b * b).sum())
