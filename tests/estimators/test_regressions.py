"""Regression tests for the bugs found by the reliability work.

Each test names the bug it pins down; the inputs are the smallest found to
trigger it.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import gtsam_rotfit as gr
from gtsam_rotfit.core import linalg as la

from helpers import angle_between, cost_independent, ml_eliminated, sample


def needles(n, seed, cond=1e8, var=1e-4):
    """Covariances of far points: sd along a random 'ray' sqrt(cond) times the
    sd across it (two equal small eigenvalues), condition number ``cond``."""
    Q = Rotation.random(n, random_state=seed).as_matrix()
    C = np.einsum("nij,j,nkj->nik", Q, var * np.array([1.0, 1.0 / cond, 1.0 / cond]), Q)
    return 0.5 * (C + np.swapaxes(C, 1, 2))


def needle_problem(seed, n=50, cond=1e8):
    """One side exact, the other with needle covariances of condition ``cond``."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 3))
    R = Rotation.random(random_state=seed).as_matrix()
    Vp = needles(n, seed + 100, cond)
    V = np.zeros_like(Vp)
    return dict(R=R, r=X, rp=X @ R.T + sample(rng, Vp), V=V, Vp=Vp)


# -- bug 1: validation rejected covariances of condition number ~2e7 as singular
def test_relative_min_eigenvalue_is_a_condition_number_test():
    """It must lie in [1/(9 cond), 1/cond] (its docstring), up to eps * cond
    round-off, for condition numbers up to 1e12, including two small
    eigenvalues (where a cofactor determinant has no correct digit)."""
    rng = np.random.default_rng(0)
    for cond in [1e2, 1e6, 1e8, 1e10, 1e12]:
        for small in ["one", "two"]:
            n = 500
            Q = Rotation.random(n, random_state=int(rng.integers(1000))).as_matrix()
            mid = np.full(n, 1.0 / cond) if small == "two" else 10 ** rng.uniform(-np.log10(cond), 0, n)
            ev = np.stack([np.ones(n), mid, np.full(n, 1.0 / cond)], axis=-1)
            S = np.einsum("nij,nj,nkj->nik", Q, ev, Q)
            x = la.relative_min_eigenvalue(la.to_sym6(S))
            slack = 1 + 100 * np.finfo(float).eps * cond
            assert np.all(x <= slack / cond) and np.all(x >= 1 / (9 * cond * slack)), (cond, small)


@pytest.mark.parametrize("f", [gr.fns, gr.svd_rotation])
def test_noise_free_side_with_needle_covariances_is_accepted(f):
    """Found by the property test: r exact, r' with covariances of condition
    number 1e8 (depth sd 1e4 x lateral) was rejected as 'a singular summed
    covariance'; the old test compared det with (tr/3)^3, i.e. 27 l1 l2 / l3^2,
    which rejects two small eigenvalues already at condition ~2e7, and took
    det from cofactors, which has no correct digit there."""
    p = needle_problem(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = f(p["r"], p["rp"], p["V"], p["Vp"])
    assert est.converged and np.isfinite(est.R).all() and np.isfinite(est.cost)
    assert np.isfinite(gr.kcr_bound(p["r"], p["rp"], p["V"], p["Vp"], est.R).rms_angle)


def test_truly_singular_summed_covariance_still_rejected():
    """Condition number 1e14 (beyond the documented ~1e13) is singular."""
    p = needle_problem(1, n=10, cond=1e14)
    with pytest.raises(ValueError, match="summed covariance.*index 0"):
        gr.fns(p["r"], p["rp"], p["V"], p["Vp"])


# -- bug 2: the weights W = Sigma^-1 were computed by cofactors (11% error at cond 1e8)
def test_inverse_is_accurate_to_eps_times_condition_number():
    """Backward-stable inversion is accurate to ~eps * cond relative (normwise);
    allow 100x. The cofactor inverse it replaces had 1e-1 error at cond 1e8
    with two small eigenvalues (1e-8 relative expected)."""
    eps = np.finfo(float).eps
    for cond in [1e4, 1e8, 1e10]:
        S = needles(2000, 7, cond, var=1.0)
        W, d = la.inv(la.to_sym6(S))
        ref = np.linalg.inv(S)
        err = np.linalg.norm(la.from_sym6(W) - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))
        assert err.max() < 100 * eps * cond, cond
        assert np.abs(d * cond**2 - 1).max() < 100 * eps * cond, cond  # det = 1 / cond^2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fns_with_needle_covariances_equals_independent_ml(seed):
    """r exact, r' with condition-1e8 needles. Before the fix FNS reported
    converged=True with J wrong by ~1e-3 relative and R off by 1-3% of the KCR
    RMS angle. Tolerances: the weights are now exact to ~eps * cond = 2e-8
    relative, which moves J by as much (allow 100x: 2e-6) and the estimate by
    that fraction of its statistical error (allow 500x: 1e-5 of the KCR RMS
    angle; the old error was 1e3 times larger)."""
    p = needle_problem(seed)
    est = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    R_ref, J_ref = ml_eliminated(p["r"], p["rp"], p["V"], p["Vp"], p["R"])
    kcr = gr.kcr_bound(p["r"], p["rp"], p["V"], p["Vp"], est.R).rms_angle
    assert est.converged
    assert angle_between(est.R, R_ref) < 1e-5 * kcr
    assert est.cost == pytest.approx(J_ref, rel=2e-6)
    assert est.cost == pytest.approx(cost_independent(p["r"], p["rp"], p["V"], p["Vp"], est.R), rel=2e-6)


