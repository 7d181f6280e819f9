"""GTSAM factors on a ``Rot3`` key for point pairs r' = R r with
inhomogeneous anisotropic noise.

Symbols (``docs/derivations.md``, section 1; the rotation form of eq. 13-14):

==========  ===============================================================
s_a         R r_a
e_a         r'_a - R r_a, the residual (eq. 13 up to the factor A, which
            cancels in the Mahalanobis distance; this form is also valid
            at 180 degrees where eq. 13 degenerates)
U_a         R V0[r_a] R^T
Sigma_a     V0[r'_a] + U_a, the covariance of e_a (eq. 14 without A)
z_a         L_a^-1 e_a with Sigma_a = L_a L_a^T, the whitened residual
J_a         (1/2) |z_a|^2, the pair's term of J (eq. 18)
==========  ===============================================================

GTSAM's Rot3 tangent is the right (body-frame) increment, R -> R Exp(d).
With w = R d the world-frame increment,

* de_a/dd = [s_a]x R                       (de = s_a x (R d))
* dSigma_a/dd_j = sum_k ([E_k]x U_a - U_a [E_k]x) R_kj

and dz_a follows from :func:`gtsam_rotfit.factors.whitening.whiten`, including the
derivative of the weight L_a^-1 (dropping it moves the fixed point away from
the ML estimate).
"""

from __future__ import annotations

import numpy as np

from ..core import linalg as la
from ._guard import (
    GuardedFactor, SetFactorMixin, check_key, check_weights, pair_inputs, rot3_at, set_inputs, set_rows,
    unit_or_robust_noise,
)
from ..core.validation import PairData
from ..core.rotation import skew
from .whitening import (
    commutator_right, commutator_right_dense, compiled_normal_sums, cross_columns_matrix, rotated_residuals, whiten,
    whiten_dense,
)

__all__ = ["PointPairFactor", "PointSetFactor"]


class RotationPairsModel:
    """Residual model of N pairs on one rotation (shared by both factors)."""

    def __init__(self, data: PairData, sqrt_w: np.ndarray | None, compressed: bool = False):
        self.data = data
        self.sqrt_w = sqrt_w
        self.compressed = compressed
        self.dim = 4 if compressed else 3 * data.n
        self._arena = la.Arena()  # the compressed blocks' scratch, reused by every evaluation

    def whitened(self, R: np.ndarray, jacobian: bool, sl: slice = slice(None), offset: int = 0, arena=la.FRESH):
        """z (3, B) and dz/d (3, 3, B) of the pairs ``sl`` (all by default);
        from ``arena`` (valid until its next block) when given."""
        r, s, U, Sigma, e = rotated_residuals(self.data, R, sl, arena)  # eq. (13)-(14), rotation form
        if not jacobian:
            return whiten(e, Sigma, None, None, offset, arena)
        B = r.shape[1]
        e_D_d = la.apply(cross_columns_matrix(R), r, arena.take(9, B)).reshape(3, 3, B)  # [s]x R = R [r]x
        Sigma_D_d = commutator_right(U, R, arena)
        return whiten(e, Sigma, e_D_d, Sigma_D_d, offset, arena)

    def evaluate(self, states, jacobian: bool):
        (R,) = states
        zv, res_D_R = set_rows(self, lambda jac, sl, o, arena: self.whitened(R, jac, sl, o, arena), 3, jacobian,
                               lambda: compiled_normal_sums(self.data, R, None, self.sqrt_w, jacobian))
        return zv, ([res_D_R] if jacobian else None)

    def pair_errors(self, R) -> np.ndarray:
        z, _ = self.whitened(R, False)
        return 0.5 * np.einsum("in,in->n", z, z)


class RotationPairModel:
    """One pair on one rotation, with dense 3x3 algebra (a per-pair Python
    callback pays per numpy call, so fewer, larger calls are faster)."""

    dim = 3

    def __init__(self, data: PairData):
        self.data = data
        self.r, self.rp = data.r[:, 0].copy(), data.rp[:, 0].copy()
        self.V, self.Vp = la.from_sym6(data.V)[0].copy(), la.from_sym6(data.Vp)[0].copy()

    def whitened(self, R, jacobian):
        s = R @ self.r
        Sigma = self.Vp + R @ self.V @ R.T  # eq. (14), rotation form
        e = self.rp - s  # eq. (13), rotation form
        if not jacobian:
            return whiten_dense(e, Sigma, None, None)
        return whiten_dense(e, Sigma, skew(s) @ R, commutator_right_dense(R, self.V))

    def evaluate(self, states, jacobian: bool):
        (R,) = states
        z, res_D_R = self.whitened(R, jacobian)
        return z, ([res_D_R] if jacobian else None)

    def pair_errors(self, R) -> np.ndarray:
        z, _ = self.whitened(R, False)
        return np.array([0.5 * float(z @ z)])


def _rotation_matrix(R) -> np.ndarray:
    from ..core.validation import as_rotation_matrix

    return as_rotation_matrix(R)


