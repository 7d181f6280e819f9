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


def cost_terms(data: PairData, R: np.ndarray, offset: int = 0) -> CostTerms:
    """J and its per-pair terms at R (``offset``: the index of the first pair
    among all pairs, for the message when ``data`` is a block of them)."""
    s = la.apply(R, data.r)
    U = la.apply(la.congruence_matrix(R), data.V)
    Sigma = data.Vp + U
    W, rel = la.inv_checked(Sigma)  # the weights and the singularity test from one factorization
    bad = ~(rel > SINGULAR_RTOL)
    if bad.any():
        i = int(np.argmax(bad)) + offset
        raise SingularCovarianceError(
            f"Expected V0[r'_a] + R V0[r_a] R^T to be positive definite, got a singular one at index {i} "
            "for the current rotation (both sides of that pair are singular along the same direction)"
        )
    e = data.rp - s
    p = la.matvec(W, e)
    J = 0.5 * la.dot_sum(p, e)
    return CostTerms(J, s, U, W, e, p)


# Pairs per block of :func:`cost_summary` and :func:`cost`: the block's ~30
# temporary rows stay in the CPU caches, and no (k, N) array is allocated
# (at N = 1e5 the fresh pages of cost_terms' arrays, ~20 MB, cost more than
# its arithmetic).
_BLOCK = 8192


def _blocks_of(data: PairData):
    """(offset, the pairs of one block as PairData views) over la.blocks."""
    for sl in la.blocks(data.n, _BLOCK):
        yield sl.start, data.pairs(sl)


@dataclass(frozen=True)
class CostSummary:
    """J, its left gradient (:func:`gradient_left`) and the Fisher
    information in the left tangent (:func:`fisher_left`) at one rotation."""

    J: float
    gradient: np.ndarray  # (3,)
    fisher: np.ndarray  # (3, 3)


def cost_summary(data: PairData, R: np.ndarray) -> CostSummary:
    """:func:`cost_terms`' J, :func:`gradient_left` and :func:`fisher_left` at
    R, summed over blocks of pairs, each block in one preallocated buffer
    (no (k, N) array; the same sums as those functions, to round-off)."""
    J, g, F = 0.0, np.zeros(3), np.zeros((3, 3))
    parts = la.blocks(data.n, _BLOCK)
    buf = np.empty((36, parts[0].stop))
    maps = la.congruence_matrix(R)
    for sl in parts:
        dJ, dg, dF = _summary_block(data, R, maps, sl, buf[:, : sl.stop - sl.start])
        J += dJ
        g += dg
        F += dF
    return CostSummary(J, g, F)


def _summary_block(data: PairData, R: np.ndarray, maps: np.ndarray, sl: slice, b: np.ndarray):
    """J, the left gradient and the left Fisher information of the pairs
    ``sl``, in the block buffer b (36, B). The singularity test of
    :func:`cost_terms` (det / (c2 tr) > SINGULAR_RTOL) by a fast accept from
    the inverse's pivots (det / tr^3, a lower bound: c2 <= tr^2) and the
    exact test, :func:`cost_terms` itself, for a block with any other pair."""
    s, U, Sigma, W, tmp = b[0:3], b[3:9], b[9:15], b[15:21], b[21:27]
    e, p, v = b[27:30], b[30:33], b[33:36]
    la.apply(R, data.r[:, sl], s)
    la.apply(maps, data.V[:, sl], U)
    np.add(data.Vp[:, sl], U, out=Sigma)
    positive = la.inv_into(Sigma, W, tmp)
    # after inv_into: tmp[2] = 1 / d2 and W[2] = 1 / d3; det / tr^3 =
    # (xx / tr) (1 / (tr tmp[2])) (1 / (tr W[2])), scale-free
    with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
        tr = tmp[0]
        np.add(Sigma[0], Sigma[1], out=tr)
        tr += Sigma[2]
        q = tmp[1]
        np.multiply(tmp[2], tr, out=q)
        np.multiply(W[2], tr, out=tmp[3])
        q *= tmp[3]
        np.divide(Sigma[0], tr, out=tmp[3])
        tmp[3] /= q
        ok = positive and bool((tmp[3] > SINGULAR_RTOL).all())
    if not ok:  # the exact test (and its message), on this block only
        t = cost_terms(data.pairs(sl), R, sl.start)
        return t.J, gradient_left(t), information_left(t, 0.5 * (data.rp[:, sl] + t.s))
    np.subtract(data.rp[:, sl], s, out=e)
    la.matvec_into(W, e, p, tmp[0])
    J = 0.5 * la.dot(p, e)
    la.matvec_into(U, p, v, tmp[0])  # v = s + U p
    v += s
    g = la.cross_sum(p, v)
    m = e  # e is dead: m = (r' + R r) / 2
    np.add(data.rp[:, sl], s, out=m)
    m *= 0.5
    F = la.skew_congruence_sum(m, W, tmp)
    return J, g, F


def cost(data: PairData, R: np.ndarray) -> float:
    return sum(cost_terms(b, R, offset).J for offset, b in _blocks_of(data))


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

