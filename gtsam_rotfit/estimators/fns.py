"""Exact maximum-likelihood rotation by FNS (section 5).

Symbols (besides those of :mod:`.quaternion_form`):

======  =================================================================
p_a     W_a X_a q                                              (eq. 25)
b_a     p_a x ((V0' - V0) p_a)
L       sum_a [[p^T (V0'+V0) p, b^T], [b, [p]x (V0'+V0) [p]x^T]]  (eq. 31)
        grad J = M q - L q                                      (eq. 32)
======  =================================================================

The iteration solves (M - L) q' = lambda q' for the eigenvalue nearest zero
(eq. 33; not the algebraically smallest, see ``docs/derivations.md``). It runs
in the frame of an anchor rotation R0 (q0 near 1, see :mod:`.quaternion_form`),
re-anchoring if the residual rotation exceeds 60 degrees, and is guarded by
:func:`.iteration.run`: J must not grow, and at the end the exact rotation-form
gradient must vanish. If either fails, a safeguarded Newton iteration
(:mod:`.newton`) takes over from the best point, and if that fails a second
start from renormalization.

References
----------
H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D rotation from
space data with inhomogeneous noise distributions", IPSJ (Okayama Univ.).
W. Chojnacki, M. J. Brooks, A. van den Hengel, D. Gawley, "On the fitting of
surfaces to data with covariances", IEEE PAMI 22(11), 2000.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from ..core import linalg as la
from ..core.results import RotationEstimate
from ..core.rotation import quat_to_matrix
from ..core.validation import PairData, validate_pairs
from .iteration import Iteration, IterationOutcome, check_params, initial_rotation, run
from .quaternion_form import _L_OF_GRAM, _REANCHOR, _X_OF_Q, V_maps, _L_matrix, moment  # noqa: F401
from .renormalization import RENORMALIZATION

__all__ = ["fns", "fns_from_data", "fns_iterations"]

_IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])


class _Frame:
    """The anchored pairs for the fast iteration: z = (d, c) (6, N), V0[s]
    (6, N) and the products c c^T (6, N); eq. (14) is then
    V_a(q) = A V0' A^T + B V0[s] B^T with A = q0 I - [q_l]x, B = q0 I + [q_l]x."""

    def __init__(self, data: PairData, R0: np.ndarray):
        n = data.n
        self.R0 = R0
        # one (18, N) allocation (as core.validation's stacks: huge pages
        # where the OS offers them, a third of the page faults at N = 1e5)
        buf = np.empty((18, n))
        self.z, self.Vs, self.cc = buf[0:6], buf[6:12], buf[12:18]
        d, c = self.z[:3], self.z[3:]
        la.apply(R0, data.r, c)  # s = R0 r
        np.subtract(data.rp, c, out=d)  # d = r' - s (eq. 16)
        c += data.rp  # c = r' + s
        la.apply(la.congruence_matrix(R0), data.V, self.Vs)
        la.outer6(c, self.cc)


# Pairs per block of an iteration: the block's ~24 temporary rows stay in the
# CPU caches (the whole (6, N) stacks do not beyond N ~ 1e4); M, L and J are
# sums over the pairs, accumulated block by block (at N up to about twice
# this size one block is as fast: the split costs its fixed overheads).
_BLOCK = 8192