class PointSetFactor(SetFactorMixin, GuardedFactor):
    r"""N point pairs r'_a = R r_a on one ``gtsam.Rot3`` key, in one factor.

    The error is the ML cost (eq. 18 in its rotation form)

    .. math:: J(R) = \frac12 \sum_a w_a\, e_a^T (V_0[r'_a] + R V_0[r_a] R^T)^{-1} e_a,
              \qquad e_a = r'_a - R r_a,

    as a whitened residual of dimension 3N with exact Jacobians; it equals the
    sum of the errors of N :class:`PointPairFactor` (w_a = 1 by default).

    Parameters
    ----------
    key : int
        Key of the ``gtsam.Rot3`` (e.g. ``gtsam.symbol('R', 0)``).
    r, r_prime : array-like, shape (N, 3)
        Points before and after the rotation, N >= 1.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Absolute covariances of r and r' (one side of a pair may be zero).
    weights : array-like, shape (N,), optional
        Non-negative per-pair weights w_a (used by graduated non-convexity).
    compressed : bool, optional
        Return the residual in compressed form: the same error, gradient,
        Gauss-Newton and LM steps and marginals, as 4 rows instead of 3N
        (the Cholesky factor of J^T J and the projected residual, see
        ``factors._guard.compress``), so that GTSAM copies and eliminates a
        4x3 block instead of a 3Nx3 one. The residual vector itself is then
        not the per-pair whitened residuals (use ``pair_errors`` for those).
        Default False.

    Raises
    ------
    ValueError
        On bad input, as :func:`gtsam_rotfit.fns` (shapes, finiteness,
        symmetric PSD covariances, V0 + V0' of every pair positive definite).
    TypeError
        If ``key`` is not an integer.

    Notes
    -----
    A robust kernel on the whole 3N-dimensional residual would down-weight all
    pairs together, not the bad ones; for outliers use :func:`gtsam_rotfit.fit_rotation` with
    ``robust="gnc-tls"`` or per-pair factors with a robust ``loss``.
    """

    def __init__(self, key, r, r_prime, cov, cov_prime, *, weights=None, compressed: bool = False):
        key = check_key(key)
        data = set_inputs(r, r_prime, cov, cov_prime)
        self._init(key, data, check_weights(weights, data.n), compressed=bool(compressed))

    @classmethod
    def _from_data(cls, key: int, data: PairData, weights=None, compressed: bool = False) -> "PointSetFactor":
        """From already validated data (no re-validation)."""
        new = cls.__new__(cls)
        new._init(key, data, check_weights(weights, data.n), compressed=compressed)
        return new

    def _init(self, key, data, sqrt_w, compressed: bool = False):
        model = RotationPairsModel(data, sqrt_w, compressed)
        super().__init__([key], [3], [rot3_at], model, unit_or_robust_noise(model.dim, None, "PointSetFactor"),
                         "PointSetFactor")
        self._keys = (key,)

    def pair_errors(self, R) -> np.ndarray:
        """Unweighted per-pair errors J_a = |z_a|^2 / 2 at rotation ``R``
        (gtsam.Rot3 or 3x3), shape (N,)."""
        return self._model.pair_errors(_rotation_matrix(R))


class PointPairFactor(GuardedFactor):
    r"""One point pair r' = R r on a ``gtsam.Rot3`` key.

    Its ``error(values)`` is the pair's term of J (eq. 18),
    :math:`\frac12 e^T (V_0[r'] + R V_0[r] R^T)^{-1} e`, e = r' - R r, from a
    3-dimensional whitened residual with exact Jacobian.

    Parameters
    ----------
    key : int
        Key of the ``gtsam.Rot3``.
    r, r_prime : array-like, shape (3,)
        The point before and after the rotation.
    cov, cov_prime : array-like, shape (3, 3)
        Their absolute covariances (one may be zero).
    loss : gtsam.noiseModel.mEstimator.Base or gtsam.noiseModel.Robust, optional
        A robust kernel on the Mahalanobis distance |z|, e.g.
        ``gtsam.noiseModel.mEstimator.Cauchy.Create(3.0)``.
    """

    def __init__(self, key, r, r_prime, cov, cov_prime, *, loss=None):
        self._init(check_key(key), pair_inputs(r, r_prime, cov, cov_prime), loss)

    def _init(self, key, data, loss):
        model = RotationPairModel(data)
        super().__init__([key], [3], [rot3_at], model, unit_or_robust_noise(3, loss, "PointPairFactor"),
                         "PointPairFactor")

    @classmethod
    def _from_data(cls, key: int, data: PairData, loss=None) -> "PointPairFactor":
        """From already validated one-pair data (no re-validation)."""
        new = cls.__new__(cls)
        new._init(key, data, loss)
        return new

    def pair_errors(self, R) -> np.ndarray:
        """The unweighted error J_a at rotation ``R``, shape (1,)."""
        return self._model.pair_errors(_rotation_matrix(R))
