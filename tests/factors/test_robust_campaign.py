"""The realistic outlier campaign (tests/helpers/robust_campaign.py): every robust
option of fit_pose on KITTI-like frame pairs with stereo mismatches, temporal
mismatches, a second rigid motion and uniform-box outliers at 10-60%.

The rule: a fit reported as converged must be within the derived bound of the
ML fit on the true inliers; anything beyond (a gross failure) must be
flagged. The bound: with xi = Log(T_ref^-1 T) in the Pose3 tangent and C the
ML covariance of the reference, xi^T C^-1 xi <= the chi-square(6) 0.999
quantile (22.46). Two ML fits on inlier sets A and B that share most pairs
differ by a Gaussian whose covariance is C_B - C_A for B inside A, about
C_A f / (1 - f) when a fraction f of A is left out, at most C_A while f <= 1/2
(an inlier rejected by the 0.99 threshold or an outlier within it is such a
pair), so a right fit leaves the bound with probability below 1e-3.

The default run is small (a few seconds); the full campaign is ``slow``.
"""

from __future__ import annotations

import warnings

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

import gtsam_rotfit as gr
from helpers import OUTLIER_KINDS, frame_pair, pose_distance2

BOUND = float(chi2.ppf(0.999, 6))
OPTIONS = {
    "ransac": "ransac",
    "gnc-tls": "gnc-tls",
    "cauchy(3)": gtsam.noiseModel.mEstimator.Cauchy.Create(3.0),
}


def trial(kind, f, seed, n, options):
    """{option: (q, converged, failed tests)} for one frame pair."""
    d = frame_pair(np.random.default_rng(seed), n, kind, f)
    inl = d["inliers"]
    ref = gr.fit_pose(d["r"][inl], d["rp"][inl], d["V"][inl], d["Vp"][inl])
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        for name in options:
            est = gr.fit_pose(d["r"], d["rp"], d["V"], d["Vp"], robust=OPTIONS[name])
            failed = est.diagnostics.failed if est.diagnostics is not None else ()
            out[name] = (pose_distance2(est.R, est.t, ref), est.converged, failed)
    return out


def _fractions(kind, fractions):
    """The contamination levels of ``kind``: a second motion up to 40%, with as
    many distinct levels as the others (0.2, then 0.25 and 0.35 fill in for
    the levels above 0.4)."""
    if kind != "cluster":
        return tuple(fractions)
    capped = sorted({min(f, 0.4) for f in fractions})
    fill = [f for f in (0.2, 0.25, 0.35) if f not in capped][:len(fractions) - len(capped)]
    return tuple(sorted(capped + fill))


def _cases(fractions, seeds):
    for kind in OUTLIER_KINDS:
        for f in _fractions(kind, fractions):
            for seed in seeds:
                yield kind, f, 1000 * seed + int(round(100 * f))


def _check(results):
    silent = [(c, k, q) for c, res in results for k, (q, conv, _) in res.items() if conv and q > BOUND]
    assert silent == [], f"gross failures reported as converged: {silent}"


def test_campaign_small():
    """12 frame pairs of 100 points (10, 30, 60% of each kind; the second
    motion at 10, 30, 40%), the consensus options; no silent gross failure,
    and the consensus options converge wherever nothing in the data is
    ambiguous (every kind but the 40% second motion, which they flag)."""
    results = [((kind, f, seed), trial(kind, f, seed, 100, ("ransac", "gnc-tls")))
               for kind, f, seed in _cases((0.1, 0.3, 0.6), [0])]
    _check(results)
    for (kind, f, _), res in results:
        for name, (q, conv, failed) in res.items():
            if kind == "cluster" and f >= 0.4:
                assert "second" in failed, (kind, f, name)
            else:
                assert conv, (kind, f, name, failed)


def test_cauchy_kernel_past_breakdown_is_flagged():
    """The M-estimator option in the campaign's hardest default case: 60%
    temporal mismatches, from the all-pairs start."""
    res = trial("temporal", 0.6, 60, 100, ("cauchy(3)",))
    q, conv, _ = res["cauchy(3)"]
    assert not conv or q <= BOUND


@pytest.mark.slow
def test_campaign_full():
    """The full campaign: 4 kinds x 4 fractions (10-60%; second motion 10, 20, 30, 40%)
    x 5 seeds x 150 points, every robust option (the Cauchy kernel on 2
    seeds, ~1 s a fit)."""
    results = [((kind, f, seed), trial(kind, f, seed, 150, ("ransac", "gnc-tls")))
               for kind, f, seed in _cases((0.1, 0.3, 0.5, 0.6), range(5))]
    results += [((kind, f, seed), trial(kind, f, seed, 150, ("cauchy(3)",)))
                for kind, f, seed in _cases((0.1, 0.3, 0.6), range(2))]
    _check(results)
    conv = [res[k][1] for (kind, f, _), res in results for k in ("ransac", "gnc-tls") if k in res
            and not (kind == "cluster" and f >= 0.4)]
    assert np.mean(conv) >= 0.95
