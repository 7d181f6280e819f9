"""GTSAM factors on ``Similarity3`` keys for point pairs with inhomogeneous
anisotropic noise: a similarity r' = S r on one key, and landmarks seen in
two frames of a scale-drifting map (monocular SLAM, map merging). The fit
on them, :func:`~gtsam_rotfit.fit_similarity`, is in :mod:`.fit_similarity`.

Symbols (GTSAM conventions, see :mod:`gtsam_rotfit.core.results`):

==========  ===============================================================
S           a Similarity3 (R, t_g, s): S r = s (R r + t_g); tangent
            xi = (omega, u, lambda), S -> S Exp(xi), i.e. to first order
            S r -> S r + s R (omega x r) + s R u + lambda s R r
y_a         s R r_a
U_a         s^2 R V0[r_a] R^T
e_a         r'_a - S r_a                                   (one key)
            S_i r_i,a - S_j r_j,a                          (two keys)
Sigma_a     V0[r'_a] + U_a                                 (one key)
            U_i,a + U_j,a                                  (two keys)
z_a         L_a^-1 e_a with Sigma_a = L_a L_a^T; the error is |z_a|^2 / 2
==========  ===============================================================

Jacobians (one key; the two-key factor has -(these) for S_i and these for S_j
with r_j, y_j, U_j):

* de/domega = [y]x R, de/du = -s R, de/dlambda = -y
* dSigma/domega_j = sum_k ([E_k]x U - U [E_k]x) R_kj (as for Rot3),
  dSigma/dlambda = 2 U; u does not move Sigma

and dz from :func:`gtsam_rotfit.factors.whitening.whiten`, with the derivative of
the weight L_a^-1 (so that the Gauss-Newton fixed point is the exact ML
estimate).
"""

from __future__ import annotations

import gtsam
import numpy as np

from ..core import linalg as la
from ._guard import (
    GuardedFactor,
    SetFactorMixin,
    _fetch,
    check_key,
    check_weights,
    flatten,
    key_name,
    pair_inputs,
    set_inputs,
    unit_or_robust_noise,
)
from ..core.validation import PairData, as_rotation_matrix
from .whitening import commutator_right, whiten
from .pose import _between_inputs
from ..core.results import SimilarityEstimate

__all__ = [
    "SimilarityPointSetFactor",
    "SimilarityPointPairFactor",
    "SimilarityPointSetBetweenFactor",
    "SimilarityPointPairBetweenFactor",
]


def similarity3_at(values, key: int, owner: str):
    """(R, t_g, s) of the gtsam.Similarity3 at ``key``."""
    S = _fetch(values, key, "Similarity3", "atSimilarity3", owner)
    R = S.rotation().matrix()
    tg = np.asarray(S.translation(), dtype=float)
    s = float(S.scale())
    if not (np.isfinite(R).all() and np.isfinite(tg).all() and np.isfinite(s) and s > 0):
        raise ValueError(
            f"Expected a finite Similarity3 with a positive scale at key {key_name(key)} for {owner}, "
            f"got R={R.tolist()}, t={tg.tolist()}, s={s!r}"
        )
    return R, tg, s


def _as_similarity(S):
    """(R, t_g, s) of a gtsam.Similarity3, a SimilarityEstimate or a 4x4 [[s R, t], [0, 1]]."""
    if isinstance(S, gtsam.Similarity3):
        return S.rotation().matrix(), np.asarray(S.translation(), dtype=float), float(S.scale())
    if isinstance(S, SimilarityEstimate):
        return np.array(S.R), np.array(S.t) / S.s, S.s
    a = np.asarray(S, dtype=float)
    if a.shape != (4, 4):
        raise ValueError(f"Expected a gtsam.Similarity3 or a 4x4 matrix [[s R, t], [0, 1]], got shape {a.shape}")
    s = float(np.cbrt(np.linalg.det(a[:3, :3])))
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"Expected a similarity with a positive scale, got det(s R) = {np.linalg.det(a[:3, :3]):.6g}")
    return as_rotation_matrix(a[:3, :3] / s), a[:3, 3] / s, s


