"""Shared data generators for the factor tests (and a few checks of them).

Stereo-like data: every point's covariance has a lateral standard deviation
s_a and a depth standard deviation 5 s_a (the paper's section 7 reports a
1 : 1.7 : 5 error ellipsoid), with s_a varying from point to point and each
ellipsoid in its own random orientation, independently for r and r'.
"""

from __future__ import annotations

import gtsam
import numpy as np

DEPTH_RATIO = 5.0


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed rotation matrix."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return gtsam.Rot3.Quaternion(*q).matrix()


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.array([random_rotation(rng) for _ in range(n)])


def stereo_covariances(rng: np.random.Generator, n: int, sigma: float, spread: float = 2.0) -> np.ndarray:
    """(n, 3, 3): Q diag(s^2, s^2, (5 s)^2) Q^T, s log-uniform in
    [sigma / spread, sigma * spread], Q uniform random per point."""
    Q = random_rotations(rng, n)
    s = sigma * np.exp(rng.uniform(-np.log(spread), np.log(spread), size=n))
    D = np.zeros((n, 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = s**2
    D[:, 2, 2] = (DEPTH_RATIO * s) ** 2
    return Q @ D @ Q.transpose(0, 2, 1)


def sample(rng, L, pts):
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
        return sample(rng, self.L, self.pts), sample(rng, self.Lp, self.pts_prime)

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


def angle(R_a, R_b) -> float:
    """Geodesic distance between two rotation matrices (rad)."""
    return float(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(np.asarray(R_a).T @ np.asarray(R_b)))))


def test_stereo_covariances_have_the_depth_ratio():
    rng = np.random.default_rng(0)
    C = stereo_covariances(rng, 50, 0.01)
    ev = np.linalg.eigvalsh(C)
    np.testing.assert_allclose(np.sqrt(ev[:, 2] / ev[:, 0]), DEPTH_RATIO, rtol=1e-9)
    np.testing.assert_allclose(ev[:, 0], ev[:, 1], rtol=1e-9)


def test_scene_noise_matches_its_covariance():
    # sample covariance of r - pts over 4000 draws, whitened: diagonal 1 +- 4 sqrt(2/4000)
    rng = np.random.default_rng(1)
    sc = Scene(rng, 3)
    d = np.array([sc.draw(rng)[0] - sc.pts for _ in range(4000)])  # (4000, 3, 3)
    for a in range(3):
        W = np.linalg.inv(sc.L[a])
        S = W @ (d[:, a].T @ d[:, a] / len(d)) @ W.T
        assert np.all(np.abs(np.diag(S) - 1) < 4 * np.sqrt(2 / 4000))
