"""The fits' consensus options (robust="ransac", "gnc-tls" from the
consensus; factors/robust_fit.py): the minimum-support rule, determinism,
agreement with the plain ML on clean data, the flags (small support, a second
motion, the kept pairs' chi-square), and the real frame pairs' failure
pattern rebuilt on synthetic KITTI-like pairs."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import gtsam_rotfit as gr
from gtsam_rotfit.estimators.consensus import RansacParams
from gtsam_rotfit.factors.robust_fit import min_support
from helpers import frame_pair, pose_distance2


def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, 3, 3))
    return scale * (A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3))


def _angle(Ra, Rb):
    return np.linalg.norm(Rotation.from_matrix(Ra @ Rb.T).as_rotvec())


def test_min_support_rule():
    """The smallest m at which the kept-pairs test rejects a chance consensus
    (module docstring of factors/robust_fit.py): 12 / 13 / 13 at c^2 =
    chi-square(3) 0.99; and it grows with the parameters."""
    c2 = RansacParams().c2
    assert (min_support(3, c2), min_support(6, c2), min_support(7, c2)) == (12, 13, 13)


def _clean(rng, n):
    d = frame_pair(rng, n, "box", 0.0)
    return d["r"], d["rp"], d["V"], d["Vp"], d


def test_ransac_on_clean_data_is_the_plain_ml():
    """Every pair an inlier at chi-square 0.99 is the usual case for 60 clean
    pairs; then the consensus ML is the plain ML to LM's stationarity."""
    rng = np.random.default_rng(7)
    r, rp, V, Vp, _ = _clean(rng, 60)
    ref = gr.fit_pose(r, rp, V, Vp)
    est = gr.fit_pose(r, rp, V, Vp, robust="ransac")
    assert est.converged and est.method == "gtsam-lm+ransac"
    assert est.diagnostics.failed == () and est.diagnostics.second_support < 13
    if est.inliers.all():
        assert pose_distance2(est.R, est.t, ref) < 1e-12
    else:
        assert est.inliers.mean() > 0.95


def test_ransac_is_deterministic_and_seeded():
    rng = np.random.default_rng(8)
    d = frame_pair(rng, 120, "temporal", 0.5)
    args = d["r"], d["rp"], d["V"], d["Vp"]
    a = gr.fit_pose(*args, robust="ransac")
    b = gr.fit_pose(*args, robust="ransac")
    c = gr.fit_pose(*args, robust="ransac", rng=np.random.default_rng(0))
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and np.array_equal(a.R, c.R)
    with pytest.raises(TypeError, match="Expected `rng` to be a numpy.random.Generator"):
        gr.fit_pose(*args, robust="ransac", rng=3)