def _de_D_x(y, R, s, sign):
    """de/d(omega, lambda, u) of e = sign * S r for one key (7, 3, N);
    the coordinates that move Sigma (omega, lambda) first."""
    n = y.shape[1]
    out = np.empty((7, 3, n))
    for k in range(3):
        out[k] = -sign * la.cross(y, R[:, k : k + 1])  # [y]x R for e = r' - S r
        out[4 + k] = sign * s * R[:, k : k + 1]  # -s R
    out[3] = sign * y  # -y
    return out


def _Sigma_D_x(U, R):
    """dSigma/d(omega, lambda) (4, 6, N)."""
    return np.concatenate([commutator_right(U, R), 2.0 * U[None]])


_SET_ORDER = np.r_[0:3, 4:7, 3]  # (omega, lambda, u) -> (omega, u, lambda)
# (omega_i, lambda_i, omega_j, lambda_j, u_i, u_j) -> (omega_i, u_i, lambda_i, omega_j, u_j, lambda_j)
_BETWEEN_ORDER = np.r_[0:3, 8:11, 3, 4:7, 11:14, 7]


class SimilarityPairsModel:
    """N pairs r'_a = S r_a on one Similarity3."""

    def __init__(self, data: PairData, sqrt_w):
        self.data = data
        self.sqrt_w = sqrt_w
        self.dim = 3 * data.n

    def whitened(self, R, tg, s, jacobian):
        d = self.data
        y = s * la.apply(R, d.r)
        U = (s * s) * la.apply(la.congruence_matrix(R), d.V)
        Sigma = d.Vp + U
        e = d.rp - y - (s * tg)[:, None]
        if not jacobian:
            return whiten(e, Sigma, None, None)
        z, z_D_x = whiten(e, Sigma, _de_D_x(y, R, s, -1.0), _Sigma_D_x(U, R))
        return z, z_D_x[_SET_ORDER]

    def evaluate(self, states, jacobian):
        ((R, tg, s),) = states
        z, z_D_xi = self.whitened(R, tg, s, jacobian)
        zv, res_D_S = flatten(z, z_D_xi, self.sqrt_w)
        return zv, ([res_D_S] if jacobian else None)

    def pair_errors(self, R, tg, s):
        z, _ = self.whitened(R, tg, s, False)
        return 0.5 * np.einsum("in,in->n", z, z)


class SimilarityBetweenModel:
    """N landmarks seen in two frames: S_i r_i,a = S_j r_j,a."""

    def __init__(self, data: PairData, sqrt_w):
        # data.r, data.V: observations in frame i; data.rp, data.Vp: frame j
        self.data = data
        self.sqrt_w = sqrt_w
        self.dim = 3 * data.n

    def whitened(self, Ri, tgi, si, Rj, tgj, sj, jacobian):
        d = self.data
        yi, yj = si * la.apply(Ri, d.r), sj * la.apply(Rj, d.rp)
        Ui = (si * si) * la.apply(la.congruence_matrix(Ri), d.V)
        Uj = (sj * sj) * la.apply(la.congruence_matrix(Rj), d.Vp)
        e = (yi + (si * tgi)[:, None]) - (yj + (sj * tgj)[:, None])
        if not jacobian:
            return whiten(e, Ui + Uj, None, None)
        ei, ej = _de_D_x(yi, Ri, si, 1.0), _de_D_x(yj, Rj, sj, -1.0)
        e_D_x = np.concatenate([ei[:4], ej[:4], ei[4:], ej[4:]])
        Sigma_D_x = np.concatenate([_Sigma_D_x(Ui, Ri), _Sigma_D_x(Uj, Rj)])
        z, z_D_x = whiten(e, Ui + Uj, e_D_x, Sigma_D_x)
        return z, z_D_x[_BETWEEN_ORDER]

    def evaluate(self, states, jacobian):
        (Ri, tgi, si), (Rj, tgj, sj) = states
        z, z_D_x = self.whitened(Ri, tgi, si, Rj, tgj, sj, jacobian)
        zv, H = flatten(z, z_D_x, self.sqrt_w)
        return zv, ([H[:, :7], H[:, 7:]] if jacobian else None)

    def pair_errors(self, Ri, tgi, si, Rj, tgj, sj):
        z, _ = self.whitened(Ri, tgi, si, Rj, tgj, sj, False)
        return 0.5 * np.einsum("in,in->n", z, z)


