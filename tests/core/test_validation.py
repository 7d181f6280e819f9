"""Bad input raises ValueError naming what was expected and what was given.

Every test runs twice: with validate_pairs' numpy tests, and with its
compiled pass (core/_fastcheck.c; skipped where it is not installed);
tests/core/test_validation_compiled.py compares the two."""

from __future__ import annotations

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.core import validation as validation_mod

from helpers import make_problem

FUNCS = [gr.fns, gr.renormalization, gr.svd_rotation]


@pytest.fixture(autouse=True, params=["numpy", "compiled"])
def validation_path(request, monkeypatch):
    if request.param == "compiled":
        if validation_mod._fastcheck is None:
            pytest.skip("the compiled validation pass (gtsam_rotfit/core/_fastcheck.c) is not built")
        monkeypatch.setattr(validation_mod, "FUSED", True)
    else:
        monkeypatch.setattr(validation_mod, "FUSED", False)
    return request.param


@pytest.fixture
def p():
    return make_problem(np.random.default_rng(0), n=10)


@pytest.mark.parametrize("f", FUNCS)
def test_wrong_point_shapes(f, p):
    with pytest.raises(ValueError, match=r"Expected `r` to have shape \(N, 3\), got \(10, 2\)"):
        f(p["r"][:, :2], p["rp"], p["V"], p["Vp"])
    with pytest.raises(ValueError, match=r"Expected `r_prime` to have shape \(10, 3\) to match `r`, got \(9, 3\)"):
        f(p["r"], p["rp"][:9], p["V"], p["Vp"])
    with pytest.raises(ValueError, match="numeric array"):
        f("abc", p["rp"], p["V"], p["Vp"])


@pytest.mark.parametrize("f", FUNCS)
def test_too_few_points(f, p):
    with pytest.raises(ValueError, match="Expected at least 3 point pairs, got 2"):
        f(p["r"][:2], p["rp"][:2], p["V"][:2], p["Vp"][:2])


@pytest.mark.parametrize("f", FUNCS)
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite(f, p, bad):
    r = p["r"].copy()
    r[4, 1] = bad
    with pytest.raises(ValueError, match="Expected finite values in `r`.*index 4"):
        f(r, p["rp"], p["V"], p["Vp"])
    V = p["V"].copy()
    V[6, 0, 2] = bad
    with pytest.raises(ValueError, match="Expected finite values in `cov`.*index 6"):
        f(p["r"], p["rp"], V, p["Vp"])


@pytest.mark.parametrize("f", FUNCS)
def test_wrong_covariance_shape(f, p):
    with pytest.raises(ValueError, match=r"Expected `cov_prime` to have shape \(10, 3, 3\) or \(3, 3\), got \(10, 3\)"):
        f(p["r"], p["rp"], p["V"], p["Vp"][:, 0])


@pytest.mark.parametrize("f", FUNCS)
def test_asymmetric_covariance(f, p):
    V = p["V"].copy()
    V[3, 0, 1] += 1e-3
    with pytest.raises(ValueError, match="Expected `cov` to hold symmetric matrices, got an asymmetric one at index 3"):
        f(p["r"], p["rp"], V, p["Vp"])


@pytest.mark.parametrize("f", FUNCS)
def test_indefinite_covariance_names_first_bad_point(f, p):
    Vp = p["Vp"].copy()
    Vp[5] = np.diag([1e-4, -1e-6, 1e-4])
    Vp[7] = np.diag([1e-4, -1e-6, 1e-4])
    with pytest.raises(ValueError, match="positive semidefinite.*index 5"):
        f(p["r"], p["rp"], p["V"], Vp)


@pytest.mark.parametrize("f", FUNCS)
def test_singular_summed_covariance(f, p):
    V, Vp = p["V"].copy(), p["Vp"].copy()
    V[2] = 0.0
    Vp[2] = np.diag([1e-4, 1e-4, 0.0])  # PSD, but the sum is singular
    with pytest.raises(ValueError, match="summed covariance.*index 2"):
        f(p["r"], p["rp"], V, Vp)


def test_shared_covariance_and_one_side_noise_free(p):
    est = gr.fns(p["X"], p["rp"], np.zeros((3, 3)), 1e-4 * np.eye(3))
    assert est.converged
    assert gr.fns(p["r"], p["rp"], 1e-4 * np.eye(3), p["Vp"]).converged


