"""The experiment's built-in numpy estimators on all trials of a block at once.

SVD, renormalization and FNS take the block's n trials as one stack (n, N, 3)
(:mod:`gtsam_rotfit.estimators.batch`), whose row t is the single call on
trial t to round-off; the other estimators (the GTSAM factor, peers, yours)
run trial by trial in the runner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BATCHED", "BlockOutcome", "run_batched"]

#: The built-in methods that run batched.
BATCHED = ("svd", "renormalization", "fns")


@dataclass(frozen=True)
class BlockOutcome:
    """One estimator on the n trials of a block.

    q : (n, 4); chi2 (2J), iterations, converged, failed : (n,);
    R : (n, 3, 3) (NaN where failed); message : the first failure's text or None.
    """

    q: np.ndarray
    chi2: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    failed: np.ndarray
    R: np.ndarray
    message: str | None


def run_batched(spec: str, d, start: int) -> BlockOutcome:
    """The built-in method ``spec`` (one of :data:`BATCHED`) on all trials of
    the draw ``d`` (r, r_prime (n, N, 3), cov, cov_prime (n, N, 3, 3));
    ``start``: the first trial's index, for the failure message. Bad input
    in a trial (a ValueError naming it) fails that trial; the others are
    solved by the batched call again without it."""
    from .config import estimator

    f = estimator(spec)
    n = d.r.shape[0]
    keep = np.arange(n)
    failed = np.zeros(n, dtype=bool)
    message = None
    while True:
        try:
            res = f(d.r[keep], d.r_prime[keep], d.cov[keep], d.cov_prime[keep])
            break
        except ValueError as exc:
            text = str(exc)
            if not text.startswith("problem "):
                raise
            j = int(text.split(":", 1)[0].split()[1])
            failed[keep[j]] = True
            message = message or f"trial {start + int(keep[j])}: ValueError: {text.split(': ', 1)[1]}"
            keep = np.delete(keep, j)
            if not keep.size:
                res = None
                break
    q = np.full((n, 4), np.nan)
    R = np.full((n, 3, 3), np.nan)
    chi2 = np.full(n, np.nan)
    iters = np.zeros(n, dtype=int)
    conv = np.zeros(n, dtype=bool)
    if res is not None:
        q[keep], R[keep], chi2[keep] = res.q, res.R, 2.0 * res.cost
        iters[keep], conv[keep] = res.iterations, res.converged
        bad = keep[res.failed]
        failed[bad] = True
        if bad.size and message is None:
            j = int(np.flatnonzero(res.failed)[0])
            message = f"trial {start + int(keep[j])}: {res.message[j]}"
    return BlockOutcome(q, chi2, iters, conv, failed, R, message)