class SimilarityPointSetFactor(SetFactorMixin, GuardedFactor):
    r"""N point pairs r'_a = S r_a = s (R r_a + t_g) on one ``gtsam.Similarity3`` key.

    The error is

    .. math:: \frac12 \sum_a w_a\, e_a^T (V_0[r'_a] + s^2 R V_0[r_a] R^T)^{-1} e_a,
              \qquad e_a = r'_a - S r_a,

    the exact ML cost of the similarity with the true points eliminated, as a
    3N-dimensional whitened residual with exact Jacobians in GTSAM's
    Similarity3 tangent (omega, u, lambda). Usable beside
    ``gtsam.PriorFactorSimilarity3`` and ``gtsam.BetweenFactorSimilarity3``.

    Parameters
    ----------
    key : int
        Key of the ``gtsam.Similarity3`` S.
    r, r_prime : array-like, shape (N, 3)
        Points before and after the similarity, r' = S r.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Their absolute covariances.
    weights : array-like, shape (N,), optional
        Non-negative per-pair weights.
    """

    def __init__(self, key, r, r_prime, cov, cov_prime, *, weights=None):
        key = check_key(key)
        data = set_inputs(r, r_prime, cov, cov_prime)
        self._init(key, data, check_weights(weights, data.n))

    @classmethod
    def _from_data(cls, key: int, data: PairData, weights=None) -> "SimilarityPointSetFactor":
        """From already validated data (no re-validation)."""
        new = cls.__new__(cls)
        new._init(key, data, check_weights(weights, data.n))
        return new

    def _init(self, key, data, sqrt_w):
        model = SimilarityPairsModel(data, sqrt_w)
        super().__init__([key], [7], [similarity3_at], model,
                         unit_or_robust_noise(model.dim, None, "SimilarityPointSetFactor"), "SimilarityPointSetFactor")
        self._keys = (key,)

    def pair_errors(self, S) -> np.ndarray:
        """Unweighted per-pair errors at ``S`` (gtsam.Similarity3 or 4x4), shape (N,)."""
        return self._model.pair_errors(*_as_similarity(S))