@pytest.mark.parametrize("f", FUNCS)
def test_points_on_a_line_through_origin_are_degenerate(f):
    axis = np.array([1.0, 2.0, 2.0]) / 3
    X = np.outer(np.linspace(-2, 3, 12), axis)
    V = np.broadcast_to(1e-4 * np.eye(3), (12, 3, 3))
    with pytest.raises(gr.DegenerateGeometryError, match="line through the origin") as info:
        f(X, X, V, V)
    assert abs(abs(info.value.axis @ axis) - 1) < 1e-12


def test_integer_and_float32_inputs_and_inputs_not_modified(p):
    r = np.round(p["r"] * 1000).astype(np.int64)
    rp = np.round(p["rp"] * 1000).astype(np.int64)
    V32 = (p["V"] * 1e6).astype(np.float32)
    V32 = (V32 + V32.transpose(0, 2, 1)) / 2
    r0, V0 = r.copy(), V32.copy()
    est = gr.fns(r, rp, V32, V32)
    assert est.R.dtype == np.float64 and est.converged
    np.testing.assert_array_equal(r, r0)
    np.testing.assert_array_equal(V32, V0)


def test_tol_and_max_iter_validated(p):
    with pytest.raises(ValueError, match="Expected `tol` > 0"):
        gr.fns(p["r"], p["rp"], p["V"], p["Vp"], tol=0)
    with pytest.raises(ValueError, match="Expected `max_iter` to be a positive integer"):
        gr.fns(p["r"], p["rp"], p["V"], p["Vp"], max_iter=0)


@pytest.mark.parametrize("f", FUNCS)
def test_points_on_an_oblique_line_through_origin_are_degenerate(f):
    """Regression: a line not along a coordinate axis (eigenvalue round-off of
    the scatter matrix once hid it, and FNS raised a raw LinAlgError)."""
    r = np.outer(np.arange(1.0, 6.0), [1, 2, 3])
    with pytest.raises(gr.DegenerateGeometryError, match="line through the origin"):
        f(r, r, 1e-4 * np.eye(3), 1e-4 * np.eye(3))


@pytest.mark.parametrize("kind", ["non-finite", "asymmetric", "indefinite", "singular sum"])
def test_errors_in_a_later_block_name_the_global_index(kind):
    """Covariances are validated in blocks of core.validation._BLOCK pairs;
    a bad pair in a later block is named by its index among all pairs."""
    from gtsam_rotfit.core.validation import _BLOCK, validate_pairs

    n = 2 * _BLOCK + 500
    rng = np.random.default_rng(0)
    r = rng.normal(size=(n, 3))
    rp = r + 1e-3 * rng.normal(size=(n, 3))
    V = np.tile(1e-6 * np.eye(3), (n, 1, 1))
    Vp = V.copy()
    bad = 2 * _BLOCK + 123
    if kind == "non-finite":
        V[bad, 0, 0] = np.nan
    elif kind == "asymmetric":
        V[bad, 0, 1] = 1e-7
    elif kind == "indefinite":
        V[bad] = np.diag([1e-6, -1e-6, 1e-6])
    else:
        V[bad] = Vp[bad] = np.diag([1e-6, 1e-6, 0.0])
    with pytest.raises(ValueError, match=f"index {bad}"):
        validate_pairs(r, rp, V, Vp)


