"""The results of the batched estimators: :class:`RotationBatch` and
:class:`PoseBatch`, B problems' estimates in stacked fields, whose row b is
the :class:`~.results.RotationEstimate` (:class:`~.results.PoseEstimate`)
of problem b."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .results import PoseEstimate, RotationEstimate, frozen_array

__all__ = ["RotationBatch", "PoseBatch", "matrices_to_quats"]


class _Batch:
    """What the batch results share: frozen arrays, a length, rows by index
    (the subclass's row type) and iteration over them."""

    _FLOATS: tuple = ()

    def __post_init__(self):
        for name in self._FLOATS:
            object.__setattr__(self, name, frozen_array(getattr(self, name)))
        object.__setattr__(self, "iterations", frozen_array(self.iterations, dtype=int))
        object.__setattr__(self, "converged", frozen_array(self.converged, dtype=bool))
        object.__setattr__(self, "failed", frozen_array(self.failed, dtype=bool))
        object.__setattr__(self, "message", tuple(str(m) for m in self.message))

    def __len__(self) -> int:
        return self.R.shape[0]

    def _solved(self, b):
        """Index b as a row number, and problem b's covariance (None where
        NaN); raises ValueError for a failed problem."""
        b = range(len(self))[b]
        if self.failed[b]:
            raise ValueError(f"Expected a solved problem, got problem {b}, which failed: {self.message[b]}")
        C = None if self.covariance is None or np.isnan(self.covariance[b]).any() else self.covariance[b]
        return b, C

    def __iter__(self):
        return (self[b] for b in range(len(self)))


@dataclass(frozen=True)
class RotationBatch(_Batch):
    """Estimated rotations of B independent problems, r'_b = R_b r_b.

    Attributes
    ----------
    R : ndarray, shape (B, 3, 3)
        Rotation matrices (NaN for a failed problem).
    q : ndarray, shape (B, 4)
        Unit quaternions, scalar first, q0 >= 0 (NaN for a failed problem).
    cost : ndarray, shape (B,)
        The minimized cost J of each problem (as :class:`RotationEstimate`).
    iterations : ndarray of int, shape (B,)
    converged : ndarray of bool, shape (B,)
        False for a problem that did not converge and for a failed one.
    method : str
    covariance : ndarray, shape (B, 3, 3) or None
        Per problem the covariance in the Rot3 right tangent, NaN where the
        single-problem estimator gives none; None for estimators without one.
    message : tuple of str, length B
    failed : ndarray of bool, shape (B,)
        Problems that could not be solved (e.g. points on one line through
        the origin); their message says why.
    """

    R: np.ndarray
    q: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    method: str
    covariance: np.ndarray | None
    message: tuple
    failed: np.ndarray

    _FLOATS = ("R", "q", "cost", "covariance")

    def __getitem__(self, b) -> RotationEstimate:
        """Problem b's estimate as a :class:`RotationEstimate` (its covariance
        None where NaN here); raises ValueError for a failed problem."""
        b, C = self._solved(b)
        return RotationEstimate(R=self.R[b], q=self.q[b], cost=self.cost[b], iterations=self.iterations[b],
                                converged=self.converged[b], method=self.method, covariance=C,
                                message=self.message[b])

@dataclass(frozen=True)
class PoseBatch(_Batch):
    """Estimated rigid motions of B independent problems, r'_b = R_b r_b + t_b.

    Attributes
    ----------
    R : ndarray, shape (B, 3, 3)
        Rotation matrices (NaN for a failed problem).
    t : ndarray, shape (B, 3)
        Translations, in the units of the points (NaN for a failed problem).
    cost : ndarray, shape (B,)
        The minimized cost J of each problem (as :class:`PoseEstimate`).
    iterations : ndarray of int, shape (B,)
    converged : ndarray of bool, shape (B,)
        False for a problem that did not converge and for a failed one.
    method : str
    covariance : ndarray, shape (B, 6, 6)
        Per problem the covariance in GTSAM's Pose3 tangent (omega, v), NaN
        where the single-problem estimator gives none.
    message : tuple of str, length B
    failed : ndarray of bool, shape (B,)
        Problems that could not be solved (all points of one side on one
        line, a pair whose summed covariance is singular at the estimate);
        their message says why.
    """

    R: np.ndarray
    t: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    method: str
    covariance: np.ndarray
    message: tuple
    failed: np.ndarray

    _FLOATS = ("R", "t", "cost", "covariance")

    @property
    def q(self) -> np.ndarray:
        """Unit quaternions (B, 4) of R, scalar first, q0 >= 0."""
        return matrices_to_quats(self.R)

    def __getitem__(self, b) -> PoseEstimate:
        """Problem b's estimate as a :class:`PoseEstimate` (its covariance
        None where NaN here); raises ValueError for a failed problem."""
        b, C = self._solved(b)
        return PoseEstimate(R=self.R[b], t=self.t[b], cost=self.cost[b], iterations=self.iterations[b],
                            converged=self.converged[b], method=self.method, covariance=C, message=self.message[b])


def matrices_to_quats(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (B, 4) of rotation matrices (B, 3, 3), as
    :func:`.rotation.matrix_to_quat` for each (Shepperd's method: the branch
    of the largest of tr R and the diagonal; q0 >= 0)."""
    B = R.shape[0]
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = np.argmax(np.column_stack([tr, diag]), axis=1)
    q = np.empty((B, 4))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = 2.0 * np.sqrt(np.maximum(1.0 + tr, 0.0))
        q0 = np.stack([0.25 * s, (R[:, 2, 1] - R[:, 1, 2]) / s, (R[:, 0, 2] - R[:, 2, 0]) / s,
                       (R[:, 1, 0] - R[:, 0, 1]) / s], axis=1)
        q[k == 0] = q0[k == 0]
        for i in range(3):
            sel = k == i + 1
            if not sel.any():
                continue
            Ri = R[sel]
            j, m = (i + 1) % 3, (i + 2) % 3
            si = 2.0 * np.sqrt(np.maximum(1.0 + Ri[:, i, i] - Ri[:, j, j] - Ri[:, m, m], 0.0))
            qi = np.empty((Ri.shape[0], 4))
            qi[:, 0] = (Ri[:, m, j] - Ri[:, j, m]) / si
            qi[:, 1 + i] = 0.25 * si
            qi[:, 1 + j] = (Ri[:, j, i] + Ri[:, i, j]) / si
            qi[:, 1 + m] = (Ri[:, m, i] + Ri[:, i, m]) / si
            q[sel] = qi
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q
