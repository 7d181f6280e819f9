"""Ohta-Kanatani renormalization (appendix A.2).

Symbols (besides those of :mod:`.quaternion_form`):

==========  ===============================================================
n           sum_a (W_a ; Vplus_a), the matrix inner product          (eq. 54)
n_vec       -2 sum_a vec[A[W_a Vminus_a]], A[B] = (B - B^T)/2,
            vec[A] = (A32, A13, A21)                                 (eq. 54)
            NOTE the minus sign: the paper prints +2; -2 follows from
            N = E[dX^T W dX] (dX the noise part of X_a, eq. 16) and is
            confirmed by Monte Carlo (docs/derivations.md, section 5)
N'          sum_a W_a x Vplus_a, the exterior product
            [A x B]_ij = eps_ikl eps_jmn A_km B_ln                   (eq. 54)
N           [[n, n_vec^T], [n_vec, N']]                              (eq. 55)
c           the renormalization constant; smallest eigenvalue lambda of
            M - c N (eq. 56); c <- c + lambda / (q, N q)             (eq. 57)
==========  ===============================================================

References
----------
N. Ohta, K. Kanatani, "Optimal estimation of three-dimensional rotation and
reliability evaluation", IEICE Trans. Inf. & Syst. E81-D(11), 1998.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from ..core import linalg as la
from .quaternion_form import anchor, moment, weights
from ..core.rotation import quat_to_matrix
from ..core.validation import validate_pairs
from .iteration import Iteration, IterationOutcome, check_params, initial_rotation, run

__all__ = ["renormalization", "renormalization_iterations", "RENORMALIZATION"]


def _exterior(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """[A x B] for symmetric stacks (6, N) -> (6, N)."""
    F = la.FULL_INDEX
    out = []
    for i, j in la.SYM_INDEX:
        i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
        out.append(
            A[F[i1, j1]] * B[F[i2, j2]] - A[F[i1, j2]] * B[F[i2, j1]]
            - A[F[i2, j1]] * B[F[i1, j2]] + A[F[i2, j2]] * B[F[i1, j1]]
        )
    return np.stack(out)


def _N_matrix(a, W) -> np.ndarray:
    F = la.FULL_INDEX
    Vp, Vm = a.Vplus, a.Vminus
    n = (W[:3] * Vp[:3]).sum() + 2.0 * (W[3:] * Vp[3:]).sum()

    def B(i, j):  # (W Vminus)_ij per point
        return W[F[i, 0]] * Vm[F[0, j]] + W[F[i, 1]] * Vm[F[1, j]] + W[F[i, 2]] * Vm[F[2, j]]

    # -2 vec[A[B]] = (B23 - B32, B31 - B13, B12 - B21): N_0k = E[((W dr_-) x dr_+)_k]
    nvec = np.array([(B(1, 2) - B(2, 1)).sum(), (B(2, 0) - B(0, 2)).sum(), (B(0, 1) - B(1, 0)).sum()])
    N = np.empty((4, 4))
    N[0, 0] = n
    N[0, 1:] = N[1:, 0] = nvec
    N[1:, 1:] = la.sum_full(_exterior(W, Vp))
    return N


_PAIRS = [(i, j) for i in range(6) for j in range(i, 6)]  # the 21 products z_i z_j of z = (d, c)


def _probe_N() -> np.ndarray:
    """N of eq. (55) is bilinear in (W, [Vplus; Vminus]): its 16 x (6 x 12)
    matrix on the Gram matrix G[p, q] = sum_a W_p V_q, read off the one-point
    formula :func:`_N_matrix` with basis vectors."""
    K = np.zeros((16, 6, 12))
    for p in range(6):
        for q in range(12):
            W = np.zeros((6, 1))
            W[p] = 1.0
            V = np.zeros((12, 1))
            V[q] = 1.0
            K[:, p, q] = _N_matrix(SimpleNamespace(Vplus=V[:6], Vminus=V[6:]), W).ravel()
    return K.reshape(16, -1)


def _probe_M() -> np.ndarray:
    """M of eq. (19) is linear in W and in the products z_i z_j of
    z = (d, c): its 16 x (21 x 6) matrix on G[(i, j), k] = sum_a z_i z_j W_k,
    read off the one-point :func:`.quaternion_form.moment` by polarization."""
    K = np.zeros((16, len(_PAIRS), 6))

    def M1(z, k):
        W = np.zeros((6, 1))
        W[k] = 1.0
        return moment(SimpleNamespace(d=z[:3, None], c=z[3:, None]), W).ravel()

    E = np.eye(6)
    for m, (i, j) in enumerate(_PAIRS):
        for k in range(6):
            K[:, m, k] = M1(E[i], k) if i == j else M1(E[i] + E[j], k) - M1(E[i], k) - M1(E[j], k)
    return K.reshape(16, -1)


_N_OF_GRAM = _probe_N()
_M_OF_GRAM = _probe_M()


def renormalization_iterations(data, R0: np.ndarray, tol: float, max_iter: int) -> IterationOutcome:
    """Plain renormalization from W = I, c = 0 in the frame of R0.

    M (eq. 19) and N (eq. 55) come from Gram matrices of the pairs' fixed
    products (z_i z_j with z = (d, c), and [Vplus; Vminus]) with the weights,
    one matrix product each per iteration, instead of one reduction per
    entry (the same sums, regrouped)."""
    a = anchor(data, R0)
    n = data.n
    z = np.concatenate([a.d, a.c])
    Q = np.empty((len(_PAIRS), n))  # the products z_i z_j, fixed in the anchor's frame
    for k, (i, j) in enumerate(_PAIRS):
        np.multiply(z[i], z[j], out=Q[k])
    VPM = np.concatenate([a.Vplus, a.Vminus])
    W = np.zeros((6, n))
    W[:3] = 1.0  # W_a = I
    c = 0.0
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for it in range(1, max_iter + 1):
        M = (_M_OF_GRAM @ la.gram(Q, W).ravel()).reshape(4, 4)  # eq. (19)
        N = (_N_OF_GRAM @ la.gram(W, VPM).ravel()).reshape(4, 4)  # eq. (55)
        lam, U = np.linalg.eigh(M - c * N)  # eq. (56)
        q_new = U[:, 0]
        if q_new @ q < 0:
            q_new = -q_new
        dq = float(np.linalg.norm(q_new - q))
        q = q_new
        if it > 1 and dq < tol and abs(lam[0]) <= 1e-10 * float(np.abs(np.linalg.eigvalsh(M)).max()):
            return IterationOutcome(quat_to_matrix(q) @ a.R0, None, it, "converged")
        c += lam[0] / float(q @ N @ q)  # eq. (57)
        W = weights(a, q)
    return IterationOutcome(quat_to_matrix(q) @ a.R0, None, max_iter, "max_iter")


def renormalization(r, r_prime, cov, cov_prime, *, initial=None, tol: float = 1e-10, max_iter: int = 100):
    """Rotation by Ohta-Kanatani renormalization (appendix A.2).

    Statistically nearly optimal (its error is close to the KCR bound) but not
    exactly the maximum-likelihood solution; see :func:`gtsam_rotfit.fns`.

    Parameters
    ----------
    r, r_prime, cov, cov_prime
        As for :func:`gtsam_rotfit.fns`.
    initial : None, 'svd', or a rotation
        Anchor of the computation (renormalization itself starts from W = I,
        c = 0); default the SVD estimate, which keeps q0 near 1.
    tol : float
        Stop when |q' - q| < tol and the eigenvalue of eq. (56) is ~0.
    max_iter : int
        Maximum iterations.

    Returns
    -------
    RotationEstimate
        ``method="renormalization"``. Non-convergence is reported as it is
        (``converged=False`` and a ConvergenceWarning), never replaced by
        another method's answer.
    """
    data = validate_pairs(r, r_prime, cov, cov_prime)
    check_params(tol, max_iter)
    R0, _ = initial_rotation(data, initial)
    return run(data, R0, tol, max_iter, RENORMALIZATION)


#: The plain iteration as :func:`.iteration.run` takes it: reported as it is
#: (no Newton safeguard: its fixed point is not exactly the ML solution).
RENORMALIZATION = Iteration("renormalization", renormalization_iterations, safeguard=False)