@pytest.mark.parametrize("fit", ["rotation", "similarity"])
def test_rotation_and_similarity_ransac(fit):
    """The other two models on contaminated data: the consensus ML is within
    the chi-square(dim) 0.999 region of the ML on the true inliers."""
    from scipy.stats import chi2

    rng = np.random.default_rng(9)
    n, f = 80, 0.4
    R = Rotation.random(random_state=10).as_matrix()
    s = 1.7 if fit == "similarity" else 1.0
    t = np.array([0.3, -0.2, 0.5]) if fit == "similarity" else np.zeros(3)
    r = rng.uniform(-1, 1, (n, 3))
    V = _spd(rng, n, 1e-5)
    Vp = _spd(rng, n, 1e-5)
    rp = s * r @ R.T + t
    rp = rp + np.einsum("aij,aj->ai", np.linalg.cholesky(Vp + s * s * R @ V @ R.T), rng.standard_normal((n, 3)))
    bad = rng.random(n) < f
    rp[bad] = rng.uniform(-2, 2, (bad.sum(), 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        if fit == "rotation":
            ref = gr.fit_rotation(r[~bad], rp[~bad], V[~bad], Vp[~bad])
            est = gr.fit_rotation(r, rp, V, Vp, robust="ransac")
            xi = Rotation.from_matrix(ref.R.T @ est.R).as_rotvec()
            q, dim = xi @ np.linalg.solve(ref.covariance, xi), 3
        else:
            ref = gr.fit_similarity(r[~bad], rp[~bad], V[~bad], Vp[~bad])
            est = gr.fit_similarity(r, rp, V, Vp, robust="ransac")
            import gtsam

            xi = np.asarray(gtsam.Similarity3.Logmap(ref.similarity3.inverse().compose(est.similarity3)))
            q, dim = xi @ np.linalg.solve(ref.covariance, xi), 7
    assert est.converged, est.message
    assert q <= chi2.ppf(0.999, dim)


def test_too_small_a_support_is_flagged():
    """8 clean pairs fit a pose perfectly well but cannot test it."""
    rng = np.random.default_rng(11)
    r, rp, V, Vp, _ = _clean(rng, 8)
    with pytest.warns(gr.ConvergenceWarning, match="support too small to test the model: 8 of 8 pairs"):
        est = gr.fit_pose(r, rp, V, Vp, robust="ransac")
    assert not est.converged and est.diagnostics.failed == ("support",)
    assert est.diagnostics.min_support == 13


@pytest.mark.parametrize("robust", ["ransac", "gnc-tls"])
def test_two_motions_are_flagged_with_their_shares(robust):
    """A 40% cluster on a second rigid motion beside the 60% majority: the
    majority is returned, flagged, both shares in the diagnostics."""
    rng = np.random.default_rng(12)
    d = frame_pair(rng, 150, "cluster", 0.4)
    inl = d["inliers"]
    with pytest.warns(gr.ConvergenceWarning, match="a second, disjoint consensus"):
        est = gr.fit_pose(d["r"], d["rp"], d["V"], d["Vp"], robust=robust)
    ref = gr.fit_pose(d["r"][inl], d["rp"][inl], d["V"][inl], d["Vp"][inl])
    dg = est.diagnostics
    assert not est.converged and "second" in dg.failed
    assert dg.share == pytest.approx(inl.mean(), abs=0.05)
    assert dg.second_share == pytest.approx(1 - inl.mean(), abs=0.05)
    assert not np.any(dg.second_inliers & est.inliers)
    assert pose_distance2(est.R, est.t, ref) < 22.5  # chi-square(6) 0.999


def test_initial_is_one_more_hypothesis():
    """A given start is scored with the first batch: with one hypothesis in
    all, the prediction is the consensus when it is right."""
    rng = np.random.default_rng(13)
    d = frame_pair(rng, 100, "box", 0.9)  # 10 inliers: random 3-samples hit them rarely
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = d["R"], d["t"]
    params = RansacParams(max_hypotheses=1, batch=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        est = gr.fit_pose(d["r"], d["rp"], d["V"], d["Vp"], robust=params, initial=T)
    assert np.count_nonzero(est.inliers & d["inliers"]) >= 0.9 * d["inliers"].sum()


def _gnc_from_all_pairs_ml(r, rp, V, Vp):
    """GNC-TLS started from the ML over all pairs, outliers included (the
    start fit_pose used before the consensus): (R, t, GncResult)."""
    import gtsam

    from gtsam_rotfit.core.validation import validate_pairs
    from gtsam_rotfit.estimators.pose import centre_pose_data, solve_centred
    from gtsam_rotfit.factors.fit import RigidProblem, pose_from_centred
    from gtsam_rotfit.factors.lm import FAR_POLISH_TRUST, LM, default_lm_params, graph_of, optimize
    from gtsam_rotfit.factors.robust import GncTlsParams, gnc_tls

    data = validate_pairs(r, rp, V, Vp, check_geometry=False)
    centred, c, cp = centre_pose_data(data)
    R0, t0, _ = solve_centred(centred)
    problem = RigidProblem(centred, pose=True)
    x0 = gtsam.Pose3(gtsam.Rot3(R0), t0)
    lm = LM(default_lm_params(), graph_of([problem.base]), x0)

    def solve(w, x, at_opt=False):
        g = graph_of([problem.base.with_weights(w)])
        return problem.get(optimize(g, x, lm, problem.floor_of(w), FAR_POLISH_TRUST, at_opt)[0])

    res = gnc_tls(solve, problem.distances, solve(np.ones(data.n), x0, True), data.n, GncTlsParams(), 3)
    R, t, _ = pose_from_centred(res.state.rotation().matrix(), np.asarray(res.state.translation()), None, c, cp)
    return R, t, res


@pytest.mark.parametrize("f, seed", [(0.3, 0), (0.4, 13)])
def test_gnc_from_the_all_pairs_ml_graduates_into_a_wrong_basin_but_not_from_the_consensus(f, seed):
    """The failure pattern of the real KITTI frame pairs, rebuilt: from the ML
    over all pairs GNC-TLS settles on a small self-consistent wrong set (here
    9 pairs at 2.1 degrees and 1 m, and 61 pairs at 1.1 degrees, both with
    converged=True; on the real 13 -> 14 pair: 25 pairs at 2.3 degrees and 0.9
    m). From the consensus, GNC and RANSAC return the majority's motion, and
    GNC's truncated cost is never above the consensus'."""
    d = frame_pair(np.random.default_rng(seed), 150, "cluster", f)
    args = d["r"], d["rp"], d["V"], d["Vp"]
    inl = d["inliers"]
    ref = gr.fit_pose(*(a[inl] for a in args))
    R_old, t_old, res = _gnc_from_all_pairs_ml(*args)
    assert res.converged and pose_distance2(R_old, t_old, ref) > 100 * 22.46  # the old start: silently wrong
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        est = {k: gr.fit_pose(*args, robust=k) for k in ("ransac", "gnc-tls")}
    for k, e in est.items():
        q = pose_distance2(e.R, e.t, ref)
        assert q <= 22.46, (k, q)  # chi-square(6) 0.999: the ML on the true inliers' region
        assert e.converged or "second" in e.diagnostics.failed
    from gtsam_rotfit.estimators.hypotheses import mahalanobis2

    c2 = RansacParams().c2
    tls = {k: np.minimum(mahalanobis2(e.R, e.t, *args), c2).sum() for k, e in est.items()}
    assert tls["gnc-tls"] <= tls["ransac"] * (1 + 1e-9)


def test_kept_chi2_test_flags_understated_covariances_unless_switched_off():
    """Clean pairs whose pixel noise is 1.5x the covariances' (2J / dof ~ 2.2):
    the kept pairs' chi-square flags it; with kept_chi2_alpha=None it is only
    reported."""
    d = frame_pair(np.random.default_rng(14), 120, "temporal", 0.3, noise=1.5)
    args = d["r"], d["rp"], d["V"], d["Vp"]
    with pytest.warns(gr.ConvergenceWarning, match="the kept pairs do not fit as their covariances say"):
        est = gr.fit_pose(*args, robust="ransac")
    assert not est.converged and est.diagnostics.failed == ("chi2",)
    off = gr.fit_pose(*args, robust=RansacParams(kept_chi2_alpha=None))
    assert off.converged and "not tested: kept_chi2_alpha=None" in off.message
    assert np.array_equal(off.R, est.R)


def test_a_larger_consensus_outside_the_first_replaces_it():
    """Started (one hypothesis in all) on the motion of a 30% cluster, the
    first consensus is the cluster's; the search outside it finds the
    majority's, whose consensus over all pairs is the larger: it is reported."""
    d = frame_pair(np.random.default_rng(15), 120, "cluster", 0.3)
    args = d["r"], d["rp"], d["V"], d["Vp"]
    inl = d["inliers"]
    car = gr.fit_pose(*(a[~inl] for a in args))
    T_car = np.eye(4)
    T_car[:3, :3], T_car[:3, 3] = car.R, car.t
    ref = gr.fit_pose(*(a[inl] for a in args))
    params = RansacParams(max_hypotheses=1, batch=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        est = gr.fit_pose(*args, robust=params, initial=T_car, rng=np.random.default_rng(3))
    assert "which it outnumbers: 1x" in est.message
    assert pose_distance2(est.R, est.t, ref) <= 22.46