def fns_iterations(data: PairData, R0: np.ndarray, tol: float, max_iter: int) -> IterationOutcome:
    """Plain FNS from R0: the lowest-cost point visited, its J, the
    iterations and the status ('converged', 'max_iter' or 'cost increased').

    Per iteration one pass of small kernels over the (6, N) stacks, in blocks
    of _BLOCK pairs into preallocated buffers: V_a(q) by two 6x6 maps, W by
    the LDL^T inverse, p = W X q, and M (eq. 19) and L (eq. 31) from Gram
    matrices of products with the stacks (one matrix product each) instead
    of one reduction per entry."""
    n = data.n
    blocks = la.blocks(n, _BLOCK)
    buf = np.empty((24, blocks[0].stop))
    f = _Frame(data, R0)
    q = _IDENTITY_Q.copy()
    J_best, R_best = np.inf, R0
    for it in range(1, max_iter + 1):
        maps = _maps(q)
        J, M, L = _moments(data, f, maps, buf, blocks)
        if J > J_best * (1.0 + 1e-10) + 1e-300:
            return IterationOutcome(R_best, J_best, it, "cost increased")
        J_best, R_best = J, quat_to_matrix(q) @ f.R0
        lam, U = np.linalg.eigh(M - L)  # eq. (33)
        q_new = U[:, int(np.argmin(np.abs(lam)))]
        if q_new @ q < 0:
            q_new = -q_new
        dq = float(np.linalg.norm(q_new - q))
        q = q_new
        if dq < tol:
            return IterationOutcome(quat_to_matrix(q) @ f.R0, J, it, "converged")
        if np.linalg.norm(q[1:]) > _REANCHOR:
            f = _Frame(data, quat_to_matrix(q) @ f.R0)
            q = _IDENTITY_Q.copy()
    return IterationOutcome(quat_to_matrix(q) @ f.R0, J_best, max_iter, "max_iter")


def _maps(q: np.ndarray):
    """The 6x6 maps of eq. (14) for V0' and V0[s] (the congruences by
    A = q0 I - [q_l]x and B = q0 I + [q_l]x: the sum and difference of
    :func:`.quaternion_form.V_maps`) and the 3x6 map z -> X_a q, from the
    quaternion by small products (no 3x3 algebra per iteration)."""
    T_plus, T_minus = V_maps(q)
    return T_plus + T_minus, T_plus - T_minus, (q @ _X_OF_Q).reshape(3, 6)


def _block_weights(data: PairData, f: _Frame, maps, sl: slice, b: np.ndarray):
    """V_a(q) (eq. 14), W = V_a(q)^-1, X_a q (eq. 16) and p = W X_a q
    (eq. 25) of the pairs ``sl`` into the block buffer b (24, B); returns
    (W, tmp, Xq, p), views of b (tmp: scratch; V_a(q) is overwritten)."""
    CA, CB, X = maps
    Vq, W, tmp, Xq, p = b[0:6], b[6:12], b[12:18], b[18:21], b[21:24]
    la.apply(CA, data.Vp[:, sl], Vq)
    Vq += la.apply(CB, f.Vs[:, sl])
    if not la.inv_into(Vq, W, tmp) and not np.isfinite(W).all():  # as weights()
        raise FloatingPointError("V_a(q) is singular for some pair")
    la.apply(X, f.z[:, sl], Xq)
    la.matvec_into(W, Xq, p, tmp[0])
    return W, tmp, Xq, p


def _moments(data: PairData, f: _Frame, maps, buf: np.ndarray, blocks: list):
    """J (eq. 18), M (eq. 19) and L (eq. 31) at the current q, summed over
    blocks of pairs. ``maps``: the 6x6 maps of eq. (14) for V0' and V0[s] and
    the 3x6 map z -> X_a q; ``blocks``: the pairs' slices (core.linalg.blocks),
    ``buf`` (24, >= the longest)."""
    J = 0.0
    M = np.zeros((4, 4))  # M_00 = sum d^T W d, M_0l = sum (W d) x c, M_ll = sum [c]x^T W [c]x
    G = np.zeros((3, 3))
    Gcc, Hp, Hs = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6))
    for sl in blocks:
        b = buf[:, : sl.stop - sl.start]
        W, tmp, Xq, p = _block_weights(data, f, maps, sl, b)
        Wd = b[0:3]  # V_a(q) is dead once W is computed
        z, cc, Vp, Vs = f.z[:, sl], f.cc[:, sl], data.Vp[:, sl], f.Vs[:, sl]
        J += 0.5 * la.dot(p, Xq)
        la.matvec_into(W, z[:3], Wd, tmp[0])
        M[0, 0] += la.dot(Wd, z[:3])
        G += la.gram(Wd, z[3:])
        with np.errstate(over="ignore", invalid="ignore"):
            Gcc += la.gram(cc, W)
            pp = la.outer6(p, tmp)
            Hp += la.gram(pp, Vp)  # Gram of p p^T with V0' and V0[s]
            Hs += la.gram(pp, Vs)
    M[0, 1:] = M[1:, 0] = (G[1, 2] - G[2, 1], G[2, 0] - G[0, 2], G[0, 1] - G[1, 0])
    with np.errstate(over="ignore", invalid="ignore"):
        M[1:, 1:] = la.skew_congruence_from_gram(Gcc)
        L = (_L_OF_GRAM @ np.hstack([Hp + Hs, Hp - Hs]).ravel()).reshape(4, 4)  # eq. (31)
    if not (np.isfinite(M).all() and np.isfinite(L).all()):
        # products that overflow (p ~ 1e298 for a pair of covariance 1e-300 I):
        # the entry-by-entry sums in the order that stays finite
        M, L = np.zeros((4, 4)), np.zeros((4, 4))
        for sl in blocks:
            W, _, _, p = _block_weights(data, f, maps, sl, buf[:, : sl.stop - sl.start])
            z, Vp, Vs = f.z[:, sl], data.Vp[:, sl], f.Vs[:, sl]
            a = SimpleNamespace(d=z[:3], c=z[3:], Vplus=Vp + Vs, Vminus=Vp - Vs)
            M += moment(a, W)
            L += _L_matrix(a, W, p)
    return J, M, L


