"""The one least-squares alignment (core.alignment): recovery, the
reflection rule, weights, the batch, the rank check, against an independent
solve (scipy's align_vectors).

Tolerances: noise-free data are recovered to round-off, ~eps times the
condition of the cross-covariance (spreads O(1) here: 1e-12 leaves a margin
of ~1e3 over eps cond)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtsam_rotfit.core.alignment import rotation_from_cross_covariance, umeyama_alignment
from gtsam_rotfit.core.exceptions import DegenerateGeometryError
from gtsam_rotfit.core.rotation import expmap
from gtsam_rotfit.odometry.metrics import absolute_trajectory_error

ANGLES = (0.0, 0.5 * np.pi, np.pi, np.pi - 1e-6, 1.0)


@pytest.mark.parametrize("angle", ANGLES)
@pytest.mark.parametrize("with_scale", [False, True])
def test_alignment_no_noise(angle, with_scale):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(12, 3))
    R = expmap(angle * np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5]))
    s = 2.5 if with_scale else 1.0
    t = np.array([3.0, -1.0, 2.0])
    Re, te, se = umeyama_alignment(x, s * x @ R.T + t, with_scale=with_scale)
    np.testing.assert_allclose(Re, R, atol=1e-12)
    np.testing.assert_allclose(te, t, atol=1e-12)
    assert se == pytest.approx(s, rel=1e-12)


def test_alignment_batch_equals_each_problem():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(4, 7, 3))
    y = rng.normal(size=(4, 7, 3))
    R, t, s = umeyama_alignment(x, y, with_scale=True)
    assert R.shape == (4, 3, 3) and t.shape == (4, 3) and s.shape == (4,)
    for h in range(4):
        Rh, th, sh = umeyama_alignment(x[h], y[h], with_scale=True)
        np.testing.assert_allclose(R[h], Rh, atol=1e-13)
        np.testing.assert_allclose(t[h], th, atol=1e-13)
        assert s[h] == pytest.approx(sh, rel=1e-13)
        assert np.linalg.det(R[h]) == pytest.approx(1.0, abs=1e-13)


def test_alignment_weighted_against_align_vectors_and_replication():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(9, 3))
    y = x @ expmap([0.3, 0.2, -1.0]).T + 1.0 + 0.1 * rng.normal(size=(9, 3))
    w = rng.integers(1, 4, size=9).astype(float)
    R, t, _ = umeyama_alignment(x, y, weights=w)
    # independent: scipy's weighted Wahba solution on the weighted-centred points
    mx, my = w @ x / w.sum(), w @ y / w.sum()
    Rs = Rotation.align_vectors(y - my, x - mx, weights=w)[0].as_matrix()
    np.testing.assert_allclose(R, Rs, atol=1e-12)
    np.testing.assert_allclose(t, my - R @ mx, atol=1e-12)
    # integer weights are replicated points
    k = w.astype(int)
    Rr, tr, _ = umeyama_alignment(np.repeat(x, k, axis=0), np.repeat(y, k, axis=0))
    np.testing.assert_allclose(R, Rr, atol=1e-12)
    np.testing.assert_allclose(t, tr, atol=1e-12)
    # a zero weight drops the pair
    w0 = w.copy()
    w0[0] = 0.0
    R0, t0, _ = umeyama_alignment(x, y, weights=w0)
    R1, t1, _ = umeyama_alignment(x[1:], y[1:], weights=w[1:])
    np.testing.assert_allclose(R0, R1, atol=1e-12)
    np.testing.assert_allclose(t0, t1, atol=1e-12)


def test_alignment_reflection_gives_a_proper_rotation():
    """Mirrored targets (det Sigma_xy < 0): eq. (39)/(43) flip the smallest
    singular direction, so R is a rotation, not the reflection."""
    rng = np.random.default_rng(4)
    x = rng.normal(size=(10, 3)) * [3.0, 2.0, 0.1]
    y = x * [1.0, 1.0, -1.0]
    R, t, _ = umeyama_alignment(x, y)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    # the best rotation: no worse than the identity, and no small rotation improves it
    def J(Rq):
        return np.sum((y - x @ Rq.T - (y.mean(0) - Rq @ x.mean(0))) ** 2)

    assert J(R) <= J(np.eye(3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-4
        assert J(R) <= J(expmap(e) @ R) and J(R) <= J(expmap(-e) @ R)


def test_alignment_coplanar_points_rank_two():
    """rank(Sigma_xy) = 2 (det = 0): eq. (43)'s det(U) det(V) rule still gives
    the unique rotation (eq. 39's sign of det Sigma would not)."""
    rng = np.random.default_rng(5)
    x = np.c_[rng.normal(size=(8, 2)), np.zeros(8)]
    R = expmap([0.4, -2.0, 1.0])
    Re, te, _ = umeyama_alignment(x, x @ R.T + 0.5)
    np.testing.assert_allclose(Re, R, atol=1e-12)
    np.testing.assert_allclose(te, 0.5, atol=1e-12)


@pytest.mark.parametrize("case", ["collinear", "one_place", "two_points"])
def test_alignment_degenerate_rank_raises(case):
    line = np.outer(np.linspace(-1.0, 2.0, 6), [1.0, 2.0, -0.5])
    x = {"collinear": line + 4.0, "one_place": np.ones((6, 3)), "two_points": line[:2]}[case]
    y = x @ expmap([0.1, 0.2, 0.3]).T
    with pytest.raises(DegenerateGeometryError, match="one line or at one place"):
        umeyama_alignment(x, y)
    # without the check: the SVD's choice, still a proper rotation that maps the line
    R, t, _ = umeyama_alignment(x, y, check_rank=False)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(x @ R.T + t, y, atol=1e-12)


def test_alignment_batch_names_the_degenerate_problem():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(3, 5, 3))
    x[1] = np.outer(np.arange(5.0), [1.0, 0.0, 0.0])
    with pytest.raises(DegenerateGeometryError, match="problem 1 of the stack"):
        umeyama_alignment(x, x + 1.0)


def test_rotation_from_cross_covariance_is_the_nearest_rotation():
    rng = np.random.default_rng(7)
    M = rng.normal(size=(3, 3))
    R, d, S = rotation_from_cross_covariance(M)
    # tr(R^T M) is maximal: no rotation near R does better
    for k in range(3):
        for h in (1e-4, -1e-4):
            e = np.zeros(3)
            e[k] = h
            assert np.trace((expmap(e) @ R).T @ M) <= np.trace(R.T @ M)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_alignment_invalid_input():
    with pytest.raises(ValueError, match="Expected `source` and `target` of the same shape"):
        umeyama_alignment(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="Expected finite non-negative `weights`"):
        umeyama_alignment(np.ones((4, 3)), np.ones((4, 3)), weights=-np.ones(4))


def test_ate_of_a_straight_trajectory():
    """A straight drive leaves the rotation about the line undetermined; the
    ATE does not depend on it and is computed (evo would raise)."""
    F = 10
    P = np.tile(np.eye(4), (F, 1, 1))
    P[:, :3, 3] = np.outer(np.arange(F), [0.0, 0.0, 0.8])
    Q = P.copy()
    Q[:, :3, 3] += 5.0
    ate = absolute_trajectory_error(P, Q)
    assert ate.rms < 1e-12
