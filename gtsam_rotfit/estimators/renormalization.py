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

import numpy as np

from ..core import linalg as la
from .quaternion_form import _M_OF_GRAM, _N_OF_GRAM, _PAIRS, anchor, weights
from .quaternion_form import _exterior, _N_matrix  # noqa: F401 (eq. 54-55, tested as this module's)
from ..core.rotation import quat_to_matrix
from ..core.validation import validate_pairs
from .iteration import Iteration, IterationOutcome, check_params, initial_rotation, run

__all__ = ["renormalization", "renormalization_iterations", "RENORMALIZATION"]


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
        As for :func:`gtsam_rotfit.fns`. A leading batch axis (B, N, 3) solves B problems at once
        (a :class:`~gtsam_rotfit.core.batch_results.RotationBatch`).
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
    if np.ndim(r) == 3:  # B problems at once (estimators.batch)
        from .batch import solve_batch

        check_params(tol, max_iter)

        def single(pairs, R0):
            return run(pairs, initial_rotation(pairs, R0)[0], tol, max_iter, RENORMALIZATION)

        return solve_batch("renormalization", r, r_prime, cov, cov_prime, initial=initial, tol=tol,
                           max_iter=max_iter, single=single)
    data = validate_pairs(r, r_prime, cov, cov_prime)
    check_params(tol, max_iter)
    R0, _ = initial_rotation(data, initial)
    return run(data, R0, tol, max_iter, RENORMALIZATION)


#: The plain iteration as :func:`.iteration.run` takes it: reported as it is
#: (no Newton safeguard: its fixed point is not exactly the ML solution).
RENORMALIZATION = Iteration("renormalization", renormalization_iterations, safeguard=False)
