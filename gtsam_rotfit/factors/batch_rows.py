"""The compressed rows of :class:`~gtsam_rotfit.PointSetFactor` for B
problems at once, and the factors of one joint GTSAM graph that share them.

:class:`BatchRows` evaluates, for B rotations, the compressed rows of each
problem's set factor (``compressed=True``: the residual [d; rho] (4,) and
the Jacobian [[A], [0]] (4, 3), A upper triangular, from the sums
(|z|^2, J^T J, J^T z) of its 3N whitened rows): the sums by the compiled
pass per problem (the same call, bit for bit, as the single factor's), the
Cholesky factors and solves batched. A problem whose rows the single
factor computes otherwise (no compiled pass, a rotation not orthonormal
to its tolerance, a pivot near the singular threshold, an ill-conditioned
J^T J, which takes the QR of its rows) gets its rows from its own
:class:`~gtsam_rotfit.factors.rotation.RotationPairsModel`, as the single
factor would.

:class:`SharedRowsFactor` is one problem's set factor in a graph of B
``gtsam.Rot3`` keys: the first factor GTSAM evaluates at a new Values
computes the rows of all B problems there, with their Jacobians also for
an error (LM linearizes next where it accepts a candidate), reading all B
rotations, and caches them; the others read their slice after checking that their own
rotation equals the cached one bit for bit (else they compute again). A
factor's rows depend on its own rotation only, so the check is exact. The
graph stays block-diagonal: one 3x3 block per problem.

:func:`roundoff_floor_batch` is :func:`~gtsam_rotfit.factors.lm.roundoff_floor`
(rotation, unit weights) on B problems.
"""

from __future__ import annotations

import gtsam
import numpy as np

from ..core import linalg as la
from ..estimators import batch_kernels as bk
from ..estimators.cost import DENSE_INFO_RTOL
from ..estimators.roundoff import largest_eigenvalues
from . import whitening
from ._guard import _COMPRESS_CHOLESKY_RTOL
from .rotation import RotationPairsModel

__all__ = ["BatchRows", "SharedRowsFactor", "roundoff_floor_batch"]


class BatchRows:
    """The compressed rows of B problems' set factors.

    Parameters
    ----------
    problems : list of PairData
        The validated pairs of each problem (the single-problem layout).
    """

    def __init__(self, problems):
        self.problems = list(problems)
        self._arrays = [[np.require(x, np.float64, ("C", "A")) for x in (d.r, d.rp, d.V, d.Vp)]
                        for d in self.problems]
        self._models = {}
        # (rotations' bytes per problem, rows (B, 4), A^T (B, 3, 4) or None, error rows (B, 4)):
        # A^T in C order, so that A^T[b].T is the Fortran-ordered Jacobian GTSAM copies as it is
        self.cache = None

    def _model(self, b: int) -> RotationPairsModel:
        if b not in self._models:
            self._models[b] = RotationPairsModel(self.problems[b], None, compressed=True)
        return self._models[b]

    def rows(self, R: np.ndarray, jacobian: bool, idx=None):
        """Rows of the problems ``idx`` (default all) at rotations R (k, 3, 3):
        (rows (k, 4), A (k, 4, 3) or None, error rows (k, 4), fallback (k,)
        bool: the rows came from the problem's own model). Raises what the
        model raises (a singular covariance at R)."""
        idx = np.arange(len(self.problems)) if idx is None else np.asarray(idx)
        k = idx.size
        zz = np.zeros(k)
        H = np.zeros((k, 3, 3))
        g = np.zeros((k, 3))
        own = np.zeros(k, dtype=bool)
        if whitening.COMPILED:
            own |= np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max(axis=(1, 2)) > whitening._ORTHONORMAL_TOL
        else:
            own[:] = True
        tv, w = np.zeros(3), np.empty(0)
        pivot = whitening._PIVOT_MARGIN * whitening.PIVOT_RTOL
        normal_sums = whitening._fastnormal.normal_sums if whitening.COMPILED else None
        for i in np.flatnonzero(~own):
            Ri = np.ascontiguousarray(R[i])
            zz[i], bad = normal_sums(*self._arrays[idx[i]], Ri, tv, w, False, jacobian, H[i], g[i], pivot)
            own[i] = bad >= 0
        rows = np.zeros((k, 4))
        A = np.zeros((k, 4, 3)) if jacobian else None
        if jacobian:
            fine = ~own & np.isfinite(H).all(axis=(1, 2))
            Hs = np.where(fine[:, None, None], H, np.eye(3))
            ev = np.linalg.eigvalsh(Hs)
            fine &= ev[:, 0] > _COMPRESS_CHOLESKY_RTOL * ev[:, -1]
            own |= ~fine
            L = np.linalg.cholesky(np.where(fine[:, None, None], H, np.eye(3)))
            d = np.linalg.solve(L, g[:, :, None])[:, :, 0]
            A[:, :3] = L.transpose(0, 2, 1)
            rows[:, :3] = d
            rows[:, 3] = np.sqrt(np.maximum(zz - np.einsum("bi,bi->b", d, d), 0.0))
        else:
            rows[:, 3] = np.sqrt(zz)
        err = np.zeros((k, 4))
        err[:, 3] = np.sqrt(zz)
        for i in np.flatnonzero(own):
            z, Js = self._model(int(idx[i])).evaluate([R[i]], jacobian)
            rows[i] = z
            if jacobian:
                A[i] = Js[0]
                err[i, 3] = np.sqrt(z @ z)  # (the error of the same rows: [d; rho] has |z|^2)
            else:
                err[i] = z
        if not (np.isfinite(rows).all() and (A is None or np.isfinite(A).all())):
            raise ValueError("Expected finite residuals and Jacobians of every problem, got non-finite entries "
                             "(degenerate estimate?)")
        return rows, A, err, own

    def at(self, values: gtsam.Values, keys, jacobian: bool):
        """Evaluate all problems at ``values`` (keys[b] the rotation of
        problem b) and cache the result."""
        R = np.stack([values.atRot3(k).matrix() for k in keys])
        rows, A, err, _ = self.rows(R, jacobian)
        At = None if A is None else np.ascontiguousarray(A.transpose(0, 2, 1))
        self.cache = ([x.tobytes() for x in R], rows, At, err)
        return self.cache


