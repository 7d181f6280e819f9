"""GTSAM factors on ``Pose3`` keys for point pairs with inhomogeneous
anisotropic noise: a rigid motion r' = T r on one key, and a landmark seen
from two poses (for SLAM back-ends).

Symbols (``docs/derivations.md``, section 1, with translation; GTSAM conventions):

==========  ===============================================================
T = (R, t)  a Pose3, T r = R r + t; tangent xi = (omega, v) with
            T -> T Exp(xi), i.e. R -> R Exp(omega), t -> t + R v to first
            order
e_a         r'_a - T r_a                      (one key)
            T_i r_i,a - T_j r_j,a             (two keys, world-from-frame)
Sigma_a     V0[r'_a] + R V0[r_a] R^T          (one key)
            R_i V0[r_i,a] R_i^T + R_j V0[r_j,a] R_j^T   (two keys)
z_a         L_a^-1 e_a, Sigma_a = L_a L_a^T; the error is |z_a|^2 / 2
==========  ===============================================================

Jacobians (s = R r, w = R omega the world-frame rotation increment):

* one key:  de/domega = [s]x R, de/dv = -R
* two keys: de/domega_i = -[s_i]x R_i, de/dv_i = R_i,
            de/domega_j = [s_j]x R_j, de/dv_j = -R_j
* dSigma/domega through U = R V0 R^T as in :mod:`gtsam_rotfit.factors.rotation`;
  the translations do not move Sigma.

The translation is estimated jointly with the rotation: the paper's
centroid shortcut (subtract the centroids, then solve for R) is optimal only
for identical noise, and these factors are the exact ML cost in both.

The two-key factor is the ML cost of the pair of observations with the
landmark eliminated: for a landmark seen in exactly two frames it equals
two landmark-to-pose factors with the landmark as a variable, minimized over
the landmark. For a landmark seen in k > 2 frames, factors between
consecutive observations are the usual approximation: they share
observations, so they are correlated, and the exact elimination couples all
k poses.
"""

from __future__ import annotations

import numpy as np

from ..core import linalg as la
from ._guard import (
    GuardedFactor, SetFactorMixin, check_key, check_weights, compress, flatten, pair_inputs, pose3_at, set_inputs, set_rows,
    unit_or_robust_noise,
)
from ..core.validation import PairData
from ..core.rotation import skew
from .whitening import (
    commutator_right, commutator_right_dense, compiled_between_sums, compiled_normal_sums, cross_columns_matrix,
    rotated_residuals, whiten, whiten_dense,
)

__all__ = ["PosePointPairFactor", "PosePointSetFactor", "PointPairBetweenFactor", "PointSetBetweenFactor"]


def _as_pose(T):
    """(R, t) of a gtsam.Pose3 (or a 4x4 matrix)."""
    from ..core.validation import as_rotation_matrix

    if hasattr(T, "rotation") and hasattr(T, "translation"):
        return T.rotation().matrix(), np.asarray(T.translation(), dtype=float)
    a = np.asarray(T, dtype=float)
    if a.shape != (4, 4):
        raise ValueError(f"Expected a gtsam.Pose3 or a 4x4 matrix, got shape {a.shape}")
    return as_rotation_matrix(a[:3, :3]), a[:3, 3].copy()


_BETWEEN_ORDER = np.r_[0:3, 6:9, 3:6, 9:12]  # (omega_i, omega_j, v_i, v_j) -> (omega_i, v_i, omega_j, v_j)