def _covariance_zoo(rng):
    """(K, 3, 3) matrices on both sides of every covariance test: SPD ones of
    all scales, PSD singular ones (zero, rank one and two), asymmetric ones
    just inside and just outside SYMMETRY_RTOL (of the largest entry, on the
    diagonal and off it), indefinite ones, PSD up to round-off, non-finite
    entries on and off the diagonal, and entries near the float limits."""
    from gtsam_rotfit.core.validation import SYMMETRY_RTOL

    out = []
    for scale in (1e-300, 1e-150, 1e-6, 1.0, 1e150, 1e300):
        A = rng.normal(size=(3, 3))
        out.append(scale * (A @ A.T + 0.1 * np.eye(3)) / 10.0)
        u = rng.normal(size=3)
        out.append(scale * np.outer(u, u) / (u @ u))  # rank one
    out.append(np.zeros((3, 3)))
    B = rng.normal(size=(3, 2))
    out.append(B @ B.T)  # rank two
    S = np.diag([1.0, 4.0, 9.0])
    for rel in (0.4, 0.6, 0.9, 1.1, 2.0):  # of SYMMETRY_RTOL * max|C|, asymmetry 2 x the perturbation
        for i, j in ((0, 1), (0, 2), (1, 2)):
            C = S.copy()
            C[i, j] += rel * SYMMETRY_RTOL * 9.0
            out.append(C)
    C = np.array([[1.0, 3.0, 0.0], [3.0 + 1e-8 * 3.0 * 0.9, 1.0, 0.0], [0.0, 0.0, 1.0]])
    out.append(C)  # max entry off the diagonal (and indefinite)
    out.append(np.diag([1.0, -1.0, 1.0]))
    out.append(np.diag([1.0, 1.0, -1e-12]))  # PSD up to PSD_RTOL
    out.append(np.diag([1.0, 1.0, -1e-8]))
    for i, j in ((0, 0), (1, 1), (0, 1), (2, 1)):
        for v in (np.nan, np.inf, -np.inf):
            C = np.eye(3)
            C[i, j] = v
            out.append(C)
    C = np.eye(3)
    C[0, 1] = C[1, 0] = np.inf
    out.append(C)
    out.append(np.full((3, 3), 1.7e308) * np.eye(3))
    return np.array(out)


def test_covariance_fast_path_decides_and_words_as_the_exact_tests():
    """core.validation accepts most pairs by a fast test and sends the rest to
    the exact ones (_covariance_exact): for every matrix of the zoo, alone
    and as a block of all of them, it must accept, reject and word the error
    exactly as the exact tests alone, and its sym6 output must be the halves'
    sum (u / 2 + l / 2) of the exact tests."""
    from gtsam_rotfit.core.validation import _covariance_exact, as_covariances

    zoo = _covariance_zoo(np.random.default_rng(3))

    def outcome(f):
        try:
            with np.errstate(all="ignore"):
                return "ok", f()
        except ValueError as exc:
            return str(exc), None

    n_ok = 0
    for k, C in enumerate(zoo):
        fast, S = outcome(lambda: as_covariances(C[None], "cov", 1))
        exact, _ = outcome(lambda: _covariance_exact(C.reshape(1, 9), "cov", np.array([0])))
        assert fast == exact, (k, C)
        if fast == "ok":
            n_ok += 1
            with np.errstate(all="ignore"):
                half = 0.5 * C
                expected = np.array([C[0, 0], C[1, 1], C[2, 2], half[0, 1] + half[1, 0],
                                     half[0, 2] + half[2, 0], half[1, 2] + half[2, 1]])
            np.testing.assert_array_equal(S[:, 0], expected)
    assert 10 < n_ok < len(zoo) - 10  # both outcomes are exercised
    # as one block: the first failing pair of the exact order (non-finite,
    # then asymmetric, then not PSD) is named, wherever the others are
    for order in (np.arange(len(zoo)), np.random.default_rng(4).permutation(len(zoo))):
        block = zoo[order]
        fast, _ = outcome(lambda: as_covariances(block, "cov", len(block)))
        exact, _ = outcome(lambda: _covariance_exact(block.reshape(-1, 9), "cov", np.arange(len(block))))
        assert fast == exact != "ok"


@pytest.mark.parametrize("scale", [1e-150, 1e-60, 1.0, 1e60, 1e150])
def test_collinearity_decision_does_not_depend_on_the_scale(scale):
    """core.validation.check_not_collinear screens from the scatter P P^T
    itself where its trace stays between 1e-200 and 1e200, else from the
    scaled points: at every scale, points off a line by 1e-6 of their extent
    pass, and points off it by 1e-13 (below COLLINEAR_RTOL = 1e-10 of the
    singular values) are collinear, with the line's axis."""
    from gtsam_rotfit.core.validation import check_not_collinear

    rng = np.random.default_rng(5)
    u = np.array([1.0, 2.0, 2.0]) / 3.0
    s = rng.uniform(-1, 1, 40)
    for off, collinear in ((1e-6, False), (1e-13, True)):
        P = scale * (np.outer(u, s) + off * rng.normal(size=(3, 40)))
        if collinear:
            with pytest.raises(gr.DegenerateGeometryError) as exc:
                check_not_collinear(P, centred=True)
            assert abs(abs(exc.value.axis @ u) - 1.0) < 1e-9
        else:
            check_not_collinear(P, centred=True)
