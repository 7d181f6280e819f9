"""The observations of a :class:`~gtsam_rotfit.factors.track.PointTrackFactor`,
validated and grouped (by pose, by landmark), with their covariances'
inverses and inverse Cholesky factors; the factor's model
(:mod:`gtsam_rotfit.factors.track`) computes on them."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..core import linalg as la
from ..core.covariance_checks import as_covariances

__all__ = ["TrackData", "inverse_cholesky_factors", "lower_inverse", "SINGULAR_RTOL"]

# A_l and C_m count as singular when their condition number exceeds ~1e13
# (relative_min_eigenvalue's bound), as the pair factors' covariances.
SINGULAR_RTOL = 1e-13


def _index_array(x, name: str, m: int | None, upper: int | None = None) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1 or (m is not None and a.shape[0] != m):
        want = "(M,)" if m is None else f"({m},)"
        raise ValueError(f"Expected `{name}` to have shape {want}, got {np.shape(x)}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if not (np.issubdtype(a.dtype, np.floating) and np.isfinite(a).all() and (a == np.round(a)).all()):
            raise ValueError(f"Expected `{name}` to hold integers, got dtype {a.dtype}")
    a = a.astype(np.int64)
    if a.size and a.min() < 0:
        raise ValueError(f"Expected `{name}` >= 0, got {int(a.min())} at index {int(np.argmin(a))}")
    if upper is not None and a.size and a.max() >= upper:
        i = int(np.argmax(a >= upper))
        raise ValueError(f"Expected `{name}` in [0, {upper}) (an index into `keys`), got {int(a[i])} at index {i}")
    return a


def lower_inverse(L: np.ndarray) -> np.ndarray:
    """Inverses of lower-triangular 3x3 matrices (M, 3, 3), in closed form."""
    a, b, c = L[:, 0, 0], L[:, 1, 1], L[:, 2, 2]
    d, e, f = L[:, 1, 0], L[:, 2, 0], L[:, 2, 1]
    out = np.zeros_like(L)
    out[:, 0, 0], out[:, 1, 1], out[:, 2, 2] = 1.0 / a, 1.0 / b, 1.0 / c
    out[:, 1, 0] = -d / (a * b)
    out[:, 2, 1] = -f / (b * c)
    out[:, 2, 0] = (d * f - b * e) / (a * b * c)
    return out


def inverse_cholesky_factors(covariances, m: int) -> np.ndarray:
    """L_m^-1 (M, 3, 3) of validated positive definite covariances (M, 3, 3)
    or (3, 3), C_m = L_m L_m^T.

    Raises
    ------
    ValueError
        Wrong shape, not symmetric, not finite, or singular (condition
        number beyond ~1e13).
    """
    return _inverse_factors_of(_checked_sym6(covariances, m), m)


def _checked_sym6(covariances, m: int) -> np.ndarray:
    """The validated covariances as (6, M) or (6, 1) (shared) sym6 rows."""
    V = as_covariances(covariances, "covariances", m)
    rel = la.relative_min_eigenvalue(V)
    if not (rel > SINGULAR_RTOL).all():
        i = int(np.argmax(~(rel > SINGULAR_RTOL)))
        raise ValueError(f"Expected positive definite `covariances`, got a singular one at index {i}")
    return V


def _inverse_factors_of(V: np.ndarray, m: int) -> np.ndarray:
    C = np.broadcast_to(la.from_sym6(V), (m, 3, 3))
    return lower_inverse(np.linalg.cholesky(C))


def _informations_of(V: np.ndarray, m: int) -> np.ndarray:
    """C_m^-1 (M, 3, 3) of validated sym6 covariances (linalg.inv: from
    their LDL^T factors, accurate to ~eps cond)."""
    W, _ = la.inv(V)
    return np.ascontiguousarray(np.broadcast_to(la.from_sym6(W), (m, 3, 3)))


class TrackData:
    """Validated observations, grouped: M observations of L landmarks by K
    poses (landmark labels renumbered 0..L-1 in order of first appearance
    of each label's sorted value)."""

    def __init__(self, n_keys: int, frame, landmark, points, covariances, inverse_factors: bool = False):
        pts = np.asarray(points, dtype=np.float64) if not isinstance(points, np.ndarray) else points.astype(np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"Expected `points` to have shape (M, 3), got {np.shape(points)}")
        m = pts.shape[0]
        if m == 0:
            raise ValueError("Expected at least one observation, got 0")
        if not np.isfinite(pts).all():
            i = int(np.argmax(~np.isfinite(pts).all(axis=1)))
            raise ValueError(f"Expected finite `points`, got {pts[i].tolist()} at index {i}")
        self.frame = _index_array(frame, "frame", m, n_keys)
        labels = _index_array(landmark, "landmark", m)
        self.labels, self.landmark = np.unique(labels, return_inverse=True)
        self.landmark = self.landmark.reshape(-1)
        self.points = pts.copy()
        self._set_covariances(covariances, inverse_factors, m)
        self.n_keys, self.n, self.n_landmarks = n_keys, m, self.labels.size
        self._by = None
        # at most one observation of a landmark per frame: the blocks of
        # eq. (T4) are then filled by assignment (else summed)
        cell = self.landmark * n_keys + self.frame
        self.one_per_frame = np.unique(cell).size == m
        self._pairs = None
        # the compiled pass's inputs: observations grouped by landmark
        self.order = np.argsort(self.landmark, kind="stable").astype(np.int64)
        counts = np.bincount(self.landmark, minlength=self.n_landmarks)
        self.starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.longest = int(counts.max())

    def _set_covariances(self, covariances, inverse_factors: bool, m: int):
        """Ci = C_m^-1 (C order: the compiled pass's input) and L_m^-1 (the
        numpy terms', made on first use from the validated sym6 rows)."""
        if inverse_factors:  # (L^-1, C^-1 or None)
            Li, Ci = covariances
            self._Li, self._V = Li, None
            self.Ci = np.ascontiguousarray(np.swapaxes(Li, 1, 2) @ Li if Ci is None else Ci, dtype=np.float64)
        else:
            self._Li, self._V = None, _checked_sym6(covariances, m)
            self.Ci = _informations_of(self._V, m)

    @property
    def Li(self) -> np.ndarray:
        """L_m^-1 (M, 3, 3), C_m = L_m L_m^T."""
        if self._Li is None:
            self._Li = _inverse_factors_of(self._V, self.n)
        return self._Li
    @property
    def by_frame(self):
        """(K, M) indicator of the observations' poses: group sums as sparse products."""
        return self._indicators()[0]

    @property
    def by_landmark(self):
        """(L, M) indicator of the observations' landmarks."""
        return self._indicators()[1]

    def _indicators(self):
        if self._by is None:  # (built on first use: the compiled pass does not need them)
            m, ones = self.n, np.ones(self.n)
            self._by = (sp.csr_matrix((ones, (self.frame, np.arange(m))), shape=(self.n_keys, m)),
                        sp.csr_matrix((ones, (self.landmark, np.arange(m))), shape=(self.n_landmarks, m)))
        return self._by

    def pairs(self):
        """(a, b): every ordered pair of observations of one landmark (a
        and b may be equal), for the full rows' dX/dx."""
        if self._pairs is None:
            order = np.argsort(self.landmark, kind="stable")
            counts = np.bincount(self.landmark, minlength=self.n_landmarks)
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            n_of = counts[self.landmark[order]]  # the group size of each sorted observation
            a = np.repeat(order, n_of)
            first = np.repeat(starts[self.landmark[order]], n_of)
            within = np.arange(a.size) - np.repeat(np.cumsum(n_of) - n_of, n_of)
            self._pairs = (a, order[first + within])
        return self._pairs