class PosePairsModel:
    """N pairs r'_a = T r_a on one pose."""

    def __init__(self, data: PairData, sqrt_w, compressed: bool = False):
        self.data = data
        self.sqrt_w = sqrt_w
        self.compressed = compressed
        self.dim = 7 if compressed else 3 * data.n
        self._arena = la.Arena()  # the compressed blocks' scratch, reused by every evaluation

    def whitened(self, R, t, jacobian, sl: slice = slice(None), offset: int = 0, arena=la.FRESH):
        """z (3, B) and dz/dxi (6, 3, B) of the pairs ``sl`` (all by default);
        from ``arena`` (valid until its next block) when given."""
        r, s, U, Sigma, e = rotated_residuals(self.data, R, sl, arena)  # eq. (13)-(14), rotation form
        e -= t[:, None]  # eq. (13) with translation
        if not jacobian:
            return whiten(e, Sigma, None, None, offset, arena)
        B = r.shape[1]
        e_D_xi = arena.take(6, 3, B)
        la.apply(cross_columns_matrix(R), r, e_D_xi[:3].reshape(9, B))  # [s]x R = R [r]x
        e_D_xi[3:] = -R.T[:, :, None]  # e_D_xi[3 + j] = -R_j
        return whiten(e, Sigma, e_D_xi, commutator_right(U, R, arena), offset, arena)

    def evaluate(self, states, jacobian):
        ((R, t),) = states
        zv, res_D_T = set_rows(self, lambda jac, sl, o, arena: self.whitened(R, t, jac, sl, o, arena), 6, jacobian,
                               lambda: compiled_normal_sums(self.data, R, t, self.sqrt_w, jacobian))
        return zv, ([res_D_T] if jacobian else None)

    def pair_errors(self, R, t):
        z, _ = self.whitened(R, t, False)
        return 0.5 * np.einsum("in,in->n", z, z)


_SQRT_HALF = np.sqrt(0.5)


def _between_span(Ri, Rj) -> np.ndarray:
    """An orthonormal (12, 9) basis of the directions in (omega_i, v_i,
    omega_j, v_j) that move the residuals: the rotations, and the relative
    translation (v_i, v_j) = (Ri^T c, -Rj^T c) / sqrt 2. Its complement,
    both poses moved by one world translation (Ri^T c, Rj^T c), leaves
    every e_a and Sigma_a unchanged (the translation gauge)."""
    T = np.zeros((12, 9))
    T[0:3, 0:3] = T[6:9, 3:6] = np.eye(3)
    T[3:6, 6:9] = _SQRT_HALF * Ri.T
    T[9:12, 6:9] = -_SQRT_HALF * Rj.T
    return T


class BetweenPairsModel:
    """N landmarks seen from two poses: T_i r_i,a = T_j r_j,a."""

    def __init__(self, data: PairData, sqrt_w, compressed: bool = False):
        # data.r, data.V: observations in frame i; data.rp, data.Vp: frame j
        self.data = data
        self.sqrt_w = sqrt_w
        self.compressed = compressed
        self.dim = 13 if compressed else 3 * data.n

    def whitened(self, Ri, ti, Rj, tj, jacobian, sl: slice = slice(None), offset: int = 0):
        """z (3, B) and dz/dx (12, 3, B) in the order (omega_i, v_i, omega_j,
        v_j) of the pairs ``sl`` (all by default)."""
        d = self.data
        si = la.apply(Ri, d.r[:, sl])
        sj = la.apply(Rj, d.rp[:, sl])
        Ui = la.apply(la.congruence_matrix(Ri), d.V[:, sl])
        Uj = la.apply(la.congruence_matrix(Rj), d.Vp[:, sl])
        Sigma = Ui + Uj
        e = (si + ti[:, None]) - (sj + tj[:, None])
        if not jacobian:
            return whiten(e, Sigma, None, None, offset)
        n = si.shape[1]
        # rotation coordinates first (they move Sigma): (omega_i, omega_j, v_i, v_j)
        e_D_x = np.empty((12, 3, n))
        for k in range(3):
            e_D_x[k] = -la.cross(si, Ri[:, k : k + 1])  # -[s_i]x R_i
            e_D_x[3 + k] = la.cross(sj, Rj[:, k : k + 1])  # [s_j]x R_j
            e_D_x[6 + k] = Ri[:, k : k + 1]
            e_D_x[9 + k] = -Rj[:, k : k + 1]
        Sigma_D_x = np.concatenate([commutator_right(Ui, Ri), commutator_right(Uj, Rj)])
        z, z_D_x = whiten(e, Sigma, e_D_x, Sigma_D_x, offset)
        return z, z_D_x[_BETWEEN_ORDER]

    def evaluate(self, states, jacobian):
        (Ri, ti), (Rj, tj) = states
        if self.compressed:
            sums = compiled_between_sums(self.data, Ri, ti, Rj, tj, self.sqrt_w, jacobian)
            zv, H = compress(lambda sl, jac, o: self.whitened(Ri, ti, Rj, tj, jac, sl, o), self.data.n, self.sqrt_w,
                             12, jacobian, sums, _between_span(Ri, Rj))
        else:
            z, z_D_x = self.whitened(Ri, ti, Rj, tj, jacobian)
            zv, H = flatten(z, z_D_x, self.sqrt_w)
        return zv, ([H[:, :6], H[:, 6:]] if jacobian else None)

    def pair_errors(self, Ri, ti, Rj, tj):
        z, _ = self.whitened(Ri, ti, Rj, tj, False)
        return 0.5 * np.einsum("in,in->n", z, z)


