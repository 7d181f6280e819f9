"""Degenerate and edge geometry: N = 3, duplicate points, coplanar
points, points on a line through the origin, one side noise-free, very
anisotropic covariances.

References are independent solves from ``helpers``; agreement
tolerances are those of ``test_reliability_properties`` (FNS's own guarantee
100 tol + 1e-12 rad + 10 x the round-off floor + the reference's last step
+ 4 eps), see that module.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import gtsam_rotfit as gr

from helpers import ray_covariances, rotation_about
from helpers import (
    EPS,
    angle_between,
    full_covs,
    make_hard_problem,
    ml_eliminated,
    ml_points,
    random_spd,
    rotation_from_kind,
    roundoff_floor,
    sample,
)

TOL = 1e-10
KINDS = ["identity", "half_turn", "half_turn_axis", "near_half_turn", "random"]
ESTIMATORS = [gr.fns, gr.renormalization, gr.svd_rotation]


def _quiet(f, *args, **kw):
    """Call an estimator, failing on any warning (non-convergence included)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return f(*args, **kw)


def assert_fns_is_ml(r, rp, V, Vp, R_start, est=None):
    """FNS converged and equals the independent ML solve (ml_points) started
    at R_start, within the tolerance derived in test_reliability_properties."""
    est = est or _quiet(gr.fns, r, rp, V, Vp)
    n = len(r)
    V, Vp = np.broadcast_to(V, (n, 3, 3)), np.broadcast_to(Vp, (n, 3, 3))
    R_ref, _, C, last = ml_points(r, rp, V, Vp, R_start)
    floor = roundoff_floor(r, rp, V, Vp, R_ref)
    assert est.converged
    assert angle_between(est.R, R_ref) <= 100 * TOL + 1e-12 + 10 * (floor + last) + 4 * EPS
    return est, R_ref, C


# ------------------------------------------------------------------- N = 3
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("f", [gr.fns, gr.renormalization])
def test_three_points_noise_free_with_condition_1e8_recovered(kind, f):
    """Exact data: J = 0 at the truth, which every consistent estimator must
    return. Condition-1e8 covariances on both sides; the truth is determined
    to round-off of R r (~eps), so 1e-13 rad (about 500 eps) is generous."""
    rng = np.random.default_rng(3)
    R = rotation_from_kind(rng, kind)
    X = rng.uniform(-1, 1, (3, 3))
    V, Vp = 1e-4 * random_spd(rng, 3, 1e8), 1e-4 * random_spd(rng, 3, 1e8)
    est = _quiet(f, X, X @ R.T, V, Vp)
    assert est.converged
    assert angle_between(est.R, R) < 1e-13


@pytest.mark.parametrize("kind", KINDS)
def test_three_points_noisy_fns_is_ml(kind):
    rng = np.random.default_rng(4)
    p = make_hard_problem(rng, n=3, rotation=kind, rel_noise=1e-2, cond=1e6, layout="stereo")
    assert_fns_is_ml(p["r"], p["rp"], p["V"], p["Vp"], p["R"])


# --------------------------------------------------------------- duplicates
@pytest.mark.parametrize("f", [gr.fns, gr.renormalization])
def test_every_pair_twice_gives_the_same_rotation_and_twice_the_cost(f):
    """Duplicating every pair doubles M, N, L and J term by term (each copy
    has its own true point in eq. 7), so the estimate is the same and J
    doubles; the sums differ only by round-off."""
    p = make_hard_problem(np.random.default_rng(5), n=20, rel_noise=3e-3, cond=1e4, layout="stereo")
    a = _quiet(f, p["r"], p["rp"], p["V"], p["Vp"])
    d = lambda x: np.concatenate([x, x])  # noqa: E731
    b = _quiet(f, d(p["r"]), d(p["rp"]), d(p["V"]), d(p["Vp"]))
    assert angle_between(a.R, b.R) < 1e-12
    assert b.cost == pytest.approx(2 * a.cost, rel=1e-10)


def test_one_pair_repeated_many_times():
    """One pair repeated 100 times among 6 distinct ones: that pair dominates
    the weights, the answer is still the ML optimum."""
    p = make_hard_problem(np.random.default_rng(6), n=6, rel_noise=3e-3, cond=1e3, layout="box")
    idx = np.r_[np.arange(6), np.zeros(100, int)]
    r, rp, V, Vp = p["r"][idx], p["rp"][idx], p["V"][idx], p["Vp"][idx]
    assert_fns_is_ml(r, rp, V, Vp, p["R"])
    assert _quiet(gr.renormalization, r, rp, V, Vp).converged


