"""The noise level sigma from optimal-correction residuals: consistency
against the known sigma, robustness to gross mismatches, integer (rounded) pixels,
the rectified estimator's trend removal, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from gtsam_rotfit.stereo import StereoRig, correct_matches, triangulate
from gtsam_rotfit.stereo import (
    QUANTIZATION_VARIANCE,
    estimate_noise_level,
    estimate_noise_level_rectified,
)

N = 3000
# relative standard deviation of the trimmed estimate of sigma: sqrt(0.8 / n)
# (module docstring; Monte Carlo 0.020 at n = 2000); tests allow 5 of them
REL_SD = np.sqrt(0.8 / N)
K = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])
B = 0.54


def rectified_rig():
    return StereoRig.from_opencv(K, K, np.eye(3), [-B, 0.0, 0.0], image_size=(1200, 360))


def true_matches(rng, n=N):
    """Pixels of random points 5-60 m in front of the rig, inside both images."""
    rig = rectified_rig()
    X = np.column_stack([rng.uniform(-10, 10, 4 * n), rng.uniform(-2, 2, 4 * n), rng.uniform(5, 60, 4 * n)])
    X = X[rig.visible(X)][:n]
    assert len(X) == n
    x1, x2 = rig.project(X)
    return rig, x1, x2


@pytest.mark.parametrize("sigma", [0.2, 1.0])
def test_consistent_on_the_correction_residuals(sigma):
    """triangulate's squared_error / sigma^2 is chi-square(1): the estimate recovers
    sigma, and the general (non-rectified) correction gives the same residuals."""
    rng = np.random.default_rng(1)
    rig, x1, x2 = true_matches(rng)
    o1, o2 = x1 + rng.normal(0, sigma, x1.shape), x2 + rng.normal(0, sigma, x2.shape)
    sp = triangulate(rig, o1, o2, sigma)
    est = estimate_noise_level(sp.squared_error)
    assert abs(est.sigma / sigma - 1) < 5 * REL_SD, est.message
    assert est.converged and not est.quantized and est.sigma_continuous == est.sigma
    # rectified rig: the residual is (y - y')^2 / 2 exactly
    np.testing.assert_allclose(sp.squared_error, (o1[:, 1] - o2[:, 1]) ** 2 / 2, rtol=1e-6, atol=1e-12)
    cm = correct_matches(rig.fundamental_matrix("opencv"), o1, o2)
    np.testing.assert_allclose(cm.squared_error, sp.squared_error, rtol=1e-6, atol=1e-12)
    # flags: 0.1% of the inliers by construction (binomial: 3 expected, < 15 at 5 sd)
    assert est.outliers.sum() < 15


def test_robust_to_gross_mismatches():
    """20% mismatches with vertical errors of 8-40 sigma: sigma unchanged (they are
    beyond the trimming bound), every one flagged, few inliers flagged."""
    rng = np.random.default_rng(2)
    sigma = 0.5
    rig, x1, x2 = true_matches(rng)
    o1, o2 = x1 + rng.normal(0, sigma, x1.shape), x2 + rng.normal(0, sigma, x2.shape)
    bad = rng.random(N) < 0.2
    o2[bad, 1] += rng.choice([-1, 1], bad.sum()) * rng.uniform(8, 40, bad.sum()) * sigma
    sq = triangulate(rig, o1, o2, sigma).squared_error
    est = estimate_noise_level(sq)
    # the inliers alone are (1 - 0.2) N: tolerance from their count
    assert abs(est.sigma / sigma - 1) < 5 * np.sqrt(0.8 / (0.8 * N)), est.message
    # a mismatch at 8 sigma in y has chi2 = (8 sigma + noise)^2 / (2 sigma^2) ~ 32 > 10.8
    assert est.outliers[bad].all()
    assert est.outliers[~bad].sum() < 15
    # the plain second moment is ruined by them
    assert np.sqrt(sq.mean()) > 3 * sigma
    np.testing.assert_allclose(est.chi2, sq / est.sigma**2)
    assert est.outliers.sum() == (est.chi2 > chi2.ppf(0.999, 1)).sum()


@pytest.mark.parametrize("sigma, bias", [(0.3, 0.02), (0.6, 0.013)])
def test_rounded_pixels(sigma, bias):
    """Integer keypoints (as ORB's): the median residual is 0, a MAD-type scale is 0,
    but the estimate gives sqrt(sigma^2 + 1/12) (the rounding noise, eq. 4) and the
    noise before rounding. `bias`: the shape bias of the trimming for a Gaussian +
    uniform (module docstring, Monte Carlo)."""
    rng = np.random.default_rng(3)
    rig, x1, x2 = true_matches(rng)
    o1 = np.round(x1 + rng.normal(0, sigma, x1.shape))
    o2 = np.round(x2 + rng.normal(0, sigma, x2.shape))
    sq = triangulate(rig, o1, o2, 1.0).squared_error
    if sigma < 0.4:
        # y - y' = n - n' + u - u', sd 0.59 px at sigma 0.3: |y - y'| < 1/2 for ~60%
        assert np.median(sq) == 0.0                   # what a median-based scale sees
    est = estimate_noise_level(sq, quantized="auto", pixels=(o1, o2))
    assert est.quantized
    eff = np.sqrt(sigma**2 + QUANTIZATION_VARIANCE)
    assert abs(est.sigma / eff - 1) < bias + 5 * REL_SD, (est.sigma, eff)
    # sigma_c^2 = sigma_eff^2 - 1/12: its relative error is (sigma_eff / sigma)^2 times larger
    tol = (eff / sigma) ** 2 * (bias + 5 * REL_SD)
    assert abs(est.sigma_continuous / sigma - 1) < tol, (est.sigma_continuous, sigma)
    # not declared quantized: the same second moment, no correction
    plain = estimate_noise_level(sq)
    assert plain.sigma == pytest.approx(est.sigma, rel=1e-12) and plain.sigma_continuous == plain.sigma


def test_rounded_exact_pixels_floor():
    """No noise but rounding: all-zero residuals are an error without `quantized`, and
    the floor sqrt(1/12) with it."""
    with pytest.raises(ValueError, match="quantized=True"):
        estimate_noise_level(np.zeros(50))
    est = estimate_noise_level(np.zeros(50), quantized=True)
    assert est.sigma == pytest.approx(np.sqrt(QUANTIZATION_VARIANCE)) and est.sigma_continuous == 0.0


def test_rectified_trend_removed():
    """A smooth vertical misalignment of the rectification (0.6 px RMS, quadratic in the
    position) is a calibration error, not noise: the rectified estimator removes it and
    recovers sigma; the raw estimate is inflated by it."""
    rng = np.random.default_rng(4)
    sigma = 0.15
    rig, x1, x2 = true_matches(rng)
    u = x1 / np.array([600.0, 180.0]) - 1.0
    shift = 0.5 * u[:, 0] ** 2 - 0.4 * u[:, 0] * u[:, 1] + 0.3 * u[:, 1] + 0.2
    o1, o2 = x1 + rng.normal(0, sigma, x1.shape), x2 + rng.normal(0, sigma, x2.shape)
    o2[:, 1] += shift
    est = estimate_noise_level_rectified(o1, o2)
    assert abs(est.sigma / sigma - 1) < 5 * REL_SD, est.message
    assert est.trend_rms == pytest.approx(np.sqrt(np.mean(shift**2)) / np.sqrt(2), rel=0.05)
    raw = estimate_noise_level_rectified(o1, o2, degree=-1)
    assert raw.sigma > 1.5 * sigma and raw.trend_rms == 0.0
    # with 10% mismatches the trend fit is trimmed as well
    bad = rng.random(N) < 0.1
    o2[bad, 1] += rng.choice([-1, 1], bad.sum()) * rng.uniform(3, 20, bad.sum())
    est = estimate_noise_level_rectified(o1, o2)
    assert abs(est.sigma / sigma - 1) < 5 * np.sqrt(0.8 / (0.9 * N)), est.message
    assert est.outliers[bad].mean() > 0.99


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(squared_error=[1.0]), "at least 2"),
        (dict(squared_error=[1.0, -1.0]), "non-negative"),
        (dict(squared_error=[1.0, np.nan]), "finite"),
        (dict(squared_error=np.ones((3, 3))), "shape"),
        (dict(squared_error=[1.0, 2.0], trim=0.3), "trim"),
        (dict(squared_error=[1.0, 2.0], quantized="auto"), "pixels"),
        (dict(squared_error=[1.0, 2.0], quantized="yes"), "quantized"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        estimate_noise_level(**kwargs)


def test_rectified_bad_input():
    with pytest.raises(ValueError, match="one shape"):
        estimate_noise_level_rectified(np.zeros((5, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="at least"):
        estimate_noise_level_rectified(np.zeros((5, 2)), np.zeros((5, 2)))


def test_spread_and_bias_as_documented():
    """Monte Carlo of the documented properties (module docstring): unbiased, relative
    standard deviation sqrt(0.8 / n) for Gaussian residuals; with rounding, the bias of
    the trimming's Gaussian tail (+2% at sigma = 0.3 px). 200 trials of n = 2000: the
    sample sd has a relative spread 1 / sqrt(2 * 199) = 5% (bounds: +/- 20%), the mean
    a spread of sd / sqrt(200)."""
    rng = np.random.default_rng(10)
    n, trials = 2000, 200
    for sigma, quantized, bias in ((0.5, False, 0.0), (0.3, True, 0.021)):
        est = []
        for _ in range(trials):
            y = rng.uniform(0, 100, n)
            y1, y2 = y + rng.normal(0, sigma, n), y + rng.normal(0, sigma, n)
            if quantized:
                y1, y2 = np.round(y1), np.round(y2)
            est.append(estimate_noise_level((y1 - y2) ** 2 / 2, quantized=quantized).sigma)
        rel = np.array(est) / np.sqrt(sigma**2 + (QUANTIZATION_VARIANCE if quantized else 0.0))
        sd = rel.std(ddof=1)
        # + 0.003: the documented bias is itself a Monte Carlo figure (300 trials, sd 0.0009)
        assert abs(rel.mean() - 1 - bias) < 4 * sd / np.sqrt(trials) + 0.003, (sigma, rel.mean())
        if not quantized:
            assert 0.8 * np.sqrt(0.8 / n) < sd < 1.2 * np.sqrt(0.8 / n), sd
