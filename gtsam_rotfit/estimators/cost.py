"""The ML cost J(R) in its rotation form, with its gradient and information.

Symbols (``docs/derivations.md``, section 1: this is the paper's cost, eq. 13-18):

==========  ===============================================================
s_a         R r_a
U_a         R V0[r_a] R^T
Sigma_a     V0[r'_a] + U_a, the covariance of e_a
e_a         r'_a - R r_a
W_a         Sigma_a^-1
p_a         W_a e_a
J           (1/2) sum_a e_a^T W_a e_a  (eq. 7 with the nuisance points
            eliminated; equal to eq. 18 for every q0 != 0)
==========  ===============================================================

This form is valid at every rotation angle, including 180 degrees where the
quaternion form of eq. (13) degenerates (q0 = 0); see ``docs/derivations.md``,
sections 1 and 3. All perturbations here are
left (world-frame): R -> Exp(w) R. GTSAM's right tangent is delta = R^T w.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import linalg as la
from ..core.validation import SINGULAR_RTOL, PairData


@dataclass(frozen=True)
class CostTerms:
    J: float
    s: np.ndarray  # (3, N)
    U: np.ndarray  # (6, N)
    W: np.ndarray  # (6, N)
    e: np.ndarray  # (3, N)
    p: np.ndarray  # (3, N)


class SingularCovarianceError(ValueError):
    """V0' + R V0 R^T is singular for some pair at this rotation."""


def cost_terms(data: PairData, R: np.ndarray) -> CostTerms:
    s = R @ data.r
    U = la.congruence_matrix(R) @ data.V
    Sigma = data.Vp + U
    W, _ = la.inv(Sigma)
    bad = ~(la.relative_min_eigenvalue(Sigma) > SINGULAR_RTOL)
    if bad.any():
        i = int(np.argmax(bad))
        raise SingularCovarianceError(
            f"Expected V0[r'_a] + R V0[r_a] R^T to be positive definite, got a singular one at index {i} "
            "for the current rotation (both sides of that pair are singular along the same direction)"
        )
    e = data.rp - s
    p = la.matvec(W, e)
    J = 0.5 * la.dot_sum(p, e)
    return CostTerms(J, s, U, W, e, p)


def cost(data: PairData, R: np.ndarray) -> float:
    return cost_terms(data, R).J


def gradient_left(t: CostTerms) -> np.ndarray:
    """dJ/dw for R -> Exp(w) R: sum_a p_a x (s_a + U_a p_a).

    Derivation: de = [s]x w; dSigma = [w]x U - U [w]x; dJ = p^T de - (1/2) p^T dSigma p
    = w . (p x s) - w . ((U p) x p).
    """
    return la.cross_sum(t.p, t.s + la.matvec(t.U, t.p))


def information_left(t: CostTerms, m: np.ndarray) -> np.ndarray:
    """sum_a [m_a]x^T W_a [m_a]x, the Fisher information of w (3x3)."""
    return la.skew_congruence_sum(m, t.W)


# The information matrix is numerically singular when its eigenvalue ratio is
# below this: its smallest eigenvalue is then at the round-off level ~eps
# times the largest, and neither the rotation about that axis nor a
# covariance can be computed.
INFO_RTOL = 1e-14


def right_covariance(F: np.ndarray, R: np.ndarray):
    """Covariance R^T F^-1 R in the Rot3 right tangent from the left-tangent
    information F. Returns (C or None, w, U) with (w, U) = eigh(F); C is None
    when F is numerically singular (eigenvalue ratio <= INFO_RTOL), and the
    unobservable body-frame axis is then R^T U[:, 0]."""
    w, U = np.linalg.eigh(F)
    if not (w[0] > INFO_RTOL * w[-1]):
        return None, w, U
    C = R.T @ ((U / w) @ U.T) @ R
    return 0.5 * (C + C.T), w, U


def fisher_left(data: PairData, t: CostTerms) -> np.ndarray:
    """The information of eq. (50) in the left tangent, evaluated with
    m_a = (r'_a + R r_a) / 2: the lower-right block of M (eq. 19) in the
    frame where q = (1, 0, 0, 0), times 1/4 (delta q_l = w / 2)."""
    return information_left(t, 0.5 * (data.rp + t.s))
