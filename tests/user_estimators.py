"""Estimators "from outside the package", importable by name (``user_estimators:f``)
so that worker processes of the experiment can load them again."""

from __future__ import annotations

import numpy as np


def weighted_svd(r, r_prime, cov, cov_prime):
    """Inverse-trace weighted SVD: weights 1 / tr(cov + cov'), a 3x3 matrix out."""
    w = 1.0 / np.trace(np.asarray(cov) + np.asarray(cov_prime), axis1=1, axis2=2)
    U, _, Vt = np.linalg.svd((w[:, None] * np.asarray(r_prime)).T @ np.asarray(r))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def flaky(r, r_prime, cov, cov_prime):
    """Raises in about a third of the trials (decided by the data, so the same
    trials fail in every process), returns a quaternion otherwise."""
    from scipy.spatial.transform import Rotation

    if int(abs(float(r[0, 0])) * 1e7) % 3 == 0:
        raise RuntimeError("flaky estimator gave up")
    return Rotation.from_matrix(weighted_svd(r, r_prime, cov, cov_prime)).as_quat()[[3, 0, 1, 2]]


def always_fails(r, r_prime, cov, cov_prime):
    raise ValueError("not implemented")