class SimilarityPointPairFactor(GuardedFactor):
    r"""One point pair r' = S r on a ``gtsam.Similarity3`` key; error
    :math:`\frac12 e^T (V_0[r'] + s^2 R V_0[r] R^T)^{-1} e`, e = r' - S r.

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
        model = SimilarityPairsModel(data, None)
        super().__init__([key], [7], [similarity3_at], model, unit_or_robust_noise(3, loss, "SimilarityPointPairFactor"),
                         "SimilarityPointPairFactor")

    @classmethod
    def _from_data(cls, key: int, data: PairData, loss=None) -> "SimilarityPointPairFactor":
        """From already validated one-pair data (no re-validation)."""
        new = cls.__new__(cls)
        new._init(key, data, loss)
        return new

    def pair_errors(self, S) -> np.ndarray:
        return self._model.pair_errors(*_as_similarity(S))


def _distinct(key_i, key_j):
    key_i, key_j = check_key(key_i, "key_i"), check_key(key_j, "key_j")
    if key_i == key_j:
        raise ValueError(f"Expected two different keys, got {key_i} twice")
    return key_i, key_j


class SimilarityPointSetBetweenFactor(SetFactorMixin, GuardedFactor):
    r"""N landmarks observed in two frames of a scale-drifting map, on two
    ``gtsam.Similarity3`` keys (world-from-frame S_i, S_j).

    Landmark a is observed at r_i,a in frame i and at r_j,a in frame j (each
    in its frame's own, drifting, scale), with covariances V0[r_i,a],
    V0[r_j,a] in those frames. The error is

    .. math:: \frac12 \sum_a w_a\, e_a^T (s_i^2 R_i V_0[r_{i,a}] R_i^T + s_j^2 R_j V_0[r_{j,a}] R_j^T)^{-1} e_a,
              \qquad e_a = S_i r_{i,a} - S_j r_{j,a},

    the ML cost of both observations with the landmark eliminated; beside
    ``gtsam.BetweenFactorSimilarity3`` (relative Sim(3) constraints) and
    ``gtsam.PriorFactorSimilarity3`` (gauge) in one graph. For a landmark seen
    in k > 2 frames, factors between consecutive observations are the usual
    approximation (see :class:`~gtsam_rotfit.PointSetBetweenFactor`).

    Parameters
    ----------
    key_i, key_j : int
        Keys of the two ``gtsam.Similarity3``.
    r_i, r_j : array-like, shape (N, 3)
        The landmarks in frame i and in frame j.
    cov_i, cov_j : array-like, shape (N, 3, 3) or (3, 3)
        Their absolute covariances, each in its own frame.
    weights : array-like, shape (N,), optional
        Non-negative per-pair weights.
    """

    def __init__(self, key_i, key_j, r_i, r_j, cov_i, cov_j, *, weights=None):
        key_i, key_j = _distinct(key_i, key_j)
        data = _between_inputs(r_i, r_j, cov_i, cov_j, single=False)
        self._init(key_i, key_j, data, check_weights(weights, data.n))

    def _init(self, key_i, key_j, data, sqrt_w):
        model = SimilarityBetweenModel(data, sqrt_w)
        super().__init__([key_i, key_j], [7, 7], [similarity3_at, similarity3_at], model,
                         unit_or_robust_noise(model.dim, None, "SimilarityPointSetBetweenFactor"),
                         "SimilarityPointSetBetweenFactor")
        self._keys = (key_i, key_j)

    def pair_errors(self, S_i, S_j) -> np.ndarray:
        """Unweighted per-landmark errors at ``S_i``, ``S_j``, shape (N,)."""
        return self._model.pair_errors(*_as_similarity(S_i), *_as_similarity(S_j))


class SimilarityPointPairBetweenFactor(GuardedFactor):
    r"""One landmark observed in two frames, on two ``gtsam.Similarity3`` keys; error
    :math:`\frac12 e^T (s_i^2 R_i V_0[r_i] R_i^T + s_j^2 R_j V_0[r_j] R_j^T)^{-1} e`,
    e = S_i r_i - S_j r_j.

    Parameters
    ----------
    key_i, key_j : int
    r_i, r_j : array-like, shape (3,)
    cov_i, cov_j : array-like, shape (3, 3)
    loss : gtsam.noiseModel.mEstimator.Base or gtsam.noiseModel.Robust, optional
    """

    def __init__(self, key_i, key_j, r_i, r_j, cov_i, cov_j, *, loss=None):
        key_i, key_j = _distinct(key_i, key_j)
        model = SimilarityBetweenModel(_between_inputs(r_i, r_j, cov_i, cov_j, single=True), None)
        super().__init__([key_i, key_j], [7, 7], [similarity3_at, similarity3_at], model,
                         unit_or_robust_noise(3, loss, "SimilarityPointPairBetweenFactor"),
                         "SimilarityPointPairBetweenFactor")

    def pair_errors(self, S_i, S_j) -> np.ndarray:
        return self._model.pair_errors(*_as_similarity(S_i), *_as_similarity(S_j))