def _dense(data: PairData):
    return (data.r[:, 0].copy(), data.rp[:, 0].copy(), la.from_sym6(data.V)[0].copy(),
            la.from_sym6(data.Vp)[0].copy())


class PosePairModel:
    """One pair r' = T r, dense 3x3 algebra (see factors.RotationPairModel)."""

    dim = 3

    def __init__(self, data: PairData):
        self.data = data
        self.r, self.rp, self.V, self.Vp = _dense(data)

    def whitened(self, R, t, jacobian):
        s = R @ self.r
        Sigma = self.Vp + R @ self.V @ R.T
        e = self.rp - s - t
        if not jacobian:
            return whiten_dense(e, Sigma, None, None)
        e_D_xi = np.hstack([skew(s) @ R, -R])
        return whiten_dense(e, Sigma, e_D_xi, commutator_right_dense(R, self.V))

    def evaluate(self, states, jacobian):
        ((R, t),) = states
        z, res_D_T = self.whitened(R, t, jacobian)
        return z, ([res_D_T] if jacobian else None)

    def pair_errors(self, R, t):
        z, _ = self.whitened(R, t, False)
        return np.array([0.5 * float(z @ z)])


class BetweenPairModel:
    """One landmark seen from two poses, dense 3x3 algebra."""

    dim = 3

    def __init__(self, data: PairData):
        self.data = data
        self.ri, self.rj, self.Vi, self.Vj = _dense(data)

    def whitened(self, Ri, ti, Rj, tj, jacobian):
        si, sj = Ri @ self.ri, Rj @ self.rj
        Sigma = Ri @ self.Vi @ Ri.T + Rj @ self.Vj @ Rj.T
        e = (si + ti) - (sj + tj)
        if not jacobian:
            return whiten_dense(e, Sigma, None, None)
        e_D_x = np.hstack([-skew(si) @ Ri, skew(sj) @ Rj, Ri, -Rj])
        Sigma_D_x = np.concatenate([commutator_right_dense(Ri, self.Vi), commutator_right_dense(Rj, self.Vj)])
        z, z_D_x = whiten_dense(e, Sigma, e_D_x, Sigma_D_x)
        return z, z_D_x[:, _BETWEEN_ORDER]

    def evaluate(self, states, jacobian):
        (Ri, ti), (Rj, tj) = states
        z, H = self.whitened(Ri, ti, Rj, tj, jacobian)
        return z, ([H[:, :6], H[:, 6:]] if jacobian else None)

    def pair_errors(self, Ri, ti, Rj, tj):
        z, _ = self.whitened(Ri, ti, Rj, tj, False)
        return np.array([0.5 * float(z @ z)])