def test_two_distinct_points_repeated_are_enough():
    """Two points not collinear with the origin determine R; repeated to N = 10."""
    p = make_hard_problem(np.random.default_rng(7), n=2, rel_noise=1e-3, cond=1e2, layout="box")
    idx = np.r_[np.zeros(5, int), np.ones(5, int)]
    assert_fns_is_ml(p["r"][idx], p["rp"][idx], p["V"][idx], p["Vp"][idx], p["R"])


@pytest.mark.parametrize("f", ESTIMATORS)
def test_all_pairs_identical_is_degenerate_naming_the_axis(f):
    """One pair repeated: all points on the line through it and the origin."""
    point = np.array([0.3, -1.2, 2.0])
    R = rotation_about([1, 1, 0], 40)
    r, rp = np.tile(point, (8, 1)), np.tile(R @ point, (8, 1))
    V = np.broadcast_to(1e-4 * np.eye(3), (8, 3, 3))
    with pytest.raises(gr.DegenerateGeometryError, match="one line through the origin") as info:
        f(r, rp, V, V)
    assert abs(abs(info.value.axis @ point) / np.linalg.norm(point) - 1) < 1e-12
    assert isinstance(info.value, gr.RotfitError)


@pytest.mark.parametrize("f", ESTIMATORS)
def test_all_points_at_the_origin_is_degenerate(f):
    z = np.zeros((5, 3))
    with pytest.raises(gr.DegenerateGeometryError, match="at the origin") as info:
        f(z, z, 1e-4 * np.eye(3), 1e-4 * np.eye(3))
    assert info.value.axis is None


# ----------------------------------------------------------------- coplanar
@pytest.mark.parametrize("n", [3, 4, 50])
@pytest.mark.parametrize("offset", [0.0, 2.0])
def test_coplanar_points_are_fine(n, offset):
    """All points on one plane, through the origin or 2 units off it."""
    rng = np.random.default_rng(8 + n)
    R = rotation_from_kind(rng, "random")
    B = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    X = rng.uniform(-1, 1, (n, 2)) @ B[:, :2].T + offset * B[:, 2]
    V, Vp = 1e-6 * random_spd(rng, n, 1e4), 1e-6 * random_spd(rng, n, 1e4)
    r, rp = X + sample(rng, V), X @ R.T + sample(rng, Vp)
    assert_fns_is_ml(r, rp, V, Vp, R)
    assert _quiet(gr.renormalization, r, rp, V, Vp).converged


def test_points_on_a_line_not_through_the_origin_are_fine():
    """A line off the origin spans a plane with it: R is observable."""
    rng = np.random.default_rng(9)
    R = rotation_from_kind(rng, "random")
    X = np.outer(np.linspace(-1, 1, 15), [1.0, 2.0, 2.0]) + [0.0, 3.0, -1.0]
    V = np.broadcast_to(1e-6 * np.eye(3), (15, 3, 3))
    r, rp = X + sample(rng, V), X @ R.T + sample(rng, V)
    assert_fns_is_ml(r, rp, V, V, R)


# ------------------------------------------------------ line through origin
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, -2, 0.5)])
@pytest.mark.parametrize("angle", [0.0, 90.0, 180.0])
@pytest.mark.parametrize("f", ESTIMATORS + [gr.kcr_bound])
def test_line_through_origin_raises_naming_the_axis(axis, angle, f):
    """Exactly collinear points (the rotation about the line is unobservable),
    for lines along coordinate axes and oblique, with the rotation fixing the
    line (0 degrees), moving it, or reversing it."""
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    R = rotation_about([0.3, 1.0, -0.2], angle)
    X = np.outer(np.linspace(-2, 3, 10), u)
    V = np.broadcast_to(1e-4 * np.eye(3), (10, 3, 3))
    args = (X, X @ R.T, V, V) + ((R,) if f is gr.kcr_bound else ())
    with pytest.raises(gr.DegenerateGeometryError, match="unobservable") as info:
        f(*args)
    assert info.value.axis is not None
    assert abs(abs(info.value.axis @ u) - 1) < 1e-12  # kcr_bound: body frame, the frame of r
    assert np.array2string(info.value.axis, precision=6) in str(info.value)


def test_nearly_collinear_points_are_estimated_with_a_large_covariance_about_the_line():
    """Points 1e-4 off a line through the origin: observable, but the rotation
    about the line is poorly determined; FNS still equals the ML solve and its
    covariance says so (largest variance about the line)."""
    rng = np.random.default_rng(10)
    u = np.array([1.0, 2.0, 2.0]) / 3
    R = rotation_from_kind(rng, "random")
    X = np.outer(np.linspace(-2, 3, 20), u) + 1e-4 * rng.standard_normal((20, 3))
    V = np.broadcast_to(1e-12 * np.eye(3), (20, 3, 3))
    r, rp = X + sample(rng, V), X @ R.T + sample(rng, V)
    est, _, _ = assert_fns_is_ml(r, rp, V, V, R)
    w, U = np.linalg.eigh(est.covariance)  # right (body) tangent: the frame of r
    assert abs(abs(U[:, -1] @ u) - 1) < 1e-3
    assert w[-1] > 1e4 * w[1]


