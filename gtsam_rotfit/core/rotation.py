"""Rotation helpers: unit quaternions (scalar first, the paper's (q0, q_l)),
matrices, and the SO(3) exponential/logarithm.

Conventions: r' = R r; q = (cos(Omega/2), l sin(Omega/2)) (eq. 3-4);
``expmap(w)`` is the rotation by |w| about w / |w|, as ``gtsam.Rot3.Expmap``.
"""

from __future__ import annotations

import numpy as np

from .alignment import rotation_from_cross_covariance


def skew(v) -> np.ndarray:
    """[v]x, the matrix with [v]x u = v x u; for a stack v (..., 3), the
    stack (..., 3, 3)."""
    if np.ndim(v) > 1:
        s = np.asarray(v)
        z = np.zeros(s.shape[:-1])
        return np.stack([np.stack([z, -s[..., 2], s[..., 1]], -1),
                         np.stack([s[..., 2], z, -s[..., 0]], -1),
                         np.stack([-s[..., 1], s[..., 0], z], -1)], -2)
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion, eq. (6)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q)
    q0, q1, q2, q3 = q
    return np.array(
        [
            [q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)],
            [2 * (q2 * q1 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1)],
            [2 * (q3 * q1 - q0 * q2), 2 * (q3 * q2 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3],
        ]
    )


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternion of a rotation matrix (Shepperd's method, stable at
    every angle); the sign is chosen with q0 >= 0."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    diag = np.diag(R)
    k = int(np.argmax(np.r_[tr, diag]))
    if k == 0:
        s = 2.0 * np.sqrt(max(1.0 + tr, 0.0))
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = k - 1
        j, m = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[m, m], 0.0))
        q = np.empty(4)
        q[0] = (R[m, j] - R[j, m]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + m] = (R[m, i] + R[i, m]) / s
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return q


def expmap(w) -> np.ndarray:
    """Rotation matrix exp([w]x) (Rodrigues); for a stack w (..., 3), the
    stack (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    if w.ndim > 1:
        th = np.linalg.norm(w, axis=-1)[..., None, None]
        K = skew(w)
        small = th < 1e-8
        ths = np.where(small, 1.0, th)
        a = np.where(small, 1.0, np.sin(ths) / ths)
        b = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths**2)
        return np.eye(3) + a * K + b * (K @ K)
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * (K @ K)


def logmap(R) -> np.ndarray:
    """Rotation vector w with expmap(w) = R, |w| <= pi (via the quaternion,
    accurate at every angle including pi)."""
    q = matrix_to_quat(R)
    s = np.linalg.norm(q[1:])
    if s < 1e-12:
        return 2.0 * q[1:]
    return (2.0 * np.arctan2(s, q[0]) / s) * q[1:]


def project_to_rotation(M) -> np.ndarray:
    """Nearest proper rotation (Frobenius) to a 3x3 matrix: the rotation
    step of the alignment (:func:`.alignment.rotation_from_cross_covariance`),
    without its rank check."""
    return rotation_from_cross_covariance(M, check_rank=False)[0]


def invert_rigid(T) -> np.ndarray:
    """Inverses [[R^T, -R^T t], [0, 1]] of rigid transforms (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out
