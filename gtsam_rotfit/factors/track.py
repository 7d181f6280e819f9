r"""One GTSAM factor for many landmarks, each seen from several poses, with
every landmark eliminated: the exact 3-D ML cost of the poses alone.

Symbols (GTSAM conventions; ``docs/derivations.md``, "landmark tracks"):

============  ==============================================================
T_k           camera-to-world Pose3 of key k, T_k = (R_k, t_k); tangent
              (omega, v), T -> T Exp(xi)
p_m, C_m      observation m: landmark l = landmark[m] at p_m in the frame
              of key k = frame[m], covariance C_m = L_m L_m^T (camera frame)
y_m           R_k p_m + t_k, the observation in the world
Lambda_m      (R_k C_m R_k^T)^-1 = R_k C_m^-1 R_k^T, its world information
A_l, X_l      sum_m Lambda_m, and the landmark at its information-weighted
              mean X_l = A_l^-1 sum_m Lambda_m y_m (over l's observations)
u_m           T_k^-1 X_l = R_k^T (X_l - t_k)
z_m           L_m^-1 (u_m - p_m), so |z_m|^2 = (y_m - X_l)^T Lambda_m (y_m - X_l)
============  ==============================================================

The error is :math:`\frac12 \sum_m |z_m|^2` at the X_l above: the minimum
over the landmarks of the 3-D ML cost of a graph with the landmarks as
``Point3`` variables and one factor z_m per observation (variable
projection). The world covariance R_k C_m R_k^T rotates with the pose; in the
camera-frame form z_m the weight is constant and the rotation enters through
u_m and through J_X = L_m^-1 R_k^T, the residual's derivative in X_l.

Per observation, in the tangent of key k (eq. numbers of the derivation):

* J_x = L^-1 [[u]x, -I]               (dz/dxi at fixed X, eq. T1)
* J_X = L^-1 R_k^T                     (dz/dX, eq. T2)
* G   = J_X^T J_x = R_k C^-1 [[u]x, -I] (eq. T3)

Two forms of the rows:

``compressed`` (the default when it has fewer rows): the Gauss-Newton model
of the landmark graph with the landmarks eliminated, i.e. its Schur
complement H = sum_m J_x^T J_x - sum_l G_l^T A_l^-1 G_l (eq. T4), gradient
g = sum_m J_x^T z (eq. T5) and error, as 6K + 1 rows [A; 0], [d; rho] with
A^T A = H, A^T d = g, |d|^2 + rho^2 = |z|^2 (A the
(pivoted Cholesky factor of H, whose gauge, the rigid motion of all poses
and landmarks together, is a null space). Its marginals are the landmark graph's.

full rows: the 3M residuals z_m(x, X(x)) with their exact derivative
J_x + J_X dX/dx, dX_l/dx = -A_l^-1 sum_m (G_m + E_m), E_m = [-R_k [w_m]x, 0],
w_m = C_m^-1 (u_m - p_m), the derivative of the weight (eq. T6). Its
gradient is g; its J^T J exceeds H by a term of the order of the residuals
(Golub and Pereyra's derivative against the Schur complement), so its
marginals are larger by that much.

References
----------
G. Golub, V. Pereyra, "Separable nonlinear least squares: the variable
projection method and its applications", Inverse Problems 19 (2003) R1-R26.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.lapack import dpstrf

from ..core import linalg as la
from ..estimators.cost import SingularCovarianceError
from . import whitening
from ._guard import GuardedFactor, check_key, pose3_at, unit_or_robust_noise
from .track_data import SINGULAR_RTOL as _SINGULAR_RTOL
from .track_data import TrackData, inverse_cholesky_factors, lower_inverse

__all__ = ["PointTrackFactor", "inverse_cholesky_factors"]

# Eigenvalues of H below this fraction of the largest are its gauge (the rigid
# motion of everything: exactly 0, computed as ~eps |sum J_x^T J_x| after
# the subtraction of eq. T4), and their rows are left zero.
_GAUGE_RTOL = 1e-11
# The landmarks' term of eq. (T4) as -F^T F with F (3L x 6K) dense (BLAS,
# 3L (6K)^2 flops) while that costs less than this many flops per pair of
# observations of one landmark (the pairs' 6x6 blocks in numpy: ~108 flops
# each, at ~100x BLAS's cost per flop in small blocks, measured)
_PAIR_COST = 10000
# The compiled pass (whitening.COMPILED: factors/_fastnormal.c track_sums)
# leaves landmarks within this factor of _SINGULAR_RTOL to the numpy terms
# (its A_l rounds differently, by ~eps |A_l|): only they decide, and raise.
_SINGULAR_MARGIN = 4.0


def _skew_rows(u: np.ndarray) -> np.ndarray:
    """[u]x for each row of u (M, 3) -> (M, 3, 3)."""
    S = np.zeros(u.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -u[..., 2], u[..., 1]
    S[..., 1, 0], S[..., 1, 2] = u[..., 2], -u[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -u[..., 1], u[..., 0]
    return S


class TrackModel:
    """The residual model of :class:`PointTrackFactor` (see the module)."""

    def __init__(self, data: TrackData, compressed: bool):
        self.data = data
        self.compressed = compressed
        P = 6 * data.n_keys
        self.dim = P + 1 if compressed else 3 * data.n

    # ---------------------------------------------------------- the terms
    def landmarks(self, Rs: np.ndarray, ts: np.ndarray):
        """(Rf, tf, A, X): the poses per observation, A_l and X_l (eliminated)."""
        d = self.data
        Rf, tf = Rs[d.frame], ts[d.frame]
        y = np.einsum("mij,mj->mi", Rf, d.points) + tf
        Lam = Rf @ d.Ci @ np.swapaxes(Rf, 1, 2)  # world information, eq. (T0)
        A = (d.by_landmark @ Lam.reshape(-1, 9)).reshape(-1, 3, 3)
        b = d.by_landmark @ np.einsum("mij,mj->mi", Lam, y)
        rel = la.relative_min_eigenvalue(la.to_sym6(A))
        if not (rel > _SINGULAR_RTOL).all():
            i = int(np.argmax(~(rel > _SINGULAR_RTOL)))
            raise SingularCovarianceError(
                f"Expected the summed information of every landmark to be positive definite, got a singular one "
                f"for landmark {int(d.labels[i])}"
            )
        X = np.linalg.solve(A, b[..., None])[..., 0]  # information-weighted mean
        return Rf, tf, A, X

    def residuals(self, Rs, ts):
        d = self.data
        Rf, tf, A, X = self.landmarks(Rs, ts)
        u = np.einsum("mji,mj->mi", Rf, X[d.landmark] - tf)  # T_k^-1 X_l
        z = np.einsum("mij,mj->mi", d.Li, u - d.points)
        return Rf, A, u, z

    # ------------------------------------------------------------ the rows
    def compiled_landmarks(self, Rs, ts):
        """X (L, 3), the eliminated landmarks, from the compiled pass (None
        where :meth:`compiled_sums` would give None)."""
        X = np.empty((self.data.n_landmarks, 3))
        return None if self.compiled_sums(Rs, ts, False, X) is None else X

    def compiled_sums(self, Rs, ts, jacobian, X=None):
        """(|z|^2, H, g) of the compressed rows in one compiled pass
        (factors/_fastnormal.c track_sums: the terms of
        :meth:`normal_equations`, summed per landmark); H, g None without
        ``jacobian``. None, for the numpy terms to compute, where the pass is
        not installed or switched off (whitening.COMPILED), or where a
        landmark's summed information is within _SINGULAR_MARGIN of the
        singularity test (the numpy terms decide, and raise, naming it)."""
        if not whitening.COMPILED:
            return None
        d = self.data
        P = 6 * d.n_keys
        H, g = (np.empty((P, P)), np.empty(P)) if jacobian else (np.empty(0), np.empty(0))
        F = np.empty(12 * d.longest if jacobian else 0)
        zz, bad = whitening._fastnormal.track_sums(
            np.ascontiguousarray(Rs, dtype=np.float64), np.ascontiguousarray(ts, dtype=np.float64), d.frame, d.order,
            d.starts, d.points, d.Ci, jacobian, H, g, F, _SINGULAR_MARGIN * _SINGULAR_RTOL,
            np.empty(0) if X is None else X)
        if bad >= 0:
            return None
        return (zz, H, g) if jacobian else (zz, None, None)

    def evaluate(self, states, jacobian):
        Rs = np.array([s[0] for s in states])
        ts = np.array([s[1] for s in states])
        d = self.data
        K, P = d.n_keys, 6 * d.n_keys
        if self.compressed:
            sums = self.compiled_sums(Rs, ts, jacobian)
            if sums is not None:
                zz, H, g = sums
                if not jacobian:
                    r = np.zeros(P + 1)
                    r[P] = np.sqrt(zz)
                    return r, None
                r, rows = self._rows(zz, H, g)
                return r, [rows[:, 6 * k : 6 * k + 6] for k in range(K)]
        Rf, A, u, z = self.residuals(Rs, ts)
        if self.compressed and not jacobian:
            r = np.zeros(P + 1)
            r[P] = np.sqrt(la.dot(z.ravel(), z.ravel()))
            return r, None
        if not jacobian:
            return z.ravel(), None
        Q = np.zeros((d.n, 3, 6))  # du/dxi = [[u]x, -I], eq. (T1)
        Q[:, :, :3] = _skew_rows(u)
        Q[:, :, 3:] = -np.eye(3)
        Jx = d.Li @ Q
        G = Rf @ d.Ci @ Q  # J_X^T J_x, eq. (T3)
        if self.compressed:
            r, rows = self._compressed(z, Q, Jx, G, A)
            return r, [rows[:, 6 * k : 6 * k + 6] for k in range(K)]
        return self._full(Rf, A, u, z, Jx, G)

    def normal_equations(self, z, Q, Jx, G, A):
        """(|z|^2, H, g): the Schur complement of the landmarks, eq. (T4),
        and the gradient, eq. (T5)."""
        d = self.data
        K = d.n_keys
        CQ = d.Ci @ Q
        Hd = (d.by_frame @ (np.swapaxes(Q, 1, 2) @ CQ).reshape(-1, 36)).reshape(K, 6, 6)
        g = (d.by_frame @ (np.swapaxes(Jx, 1, 2) @ z[:, :, None]).reshape(-1, 6)).reshape(-1)
        F = lower_inverse(np.linalg.cholesky(A))[d.landmark] @ G  # L_A^-1 G_m (M, 3, 6)
        a, b = d.pairs()
        if 3 * d.n_landmarks * (6 * K) ** 2 <= _PAIR_COST * a.size:
            # few keys: F as a dense (3L, 6K) matrix, H = -F^T F by BLAS
            Fd = np.zeros((d.n_landmarks, K, 3, 6))
            if d.one_per_frame:
                Fd[d.landmark, d.frame] = F
            else:
                np.add.at(Fd, (d.landmark, d.frame), F)
            Fd = np.swapaxes(Fd, 1, 2).reshape(3 * d.n_landmarks, 6 * K)
            H = -(Fd.T @ Fd)
        else:  # many keys: the 6x6 blocks F_a^T F_b of every pair (a, b) of one landmark, summed per key pair
            blocks = np.einsum("pki,pkj->pij", F[a], F[b])
            cell = d.frame[a] * K + d.frame[b]
            flat = np.bincount((cell[:, None] * 36 + np.arange(36)).ravel(), weights=blocks.reshape(-1),
                               minlength=K * K * 36)
            H = -np.swapaxes(flat.reshape(K, K, 6, 6), 1, 2).reshape(6 * K, 6 * K)
        for k in range(K):  # K diagonal blocks (not a loop over observations)
            H[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] += Hd[k]
        return la.dot(z.ravel(), z.ravel()), 0.5 * (H + H.T), g

    def _compressed(self, z, Q, Jx, G, A):
        return self._rows(*self.normal_equations(z, Q, Jx, G, A))

    @staticmethod
    def _rows(zz, H, g):
        """The 6K + 1 rows of (|z|^2, H, g) (module docstring)."""
        P = H.shape[0]
        rows = np.zeros((P + 1, P))
        r = np.zeros(P + 1)
        # pivoted Cholesky P^T H P = U^T U, stopped where the remaining pivots
        # fall below _GAUGE_RTOL of the largest diagonal (the gauge)
        U, piv, rank, info = dpstrf(H, tol=_GAUGE_RTOL * max(float(np.max(np.diag(H))), 0.0), lower=0)
        if info < 0:  # pragma: no cover - LAPACK argument error
            raise RuntimeError(f"internal error in PointTrackFactor: dpstrf info {info}")
        piv = piv[:P] - 1
        U = np.triu(U[:rank])
        rows[:rank, piv] = U
        d = solve_triangular(U[:, :rank], g[piv[:rank]], trans="T", lower=False, check_finite=False) if rank else r[:0]
        r[:rank] = d
        r[P] = np.sqrt(max(zz - float(d @ d), 0.0))
        return r, rows

    def _full(self, Rf, A, u, z, Jx, G):
        d = self.data
        K, m = d.n_keys, d.n
        w = np.einsum("mij,mj->mi", d.Ci, u - d.points)  # C^-1 (u - p) = L^-T z
        E = np.zeros((m, 3, 6))
        E[:, :, :3] = -Rf @ _skew_rows(w)  # the weight's derivative, eq. (T6)
        N = np.linalg.solve(A[d.landmark], G + E)  # -dX/dx contributions, per observation
        JX = d.Li @ np.swapaxes(Rf, 1, 2)
        out = np.zeros((m * K, 3, 6))
        np.add.at(out, np.arange(m) * K + d.frame, Jx)
        a, b = d.pairs()
        np.add.at(out, a * K + d.frame[b], -(JX[a] @ N[b]))
        out = out.reshape(m, K, 3, 6)
        return z.ravel(), [np.ascontiguousarray(out[:, k]).reshape(3 * m, 6) for k in range(K)]


class PointTrackFactor(GuardedFactor):
    r"""Landmarks seen from several ``gtsam.Pose3`` keys, every landmark
    eliminated: the exact 3-D ML cost of the poses.

    Observation m is landmark ``landmark[m]`` seen from the pose
    ``keys[frame[m]]`` (camera-to-world) at ``points[m]`` in that camera's
    frame, with covariance ``covariances[m]``. The error is

    .. math:: \frac12 \sum_m (y_m - X_l)^T (R_k C_m R_k^T)^{-1} (y_m - X_l),
              \qquad y_m = T_k p_m,

    with each landmark X_l at its information-weighted mean in the world,
    the minimum over X_l: the same error, optimum and pose marginals as a
    graph with the landmarks as ``Point3`` variables and one 3-D factor per
    observation (the :mod:`gtsam_rotfit.factors.track` module gives the
    rows and Jacobians).

    Parameters
    ----------
    keys : sequence of int, length K
        Keys of the poses (distinct; integers or ``gtsam.Symbol``).
    frame : array-like of int, shape (M,)
        Index into ``keys`` of each observation's pose.
    landmark : array-like of int, shape (M,)
        Landmark label of each observation (any non-negative integers).
    points : array-like, shape (M, 3)
        The observations, each in its camera's frame.
    covariances : array-like, shape (M, 3, 3) or (3, 3)
        Their covariances (positive definite), in the camera frame.
    compressed : bool, optional
        6K + 1 rows holding the landmark graph's Gauss-Newton model (Schur
        complement) instead of the 3M residuals with their exact derivative;
        default: compressed when that has fewer rows (6K + 1 < 3M).
    """

    def __init__(self, keys, frame, landmark, points, covariances, *, compressed: bool | None = None,
                 _inverse_factors: bool = False):
        keys = [check_key(k, f"keys[{i}]") for i, k in enumerate(keys)]
        if not keys:
            raise ValueError("Expected at least one key, got 0")
        if len(set(keys)) != len(keys):
            raise ValueError(f"Expected distinct `keys`, got {len(keys) - len(set(keys))} repeated")
        data = TrackData(len(keys), frame, landmark, points, covariances, _inverse_factors)
        if compressed is None:
            compressed = 6 * len(keys) + 1 < 3 * data.n
        model = TrackModel(data, bool(compressed))
        super().__init__(keys, [6] * len(keys), [pose3_at] * len(keys), model,
                         unit_or_robust_noise(model.dim, None, "PointTrackFactor"), "PointTrackFactor")
        self._keys = tuple(keys)

    @classmethod
    def from_inverse_factors(cls, keys, frame, landmark, points, inverse_factors, *, informations=None,
                             compressed: bool | None = None) -> "PointTrackFactor":
        """As the constructor, with ``inverse_factors`` (M, 3, 3) = L_m^-1 of
        covariances already validated by :func:`inverse_cholesky_factors`
        (for back-ends that rebuild factors of the same observations: no
        second validation and factorization), and optionally their
        ``informations`` L_m^-T L_m^-1 (M, 3, 3), else computed."""
        m = np.shape(points)[0]
        Li = np.asarray(inverse_factors, dtype=np.float64)
        if Li.shape != (m, 3, 3):
            raise ValueError(f"Expected `inverse_factors` of shape ({m}, 3, 3), got {Li.shape}")
        if informations is not None and np.shape(informations) != (m, 3, 3):
            raise ValueError(f"Expected `informations` of shape ({m}, 3, 3), got {np.shape(informations)}")
        return cls(keys, frame, landmark, points, (Li, informations), compressed=compressed, _inverse_factors=True)

    @property
    def n(self) -> int:
        """Number of observations M."""
        return self._model.data.n

    @property
    def n_landmarks(self) -> int:
        return self._model.data.n_landmarks

    def landmarks(self, values):
        """The eliminated landmarks at the poses of ``values``: (labels (L,),
        world points X (L, 3)), X_l the information-weighted mean."""
        Rs, ts = self._poses(values)
        X = self._model.compiled_landmarks(Rs, ts) if self._model.compressed else None
        return self._model.data.labels.copy(), (self._model.landmarks(Rs, ts)[3] if X is None else X)

    def with_covariances(self, covariances) -> "PointTrackFactor":
        """The factor of the same keys and observations with other
        ``covariances`` ((M, 3, 3) or (3, 3), validated as by the
        constructor; the observations' grouping is reused)."""
        new = type(self).__new__(type(self))
        old = self._model.data
        data = object.__new__(TrackData)
        data.__dict__.update(old.__dict__)
        data._set_covariances(covariances, False, old.n)
        model = TrackModel(data, self._model.compressed)
        keys = list(self._keys)
        GuardedFactor.__init__(new, keys, [6] * len(keys), [pose3_at] * len(keys), model,
                               unit_or_robust_noise(model.dim, None, "PointTrackFactor"), "PointTrackFactor")
        new._keys = self._keys
        return new

    def observation_errors(self, values) -> np.ndarray:
        """|z_m|^2 / 2 per observation at the poses of ``values``, shape (M,)."""
        Rs, ts = self._poses(values)
        z = self._model.residuals(Rs, ts)[3]
        return 0.5 * np.einsum("mi,mi->m", z, z)

    def _poses(self, values):
        st = [pose3_at(values, k, "PointTrackFactor") for k in self._keys]
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])
