"""Outliers: GNC-TLS on the set factor and robust kernels on per-pair factors.

Scenario: N = 100 stereo-like pairs, a fraction of r' replaced by points
uniform in a box of half-width 1.5 (gross outliers). Requirement: the
rotation within 2x the inlier-only ML error, and the outliers flagged.
Errors of single trials fluctuate, so the 2x is applied to the RMS over
6 seeds. Flagging: every gross outlier must be flagged (they are hundreds of
standard deviations off); among the inliers, the 0.99 chi-square(3)
threshold rejects ~1% (at most 4 of 80 with probability > 0.99, binomial).
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import gtsam
import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.factors.robust import tls_weights

from helpers import Scene, with_outliers, angle_between as angle

SEEDS = range(6)
N = 100


def _trial(seed, fraction, angle_deg=40.0):
    rng = np.random.default_rng(1000 * seed + int(100 * fraction))
    scene = Scene(rng, N, angle_deg=angle_deg)
    r, rp, V, Vp = scene.data(rng)
    rp_bad, inl = with_outliers(rng, rp, fraction)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)  # FNS on contaminated data: a reference only
        ref = gr.fns(r[inl], rp_bad[inl], V[inl], Vp[inl], tol=1e-14)
        ls = gr.fns(r, rp_bad, V, Vp)
    return scene, r, rp_bad, V, Vp, inl, angle(ref.R, scene.R), angle(ls.R, scene.R)


def _check(results, fraction):
    e_in = np.sqrt(np.mean([x[0] ** 2 for x in results]))
    e_rob = np.sqrt(np.mean([x[1] ** 2 for x in results]))
    assert e_rob <= 2.0 * e_in, (e_rob, e_in)
    n_out = int(round(fraction * N))
    for _, _, missed_outliers, rejected_inliers in results:
        assert missed_outliers == 0
        assert rejected_inliers <= 4 if n_out < 50 else rejected_inliers <= 3


@pytest.mark.parametrize("fraction", [0.2, 0.5])
def test_gnc_tls_recovers_rotation_and_flags_outliers(fraction):
    results = []
    for seed in SEEDS:
        scene, r, rp, V, Vp, inl, e_in, e_ls = _trial(seed, fraction)
        est = gr.fit_rotation(r, rp, V, Vp, robust="gnc-tls")
        assert est.converged and est.method == "gtsam-lm+gnc-tls"
        assert est.inliers.shape == (N,)
        results.append((e_in, angle(est.R, scene.R), int(np.sum(est.inliers & ~inl)), int(np.sum(~est.inliers & inl))))
        assert e_ls > 10 * e_in  # the non-robust estimate is really broken (so the test means something)
    _check(results, fraction)


@pytest.mark.parametrize("fraction", [0.2, 0.5])
def test_cauchy_kernel_on_pair_factors_recovers_rotation_and_flags_outliers(fraction):
    k = gtsam.noiseModel.mEstimator.Cauchy.Create(3.0)
    results = []
    for seed in SEEDS[:3]:  # ~0.5 s per fit (100 Python factors)
        scene, r, rp, V, Vp, inl, e_in, _ = _trial(seed, fraction)
        est = gr.fit_rotation(r, rp, V, Vp, robust=k)
        assert est.converged and est.method == "gtsam-lm+robust"
        results.append((e_in, angle(est.R, scene.R), int(np.sum(est.inliers & ~inl)), int(np.sum(~est.inliers & inl))))
    _check(results, fraction)


def test_gnc_tls_on_pose():
    rng = np.random.default_rng(21)
    scene = Scene(rng, N, t=[0.3, 0.1, -0.2])
    r, rp, V, Vp = scene.data(rng)
    rp_bad, inl = with_outliers(rng, rp, 0.3)
    est = gr.fit_pose(r, rp_bad, V, Vp, robust=gr.GncTlsParams())
    ref = gr.fit_pose(r[inl], rp_bad[inl], V[inl], Vp[inl])
    assert est.converged and np.all(est.inliers[~inl] == False)  # noqa: E712
    if np.array_equal(est.inliers, inl):  # same pairs -> the same ML estimate
        assert angle(est.R, ref.R) < 1e-9
        np.testing.assert_allclose(est.t, ref.t, atol=1e-9)
    assert angle(est.R, scene.R) < 2 * angle(ref.R, scene.R) + 1e-3


def test_gnc_tls_without_outliers_is_plain_ml():
    rng = np.random.default_rng(22)
    r, rp, V, Vp = Scene(rng, 60).data(rng)
    est = gr.fit_rotation(r, rp, V, Vp, robust="gnc-tls")
    ref = gr.fit_rotation(r, rp, V, Vp)
    if est.inliers.all():
        assert angle(est.R, ref.R) < 1e-9
    assert est.inliers.mean() >= 0.95


def test_gnc_tls_reports_non_convergence():
    rng = np.random.default_rng(23)
    scene = Scene(rng, N)
    r, rp, V, Vp = scene.data(rng)
    rp_bad, _ = with_outliers(rng, rp, 0.3)
    with pytest.warns(gr.ConvergenceWarning, match="no convergence in 2 iterations"):
        est = gr.fit_rotation(r, rp_bad, V, Vp, robust=gr.GncTlsParams(max_iterations=2))
    assert not est.converged


def test_tls_weights_follow_eq_14():
    c2, mu = 9.0, 0.5
    d2 = np.array([0.0, mu / (mu + 1) * c2, 6.0, 12.0, (mu + 1) / mu * c2, 1e6])
    w = tls_weights(d2, mu, c2)
    assert w[0] == 1.0 and w[1] == 1.0 and w[-1] == 0.0 and w[-2] == 0.0
    np.testing.assert_allclose(w[2:4], np.sqrt(c2 * mu * (mu + 1) / d2[2:4]) - mu)
    # continuous at both ends of the middle band
    eps = 1e-9
    lo, hi = mu / (mu + 1) * c2, (mu + 1) / mu * c2
    assert tls_weights(np.array([lo + eps]), mu, c2)[0] == pytest.approx(1.0, abs=1e-8)
    assert tls_weights(np.array([hi - eps]), mu, c2)[0] == pytest.approx(0.0, abs=1e-8)


# ---- the Cauchy kernel past its breakdown point: flagged, not a clean success
def _cauchy_fit(f, *args):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = f(*args, robust=gtsam.noiseModel.mEstimator.Cauchy.Create(3.0))
    return est, [w for w in caught if issubclass(w.category, gr.ConvergenceWarning)]


def test_cauchy_kernel_past_its_breakdown_point_is_flagged():
    """90% gross outliers, the trial of benchmarks/bench_breakdown.py (N = 100,
    f = 0.9, trial 5) where the kernel converged to a rotation 52x the
    inlier-only error away and said converged=True: it keeps 2 pairs, whose
    3 dof for 3 parameters cannot confirm anything (a wrong rotation fits two
    pairs chosen among 98 outliers as well as a right one)."""
    n, f, t = 100, 0.9, 5
    rng = np.random.default_rng(100_000 * n + 1000 * t + int(round(100 * f)))
    scene = Scene(rng, n, angle_deg=40.0)
    r, rp, V, Vp = scene.data(rng)
    rp_bad, inl = with_outliers(rng, rp, f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        e_in = angle(gr.fns(r[inl], rp_bad[inl], V[inl], Vp[inl], tol=1e-14).R, scene.R)
    est, cw = _cauchy_fit(gr.fit_rotation, r, rp_bad, V, Vp)
    assert angle(est.R, scene.R) > 10 * e_in  # a gross failure, so the test means something
    assert not est.converged and len(cw) == 1
    assert "pairs kept" in est.message and "breakdown" in est.message, est.message


@pytest.mark.parametrize("f", [gr.fit_rotation, gr.fit_pose])
def test_cauchy_kernel_with_kept_pairs_inconsistent_with_the_covariances_is_flagged(f):
    """20% gross outliers, but the covariances handed over are 1/4 of the
    true ones (sd 2x understated): the kernel keeps ~45 pairs whose 2J (~250)
    is far above the 0.999 range of 2J over kept pairs (~[85, 180], from
    ``fit.kept_chi_square_range``): flagged."""
    rng = np.random.default_rng(700)
    r, rp, V, Vp = Scene(rng, N, angle_deg=40.0).data(rng)
    rp_bad, _ = with_outliers(rng, rp, 0.2)
    est, cw = _cauchy_fit(f, r, rp_bad, V / 4, Vp / 4)
    assert not est.converged and len(cw) == 1
    assert "the kept pairs do not fit as their covariances say" in est.message, est.message


@pytest.mark.parametrize("f", [gr.fit_rotation, gr.fit_pose])
def test_cauchy_kernel_clean_fit_is_not_flagged(f):
    """The same data with the true covariances: the kept pairs' 2J is inside
    its range (checked here independently of the library's flag), and the
    fit is a clean success."""
    from scipy.stats import chi2

    from gtsam_rotfit.factors.robust import kept_chi_square_range

    rng = np.random.default_rng(700)
    r, rp, V, Vp = Scene(rng, N, angle_deg=40.0).data(rng)
    rp_bad, inl = with_outliers(rng, rp, 0.2)
    est, cw = _cauchy_fit(f, r, rp_bad, V, Vp)
    assert est.converged and not cw, est.message
    assert np.all(~est.inliers[~inl])
    # 2J of the kept pairs, recomputed with np.linalg.solve
    t = getattr(est, "t", np.zeros(3))
    e = rp_bad - r @ est.R.T - t
    S = Vp + np.einsum("ij,njk,lk->nil", est.R, V, est.R)
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(S, e[..., None])[..., 0])
    kept = d2 <= chi2.ppf(0.99, 3)
    np.testing.assert_array_equal(kept, est.inliers)
    lo, hi, _ = kept_chi_square_range(int(kept.sum()), 6 if hasattr(est, "t") else 3, chi2.ppf(0.99, 3))
    assert lo <= d2[kept].sum() <= hi


# ---- chi-square and gamma quantiles without scipy.stats
def test_quantiles_are_scipy_stats_bit_for_bit():
    """The thresholds from scipy.special are scipy.stats' numbers exactly (the
    same expressions; scipy.stats is only imported here, by the test)."""
    from scipy.stats import chi2, gamma

    from gtsam_rotfit.factors import robust

    q = np.array([1e-6, 0.005, 0.01, 0.5, 0.9, 0.95, 0.99, 0.995, 0.999, 1 - 1e-9])
    for dof in (1, 2, 3, 5, 7, 30, 297):
        assert np.array_equal(robust.chi2_quantile(q, dof), chi2.ppf(q, dof))
        x = chi2.ppf(q, dof)
        assert np.array_equal(robust._chi2_cdf(x, dof), chi2.cdf(x, dof))
    for shape, scale in ((0.7, 2.0), (14.6, 0.19), (300.0, 3.1)):
        assert np.array_equal(robust._gamma_quantile(q, shape, scale), gamma.ppf(q, shape, scale=scale))
    for p in (0.9, 0.99, 0.999):
        assert robust.GncTlsParams(inlier_probability=p).c2 == float(chi2.ppf(p, 3))
        assert gr.RansacParams(inlier_probability=p).c2 == float(chi2.ppf(p, 3))
    for m, dim, c2 in ((10, 3, 11.34), (200, 6, 7.81), (5000, 6, 16.27)):
        F = [chi2.cdf(c2, k) for k in (3, 5, 7)]
        mean1, var1 = 3.0 * F[1] / F[0], 15.0 * F[2] / F[0] - (3.0 * F[1] / F[0]) ** 2
        shrink = (3 * m - dim) / (3.0 * m)
        mean, var = m * mean1 * shrink, m * var1 * shrink
        want = gamma.ppf([0.5 * 1e-3, 1 - 0.5 * 1e-3], mean**2 / var, scale=var / mean)
        lo, hi, _ = robust.kept_chi_square_range(m, dim, c2, 1e-3)
        assert (lo, hi) == (float(want[0]), float(want[1]))


def test_the_fits_do_not_import_scipy_stats():
    """scipy.stats costs most of a second to import: the fits use scipy.special."""
    code = ("import sys\nimport numpy as np\nimport gtsam_rotfit as gr\n"
            "gr.fit_pose, gr.fit_rotation, gr.fit_similarity, gr.GncTlsParams().c2, gr.RansacParams().c2\n"
            "x = np.random.default_rng(0).normal(size=(20, 3))\n"
            "gr.fit_pose(x, x + 1.0, 1e-4 * np.eye(3), 1e-4 * np.eye(3), robust='ransac')\n"
            "print('scipy.stats' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "False", res.stderr + res.stdout
