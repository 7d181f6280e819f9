"""Property-based tests of FNS and renormalization on hard inputs.

The inputs (``helpers.make_hard_problem``): random rotations
including exactly 0 degrees, exactly 180 degrees (about random and
coordinate axes) and 180 - 10^-k degrees; per-point SPD covariances of
condition number up to 1e8 with random orientations, on one or both sides,
per point (sizes varying by up to 1e8 between pairs) or shared; coordinates from millimetres to kilometres
(``scale`` 1e-3 .. 1e3) with noise 1e-6 .. 1e-2 of the extent, covariances
then scaled independently by 1e-6 .. 1e6 (estimates must not depend on that
factor); points in a box, on a stereo-like patch in front of the origin, or on
a plane through the origin; N from 3 to 1000 here and 1e4 in a separate
bounded test.

What each check proves
----------------------
- No NaN or inf is ever returned (R, q, cost, covariance), R is a proper
  rotation, and ``converged`` is False exactly when a ConvergenceWarning was
  issued: failures are never silent.
- FNS, when it reports convergence, agrees with ``ml_points``: an
  independent maximum-likelihood solve of eq. (7) itself, with every true
  point an unknown (Schur-complement Gauss-Newton with the analytic Jacobian,
  plain numpy, started from the true rotation while FNS starts from SVD).
  This proves the answer is the ML optimum and not another stationary point
  or a stalled iterate (either would be off by a sizeable fraction of the
  KCR RMS angle, usually far more).
  Tolerance: 100 tol + 1e-12 rad, what FNS itself guarantees when it reports
  convergence (``estimators.iteration.run`` accepts its answer only if the Newton step
  |F^-1 grad J| there, the distance to the stationary point, is below that;
  a first version of this test used 2 tol, the last update's size, and found
  FNS answers up to ~10 x 2 tol away where the iteration contracts slowly)
  + 10 x the round-off floor of the data
  (``roundoff_floor``: the RMS motion of the stationary point of J under the
  first-order round-off of its gradient, which grows with the covariance
  condition number; the factor 10 covers unit constants and tails) + the
  reference's own last step + 4 eps for comparing rotation matrices. The
  floor is at most ~1e-5 of the KCR RMS angle on these inputs, so wherever
  100 tol is below 1e-3 of the KCR angle (the event "resolves 1e-3 of the
  KCR angle" counts those examples) the check resolves errors far smaller
  than the statistical error.
- The reported cost is J at the answer (recomputed with np.linalg.solve)
  within 10 x the first-order round-off of evaluating J
  (``cost_roundoff``), and J there equals J at the reference within the
  round-off of both plus the quadratic change 1/2 lambda_max(F) d^2 for the
  measured angle d between them: FNS's point is no worse than the
  independent optimum.
- Renormalization (not ML), when it reports convergence, is at a fixed point
  of its own iteration, checked by rebuilding V_a(q), M and N from their
  definitions (``renormalization_fixed_point``; one more step would move the
  rotation by < 2 tol + 10 x its round-off floor) -- the precise check --
  and is within 2 KCR RMS angles of the ML solve, a sanity bound against
  gross failures only: renormalization is not ML, and its difference from
  ML is of higher order in the noise, so its ratio to the KCR angle grows
  linearly with the noise. Measured on the worst case the slow run found
  (N = 37 on a plane, one side exact, the other a shared condition-1e5
  covariance): 0.90 at 1% noise, 0.25 at 0.3%, 0.08 at 0.1%, 0.008 at
  0.01% (median over 10 seeds 0.007 at 1%); a first bound of 0.5 failed
  there.
"""

from __future__ import annotations

import importlib
import pkgutil
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, event, example, given, settings, target
from hypothesis import strategies as st

import gtsam_rotfit as gr

from helpers import (
    EPS,
    angle_between,
    cost_independent,
    cost_roundoff,
    fisher_independent,
    full_covs,
    make_hard_problem,
    ml_points,
    renormalization_fixed_point,
    roundoff_floor,
)

TOL = 1e-10  # the estimators' default ``tol``

# Hypothesis mixes literal constants found in the project's modules loaded in
# sys.modules into the values it generates (hypothesis.internal.conjecture.
# providers._get_local_constants), so with derandomize=True the examples
# would still depend on which other tests ran first (found: the same test
# drew different examples alone and in the full suite). Importing every
# module of the package here makes them the same in both (the optional ones
# that cannot be imported, e.g. plotting without matplotlib, are skipped).
for _m in pkgutil.walk_packages(gr.__path__, "gtsam_rotfit."):
    if not _m.name.endswith("__main__"):
        try:
            importlib.import_module(_m.name)
        except ImportError:
            pass

KINDS = ["identity", "half_turn", "half_turn_axis", "near_half_turn", "random"]


