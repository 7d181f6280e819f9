r"""The ML cost of a 3-D similarity r' = s R r + t in a centred, scaled frame,
with its gradient and information, the Similarity3 tangent convention, and
the similarity's input and observability checks (used by
:mod:`gtsam_rotfit.estimators.similarity` and the Similarity3 factors' fit).

The ML cost with the true points eliminated (the similarity form of eq. 18;
Kanatani and Niitsuma's similarity extension of the rotation paper):

.. math:: J(R, s, t) = \frac12 \sum_a e_a^T (V_0[r'_a] + s^2 R V_0[r_a] R^T)^{-1} e_a,
          \qquad e_a = r'_a - s R r_a - t.

Symbols:

==========  ===============================================================
c, c'       centroids of r and r'; L, L' their RMS spreads
x, x'       (r - c) / L and (r' - c') / L', the normalized points
V, V'       V0[r] / L^2 and V0[r'] / L'^2, their covariances
s_n         s L / L', the scale in the normalized frame; sigma = log s_n
t_n         (s R c + t - c') / L', the translation in the normalized frame
y_a         s_n R x_a
U_a         s_n^2 R V_a R^T
Sigma_a     V'_a + U_a, the covariance of e_a = x'_a - y_a - t_n
W_a         Sigma_a^-1; p_a = W_a e_a
m_a         y_a + U_a p_a = s_n R x^_a, with x^_a = x_a + s_n V_a R^T p_a the
            ML estimate of the true point given (R, s, t); m_a = s_n R x_a-bar
            at the true values
==========  ===============================================================

Everything is computed in the normalized frame, where the coordinates are
O(1) whatever the user's origin and units: Earth-centred coordinates
(~6.4e6 m) with mm covariances keep full accuracy (the translation would
otherwise be the difference of two 1e7-sized terms in every residual and the
information matrix would mix entries 1e13 apart). J is invariant under the
normalization.

For given (R, s) the translation is eliminated in closed form,
t_n = (sum W_a)^-1 sum W_a (x'_a - y_a) (dJ/dt = -sum p_a = 0). Gradient of
the reduced J(R, sigma) in the left increment R -> Exp(w) R,
sigma -> sigma + d (by the envelope theorem the partial derivative at t_n;
dJ = p^T de - (1/2) p^T dSigma p):

* w:     de = [y]x w, dSigma = [w]x U - U [w]x  ->  dJ/dw = sum p x (y + U p)
* sigma: de = -y d, dSigma = 2 U d              ->  dJ/dsigma = -sum (p.y + p^T U p)

The information (the KCR bound at the true values; at an estimate its
covariance) of (w, sigma, t_n) is F = sum A_a^T W_a A_a with
A_a = de_a/d(w, sigma, t_n) = [[m_a]x, -m_a, -I].

References
----------
K. Kanatani, H. Niitsuma, "Optimal computation of 3-D similarity:
Gauss-Newton vs. Gauss-Helmert", Computational Statistics & Data Analysis
56(12), 2012.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import linalg as la
from .cost import INFO_RTOL, SingularCovarianceError
from ..core.rotation import skew
from ..core.validation import SINGULAR_RTOL, PairData, check_sides_not_collinear, validate_pairs
from ..core.exceptions import DegenerateGeometryError

__all__ = [
    "Normalized", "Terms", "terms", "gradient", "information", "reduced_information", "covariance_from_information",
    "describe_unobservable", "check_similarity_observable", "validate_similarity_pairs", "COINCIDE_RTOL",
]

# All points of one side "coincide" when their spread about the centroid is
# below this fraction of their largest coordinate: the centring itself
# leaves a round-off of ~eps * log2(N) * max|r| (numpy's pairwise sum), far
# below it, and any usable network is many orders above it.
COINCIDE_RTOL = 1e-10


# ----------------------------------------------------------------- problem
@dataclass(frozen=True)
class Normalized:
    """The pairs in the normalized frame (see the module docstring)."""

    x: np.ndarray  # (3, N)
    xp: np.ndarray  # (3, N)
    V: np.ndarray  # (6, N)
    Vp: np.ndarray  # (6, N)
    c: np.ndarray  # (3,)
    cp: np.ndarray  # (3,)
    L: float
    Lp: float

    @classmethod
    def of(cls, data: PairData) -> "Normalized":
        c = data.r.mean(axis=1)
        cp = data.rp.mean(axis=1)
        x = data.r - c[:, None]
        xp = data.rp - cp[:, None]
        L = math.sqrt(la.dot_sum(x, x) / data.n)
        Lp = math.sqrt(la.dot_sum(xp, xp) / data.n)
        return cls(x / L, xp / Lp, data.V / L**2, data.Vp / Lp**2, c, cp, L, Lp)

    def sigma_of(self, s: float) -> float:
        return math.log(s) + math.log(self.L) - math.log(self.Lp)

    def scale_of(self, sigma: float) -> float:
        return math.exp(sigma + math.log(self.Lp) - math.log(self.L))

    def t_n_of(self, R, s, t) -> np.ndarray:
        return (s * (R @ self.c) + t - self.cp) / self.Lp

    def t_of(self, R, s, t_n) -> np.ndarray:
        return self.Lp * t_n + self.cp - s * (R @ self.c)


@dataclass(frozen=True)
class Terms:
    J: float
    t_n: np.ndarray  # (3,)
    y: np.ndarray  # (3, N)
    U: np.ndarray  # (6, N)
    W: np.ndarray  # (6, N)
    p: np.ndarray  # (3, N)


def terms(P: Normalized, R: np.ndarray, sigma: float, t_n: np.ndarray | None = None) -> Terms:
    """J and its parts at (R, sigma), with t_n eliminated unless given."""
    sn = math.exp(sigma)
    y = sn * (R @ P.x)
    U = (sn * sn) * (la.congruence_matrix(R) @ P.V)
    Sigma = P.Vp + U
    bad = ~(la.relative_min_eigenvalue(Sigma) > SINGULAR_RTOL)
    if bad.any():
        i = int(np.argmax(bad))
        raise SingularCovarianceError(
            f"Expected V0[r'_a] + s^2 R V0[r_a] R^T to be positive definite, got a singular one at index {i} "
            "for the current estimate (both sides of that pair are singular along the same direction)"
        )
    W, _ = la.inv(Sigma)
    d = P.xp - y
    if t_n is None:
        t_n = np.linalg.solve(la.sum_full(W), la.matvec(W, d).sum(axis=1))  # dJ/dt = 0
    e = d - t_n[:, None]
    p = la.matvec(W, e)
    return Terms(0.5 * la.dot_sum(p, e), t_n, y, U, W, p)


def gradient(T: Terms) -> np.ndarray:
    """dJ/d(w, sigma) at the eliminated t_n (module docstring)."""
    Up = la.matvec(T.U, T.p)
    g = np.empty(4)
    g[:3] = la.cross_sum(T.p, T.y + Up)
    g[3] = -(la.dot_sum(T.p, T.y) + la.dot_sum(T.p, Up))
    return g


def information(T: Terms) -> np.ndarray:
    """F = sum A^T W A of (w, sigma, t_n), 7x7, with m_a = y_a + U_a p_a."""
    m = T.y + la.matvec(T.U, T.p)
    n = m.shape[1]
    A = np.zeros((3, 7, n))
    A[:, :3] = -np.einsum("ijk,kn->ijn", _EPS3, m)  # [m]x, with [m]x_ij = -eps_ijk m_k
    A[:, 3] = -m
    A[0, 4], A[1, 5], A[2, 6] = -1.0, -1.0, -1.0
    WA = np.einsum("nij,jqn->iqn", la.from_sym6(T.W), A)
    F = np.einsum("ipn,iqn->pq", A, WA)
    return 0.5 * (F + F.T)


_EPS3 = np.zeros((3, 3, 3))
_EPS3[0, 1, 2] = _EPS3[1, 2, 0] = _EPS3[2, 0, 1] = 1.0
_EPS3[0, 2, 1] = _EPS3[2, 1, 0] = _EPS3[1, 0, 2] = -1.0


def reduced_information(F: np.ndarray) -> np.ndarray:
    """Information of (w, sigma) with t_n eliminated (Schur complement)."""
    return F[:4, :4] - F[:4, 4:] @ np.linalg.solve(F[4:, 4:], F[4:, :4])


# ------------------------------------------------------------ conventions
def similarity3_tangent_map(P: Normalized, R: np.ndarray, s: float) -> np.ndarray:
    """K (7x7) with xi = K (w, sigma, t_n): the GTSAM Similarity3 tangent
    (omega, u, lambda) from the internal parameters.

    t = L' t_n + c' - s R c gives dt = L' dt_n - s R c dsigma + s [R c]x w;
    Similarity3 has omega = R^T w, lambda = dsigma and dt = s R u
    (the convention stated with SimilarityEstimate), so u = [c]x R^T w - c dsigma + (L'/s) R^T dt_n.
    """
    K = np.zeros((7, 7))
    K[:3, :3] = R.T
    K[3:6, :3] = skew(P.c) @ R.T
    K[3:6, 3] = -P.c
    K[3:6, 4:] = (P.Lp / s) * R.T
    K[6, 3] = 1.0
    return K


def covariance_from_information(P, R, s, F):
    """(C or None, w, U): the Similarity3-tangent covariance from the
    internal information F (None when F is numerically singular, judged in
    the normalized frame where it is well scaled)."""
    w, U = np.linalg.eigh(F)
    if not (w[0] > INFO_RTOL * w[-1]):
        return None, w, U
    K = similarity3_tangent_map(P, R, s)
    C = K @ ((U / w) @ U.T) @ K.T
    return 0.5 * (C + C.T), w, U


def describe_unobservable(P, R, U0) -> str:
    """Words for the unobservable direction U0 of F (7,)."""
    names = ("rotation", "scale", "translation")
    k = int(np.argmax([np.linalg.norm(U0[:3]), abs(U0[3]), np.linalg.norm(U0[4:])]))
    if k == 0:
        return f"the rotation about the axis {np.array2string(R.T @ (U0[:3] / np.linalg.norm(U0[:3])), precision=6)} (body frame)"
    return f"the {names[k]}"


# ------------------------------------------------------------- geometry
def check_similarity_observable(data: PairData) -> None:
    """Raise DegenerateGeometryError when a side's points coincide (scale
    and rotation unobservable) or lie on one line (any line: the rotation
    about it is unobservable)."""
    centred = []
    for P, name in ((data.r, "`r`"), (data.rp, "`r_prime`")):
        D = P - P.mean(axis=1, keepdims=True)
        size = float(np.abs(P).max())
        if not float(np.abs(D).max()) > COINCIDE_RTOL * size:
            raise DegenerateGeometryError(
                f"All points of {name} coincide: the scale and the rotation are unobservable. "
                "Use points spread in at least two directions.",
                axis=None,
            )
        centred.append(D)
    check_sides_not_collinear(*centred, centred=True)


def validate_similarity_pairs(r, r_prime, cov, cov_prime) -> PairData:
    """:func:`~gtsam_rotfit.core.validation.validate_pairs` plus the similarity's
    observability check (:func:`check_similarity_observable`)."""
    data = validate_pairs(r, r_prime, cov, cov_prime, check_geometry=False)
    check_similarity_observable(data)
    return data
