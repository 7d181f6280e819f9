"""The structure-of-arrays kernels against dense numpy on (N, 3, 3) stacks."""

from __future__ import annotations

import numpy as np

from gtsam_rotfit.core import linalg as la
from gtsam_rotfit.estimators.renormalization import _exterior
from gtsam_rotfit.core.rotation import expmap, logmap, matrix_to_quat, quat_to_matrix, skew

from helpers import random_rotation

RNG = np.random.default_rng(0)
N = 7
A = RNG.standard_normal((N, 3, 3))
SPD = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
v = RNG.standard_normal((N, 3))
S6 = la.to_sym6(SPD)


def test_roundtrip_inv_det_matvec_quad():
    np.testing.assert_allclose(la.from_sym6(S6), SPD, rtol=1e-15)
    Si, d = la.inv(S6)
    np.testing.assert_allclose(la.from_sym6(Si), np.linalg.inv(SPD), rtol=1e-10)
    np.testing.assert_allclose(d, np.linalg.det(SPD), rtol=1e-12)
    np.testing.assert_allclose(la.matvec(S6, v.T).T, np.einsum("nij,nj->ni", SPD, v), rtol=1e-13)
    np.testing.assert_allclose(la.quad(S6, v.T), np.einsum("ni,nij,nj->n", v, SPD, v), rtol=1e-13)
    assert np.isclose(la.quad_sum(S6, v.T), np.einsum("ni,nij,nj->", v, SPD, v), rtol=1e-13)


def test_cross_and_skew_products():
    w = RNG.standard_normal((N, 3))
    np.testing.assert_allclose(la.cross(v.T, w.T).T, np.cross(v, w), rtol=1e-13)
    np.testing.assert_allclose(la.cross_sum(v.T, w.T), np.cross(v, w).sum(0), rtol=1e-13)
    K = np.array([skew(x) for x in v])
    dense = K @ SPD @ K.transpose(0, 2, 1)
    np.testing.assert_allclose(la.skew_congruence_sum(v.T, S6), dense.sum(0), rtol=1e-12, atol=1e-13)


def test_constant_linear_maps():
    B = RNG.standard_normal((3, 3))
    np.testing.assert_allclose(la.from_sym6(la.congruence_matrix(B) @ S6), B @ SPD @ B.T, rtol=1e-12, atol=1e-13)
    BS = B @ SPD
    np.testing.assert_allclose(la.from_sym6(la.left_multiply_matrix(B) @ S6), 0.5 * (BS + BS.transpose(0, 2, 1)),
                               rtol=1e-12, atol=1e-13)


def test_exterior_product_definition():
    """[A x B]_ij = eps_ikl eps_jmn A_km B_ln (eq. 54 of the paper; docs/derivations.md, section 5)."""
    eps = np.zeros((3, 3, 3))
    for i, j, k in [(0, 1, 2), (1, 2, 0), (2, 0, 1)]:
        eps[i, j, k], eps[i, k, j] = 1, -1
    B = SPD[::-1].copy()
    dense = np.einsum("ikl,jmn,pkm,pln->pij", eps, eps, SPD, B)
    np.testing.assert_allclose(la.from_sym6(_exterior(S6, la.to_sym6(B))), dense, rtol=1e-12, atol=1e-12)


def test_rotation_helpers_roundtrip_including_pi():
    for R in [random_rotation(RNG) for _ in range(5)] + [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1])]:
        q = matrix_to_quat(R)
        np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-14)
        np.testing.assert_allclose(expmap(logmap(R)), R, atol=1e-14)
        assert np.linalg.norm(logmap(R)) <= np.pi + 1e-15
