"""Safeguarded Newton on SO(3) for the rotation-form cost J(R).

The fallback of the iterative estimators. The gradient is exact (so the fixed
point is the exact stationary point of J); the Hessian is the central
difference of that exact gradient (6 extra cost evaluations, quadratic
convergence even when residuals are large, as with gross outliers), replaced
by the Fisher information (always positive definite; linear convergence)
wherever it is not positive definite; a backtracking line search makes J
decrease monotonically, so it cannot wander off.

Convergence means that the full step, the distance to the stationary point
predicted from the exact gradient, is below ``tol`` radians, or, where the
data cannot resolve that (far from the origin, along the poorly determined
axis), below the round-off floor of the step in standard deviations
(:func:`.roundoff.step_floor`, the same rule as GTSAM's side,
:mod:`gtsam_rotfit.factors.lm`). A step that the line search shortened says
nothing about that distance and never counts.
Within a small fraction of the statistical uncertainty the quadratic model is
trusted without a line search: J cannot resolve such steps in floating point
(its round-off, ~eps cond(Sigma_a) J, exceeds the decrease). The loop, its
line search and step cap are :func:`.safeguarded_newton.minimize`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.rotation import expmap
from ..core.validation import PairData
from .cost import (
    DENSE_INFO_RTOL, FACTOR_INFO_RTOL, CostTerms, cost_terms, far_from_origin, gradient_left, information_factor,
    information_left,
)
from .roundoff import FLOOR_FACTOR, step_floor
from . import safeguarded_newton as newton_loop

# Difference step, as a fraction of the rotation's standard deviation
# sqrt(tr F^-1): truncation error ~(h/sd)^2, round-off ~eps / (h/sd), both
# far below the 1e-10-level tolerances for h/sd = 1e-4.
_FD_STEP = 1e-4
# See _preconditioned_step: the difference step is at least this many times
# the gradient's noise from the rounding of R.
_FD_NOISE = 1e3

# The round-off floor is evaluated (one pass over the data) only once the
# step is below this many standard deviations; no floor comes near it.
_FLOOR_CHECK = 1e-2


def newton_step(data: PairData, R: np.ndarray, t):
    """The Newton step w (R -> Exp(w) R), the rotation's standard deviation
    sd = sqrt(tr F^-1) and the step's size in standard deviations,
    sqrt(w^T F w). Raises LinAlgError if F is singular."""
    g = gradient_left(t)
    F = information_left(t, t.s)
    w_F, U_F = np.linalg.eigh(F)
    if not (np.isfinite(w_F).all() and w_F[0] > DENSE_INFO_RTOL * w_F[-1]) and far_from_origin(data):
        return _preconditioned_step(data, R, t, g)
    with np.errstate(invalid="ignore"):
        sd = float(np.sqrt(np.trace(np.linalg.inv(F))))
    if not np.isfinite(sd) or not np.isfinite(g).all():  # numerically singular F (NaN, not an exception)
        raise np.linalg.LinAlgError("information matrix numerically singular")
    try:
        h = _FD_STEP * sd
        H = np.empty((3, 3))
        for j, e in enumerate(np.eye(3)):
            gp = gradient_left(cost_terms(data, expmap(h * e) @ R))
            gm = gradient_left(cost_terms(data, expmap(-h * e) @ R))
            H[:, j] = (gp - gm) / (2.0 * h)
        H = 0.5 * (H + H.T)
        np.linalg.cholesky(H)  # positive definite, else use F
    except np.linalg.LinAlgError:
        H = F
    w = -np.linalg.solve(H, g)
    if not np.isfinite(w).all():
        raise np.linalg.LinAlgError("Newton step not finite")
    return w, sd, float(np.sqrt(max(w @ F @ w, 0.0)))


def _preconditioned_step(data: PairData, R: np.ndarray, t, g: np.ndarray):
    """:func:`newton_step` where the dense information F is ill-conditioned
    (eigenvalue ratio below DENSE_INFO_RTOL, e.g. points far from the origin:
    the rotation about the direction of their centroid is determined
    |c| / spread times worse than about the others). Solving with F, or
    with a Hessian of that condition, loses the poorly determined axis
    entirely (the iteration can stop 35 degrees from the optimum, at a J
    thousands of times the minimum's). Instead, in the coordinates y with
    w = P y, P = V Sigma^-1 from the SVD B = U Sigma V^T of a square root of F
    (accurate to eps cond(F)^(1/2)), the information is the identity; the
    Hessian there is differenced along the columns of P (one standard
    deviation each), and the step solved in that well-conditioned basis."""
    _, sv, Vt = np.linalg.svd(information_factor(t, t.s), full_matrices=False)
    if not (sv[-1] > 0 and sv[-1] ** 2 > FACTOR_INFO_RTOL * sv[0] ** 2) or not np.isfinite(g).all():
        raise np.linalg.LinAlgError("information matrix numerically singular")
    P = Vt.T / sv
    sd = float(np.sqrt(np.sum(1.0 / sv**2)))
    gy = P.T @ g
    # The difference step, in these coordinates: _FD_STEP, or larger where
    # the rotation matrix cannot resolve it. R is stored to ~eps rad about
    # every axis, ~eps sv[0] standard deviations about the best determined
    # one (1e-16 rad can be 1e-4 sd there, below R's own rounding: the
    # differenced Hessian is then noise, and its Newton steps of ~0.02 sd
    # never shrink). The gradient then carries ~3 eps sv[0] of noise; a step
    # _FD_NOISE times that keeps it at 1/(2 _FD_NOISE) of the difference,
    # while the step in radians (~_FD_NOISE 3 eps sv[0] / sv[j]) stays far
    # below the scale on which J departs from its quadratic model (~1 rad).
    h = max(_FD_STEP, _FD_NOISE * 3.0 * np.finfo(float).eps * sv[0])
    try:
        HP = np.empty((3, 3))
        for j in range(3):
            d = h * P[:, j]
            gp = gradient_left(cost_terms(data, expmap(d) @ R))
            gm = gradient_left(cost_terms(data, expmap(-d) @ R))
            HP[:, j] = (gp - gm) / (2.0 * h)
        H = P.T @ HP
        H = 0.5 * (H + H.T)
        np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        H = np.eye(3)  # the information, in these coordinates
    y = -np.linalg.solve(H, gy)
    w = P @ y
    if not np.isfinite(w).all():
        raise np.linalg.LinAlgError("Newton step not finite")
    return w, sd, float(np.linalg.norm(y))


@dataclass(frozen=True)
class NewtonResult:
    """The end of :func:`minimize`: the rotation, its cost terms, the
    iterations used, whether the full step fell below ``tol`` (or the
    round-off floor), and that floor (standard deviations) when it was the
    floor that stopped the iteration (0 otherwise)."""

    R: np.ndarray
    terms: CostTerms
    iterations: int
    converged: bool
    floor: float = 0.0

    @property
    def note(self) -> str:
        """The stop in words, for the estimators' messages."""
        return (f" (at the round-off floor {self.floor:.2g} standard deviations of these data: stopped there)"
                if self.floor > 0 else "")


class _RotationNewton:
    """J(R) as a :class:`.safeguarded_newton.NewtonProblem`: state R, terms
    :class:`.cost.CostTerms`, left increments R -> Exp(w) R."""

    def __init__(self, data: PairData, tol: float):
        self.data, self.tol = data, tol

    def evaluate(self, R):
        return cost_terms(self.data, R)

    def retract(self, R, w):
        return expmap(w) @ R

    def step(self, R, t) -> newton_loop.Step:
        w, sd, step_sd = newton_step(self.data, R, t)
        step = float(np.linalg.norm(w))
        floor, J_slack = step_floor(self.data, R) if step >= self.tol and step_sd < _FLOOR_CHECK else (0.0, 0.0)
        # A step at the round-off floor, or one whose predicted decrease of J
        # (step_sd^2 / 2) is below J's own round-off, is taken in full, as a
        # trusted one: J cannot judge it, and a line search on it would halve
        # the step at random (far from the origin: steps of 1e-3 sd that
        # never shrank, J's round-off 2e-3 against a decrease of 5e-7).
        trusted = (step < newton_loop.TRUST_FRACTION * sd or step_sd <= floor
                   or 0.5 * step_sd**2 <= FLOOR_FACTOR * J_slack)
        # converged after this step: below tol, or at the round-off floor
        # (then reported: floor > 0)
        return newton_loop.Step(w, step, trusted, newton_loop.step_cap(step), final=step < self.tol or step_sd <= floor,
                                info=floor)

    def accepted(self, step, alpha) -> None:
        pass


def minimize(data: PairData, R: np.ndarray, *, tol: float = 1e-12, max_iter: int = 100) -> NewtonResult:
    """Safeguarded Newton (:func:`.safeguarded_newton.minimize`) from ``R``;
    see the module docstring."""
    out = newton_loop.minimize(_RotationNewton(data, tol), R, tol=tol, max_iter=max_iter)
    return NewtonResult(out.x, out.terms, out.iterations, out.converged, out.info if out.converged else 0.0)