def _settings(n):
    return settings(
        max_examples=n,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


@st.composite
def hard_problems(draw, n=st.one_of(st.integers(3, 10), st.integers(11, 100), st.integers(101, 1000))):
    return dict(
        n=draw(n),
        rotation=draw(st.sampled_from(KINDS)),
        scale=10.0 ** draw(st.floats(-3, 3)),
        rel_noise=10.0 ** draw(st.floats(-6, -2)),
        cond=10.0 ** draw(st.floats(0, 8)),
        cov_factor=10.0 ** draw(st.floats(-6, 6)),
        layout=draw(st.sampled_from(["box", "stereo", "plane"])),
        noise_free_side=draw(st.sampled_from([None, "r", "r_prime"])),
        shared=draw(st.booleans()),
        spread=draw(st.floats(0, 4)),
        seed=draw(st.integers(0, 2**32 - 1)),
    )


def _describe(params):
    """Hypothesis events (shown by --hypothesis-show-statistics): what was covered."""
    n = params["n"]
    event(f"N {'3' if n == 3 else '4-10' if n <= 10 else '11-100' if n <= 100 else '101-1000' if n <= 1000 else '1e4'}")
    event(f"condition {'>= 1e6' if params['cond'] >= 1e6 else '1e2-1e6' if params['cond'] >= 1e2 else '< 1e2'}")
    event(f"rotation {params['rotation']}")
    event(f"noise-free side {params['noise_free_side']}")
    event(f"scale {'<= 1e-2' if params['scale'] <= 1e-2 else '>= 1e2' if params['scale'] >= 1e2 else 'middle'}")


def _problem(params):
    _describe(params)
    params = dict(params)
    seed = params.pop("seed")
    return make_hard_problem(np.random.default_rng(seed), **params)


def _run(f, p, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = f(p["r"], p["rp"], p["V"], p["Vp"], **kw)
    conv_warnings = [w for w in caught if issubclass(w.category, gr.ConvergenceWarning)]
    return est, conv_warnings


def _check_sane(est, conv_warnings):
    """Never NaN/inf, a proper rotation, and non-convergence always announced."""
    assert np.isfinite(est.R).all() and np.isfinite(est.q).all() and np.isfinite(est.cost)
    np.testing.assert_allclose(est.R.T @ est.R, np.eye(3), atol=1e-14)
    assert np.linalg.det(est.R) > 0
    # a covariance, finite and positive definite; None only with converged=False
    assert est.covariance is not None or not est.converged
    if est.covariance is not None:
        assert np.isfinite(est.covariance).all()
        assert np.linalg.eigvalsh(0.5 * (est.covariance + est.covariance.T))[0] > 0
    assert est.converged == (len(conv_warnings) == 0), (est.message, conv_warnings)
    if not est.converged:
        assert "did not converge" in est.message or "max_iter" in est.message, est.message


def _reference(p):
    V, Vp = full_covs(p)
    R_ref, J_ref, C, last = ml_points(p["r"], p["rp"], V, Vp, p["R"])
    # the statistical error of the data: C was computed with the covariances
    # handed to the estimators, which are cov_factor times the true ones
    kcr = float(np.sqrt(np.trace(C) / p["cov_factor"]))
    return V, Vp, R_ref, J_ref, C, last, kcr


def check_fns(params, **kw):
    p = _problem(params)
    est, cw = _run(gr.fns, p, **kw)
    _check_sane(est, cw)
    if "safeguard" in est.message:
        event("fns: safeguard used")
    if not est.converged:
        event("fns: reported non-convergence")
        return
    V, Vp, R_ref, J_ref, C, last, kcr = _reference(p)
    d = angle_between(est.R, R_ref)
    floor = roundoff_floor(p["r"], p["rp"], V, Vp, R_ref)
    tol_angle = 100 * kw.get("tol", TOL) + 1e-12 + 10 * (floor + last) + 4 * EPS
    target(d / tol_angle, label="fns angle error / tolerance")
    target(d / kcr, label="fns angle error / KCR angle")
    if tol_angle < 1e-3 * kcr:
        event("fns check resolves 1e-3 of the KCR angle")
    assert d <= tol_angle, (d, tol_angle, kcr, est.message)
    # the reported cost is J at the answer, and the answer is no worse than the
    # reference's (J by np.linalg.solve; the full-form J_ref has the larger
    # round-off of the separate sides' condition numbers, so it is not used)
    J_est = cost_independent(p["r"], p["rp"], V, Vp, est.R)
    J_at_ref = cost_independent(p["r"], p["rp"], V, Vp, R_ref)
    slack_est = 10 * cost_roundoff(p["r"], p["rp"], V, Vp, est.R)
    slack_ref = 10 * cost_roundoff(p["r"], p["rp"], V, Vp, R_ref)
    assert abs(est.cost - J_est) <= slack_est, (est.cost, J_est, slack_est)
    lam_max = np.linalg.eigvalsh(fisher_independent(p["r"], p["rp"], V, Vp, R_ref))[-1]
    assert abs(J_est - J_at_ref) <= slack_est + slack_ref + 0.5 * lam_max * d**2, (J_est, J_at_ref)


def check_renormalization(params):
    p = _problem(params)
    est, cw = _run(gr.renormalization, p)
    _check_sane(est, cw)
    if not est.converged:
        event("renormalization: reported non-convergence")
        return
    V, Vp, R_ref, J_ref, C, last, kcr = _reference(p)
    R0 = gr.svd_rotation(p["r"], p["rp"]).R  # the library's anchor
    step, floor, _ = renormalization_fixed_point(p["r"], p["rp"], V, Vp, est.R, R0)
    assert step <= 2 * TOL + 10 * floor + 4 * EPS, (step, floor, est.message)
    d = angle_between(est.R, R_ref)
    target(d / kcr, label="renormalization - ML / KCR angle")
    assert d <= 2.0 * kcr, (d, kcr)
    # the reported cost is J at the answer, and not below the ML minimum
    J_est = cost_independent(p["r"], p["rp"], V, Vp, est.R)
    slack_est = 10 * cost_roundoff(p["r"], p["rp"], V, Vp, est.R)
    slack_ref = 10 * cost_roundoff(p["r"], p["rp"], V, Vp, R_ref)
    assert abs(est.cost - J_est) <= slack_est, (est.cost, J_est, slack_est)
    assert J_est >= cost_independent(p["r"], p["rp"], V, Vp, R_ref) - slack_est - slack_ref


EDGE_EXAMPLES = [
    # N = 3, exact half turn about a coordinate axis, condition 1e8, mm scale
    dict(n=3, rotation="half_turn_axis", scale=1e-3, rel_noise=1e-2, cond=1e8, cov_factor=1e-6, layout="stereo",
         noise_free_side=None, shared=False, seed=1),
    # exactly 0 degrees, km scale, condition 1e8, one side exact
    dict(n=3, rotation="identity", scale=1e3, rel_noise=1e-6, cond=1e8, cov_factor=1e6, layout="box",
         noise_free_side="r", shared=False, seed=2),
    # near 180 degrees on a plane, shared covariance, other side exact
    dict(n=10, rotation="near_half_turn", scale=1.0, rel_noise=1e-3, cond=1e8, cov_factor=1.0, layout="plane",
         noise_free_side="r_prime", shared=True, seed=3),
    # the safeguard cases of test_reliability_regressions: false convergence,
    # and the unbounded step into another basin (found by this test)
    dict(n=3, rotation="identity", scale=0.03, rel_noise=3e-3, cond=8e7, cov_factor=1.0, layout="plane",
         noise_free_side=None, shared=False, seed=29),
    dict(n=4, rotation="near_half_turn", scale=1.0, rel_noise=0.0031622776601683794, cond=8659643.233600654,
         cov_factor=1.0, layout="box", noise_free_side=None, shared=False, seed=263),
]


def _with_examples(test):
    for ex in EDGE_EXAMPLES:
        test = example(params=ex)(test)
    return test


@_with_examples
@_settings(1000)
@given(params=hard_problems())
def test_fns_converges_or_says_so_and_agrees_with_independent_ml(params):
    check_fns(params)


# found by the slow variant under OPENBLAS_CORETYPE=Haswell: the reference
# ml_points stopped 2.5e-11 rad from the optimum (test_reliability_regressions
# bug 11), FNS was right
@example(params=dict(n=125, rotation="identity", scale=1.0, rel_noise=0.01, cond=1.0, cov_factor=1e5, layout="box",
                     noise_free_side=None, shared=False, spread=0.0, seed=1))
@_settings(300)
@given(params=hard_problems())
def test_fns_at_tight_tolerance_converges_or_says_so_and_agrees(params):
    """tol = 1e-13, below the round-off floor of some inputs: FNS must then
    either meet it or report non-convergence (the false convergence of the
    Newton safeguard was found this way)."""
    check_fns(params, tol=1e-13)


# found under OPENBLAS_CORETYPE=Prescott while fixing ml_points (bug 11 of
# test_reliability_regressions): the points re-eliminated by a direct solve
# were off by eps cond(H_xx) |X| = 1e-8 against standard deviations of 1e-13,
# the reference stalled with J 0.04 above renormalization's
@example(params=dict(n=54, rotation="near_half_turn", scale=1.0, rel_noise=1e-06, cond=48696752.51658631,
                     cov_factor=1.0, layout="box", noise_free_side=None, shared=False, spread=3.0, seed=0))
@_with_examples
@_settings(600)
@given(params=hard_problems())
def test_renormalization_converges_or_says_so_and_is_at_its_fixed_point(params):
    check_renormalization(params)


@_settings(6)
@given(params=hard_problems(n=st.just(10_000)))
def test_large_n_fns_and_renormalization(params):
    check_fns(params)
    check_renormalization(params)


# -- slow variants: the same properties with many more examples (pytest -m slow)
@pytest.mark.slow
@_settings(10_000)
@given(params=hard_problems())
def test_slow_fns_many_examples(params):
    check_fns(params)


@pytest.mark.slow
@_settings(3000)
@given(params=hard_problems())
def test_slow_fns_tight_tolerance_many_examples(params):
    check_fns(params, tol=1e-13)


@pytest.mark.slow
@_settings(5000)
@given(params=hard_problems())
def test_slow_renormalization_many_examples(params):
    check_renormalization(params)


@pytest.mark.slow
@_settings(100)
@given(params=hard_problems(n=st.just(10_000)))
def test_slow_large_n(params):
    check_fns(params)
    check_renormalization(params)
