"""Checks of the factor tests' stereo-like scenes (helpers.scene)."""

from __future__ import annotations

import numpy as np

from helpers import DEPTH_RATIO, Scene, stereo_covariances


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
