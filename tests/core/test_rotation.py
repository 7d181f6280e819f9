"""core.rotation's stacked forms: skew and expmap over (..., 3), the rigid
inverse over (..., 4, 4), against the single-vector forms and gtsam.

Tolerance 1e-14: Rodrigues' terms are O(1), evaluated with a different
operation order (a few eps)."""

from __future__ import annotations

import gtsam
import numpy as np

from gtsam_rotfit.core.rotation import expmap, invert_rigid, skew


def test_stacked_skew_and_expmap_equal_the_single_forms():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(2, 5, 3)) * [[[1.0]], [[1e-9]]]  # incl. angles below the series switch (1e-8)
    w[0, 0] = [np.pi, 0.0, 0.0]
    K, E = skew(w), expmap(w)
    assert K.shape == E.shape == (2, 5, 3, 3)
    for i in np.ndindex(2, 5):
        np.testing.assert_array_equal(K[i], skew(w[i]))
        np.testing.assert_allclose(E[i], expmap(w[i]), atol=1e-14)
        np.testing.assert_allclose(E[i], gtsam.Rot3.Expmap(w[i]).matrix(), atol=1e-14)


def test_invert_rigid():
    rng = np.random.default_rng(1)
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, :3, :3] = expmap(rng.normal(size=(4, 3)))
    T[:, :3, 3] = rng.normal(size=(4, 3)) * 10
    Ti = invert_rigid(T)
    np.testing.assert_allclose(Ti @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-13)
    np.testing.assert_array_equal(invert_rigid(T[2]), Ti[2])