FNS = Iteration("fns", fns_iterations)


def fns(r, r_prime, cov, cov_prime, *, initial=None, tol: float = 1e-10, max_iter: int = 100) -> RotationEstimate:
    r"""Maximum-likelihood rotation under inhomogeneous anisotropic noise (FNS).

    Minimizes

    .. math:: J = \frac12 \sum_a (r'_a - R r_a)^T (V_0[r'_a] + R V_0[r_a] R^T)^{-1} (r'_a - R r_a),

    the Mahalanobis cost of eq. (7) with the true points eliminated (eq. 18).

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
        Points before and after the rotation, r' = R r, N >= 3.
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
        Covariances of r and r' (absolute units; one side may be zero).
        With a leading batch axis, r, r_prime (B, N, 3) and covariances
        (B, N, 3, 3) or (3, 3), B problems are solved at once and the
        result is a :class:`~gtsam_rotfit.core.batch_results.RotationBatch`
        (:mod:`gtsam_rotfit.estimators.batch`).
    initial : None, 'svd', 'unweighted', (3, 3) array, gtsam.Rot3 or quaternion
        Start. Default (None, 'svd'): the SVD estimate. 'unweighted' is the
        paper's eq. (34), which can be far off for very unequal covariances.
    tol : float
        Stop when the quaternion update |q' - q| is below ``tol`` (the rotation
        then changes by about 2 tol rad). Default 1e-10.
    max_iter : int
        Maximum FNS iterations (and safeguard iterations), default 100.

    Returns
    -------
    RotationEstimate
        With ``covariance``: the 3x3 covariance of the rotation in the Rot3
        right tangent, evaluated at the estimate (Ohta-Kanatani's reliability
        evaluation, eq. 50 at the estimate); None, with ``converged=False``,
        if the information matrix is numerically singular there.

    Raises
    ------
    ValueError
        Bad input (see :func:`gtsam_rotfit.kcr_bound` for the rules).
    DegenerateGeometryError
        All points on one line through the origin.
    """
    if np.ndim(r) == 3:  # B problems at once (estimators.batch)
        from .batch import solve_batch

        check_params(tol, max_iter)
        return solve_batch("fns", r, r_prime, cov, cov_prime, initial=initial, tol=tol, max_iter=max_iter,
                           single=lambda pairs, R0: fns_from_data(pairs, initial=R0, tol=tol, max_iter=max_iter))
    return fns_from_data(validate_pairs(r, r_prime, cov, cov_prime), initial=initial, tol=tol, max_iter=max_iter)


def fns_from_data(data: PairData, *, initial=None, tol: float = 1e-10, max_iter: int = 100) -> RotationEstimate:
    """:func:`fns` on already validated pairs (no second validation)."""
    check_params(tol, max_iter)
    R0, _ = initial_rotation(data, initial)
    return run(data, R0, tol, max_iter, FNS, restart=RENORMALIZATION)
