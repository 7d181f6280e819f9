"""The shared safeguarded Newton loop on toy problems: the cap, the line
search, its failure, a failing step, and trusted steps taken in full."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gtsam_rotfit.estimators import safeguarded_newton as sn


@dataclass
class _T:
    J: float


class _Quadratic:
    """J(x) = (x - 3)^2 / 2 in 1-D; the step is scaled by `gain` (1: exact
    Newton; -1: uphill), capped at `cap` per step."""

    def __init__(self, gain=1.0, cap=np.inf, trusted=False, tol=1e-12):
        self.gain, self.cap, self.trusted, self.tol = gain, cap, trusted, tol
        self.taken = []

    def evaluate(self, x):
        return _T(0.5 * (x - 3.0) ** 2)

    def retract(self, x, v):
        return x + float(v[0])

    def step(self, x, t):
        d = np.array([self.gain * (3.0 - x)])
        size = abs(float(d[0]))
        return sn.Step(d, size, self.trusted, sn.step_cap(size, self.cap), final=size < self.tol)

    def accepted(self, st, alpha):
        self.taken.append(alpha * st.size)


def test_newton_converges_in_one_step_then_checks():
    out = sn.minimize(_Quadratic(), 0.0, tol=1e-12, max_iter=10)
    assert out.converged and out.x == 3.0 and out.iterations == 2


def test_cap_limits_each_step():
    p = _Quadratic(cap=0.5)
    out = sn.minimize(p, 0.0, tol=1e-12, max_iter=20)
    assert out.converged and abs(out.x - 3.0) < 1e-12
    np.testing.assert_allclose(p.taken[:6], 0.5)  # six capped steps cover the 3 units


def test_uphill_step_fails_with_a_reason():
    out = sn.minimize(_Quadratic(gain=-1.0), 0.0, tol=1e-8, max_iter=10)
    assert not out.converged and out.x == 0.0 and out.iterations == 1
    assert out.reason == "J does not decrease along the Newton step"


def test_trusted_step_is_taken_without_a_search():
    out = sn.minimize(_Quadratic(gain=-1.0, trusted=True), 0.0, tol=1e-8, max_iter=3)
    assert not out.converged and out.iterations == 3 and out.x != 0.0
    assert out.reason == "maximum number of iterations reached"


def test_failing_step_reports_its_reason():
    class Singular(_Quadratic):
        def step(self, x, t):
            raise np.linalg.LinAlgError("the Hessian is singular")

    out = sn.minimize(Singular(), 1.0, tol=1e-8, max_iter=5)
    assert not out.converged and out.iterations == 1 and out.reason == "the Hessian is singular"


def test_step_cap():
    assert sn.step_cap(0.0) == 1.0
    assert sn.step_cap(np.pi) == 0.25
    assert sn.step_cap(0.1) == 1.0