class PosePointSetFactor(SetFactorMixin, GuardedFactor):
    r"""N point pairs r'_a = T r_a = R r_a + t on one ``gtsam.Pose3`` key.

    The error is

    .. math:: \frac12 \sum_a w_a\, e_a^T (V_0[r'_a] + R V_0[r_a] R^T)^{-1} e_a,
              \qquad e_a = r'_a - R r_a - t,

    the exact ML cost of the rigid motion with the true points eliminated,
    as a 3N-dimensional whitened residual with exact Jacobians (in GTSAM's
    Pose3 tangent (omega, v)).

    Parameters
    ----------
    key : int
        Key of the ``gtsam.Pose3`` T.
    r, r_prime : array-like, shape (N, 3)
        Points before and after the motion, r' = T r.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Their absolute covariances.
    weights : array-like, shape (N,), optional
        Non-negative per-pair weights.
    compressed : bool, optional
        Return the residual in compressed form: the same error, gradient,
        Gauss-Newton and LM steps and marginals, as 7 rows instead of 3N
        (the Cholesky factor of J^T J and the projected residual, see
        ``factors._guard.compress``), so that GTSAM copies and eliminates a
        7x6 block instead of a 3Nx6 one. The residual vector itself is then
        not the per-pair whitened residuals (use ``pair_errors`` for those).
        Default False.
    """

    def __init__(self, key, r, r_prime, cov, cov_prime, *, weights=None, compressed: bool = False):
        key = check_key(key)
        data = set_inputs(r, r_prime, cov, cov_prime)
        self._init(key, data, check_weights(weights, data.n), compressed=bool(compressed))

    @classmethod
    def _from_data(cls, key: int, data: PairData, weights=None, compressed: bool = False) -> "PosePointSetFactor":
        """From already validated data (no re-validation)."""
        new = cls.__new__(cls)
        new._init(key, data, check_weights(weights, data.n), compressed=compressed)
        return new

    def _init(self, key, data, sqrt_w, compressed: bool = False):
        model = PosePairsModel(data, sqrt_w, compressed)
        super().__init__([key], [6], [pose3_at], model, unit_or_robust_noise(model.dim, None, "PosePointSetFactor"),
                         "PosePointSetFactor")
        self._keys = (key,)

    def pair_errors(self, T) -> np.ndarray:
        """Unweighted per-pair errors at pose ``T`` (gtsam.Pose3), shape (N,)."""
        return self._model.pair_errors(*_as_pose(T))


class PosePointPairFactor(GuardedFactor):
    r"""One point pair r' = T r on a ``gtsam.Pose3`` key; error
    :math:`\frac12 e^T (V_0[r'] + R V_0[r] R^T)^{-1} e`, e = r' - R r - t.

    Parameters
    ----------
    key : int
    r, r_prime : array-like, shape (3,)
    cov, cov_prime : array-like, shape (3, 3)
    loss : gtsam.noiseModel.mEstimator.Base or gtsam.noiseModel.Robust, optional
        Robust kernel on the Mahalanobis distance.
    """

    def __init__(self, key, r, r_prime, cov, cov_prime, *, loss=None):
        self._init(check_key(key), pair_inputs(r, r_prime, cov, cov_prime), loss)

    def _init(self, key, data, loss):
        model = PosePairModel(data)
        super().__init__([key], [6], [pose3_at], model, unit_or_robust_noise(3, loss, "PosePointPairFactor"),
                         "PosePointPairFactor")

    @classmethod
    def _from_data(cls, key: int, data: PairData, loss=None) -> "PosePointPairFactor":
        """From already validated one-pair data (no re-validation)."""
        new = cls.__new__(cls)
        new._init(key, data, loss)
        return new

    def pair_errors(self, T) -> np.ndarray:
        return self._model.pair_errors(*_as_pose(T))