# An axis is reported as poorly determined when its standard deviation is
# this many times that of the best determined axis (and always when the
# information is numerically singular).
_POOR_AXIS_RATIO = 1e5

# Below this eigenvalue ratio the dense 3x3 information is not trusted: its
# entries carry round-off ~eps lambda_max, i.e. a relative error
# eps / ratio > 2e-4 in lambda_min, and its eigenvalues are recomputed from
# the SVD of a square root B (F = B^T B), whose singular values carry
# relative errors ~eps sqrt(lambda_max / lambda_min): the square root of the
# condition number. This happens with points far from the origin relative
# to their spread (F ~ N [c]x^T W [c]x + O(spread^2)): the rotation about
# the direction of the centroid c is then determined (|c| / spread) times
# worse than about the others, and the dense F loses it beyond
# |c| / spread ~ 1e6..1e7.
DENSE_INFO_RTOL = 1e-12
# With eigenvalues from the square root, the information is numerically
# singular when lambda_min / lambda_max <= this: the singular values of B
# then keep fewer than ~2 digits (relative error eps / sqrt(ratio) > 1e-2).
FACTOR_INFO_RTOL = 1e-26


def information_factor(t: CostTerms, m: np.ndarray) -> np.ndarray:
    """B, shape (3N, 3), with B^T B = sum_a [m_a]x^T W_a [m_a]x
    (:func:`information_left`): B_a = Lambda_a^(1/2) Q_a^T [m_a]x from
    W_a = Q_a Lambda_a Q_a^T."""
    lam, Q = np.linalg.eigh(la.from_sym6(t.W))
    G = Q * np.sqrt(np.maximum(lam, 0.0))[:, None, :]  # W_a = G_a G_a^T
    n = m.shape[1]
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -m[2], m[1], -m[0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = m[2], -m[1], m[0]
    return np.einsum("nji,njk->nik", G, K).reshape(-1, 3)


def geometric_ratio(data: PairData) -> float:
    """(spread / distance)^2 of the points r_a: their mean squared distance
    from their centroid over the centroid's squared distance from the
    origin (inf at the origin). The rotation information has a condition
    number of at least ~1 / this. (Blockwise: no (3, N) temporary.)"""
    c = data.r.mean(axis=1, keepdims=True)
    dist2 = float(np.sum(c**2))
    sq = 0.0
    for sl in la.blocks(data.n, _BLOCK):
        d = data.r[:, sl] - c
        sq += la.dot(d, d)
    spread2 = sq / data.n
    return spread2 / dist2 if dist2 > 0 else np.inf


def far_from_origin(data: PairData) -> bool:
    """Points whose spread is below 1e-3 of their distance from the origin:
    there the information's ill-conditioning is geometric (the rotation about
    the centroid's direction), the per-pair weights are not its cause, and
    its square root keeps the digits (see DENSE_INFO_RTOL)."""
    return geometric_ratio(data) < 1e-6


def information_eigh(data: PairData, R: np.ndarray, F: np.ndarray):
    """For points far from the origin where the information F (left tangent,
    at R: :func:`fisher_left`) is ill-conditioned (eigenvalue ratio below
    DENSE_INFO_RTOL), its eigen-decomposition (w ascending, U, singularity
    threshold FACTOR_INFO_RTOL) from the SVD of its square root; else None
    (use F itself, as always, with INFO_RTOL)."""
    if not np.isfinite(F).all() or not far_from_origin(data):
        return None
    w, U = np.linalg.eigh(F)
    if w[0] > DENSE_INFO_RTOL * w[-1]:
        return None
    t = cost_terms(data, R)
    _, sv, Vt = np.linalg.svd(information_factor(t, 0.5 * (data.rp + t.s)), full_matrices=False)
    order = np.argsort(sv)
    return sv[order] ** 2, Vt[order].T, FACTOR_INFO_RTOL


def right_covariance(F: np.ndarray, R: np.ndarray, eig=None):
    """Covariance R^T F^-1 R in the Rot3 right tangent from the left-tangent
    information F. Returns (C or None, w, U) with (w, U) = eigh(F); C is None
    when F is numerically singular (eigenvalue ratio <= INFO_RTOL), and the
    unobservable body-frame axis is then R^T U[:, 0]. ``eig`` = (w, U, rtol)
    from :func:`information_eigh` replaces eigh(F) and its threshold."""
    if eig is None:
        w, U = np.linalg.eigh(F)
        rtol = INFO_RTOL
    else:
        w, U, rtol = eig
    if not (w[0] > rtol * w[-1]):
        return None, w, U
    C = R.T @ ((U / w) @ U.T) @ R
    return 0.5 * (C + C.T), w, U


def fisher_left(data: PairData, t: CostTerms) -> np.ndarray:
    """The information of eq. (50) in the left tangent, evaluated with
    m_a = (r'_a + R r_a) / 2: the lower-right block of M (eq. 19) in the
    frame where q = (1, 0, 0, 0), times 1/4 (delta q_l = w / 2)."""
    return information_left(t, 0.5 * (data.rp + t.s))
