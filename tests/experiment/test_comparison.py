"""The comparison suite: the paper's claims (section 7, figure 4) as statistical
assertions on the default geometry, with the real stereo pipeline (pixel noise ->
optimal correction -> triangulation -> predicted covariances, eq. 47).

Every tolerance is a multiple of a Monte Carlo standard error computed from the
trials themselves (k = 4 for two-sided checks, so a correct implementation fails
with probability ~6e-5 per check; the seeds are fixed, so the outcome is
deterministic). The default run uses 300 trials at the smallest and the largest
noise level; the paper's full setting (1000 trials, 8 levels) is the ``slow`` test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest


from gtsam_rotfit.experiment import METHODS, ExperimentConfig, run_experiment

K = 4.0  # standard errors allowed for a two-sided check


def _run(trials, sigmas, seed, jobs=1):
    cfg = ExperimentConfig(sigmas=sigmas, trials=trials, seed=seed, methods=METHODS)
    return run_experiment(cfg, jobs=jobs)


@pytest.fixture(scope="module")
def fast():
    return _run(300, (0.25, 2.0), seed=20240601)


@pytest.fixture(scope="module")
def full():
    return _run(1000, ExperimentConfig().sigmas, seed=1, jobs=2)


def _k(res, m):
    return res.method_index(m)


# ------------------------------------------------------------ the assertions
def check_svd_far_above_kcr(res):
    """(1) the isotropic method is far from optimal: at every sigma its E exceeds
    1.5 x KCR by more than K standard errors (measured ratio ~4 on this geometry)."""
    k = _k(res, "svd")
    for i, s in enumerate(res.sigmas):
        assert res.rms[i, k] - K * res.rms_se[i, k] > 1.5 * res.kcr[i], (s, res.rms[i, k], res.kcr[i])


def check_optimal_at_kcr_at_small_sigma(res, method):
    """FNS (and the GTSAM factor) attain the bound to first order: at the smallest
    sigma, |E - E_KCR| < K SE(E). (At larger sigma E rises above the bound by
    second-order terms, ~5 percent at 1 px here; not asserted.)"""
    k = _k(res, method)
    i = int(np.argmin(res.sigmas))
    assert abs(res.rms[i, k] - res.kcr[i]) < K * res.rms_se[i, k], (res.rms[i, k], res.kcr[i], res.rms_se[i, k])


def check_fns_not_worse_than_renormalization(res):
    """(3) vs (2): paired on the same draws, the mean of |Δq_FNS|^2 - |Δq_renorm|^2
    is not significantly positive at any sigma (one-sided, K SE)."""
    d, se = res.paired_difference("fns", "renormalization")
    assert (d < K * se).all(), (d, se)
    return d, se


def check_gtsam_equals_fns(res):
    """The GTSAM factor's answer equals FNS in every trial: both minimize the same
    J, so their |Δq|^2 agree to the optimizers' tolerances. Tolerance: 1e-3 of
    the trial's own error plus 1e-14 (a difference of a few 1e-8 rad in the
    rotation changes |Δq|^2 ~ 1e-6 by far less)."""
    a = res.sq_error[:, :, _k(res, "gtsam-lm")]
    b = res.sq_error[:, :, _k(res, "fns")]
    assert np.all(np.abs(a - b) <= 1e-3 * b + 1e-14), np.max(np.abs(a - b) / b)
    ca = res.chi2[:, :, _k(res, "gtsam-lm")]
    cb = res.chi2[:, :, _k(res, "fns")]
    assert np.allclose(ca, cb, rtol=1e-6), np.max(np.abs(ca - cb) / cb)


def check_mean_chi2(res):
    """2J at the ML estimate is chi-square with 3N - 3 dof to first order: the mean
    over T trials is within K sqrt(2 (3N - 3) / T) of 3N - 3 at every sigma."""
    k = _k(res, "fns")
    T = res.sq_error.shape[1]
    se = math.sqrt(2 * res.dof / T)
    assert np.all(np.abs(res.mean_chi2[:, k] - res.dof) < K * se), (res.mean_chi2[:, k], res.dof, se)


def check_ellipsoid_prediction(res):
    """Eq. (47) predicts the triangulation errors: measured vertical : horizontal :
    depth ratios equal the predicted ones within K SE at every sigma."""
    dev = np.abs(res.ellipsoid_measured - res.ellipsoid_predicted)[:, 1:]
    assert np.all(dev < K * res.ellipsoid_measured_se[:, 1:]), (res.ellipsoid_measured, res.ellipsoid_predicted)
    assert res.ellipsoid_predicted[2] > 3.0  # depth error several times the lateral one


# ------------------------------------------------------------------ fast run
def test_all_trials_converged(fast):
    assert fast.trial_converged.all()


def test_svd_far_above_kcr(fast):
    check_svd_far_above_kcr(fast)


def test_fns_at_kcr_at_small_sigma(fast):
    check_optimal_at_kcr_at_small_sigma(fast, "fns")


def test_gtsam_at_kcr_at_small_sigma(fast):
    check_optimal_at_kcr_at_small_sigma(fast, "gtsam-lm")


def test_gtsam_equals_fns_in_every_trial(fast):
    check_gtsam_equals_fns(fast)


def test_fns_not_worse_than_renormalization(fast):
    check_fns_not_worse_than_renormalization(fast)


def test_mean_chi2_is_3n_minus_3(fast):
    check_mean_chi2(fast)


def test_ellipsoid_prediction(fast):
    check_ellipsoid_prediction(fast)


def test_assertions_can_fail(fast):
    """The checks are not vacuous: each rejects a plainly wrong result."""
    from dataclasses import replace

    with pytest.raises(AssertionError):
        check_svd_far_above_kcr(replace(fast, rms=fast.rms * 0 + fast.kcr[:, None]))
    with pytest.raises(AssertionError):
        check_optimal_at_kcr_at_small_sigma(replace(fast, kcr=fast.kcr * 1.2), "fns")
    sq = fast.sq_error.copy()
    sq[:, :, _k(fast, "fns")] *= 1.05
    with pytest.raises(AssertionError):
        check_fns_not_worse_than_renormalization(replace(fast, sq_error=sq))
    with pytest.raises(AssertionError):
        check_mean_chi2(replace(fast, mean_chi2=fast.mean_chi2 * 1.05))
    with pytest.raises(AssertionError):
        check_ellipsoid_prediction(replace(fast, ellipsoid_predicted=fast.ellipsoid_predicted * [1, 1, 1.05]))


# ------------------------------------------------------------------ full run
@pytest.mark.slow
def test_full_experiment(full):
    """The paper's setting: 1000 trials at each of 8 noise levels, all methods."""
    assert full.trial_converged.all()
    check_svd_far_above_kcr(full)
    check_optimal_at_kcr_at_small_sigma(full, "fns")
    check_fns_not_worse_than_renormalization(full)
    check_mean_chi2(full)
    check_ellipsoid_prediction(full)
    check_optimal_at_kcr_at_small_sigma(full, "gtsam-lm")
    check_gtsam_equals_fns(full)
    # The paper's claim (3) "slightly better" than (2): at the largest sigma the
    # paired difference is significantly negative.
    d, se = full.paired_difference("fns", "renormalization")
    assert d[-1] < -3 * se[-1], (d, se)