class PointSetBetweenFactor(SetFactorMixin, GuardedFactor):
    r"""N landmarks observed in two frames, on two ``gtsam.Pose3`` keys
    (world-from-frame poses T_i, T_j).

    Landmark a is observed at r_i,a in frame i and at r_j,a in frame j, with
    covariances V0[r_i,a], V0[r_j,a] in those frames. The error is

    .. math:: \frac12 \sum_a w_a\, e_a^T (R_i V_0[r_{i,a}] R_i^T + R_j V_0[r_{j,a}] R_j^T)^{-1} e_a,
              \qquad e_a = T_i r_{i,a} - T_j r_{j,a},

    the ML cost of both observations with the landmark eliminated. It can be
    used beside ``gtsam.BetweenFactorPose3`` (odometry) and
    ``gtsam.PriorFactorPose3`` (gauge) in one graph.

    Parameters
    ----------
    key_i, key_j : int
        Keys of the two ``gtsam.Pose3``.
    r_i, r_j : array-like, shape (N, 3)
        The landmarks in frame i and in frame j.
    cov_i, cov_j : array-like, shape (N, 3, 3) or (3, 3)
        Their absolute covariances, each in its own frame.
    weights : array-like, shape (N,), optional
        Non-negative per-pair weights.
    compressed : bool, optional
        Return the residual in compressed form, 13 rows instead of 3N: the
        same error, gradient, Gauss-Newton and LM steps and marginals (as
        :class:`PosePointSetFactor`'s). Prefer it in a SLAM graph. Default
        False.
    """

    def __init__(self, key_i, key_j, r_i, r_j, cov_i, cov_j, *, weights=None, compressed: bool = False):
        key_i, key_j = check_key(key_i, "key_i"), check_key(key_j, "key_j")
        if key_i == key_j:
            raise ValueError(f"Expected two different keys, got {key_i} twice")
        data = _between_inputs(r_i, r_j, cov_i, cov_j, single=False)
        self._init(key_i, key_j, data, check_weights(weights, data.n), compressed=bool(compressed))

    def _init(self, key_i, key_j, data, sqrt_w, compressed: bool = False):
        model = BetweenPairsModel(data, sqrt_w, compressed)
        super().__init__([key_i, key_j], [6, 6], [pose3_at, pose3_at], model,
                         unit_or_robust_noise(model.dim, None, "PointSetBetweenFactor"), "PointSetBetweenFactor")
        self._keys = (key_i, key_j)

    def pair_errors(self, T_i, T_j) -> np.ndarray:
        """Unweighted per-landmark errors at poses ``T_i``, ``T_j``, shape (N,)."""
        return self._model.pair_errors(*_as_pose(T_i), *_as_pose(T_j))


class PointPairBetweenFactor(GuardedFactor):
    r"""One landmark observed in two frames, on two ``gtsam.Pose3`` keys; error
    :math:`\frac12 e^T (R_i V_0[r_i] R_i^T + R_j V_0[r_j] R_j^T)^{-1} e`,
    e = T_i r_i - T_j r_j.

    Parameters
    ----------
    key_i, key_j : int
    r_i, r_j : array-like, shape (3,)
        The landmark in frame i and in frame j.
    cov_i, cov_j : array-like, shape (3, 3)
    loss : gtsam.noiseModel.mEstimator.Base or gtsam.noiseModel.Robust, optional
        Robust kernel on the Mahalanobis distance.
    """

    def __init__(self, key_i, key_j, r_i, r_j, cov_i, cov_j, *, loss=None):
        key_i, key_j = check_key(key_i, "key_i"), check_key(key_j, "key_j")
        if key_i == key_j:
            raise ValueError(f"Expected two different keys, got {key_i} twice")
        model = BetweenPairModel(_between_inputs(r_i, r_j, cov_i, cov_j, single=True))
        super().__init__([key_i, key_j], [6, 6], [pose3_at, pose3_at], model,
                         unit_or_robust_noise(3, loss, "PointPairBetweenFactor"), "PointPairBetweenFactor")

    def pair_errors(self, T_i, T_j) -> np.ndarray:
        return self._model.pair_errors(*_as_pose(T_i), *_as_pose(T_j))


def _between_inputs(r_i, r_j, cov_i, cov_j, single: bool) -> PairData:
    names = ("r_i", "r_j", "cov_i", "cov_j")
    try:
        if single:
            return pair_inputs(r_i, r_j, cov_i, cov_j, names)
        return set_inputs(r_i, r_j, cov_i, cov_j)
    except ValueError as exc:  # name the arguments as the caller knows them
        msg = str(exc)
        for old, new in zip(("`r`", "`r_prime`", "`cov`", "`cov_prime`"), ("`r_i`", "`r_j`", "`cov_i`", "`cov_j`")):
            msg = msg.replace(old, new)
        raise ValueError(msg.replace("cov[a] + cov_prime[a]", "cov_i[a] + cov_j[a]")) from None
