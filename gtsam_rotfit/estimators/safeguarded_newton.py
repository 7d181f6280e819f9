"""The safeguarded Newton iteration shared by the numpy estimators: one loop
(:func:`minimize`) over a small problem protocol (:class:`NewtonProblem`).

The problems: the rotation cost J(R) (:mod:`.newton`, the fallback of FNS
and renormalization), the reduced pose cost J(R, t(R)) (:mod:`.pose`) and
the reduced similarity cost J(R, log s) (:mod:`.similarity`). Each gives its
Newton step (its own Hessian, fallback and convergence test); the loop owns
the safeguards they share:

* the step length starts at the problem's cap (:func:`step_cap`: at most a
  quarter turn of rotation per step, :data:`QUARTER_TURN`);
* a backtracking line search halves it until J decreases (or changes only at
  round-off level near the optimum, 1e-13 |J|), and gives up once the step is
  below 1e-3 ``tol``: J does not decrease along a step it should resolve;
* a step the problem trusts (below :data:`TRUST_FRACTION` of the standard
  deviation, or at the round-off floor) is taken in full: J cannot judge it.

Longest rotation per step. Far from the optimum (J large, the Hessian
indefinite) the Gauss-Newton step can be tens of radians; Exp wraps such a
vector around, so the line search would start at an arbitrary rotation, and
a decrease of J there can put the iteration into another basin (a 25.9 rad
step from the SVD start, accepted in full, ends at a stationary point 0.9 rad
from the optimum with J 3.5e4 times larger). The iterations start from a
consistent estimate, so a quarter turn per step, well inside the injectivity
radius pi of Exp, costs nothing else.

Trust fraction. Below 1e-3 of the standard deviation the quadratic model of
J is exact to ~1e-3 relative, while the decrease it predicts is below
(1/2) 1e-6, less than the round-off of J once eps cond(Sigma_a) J exceeds it
(e.g. condition 1e7 and J ~ 10): the full step is taken there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

__all__ = ["QUARTER_TURN", "TRUST_FRACTION", "CHORD_STEP", "step_cap", "Step", "NewtonProblem", "Outcome", "minimize"]

QUARTER_TURN = np.pi / 4
TRUST_FRACTION = 1e-3
#: A problem may reuse the previous iterate's Hessian (a chord step) once
#: the last full step was below this (rad): H changes by O(|w|) relative per
#: step of w (the geometry varies on the scale of a radian), so the chord
#: iteration contracts by ~|w| < 1e-3 per step -- as fast as Newton's
#: quadratic rate there, at half the cost of an iteration (the pose problem's
#: choice, :mod:`.pose` and its batched twin).
CHORD_STEP = 1e-3


def step_cap(size: float, limit: float = QUARTER_TURN) -> float:
    """The largest step fraction (<= 1) that keeps a step of ``size`` within ``limit``."""
    return min(1.0, limit / size) if size > 0 else 1.0


@dataclass(frozen=True)
class Step:
    """A Newton step proposed by a problem.

    Attributes
    ----------
    direction : ndarray
        The full step, in the problem's tangent coordinates.
    size : float
        Its size as the problem's ``tol`` measures it (also the line
        search's floor: it gives up below ``alpha * size < 1e-3 tol``).
    trusted : bool
        Take it in full, without asking J to decrease.
    alpha : float
        The first fraction tried (the problem's caps, :func:`step_cap`).
    final : bool
        Converged once this step is taken.
    stop : bool
        Converged at the current iterate, without taking the step.
    info : object
        Returned in :attr:`Outcome.info` when ``final`` or ``stop`` ends the loop.
    """

    direction: np.ndarray
    size: float
    trusted: bool
    alpha: float
    final: bool = False
    stop: bool = False
    info: Any = None


class NewtonProblem(Protocol):
    """What :func:`minimize` needs from a problem (x: the problem's state,
    terms: its evaluation at x, with the cost as ``terms.J``)."""

    def evaluate(self, x) -> Any:
        """The terms at x (the problem may keep them in a workspace: the
        loop evaluates again at the x it returns after a failed search)."""

    def step(self, x, terms) -> Step:
        """The Newton step at x; raises ``numpy.linalg.LinAlgError`` (with
        the reason) where there is none."""

    def retract(self, x, v) -> Any:
        """x moved by the tangent vector v."""

    def accepted(self, step: Step, alpha: float) -> None:
        """Called after ``alpha * step`` was taken (state for the next step)."""


@dataclass(frozen=True)
class Outcome:
    """The end of :func:`minimize`: the state, its terms, the iterations used,
    whether a step said so (``final`` or ``stop``), that step's ``info``, and
    the reason when not converged."""

    x: Any
    terms: Any
    iterations: int
    converged: bool
    info: Any = None
    reason: str = ""


def minimize(problem: NewtonProblem, x, *, tol: float, max_iter: int) -> Outcome:
    """Safeguarded Newton from ``x``; see the module docstring."""
    terms = problem.evaluate(x)
    for it in range(1, max_iter + 1):
        try:
            st = problem.step(x, terms)
        except np.linalg.LinAlgError as exc:
            return Outcome(x, terms, it, False, reason=str(exc))
        if st.stop:
            return Outcome(x, terms, it, True, st.info)
        alpha = st.alpha
        J_old = terms.J
        while True:
            x_new = problem.retract(x, alpha * st.direction)
            terms_new = problem.evaluate(x_new)
            # accept a decrease, or a change at round-off level near the optimum
            if st.trusted or terms_new.J <= J_old + 1e-13 * abs(J_old):
                break
            alpha *= 0.5
            if alpha * st.size < 1e-3 * tol:
                return Outcome(x, problem.evaluate(x), it, False, reason="J does not decrease along the Newton step")
        x, terms = x_new, terms_new
        if st.final:
            return Outcome(x, terms, it, True, st.info)
        problem.accepted(st, alpha)
    return Outcome(x, terms, max_iter, False, reason="maximum number of iterations reached")
