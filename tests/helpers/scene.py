"""Stereo-like scenes of the factor tests (checked in tests/factors/test_scene.py).

Stereo-like data: every point's covariance has a lateral standard deviation
s_a and a depth standard deviation 5 s_a (the paper's section 7 reports a
1 : 1.7 : 5 error ellipsoid), with s_a varying from point to point and each
ellipsoid in its own random orientation, independently for r and r'.
"""

from __future__ import annotations

import gtsam
import numpy as np

DEPTH_RATIO = 5.0


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """n uniformly distributed rotation matrices, from normalized Gaussian
    quaternions (the same distribution as problems.random_rotation, another
    draw from the generator: the scenes' seeded data stay as they were)."""
    out = np.empty((n, 3, 3))
    for a in range(n):
        q = rng.normal(size=4)
        out[a] = gtsam.Rot3.Quaternion(*(q / np.linalg.norm(q))).matrix()
    return out


def stereo_covariances(rng: np.random.Generator, n: int, sigma: float, spread: float = 2.0) -> np.ndarray:
    """(n, 3, 3): Q diag(s^2, s^2, (5 s)^2) Q^T, s log-uniform in
    [sigma / spread, sigma * spread], Q uniform random per point."""
    Q = _random_rotations(rng, n)
    s = sigma * np.exp(rng.uniform(-np.log(spread), np.log(spread), size=n))
    D = np.zeros((n, 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = s**2
    D[:, 2, 2] = (DEPTH_RATIO * s) ** 2
    return Q @ D @ Q.transpose(0, 2, 1)


def _perturb(rng, L, pts):
    """pts + L w, w standard normal, for Cholesky factors L (n, 3, 3)."""
    return pts + np.einsum("nij,nj->ni", L, rng.normal(size=pts.shape))


class Scene:
    """True points, a true motion and fixed covariances; ``draw`` makes noisy data.

    Points fill a box of half-widths (1, 0.7, 0.4) (units: metres, say), so
    that sigma = 0.005 is a 0.5% lateral, 2.5% depth error at unit distance.
    """

    def __init__(self, rng, n, *, sigma=0.005, R=None, angle_deg=30.0, t=None, spread=2.0):
        self.n = n
        self.pts = rng.uniform(-1, 1, size=(n, 3)) * [1.0, 0.7, 0.4]
        if R is None:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            R = gtsam.Rot3.Expmap(np.deg2rad(angle_deg) * axis).matrix()
        self.R = np.asarray(R, dtype=float)
        self.t = np.zeros(3) if t is None else np.asarray(t, dtype=float)
        self.V = stereo_covariances(rng, n, sigma, spread)
        self.Vp = stereo_covariances(rng, n, sigma, spread)
        self.L = np.linalg.cholesky(self.V)
        self.Lp = np.linalg.cholesky(self.Vp)

    @property
    def pts_prime(self):
        return self.pts @ self.R.T + self.t

    def draw(self, rng):
        """(r, r_prime) with fresh noise."""
        return _perturb(rng, self.L, self.pts), _perturb(rng, self.Lp, self.pts_prime)

    def data(self, rng):
        r, rp = self.draw(rng)
        return r, rp, self.V, self.Vp


def with_outliers(rng, r_prime, fraction):
    """Replace a fraction of r' by points uniform in a box of half-width 1.5
    (gross outliers: hundreds of standard deviations off). Returns (r', mask
    of true inliers)."""
    n = len(r_prime)
    k = int(round(fraction * n))
    out = rng.choice(n, k, replace=False)
    rp = np.array(r_prime, copy=True)
    rp[out] = rng.uniform(-1.5, 1.5, size=(k, 3))
    inl = np.ones(n, bool)
    inl[out] = False
    return rp, inl