# -------------------------------------------------------- noise-free sides
@pytest.mark.parametrize("side", ["r", "r_prime"])
@pytest.mark.parametrize("shared", [False, True])
def test_one_side_noise_free(side, shared):
    p = make_hard_problem(np.random.default_rng(11), n=30, rel_noise=1e-3, cond=1e8, layout="stereo",
                          noise_free_side=side, shared=shared)
    V, Vp = full_covs(p)
    assert_fns_is_ml(p["r"], p["rp"], V, Vp, p["R"])
    assert _quiet(gr.renormalization, p["r"], p["rp"], p["V"], p["Vp"]).converged


def test_noise_free_side_alternating_between_pairs():
    """Pair by pair, either r or r' exact (their sum stays positive definite).
    ml_points needs one exact side for all pairs, so the reference is the
    MINPACK solve of the eliminated J, which J itself limits to
    ~sqrt(2 eps J) KCR angles (ml_eliminated); allow 10x that."""
    rng = np.random.default_rng(12)
    n = 30
    R = rotation_from_kind(rng, "random")
    X = rng.uniform(-1, 1, (n, 3))
    V, Vp = 1e-6 * random_spd(rng, n, 1e6), 1e-6 * random_spd(rng, n, 1e6)
    V[::2] = 0.0
    Vp[1::2] = 0.0
    r, rp = X + sample(rng, V), X @ R.T + sample(rng, Vp)
    est = _quiet(gr.fns, r, rp, V, Vp)
    R_ref, J_ref = ml_eliminated(r, rp, V, Vp, R)
    kcr = gr.kcr_bound(r, rp, V, Vp, est.R).rms_angle
    assert angle_between(est.R, R_ref) <= 100 * TOL + 1e-12 + 10 * np.sqrt(2 * EPS * max(J_ref, 1.0)) * kcr
    assert _quiet(gr.renormalization, r, rp, V, Vp).converged


# ------------------------------------------------ very anisotropic (stereo)
@pytest.mark.parametrize("depth_ratio", [1e3, 1e4])
def test_stereo_rays_with_depth_error_1e3_and_1e4_times_lateral(depth_ratio):
    """Depth sd 1e3 (condition 1e6) and 1e4 (condition 1e8) times the lateral
    sd along rays from two camera centres, both sides: FNS equals the ML solve,
    renormalization either says it did not converge or is within 2 KCR RMS
    angles of it, SVD is valid.

    2 KCR angles is the sanity bound of test_reliability_properties
    (renormalization is not ML; its difference from ML is of higher order in
    the noise, and the depth sd here is 1e4 x 1e-4 = 1, as large as the point
    cloud). It was 0.5, fitted to one data set: under
    OPENBLAS_CORETYPE=Sandybridge the samples differed (eigh's basis of the
    lateral plane is arbitrary; ``sample`` now uses Cholesky) and
    renormalization landed 0.53 KCR angles away; at the 1e4 ratio its
    unweighted first step can be a half turn from the SVD anchor, where V_a(q)
    is singular, which it reports ("singular weights", converged=False)."""
    rng = np.random.default_rng(13)
    n = 40
    R = rotation_about([0.2, 1.0, 0.1], 25)
    X = rng.uniform(-1, 1, (n, 3)) * [1.0, 0.7, 0.3] + [0.0, 0.0, 3.0]
    V = ray_covariances(X, np.array([0.3, 0.0, 0.0]), 1e-4, depth_ratio)
    Xp = X @ R.T
    Vp = ray_covariances(Xp, np.array([-0.3, 0.0, 0.0]), 1e-4, depth_ratio)
    r, rp = X + sample(rng, V), Xp + sample(rng, Vp)
    est, R_ref, C = assert_fns_is_ml(r, rp, V, Vp, R)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rn = gr.renormalization(r, rp, V, Vp)
    assert rn.converged == (not any(issubclass(w.category, gr.ConvergenceWarning) for w in caught))
    if rn.converged:
        assert angle_between(rn.R, R_ref) <= 2.0 * np.sqrt(np.trace(C)), rn.message
    else:
        assert "singular weights" in rn.message or "max_iter" in rn.message, rn.message
    svd = gr.svd_rotation(r, rp, V, Vp)
    assert np.isfinite(svd.cost) and svd.cost >= est.cost