class SharedRowsFactor(gtsam.CustomFactor):
    """Problem ``b``'s set factor (compressed rows, 4 x 3) on key ``keys[b]``
    in a graph of the factors of all problems of ``shared`` (a
    :class:`BatchRows`), which evaluates them together (module docstring)."""

    def __init__(self, shared: BatchRows, keys, b: int):
        key = int(keys[b])

        def error_func(this, values, H):
            R = values.atRot3(key).matrix()
            c = shared.cache
            if c is None or c[0][b] != R.tobytes():
                # with the Jacobians also for an error: LM linearizes next where it accepts a candidate
                c = shared.at(values, keys, True)
            if H is not None:
                H[0] = c[2][b].T
                return c[1][b]
            return c[3][b]

        super().__init__(gtsam.noiseModel.Unit.Create(4), [key], error_func)


def roundoff_floor_batch(r, rp, V, Vp, R):
    """:func:`~gtsam_rotfit.factors.lm.roundoff_floor` (rotation, unit
    weights) of B problems in the batched layout (3, B, N), (6, B, N) at
    rotations R (B, 3, 3), to round-off: (floor (B,), J_slack (B,), ok (B,));
    not ok where the single-problem function takes its other branches (an
    information whose eigenvalue ratio is below DENSE_INFO_RTOL, non-finite
    terms), for the caller to evaluate by that function."""
    eps = np.finfo(float).eps
    with np.errstate(all="ignore"):
        Sigma = Vp + bk.apply(bk.congruences(R), V)
        s = bk.rotate(R, r)
        e = rp - s
        W, _ = la.inv(Sigma)
        p = la.matvec(W, e)
        p_size = np.sqrt(np.einsum("ibn,ibn->bn", p, p))
        norm = lambda v: np.sqrt(np.einsum("ibn,ibn->bn", v, v))  # noqa: E731
        c = eps * (norm(r) + norm(rp) + largest_eigenvalues(Sigma) * p_size)
        Wf = W[la.FULL_INDEX]
        W2 = np.stack([np.einsum("kbn,kbn->bn", Wf[i], Wf[:, j]) for i, j in la.SYM_INDEX])
        W2 *= c * c / 3.0
        outer = la.outer6(s.reshape(3, -1)).reshape(6, *s.shape[1:])
        H = bk.skew_from_gram(bk.gram(outer, W))
        G = bk.skew_from_gram(bk.gram(outer, W2))
        ok = np.isfinite(H).all(axis=(1, 2)) & np.isfinite(G).all(axis=(1, 2))
        h = np.linalg.eigvalsh(np.where(ok[:, None, None], H, np.eye(3)))
        ok &= h[:, 0] > DENSE_INFO_RTOL * h[:, -1]
        Hs = np.where(ok[:, None, None], H, np.eye(3))
        trace = np.trace(np.linalg.solve(Hs, G), axis1=1, axis2=2)
        trace += eps * eps * np.trace(H, axis1=1, axis2=2)
        floor = np.sqrt(np.maximum(trace, 0.0))
        slack = np.sum(p_size * c, axis=1)
        ok &= np.isfinite(floor) & np.isfinite(slack)
    return floor, slack, ok