def test_renormalization_converges_with_needle_covariances():
    """With the inaccurate cofactor weights renormalization ran into max_iter
    (100) on this input; with exact weights it converges in ~5 iterations to
    within its usual distance of FNS (a few % of the KCR angle; it is not ML)."""
    p = needle_problem(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = gr.renormalization(p["r"], p["rp"], p["V"], p["Vp"])
    assert est.converged and est.iterations < 20
    f = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    assert angle_between(est.R, f.R) < 0.1 * gr.kcr_bound(p["r"], p["rp"], p["V"], p["Vp"], f.R).rms_angle


# -- bug 3: the safeguard claimed convergence when its line search, not the
#    Newton step, had become small
def _safeguard_case(seed):
    from helpers import make_hard_problem

    return make_hard_problem(np.random.default_rng(seed), n=3, rotation="identity", scale=0.03, rel_noise=3e-3,
                             cond=8e7, layout="plane")


@pytest.mark.parametrize("seed", [29, 50])
def test_safeguard_never_claims_convergence_away_from_the_optimum(seed):
    """Found by the property test: covariances of condition ~1e8, FNS's own
    iteration stops ('cost increased'), the Gauss-Newton safeguard crawls
    (its Hessian misses the rotation dependence of Sigma) and then reported
    converged=True 1.2e-7 rad (1147 tol) from the optimum: its test was
    alpha * |step| < tol, and J, which the line search consults, no longer
    resolves such steps. Converged must mean |full step| < tol; the result
    is then within ~2 tol + round-off of the independent solve (the
    round-off floor of these data is < 1e-14 rad)."""
    from helpers import full_covs, ml_points

    p = _safeguard_case(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        est = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    V, Vp = full_covs(p)
    R_ref, *_ = ml_points(p["r"], p["rp"], V, Vp, p["R"])
    if est.converged:
        assert angle_between(est.R, R_ref) < 2e-10 + 1e-14
    else:
        assert "did not converge" in est.message


@pytest.mark.parametrize("seed", [29, 50])
def test_safeguard_converges_quickly(seed):
    """The same inputs: the Gauss-Newton Hessian is a factor ~4 off there
    (it misses the rotation dependence of Sigma) and took 35-74
    line-searched steps; with the difference Hessian of the exact gradient
    the safeguard converges in a few."""
    p = _safeguard_case(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    assert est.converged and est.iterations < 20


# -- bug 4: points on a line through the origin were only caught when the
#    rotation maps the line onto itself
LINE_AXIS = np.array([1.0, 2.0, 2.0]) / 3


def _line_case(noise_r=0.0, noise_rp=0.0, offset=None):
    from helpers import rotation_about

    rng = np.random.default_rng(5)
    X = np.outer(np.linspace(-2, 3, 12), LINE_AXIS)
    if offset is not None:
        X = X + offset
    R = rotation_about([0, 0, 1], 90)  # moves the line: r on u, r' on R u
    V = np.broadcast_to(1e-4 * np.eye(3), (12, 3, 3))
    return X + noise_r * rng.standard_normal(X.shape), X @ R.T + noise_rp * rng.standard_normal(X.shape), V, R


@pytest.mark.parametrize("f", [gr.fns, gr.renormalization, gr.svd_rotation, gr.fit_rotation])
def test_line_through_origin_moved_by_the_rotation_is_degenerate(f):
    """Found by the edge tests: all r on a line through the origin and r' on
    its image under a 90-degree turn. The check stacked r and r', which then
    span a plane, so it passed; fns reported converged=True with an
    arbitrary rotation about the line and a covariance with a negative
    eigenvalue (-1.2e-6) next to 7.7e10. Each side is now checked alone."""
    r, rp, V, _ = _line_case()
    with pytest.raises(gr.DegenerateGeometryError, match=r"`r` lie on one line through the origin") as info:
        f(r, rp, V, V)
    assert abs(abs(info.value.axis @ LINE_AXIS) - 1) < 1e-12
    assert np.array2string(info.value.axis, precision=6) in str(info.value)


def test_one_side_on_a_line_is_degenerate():
    """r exact and on a line through the origin, r' noisy: r' - R r does not
    depend on a rotation about that line (R -> R Rot(u, t)), so only the
    covariances would pick it. Also r generic and r' on a line."""
    r, rp, V, _ = _line_case(noise_rp=1e-3)
    with pytest.raises(gr.DegenerateGeometryError, match="`r` lie on one line"):
        gr.fns(r, rp, np.zeros((3, 3)), V)
    r, rp, V, R = _line_case(noise_r=1e-3)
    with pytest.raises(gr.DegenerateGeometryError, match="`r_prime` lie on one line") as info:
        gr.fns(r, rp, V, np.zeros((3, 3)))
    assert abs(abs(info.value.axis @ (R @ LINE_AXIS)) - 1) < 1e-12  # in the frame of r'


def test_pose_with_points_on_a_line_moved_by_the_rotation_is_degenerate():
    """The same for fit_pose (any line, through the centroid)."""
    r, rp, V, _ = _line_case(offset=np.array([0.5, -1.0, 2.0]))
    with pytest.raises(gr.DegenerateGeometryError, match="`r` lie on one line"):
        gr.fit_pose(r, rp + [1.0, 2.0, 3.0], V, V)
    gr.fit_rotation(r, rp, V, V)  # about the origin the rotation is observable


# -- bug 5: an unbounded safeguard step jumped to another basin
def test_safeguard_step_is_bounded_and_stays_in_the_basin():
    """Found by the property test (targeting the error / KCR ratio): N = 4,
    covariance condition 8.7e6, 180 - eps degrees. FNS's own step raises J, the
    safeguard starts at the SVD estimate (7 mrad from the truth, J 2.9e5),
    whose Hessian is indefinite there; its Gauss-Newton steps were 2.4, 8.4,
    25.9 and 61 rad long, the 25.9 rad one was accepted in full (Exp wraps it
    around), and the result was converged=True at a stationary point 0.9 rad
    from the ML optimum with J = 1.7e5 against 4.97 (355 KCR angles off). Steps
    are now at most a quarter turn."""
    from helpers import full_covs, make_hard_problem, ml_points

    params = dict(n=4, rotation="near_half_turn", scale=1.0, rel_noise=0.0031622776601683794,
                  cond=8659643.233600654, cov_factor=1.0, layout="box", noise_free_side=None, shared=False)
    p = make_hard_problem(np.random.default_rng(263), **params)
    V, Vp = full_covs(p)
    R_ref, J_ref, *_ = ml_points(p["r"], p["rp"], V, Vp, p["R"])
    est = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    assert est.converged
    assert angle_between(est.R, R_ref) < 1e-10
    assert est.cost == pytest.approx(J_ref, rel=1e-8)


def test_safeguard_from_a_spurious_basin_takes_the_second_start():
    """Found by the property test after the layout change (hypothesis drew
    new examples): N = 11 on a plane, one shared covariance of condition
    6.5e7, 1% noise. FNS's own iteration raises J, the Newton safeguard from
    its best point converges -- to a spurious minimum 0.072 rad (14.6 KCR
    angles) from the ML optimum, with J = 207 against 14.4 -- and that was
    reported as converged; fit_rotation, started there, agreed. The second
    start from renormalization now runs whenever the safeguard did, and the
    lower J is kept. Tolerance: the property test's own for this case
    (100 tol + 1e-12 + its round-off floors = 1.0e-8 rad)."""
    from helpers import full_covs, make_hard_problem, ml_points

    params = dict(n=11, rotation="identity", scale=1.0, rel_noise=0.01, cond=64938163.15762113, cov_factor=1.0,
                  layout="plane", noise_free_side=None, shared=True, spread=0.0)
    p = make_hard_problem(np.random.default_rng(91), **params)
    V, Vp = full_covs(p)
    R_ref, J_ref, *_ = ml_points(p["r"], p["rp"], V, Vp, p["R"])
    for f in (gr.fns, gr.fit_rotation):
        est = f(p["r"], p["rp"], p["V"], p["Vp"])
        assert est.converged, est.message
        assert angle_between(est.R, R_ref) < 1e-8, f.__name__
        assert est.cost == pytest.approx(J_ref, rel=1e-8), f.__name__


# -- bug 6: a CSV with a byte-order mark (Excel's "CSV UTF-8") was rejected
def test_csv_with_byte_order_mark_is_read(tmp_path, capsys):
    """Found by the CLI fuzz cases: the BOM became part of the first column's
    name, and the error was "unknown column '\\ufeffx'" (the BOM is invisible
    in an editor). The file must read as without it."""
    from helpers import make_problem

    from gtsam_rotfit.cli import main
    from gtsam_rotfit.io import read_pairs, write_csv

    p = make_problem(np.random.default_rng(42), n=25)
    plain, bom = tmp_path / "plain.csv", tmp_path / "bom.csv"
    write_csv(plain, p["r"], p["rp"], p["V"], p["Vp"])
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    a, b = read_pairs(plain), read_pairs(bom)
    for name in ("r", "r_prime", "cov", "cov_prime"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert main(["fit", str(bom)]) == 0
    out_bom = capsys.readouterr().out.replace(str(bom), "FILE")
    assert main(["fit", str(plain)]) == 0
    assert capsys.readouterr().out.replace(str(plain), "FILE") == out_bom


# -- bug 7: the relative validation tests under/overflowed at extreme units
@pytest.mark.parametrize("s", [1e-100, 1e100])
def test_validation_is_scale_free(s):
    """Found by the CLI fuzz cases (covariances 1e-300 and 1e200 in a file):
    well-conditioned covariances were called 'singular' because det S
    (~entries^3) under- or overflowed, and PSD minors and the collinearity
    scatter raised overflow warnings (coordinates 1e300 ended in a raw
    LinAlgError 'Eigenvalues did not converge'). Scaling coordinates by s and
    covariances by s^2 changes nothing in the problem: R and J are the same."""
    p = make_problem_for_scaling()
    a = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow / underflow warnings either
        b = gr.fns(s * p["r"], s * p["rp"], s**2 * p["V"], s**2 * p["Vp"])
        c = gr.renormalization(s * p["r"], s * p["rp"], s**2 * p["V"], s**2 * p["Vp"])
        k = gr.kcr_bound(s * p["r"], s * p["rp"], s**2 * p["V"], s**2 * p["Vp"], b.R)
    assert b.converged and c.converged
    assert angle_between(a.R, b.R) < 1e-12
    assert b.cost == pytest.approx(a.cost, rel=1e-10)
    assert k.rms_angle == pytest.approx(gr.kcr_bound(p["r"], p["rp"], p["V"], p["Vp"], a.R).rms_angle, rel=1e-10)
    # and a covariance that is singular at any scale is still singular
    V = s**2 * p["V"].copy()
    V[2] = 0.0
    Vp = s**2 * p["Vp"].copy()
    Vp[2] = s**2 * np.diag([1e-4, 1e-4, 0.0])
    with pytest.raises(ValueError, match="summed covariance.*index 2"):
        gr.fns(s * p["r"], s * p["rp"], V, Vp)


def make_problem_for_scaling():
    from helpers import make_problem

    return make_problem(np.random.default_rng(3), n=20)


# -- bug 8: information matrix numerically singular -> NaN or a misleading error
@pytest.mark.parametrize("tiny", [1e-20, 1e-40, 1e-300])
@pytest.mark.parametrize("f", [gr.fns, gr.renormalization])
def test_numerically_singular_information_is_reported_not_nan(f, tiny):
    """Found by the CLI fuzz cases: one pair with covariance tiny * I among
    pairs with ~1e-4, so the Fisher matrix has eigenvalues spanning more
    than 1/eps (computed (0, 5.5e19, 5.5e19) at tiny = 1e-20). fns raised
    "Expected V0[r'_a] + R V0[r_a] R^T to be positive definite, got a singular
    one at index 0" (a NaN Newton step had made R NaN; pair 0 is fine) and
    renormalization returned a NaN covariance. Now both return finite R and
    cost, converged=False, a ConvergenceWarning that says why, and no
    covariance."""
    from helpers import make_problem

    p = make_problem(np.random.default_rng(42), n=25)
    V, Vp = p["V"].copy(), p["Vp"].copy()
    V[1] = tiny * np.eye(3)
    Vp[1] = tiny * np.eye(3)
    with pytest.warns(gr.ConvergenceWarning):
        est = f(p["r"], p["rp"], V, Vp)
    assert not est.converged
    assert np.isfinite(est.R).all() and np.isfinite(est.q).all() and np.isfinite(est.cost)
    assert est.covariance is None or np.isfinite(est.covariance).all()
    if est.covariance is None:
        assert "numerically singular" in est.message or "not finite" in est.message


def test_pair_covariances_spanning_1e12_still_give_the_ml_estimate():
    """The same with consistent data (that pair's noise from its own tiny
    covariance) and tiny = 1e-16: still well inside float64, FNS equals the
    independent solve, within the tolerance derived in
    test_reliability_properties (what FNS guarantees, 100 tol + 1e-12, + 10 x
    the round-off floor and the reference's last step + 4 eps).

    Under OPENBLAS_CORETYPE=Prescott (the data differed: ``sample`` used
    eigh, whose basis for the isotropic 1e-16 I is arbitrary; it now uses
    Cholesky, the same under every kernel) this failed with FNS 1.5e-7 rad
    from the reference: the reference was wrong -- its Gauss-Newton over all
    points converges erratically here (small steps 2e-6, 6e-6, 9e-8, 1e-9,
    1.4e-9, ...) and it stopped at the first step that did not halve; started
    from the FNS answer it stayed there to 2e-12. Fixed in ml_points'
    step control (helpers.hard_problems._StepControl); the erratic steps
    themselves were bug 11 below (the points not re-eliminated after a
    step): now they shrink steadily, 4.8e-6, 6.7e-8, 9.4e-10, 1.4e-11 rad,
    to the round-off floor (~5e-13)."""
    from helpers import make_problem
    from helpers import EPS, ml_points, roundoff_floor, sample

    p = make_problem(np.random.default_rng(42), n=25, noise=False)
    rng = np.random.default_rng(1)
    V, Vp = p["V"].copy(), p["Vp"].copy()
    V[1] = 1e-16 * np.eye(3)
    Vp[1] = 1e-16 * np.eye(3)
    r, rp = p["X"] + sample(rng, V), p["Xp"] + sample(rng, Vp)
    est = gr.fns(r, rp, V, Vp)
    R_ref, _, _, last = ml_points(r, rp, V, Vp, p["R"])
    floor = roundoff_floor(r, rp, V, Vp, R_ref)
    assert est.converged
    assert angle_between(est.R, R_ref) <= 100 * 1e-10 + 1e-12 + 10 * (floor + last) + 4 * EPS


# -- bug 9: covariance entries near the float maximum overflowed in validation
@pytest.mark.parametrize("case", ["one side 1e308", "both sides 1e308", "off-diagonal -1e308"])
def test_huge_covariance_entries_are_a_clean_value_error(case):
    """Found by the CLI fuzz (a cell set to 1e308): the symmetrization
    (C + C^T)/2 overflowed with a RuntimeWarning (two extra stderr lines in
    the CLI) before the error; when both sides were 1e308 the sum
    overflowed to inf and the message spoke of a 'singular' matrix. Now
    ValueErrors, without warnings."""
    from helpers import make_problem

    p = make_problem(np.random.default_rng(0), n=10)
    V, Vp = p["V"].copy(), p["Vp"].copy()
    if case == "one side 1e308":
        V[3] = np.diag([1e308, 1.0, 1.0])
        match = "summed covariance.*index 3"  # condition number 1e308: singular
    elif case == "both sides 1e308":
        V[3] = Vp[3] = 1e308 * np.eye(3)
        match = "sum cov\\[a\\] \\+ cov_prime\\[a\\] is finite, got an overflow at index 3"
    else:
        V[3] = np.array([[1e308, -1e308, 0], [-1e308, 1e308, 0], [0, 0, 1.0]])
        match = "index 3"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=match):
            gr.fns(p["r"], p["rp"], V, Vp)


# -- bug 10: an unreadable .npz left a file handle open
def test_unreadable_npz_closes_its_file(tmp_path):
    """Found by the CLI fuzz (ResourceWarning 'unclosed file' printed under
    -W always): np.load opens the path itself and keeps the handle when the
    zip turns out to be broken. read_npz now opens and closes the file."""
    import gc

    from gtsam_rotfit.io import FileFormatError, read_npz

    path = tmp_path / "broken.npz"
    np.savez(path, r=np.zeros((4, 3)))
    path.write_bytes(path.read_bytes()[:40])
    import sys

    leaked = []
    hook = sys.unraisablehook
    sys.unraisablehook = lambda u: leaked.append(u)  # a leaked handle warns from its __del__
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", ResourceWarning)
            with pytest.raises(FileFormatError, match="unreadable"):
                read_npz(path)
            gc.collect()
    finally:
        sys.unraisablehook = hook
    assert not leaked, [str(u.exc_value) for u in leaked]


def test_fns_second_start_from_renormalization_rescues_hardest_corner():
    """N = 3, covariance condition ~3e7-4e7, noise ~0.7-0.9% of the extent
    (draws 2524 and 5990 of a 6000-draw sweep, seed 12345, of the corner the
    property tests flagged): plain FNS increases J, the Newton safeguard from
    its best point does not converge in 100 iterations, and the second start
    from the renormalization estimate converges. The answer must equal the
    independent ML solve with all points kept, started from the truth, to
    1e-9 rad (measured <= 1.4e-11 on all 12 sweep failures; the KCR angles
    are ~1e-3 rad)."""
    import json
    import os

    from helpers import angle_between, ml_points

    with open(os.path.join(os.path.dirname(__file__), "data", "second_start_cases.json")) as fh:
        cases = json.load(fh)
    for key, c in cases.items():
        arr = {k: np.array(v) for k, v in c.items()}
        est = gr.fns(arr["r"], arr["rp"], arr["V"], arr["Vp"])
        assert est.converged, (key, est.message)
        assert "second start from renormalization" in est.message
        out = ml_points(arr["r"], arr["rp"], arr["V"], arr["Vp"], arr["R"])
        R_ml = out[0] if isinstance(out, tuple) else out
        assert angle_between(est.R, R_ml) < 1e-9, key



# -- bug 11: the ML reference stopped on a step that only restored the points
def test_ml_references_reach_the_procrustes_optimum_of_isotropic_equal_covariances():
    """Found by the slow tight-tolerance FNS property test under
    OPENBLAS_CORETYPE=Haswell (its examples reached it; the case fails under
    every kernel): N = 125 in a box of +-1, noise 1e-2, isotropic equal
    covariances handed over 1e5 times too large (10 I). ``fns`` was
    2.5e-17 rad from a 40-digit Newton solve of the data, ``ml_points``
    2.5e-11 rad, after a last step of 4.3e-14 rad. Joint Gauss-Newton over
    (w, X) left X off its conditional optimum after each step, the next
    step's rotation part nearly vanished while it restored X, and the
    stopping rule read that as convergence (root cause and numbers in
    ``ml_points``). Now the points are re-eliminated exactly after every
    step.

    The same data with covariances exactly 10 I on both sides make J = sum
    |r' - R r - t|^2 / 40 the orthogonal Procrustes problem, solved in
    closed form by the SVD of M = sum (r' - c')(r - c)^T (c = c' = 0 for a
    rotation): an independent optimum. Before the fix the references were
    2.5e-11 (rotation) and 2.3e-11 rad (pose) from it, beyond their own
    claimed precision 10 (floor + last) + 4 eps (the property tests'
    reference terms, 4e-13 here); now 8e-17 and 6e-17 (measured).
    Procrustes' own round-off: M carries an error <= eps sum |r'_a - c'|
    |r_a - c| (+ eps |M| from the SVD's backward error), which turns the
    polar factor by <= 2 |dM| / (sigma_2 + sigma_3) (its first-order
    perturbation; det M > 0 here, so no sign flip); x10 for unit constants
    and summation order (1.1e-14 here)."""
    from helpers import (
        EPS, make_hard_problem, ml_points, ml_points_pose, roundoff_floor, roundoff_floor_pose,
    )

    p = make_hard_problem(np.random.default_rng(1), n=125, rotation="identity", scale=1.0, rel_noise=0.01, cond=1.0,
                          cov_factor=1e5, layout="box", noise_free_side=None, shared=False, spread=0.0)
    r, rp, n = p["r"], p["rp"], len(p["r"])
    V = np.broadcast_to(10.0 * np.eye(3), (n, 3, 3)).copy()

    def procrustes(a, b):
        M = b.T @ a
        U, sv, Wt = np.linalg.svd(M)
        assert np.linalg.det(M) > 0
        mag = np.sum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)) + np.linalg.norm(M)
        return U @ Wt, 10 * 2 * EPS * mag / (sv[1] + sv[2])

    # rotation only
    R_star, err = procrustes(r, rp)
    R_ref, _, _, last = ml_points(r, rp, V, V, p["R"])
    floor = roundoff_floor(r, rp, V, V, R_ref)
    assert angle_between(R_ref, R_star) <= 10 * (floor + last) + 4 * EPS + err
    est = gr.fns(r, rp, V, V, tol=1e-13)
    assert est.converged and angle_between(est.R, R_star) <= 100 * 1e-13 + 1e-12 + err

    # pose (a translation added): R* from the centred points, t* = c' - R* c
    t = np.array([0.3, -0.5, 0.7])
    rp = rp + t
    c, cp = r.mean(axis=0), rp.mean(axis=0)
    R_star, err = procrustes(r - c, rp - cp)
    t_star = cp - R_star @ c
    R_ref, t_ref, _, _, last = ml_points_pose(r, rp, V, V, p["R"], t)
    floor_w, floor_t = roundoff_floor_pose(r, rp, V, V, R_ref, t_ref)
    d = angle_between(R_ref, R_star)
    assert d <= 10 * (floor_w + last) + 4 * EPS + err
    # t* carries R*'s error through R c, and c, c' their sums' round-off
    t_err = (err + d) * np.linalg.norm(c) + 4 * EPS * (np.abs(r).max() + np.abs(rp).max())
    assert np.linalg.norm(t_ref - t_star) <= 10 * floor_t + t_err


# -- found by the review of the compiled normal equations: a rank-deficient
# information matrix whose round-off eigenvalues came out positive was
# inverted into a "covariance" (eigenvalues up to 1e13, some negative after
# the centring adjoint)
@pytest.mark.parametrize("form", ["full rows", "compressed, numpy sums", "compressed, compiled sums"])
def test_rank_deficient_information_gives_no_covariance(form, monkeypatch):
    """A pose from 1 or 2 pairs with non-zero weight (the rotation about
    their line is free): H = A^T A has eigenvalues ~eps |H| of either sign,
    so the decision is the Jacobian's (its singular values keep their
    digits): no covariance, in every form of the set factor, while 3 pairs
    do give one."""
    import gtsam
    from gtsam_rotfit.factors import whitening
    from gtsam_rotfit.factors.lm import _covariance_of

    compiled = form.endswith("compiled sums")
    if compiled and whitening._fastnormal is None:
        pytest.skip("the compiled normal equations are not built")
    monkeypatch.setattr(whitening, "COMPILED", compiled)
    rng = np.random.default_rng(1)
    n = 12
    for trial in range(40):
        k = 1 + trial % 3  # 1, 2 (singular) or 3 (regular) pairs with weight
        r = rng.normal(size=(n, 3))
        rp = r + 0.01 * rng.normal(size=(n, 3))
        w = np.zeros(n)
        w[rng.choice(n, k, replace=False)] = 1.0
        x = gtsam.Pose3(gtsam.Rot3.Expmap(0.01 * rng.normal(size=3)), 0.01 * rng.normal(size=3))
        v = gtsam.Values()
        v.insert(0, x)
        f = gr.PosePointSetFactor(0, r, rp, 1e-4 * np.eye(3), 1e-4 * np.eye(3), weights=w,
                                  compressed=form != "full rows")
        g = gtsam.NonlinearFactorGraph()
        g.add(f)
        C = _covariance_of(g.linearize(v))
        if k < 3:
            assert C is None, (k, None if C is None else np.linalg.eigvalsh(C))
        else:
            assert C is not None and np.linalg.eigvalsh(C)[0] > 0
