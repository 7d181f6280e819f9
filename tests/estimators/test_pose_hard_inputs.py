"""Property tests of the numpy exact-ML pose on the hard inputs of
``test_reliability_properties`` (rotations up to exactly 180 degrees, scales
1e-3..1e3, covariance conditions up to 1e8, noise-free sides, shared
covariances, planar layouts, inhomogeneous sizes): it converges or says so,
returns finite values, and when converged equals the independent ML solve
with all points kept (``ml_points_pose``).

Tolerance: the estimator stops when its Newton step is below tol = 1e-10 rad,
or at the round-off floor below 1e-6 standard deviations (STATIONARITY_TOL);
plus 10 x (the round-off floor of the stationary point + the reference's own
last step) + 4 eps, as the fits' property tests. The translation: the same in
its own standard deviation, plus the rotation difference times the lever arm
max|r_a| (t(R) = c'_w - R c_w), plus the round-off of t(R), a weighted mean
of coordinates of size ``scale_t`` (1e3 eps x scale_t, as check_fit_pose).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st

import gtsam_rotfit as gr
from gtsam_rotfit import pose_ml
from gtsam_rotfit.estimators.roundoff import STATIONARITY_TOL

from helpers import EPS, angle_between, full_covs, make_hard_problem, ml_points_pose, roundoff_floor
from .test_hard_inputs import _describe, _settings, hard_problems

TOL = 1e-10  # pose_ml's default


def check_pose_ml(params):
    _describe(params)
    params = dict(params)
    rng = np.random.default_rng(params.pop("seed"))
    p = make_hard_problem(rng, **params)
    t = params["scale"] * rng.uniform(-2, 2, 3)
    rp = p["rp"] + t
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = pose_ml(p["r"], rp, p["V"], p["Vp"])
    cw = [w for w in caught if issubclass(w.category, gr.ConvergenceWarning)]
    assert np.isfinite(est.R).all() and np.isfinite(est.t).all() and np.isfinite(est.cost)
    np.testing.assert_allclose(est.R.T @ est.R, np.eye(3), atol=1e-12)
    assert est.converged == (len(cw) == 0), (est.message, cw)
    event(f"converged {est.converged}")
    if not est.converged:
        return
    assert est.covariance is not None and np.isfinite(est.covariance).all()
    V, Vp = full_covs(p)
    R_ref, t_ref, J_ref, C, last = ml_points_pose(p["r"], rp, V, Vp, p["R"], t)
    floor = roundoff_floor(p["r"], p["rp"], V, Vp, R_ref)
    sd_R, sd_t = float(np.sqrt(np.trace(C[:3, :3]))), float(np.sqrt(np.trace(C[3:, 3:])))
    d = angle_between(est.R, R_ref)
    assert d <= TOL + STATIONARITY_TOL * sd_R + 10 * (floor + last) + 4 * EPS, (d, sd_R, floor, last, est.message)
    # t(R) = c'_w - R c_w with c_w a weighted centroid of the r_a: a rotation
    # difference d moves it by at most d max|r_a| (the lever arm)
    lever = float(np.linalg.norm(p["r"], axis=1).max())
    scale_t = max(np.abs(rp).max(), np.abs(t).max())
    dt = np.linalg.norm(est.t - t_ref)
    assert dt <= (TOL + STATIONARITY_TOL) * sd_t + (d + 10 * (floor + last)) * lever + 1e3 * EPS * scale_t, \
        (dt, sd_t, d, lever, est.message)


@_settings(200)
@given(params=hard_problems(n=st.one_of(st.integers(3, 10), st.integers(11, 100), st.integers(101, 1000))))
def test_pose_ml_converges_or_says_so_and_agrees_with_independent_ml(params):
    check_pose_ml(params)


@pytest.mark.slow
@_settings(2000)
@given(params=hard_problems())
def test_slow_pose_ml_many_examples(params):
    check_pose_ml(params)
