"""validate_pairs' compiled pass (gtsam_rotfit/core/_fastcheck.c) against its
numpy tests: the same flags pair by pair, the same arrays bit for bit, and
the same error, word for word, for every kind of bad input.

The compiled pass implements the numpy fast-accept tests operation for
operation (IEEE double, no fused multiply-adds), so agreement is exact, not
to a tolerance; the pairs it flags take the numpy exact tests."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_rotfit.core import linalg as la
from gtsam_rotfit.core import covariance_checks as cc
from gtsam_rotfit.core import validation as v

pytestmark = pytest.mark.skipif(v._fastcheck is None, reason="the compiled validation pass is not built")


def _zoo(rng, n):
    """(n, 3, 3) covariances of every kind, mixed at random: SPD of scales
    1e-160..1e160, rank one and two, nearly singular (1e-18..1e-10 along one
    direction), asymmetric around SYMMETRY_RTOL, indefinite and PSD up to
    round-off, a non-finite entry anywhere, zero, and entries near the float
    maximum."""
    A = rng.normal(size=(n, 3, 3))
    C = A @ A.transpose(0, 2, 1)
    kind = rng.integers(0, 10, size=n)
    u = rng.normal(size=(n, 3, 1))
    B = rng.normal(size=(n, 3, 2))
    BB = B @ B.transpose(0, 2, 1)
    C = np.where((kind == 1)[:, None, None], u @ u.transpose(0, 2, 1), C)
    C = np.where((kind == 2)[:, None, None], BB, C)
    tiny = 10.0 ** rng.uniform(-18, -10, size=(n, 1, 1))
    C = np.where((kind == 3)[:, None, None], BB + tiny * (u @ u.transpose(0, 2, 1)), C)
    E = rng.normal(size=(n, 3, 3)) * 10.0 ** rng.uniform(-10, -7, size=(n, 1, 1))
    C = np.where((kind == 4)[:, None, None], C + E * np.abs(C).max(axis=(1, 2))[:, None, None], C)
    lam = np.linalg.eigvalsh(C)[:, :1, None]
    C = np.where((kind == 5)[:, None, None], C - 1.01 * lam * np.eye(3), C)
    C = np.where((kind == 6)[:, None, None], C - 0.999999 * lam * np.eye(3), C)
    C = C * (10.0 ** rng.uniform(-160, 160, size=n))[:, None, None]
    flat = C.reshape(n, 9).copy()
    m = kind == 7
    flat[m, rng.integers(0, 9, size=n)[m]] = rng.choice([np.nan, np.inf, -np.inf], size=n)[m]
    flat[kind == 8] = 0.0
    big = kind == 9
    with np.errstate(over="ignore"):  # tiny matrices scaled up overflow: more non-finite entries
        flat[big] *= 1e300 / np.maximum(np.abs(flat[big]).max(axis=1, keepdims=True), 1e-300)
    return flat.reshape(n, 3, 3)


@pytest.mark.parametrize("seed", range(4))
def test_flags_and_sym6_rows_equal_the_numpy_fast_tests(seed):
    rng = np.random.default_rng(seed)
    n = 5000
    C, Cp = _zoo(rng, n), _zoo(rng, n)
    if seed == 3:  # one matrix for all pairs on one side (stride 0)
        Cp = np.ascontiguousarray(Cp[7])
    r, rp = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    r[rng.integers(0, n, 20)] = np.nan
    out, flags = np.empty((18, n)), np.empty(n, np.uint8)
    count = v._fastcheck.accept_pairs(r, rp, C, Cp, out, flags, np.empty(12), 0.5 * v.SYMMETRY_RTOL,
                                      v.SINGULAR_RTOL)
    assert count == np.count_nonzero(flags)
    with np.errstate(all="ignore"):
        S, Sp = np.empty((6, n)), np.empty((6, n))
        ok = cc._fast_accept(C.reshape(-1, 9), S, np.empty((9, n)))
        okp = cc._fast_accept(np.broadcast_to(Cp.reshape(-1, 9), (n, 9)), Sp, np.empty((9, n)))
        Vs = S + Sp
        ok_sum = np.isfinite(Vs).all(axis=0) & cc._regular_fast(Vs, np.empty((4, n)))
    np.testing.assert_array_equal((flags & 1) == 0, np.isfinite(r).all(axis=1) & np.isfinite(rp).all(axis=1))
    np.testing.assert_array_equal((flags & 2) == 0, ok)
    np.testing.assert_array_equal((flags & 4) == 0, okp)
    np.testing.assert_array_equal((flags & 8) == 0, ok_sum)
    assert 0.2 < ok.mean() < 0.8 and 0.1 < ok_sum.mean() < 0.8  # both outcomes exercised
    np.testing.assert_array_equal(out[0:3], r.T)
    np.testing.assert_array_equal(out[3:6], rp.T)
    np.testing.assert_array_equal(out[6:12], S)  # NaN where numpy has NaN
    np.testing.assert_array_equal(out[12:18], Sp)


def test_scatter_is_the_sum_of_outer_products():
    """Summed in blocks of 256 pairs: round-off ~(256 + N / 256) eps of the
    sum of |x|^2, ~1e-13 at N = 3e4; 1e-12 of the trace leaves room."""
    rng = np.random.default_rng(5)
    n = 30000
    r, rp = rng.normal(size=(n, 3)) + 5.0, 1e3 * rng.normal(size=(n, 3))
    C = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    sc = np.empty(12)
    v._fastcheck.accept_pairs(r, rp, C, C, np.empty((18, n)), np.empty(n, np.uint8), sc, 5e-9, 1e-13)
    for P, got in ((r, sc[:6]), (rp, sc[6:])):
        G = np.einsum("ni,nj->ij", P, P)
        np.testing.assert_allclose(la.from_sym6(got[:, None])[0], G, rtol=0, atol=1e-12 * np.trace(G))


def test_buffer_sizes_are_checked():
    n = 10
    args = [np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros((3, 3)), np.empty((18, n)),
            np.empty(n, np.uint8), np.empty(12)]
    v._fastcheck.accept_pairs(*args, 5e-9, 1e-13)
    for k, wrong in ((1, np.zeros((n - 1, 3))), (2, np.zeros((n, 3, 2))), (4, np.empty((17, n))),
                     (6, np.empty(11))):
        bad = list(args)
        bad[k] = wrong
        with pytest.raises(ValueError, match="Expected float64 buffers"):
            v._fastcheck.accept_pairs(*bad, 5e-9, 1e-13)


N = 2 * v._BLOCK + 300  # three blocks of the numpy tests' order
LATE = 2 * v._BLOCK + 17  # a pair in the last block


def _base(rng):
    r = rng.normal(size=(N, 3))
    rp = r + 1e-3 * rng.normal(size=(N, 3))
    A = rng.normal(size=(N, 3, 3))
    V = 1e-6 * (A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3))
    Vp = 1e-6 * np.broadcast_to(np.diag([1.0, 1.0, 25.0]), (N, 3, 3)).copy()
    return r, rp, V, Vp


def _case(name, rng):
    r, rp, V, Vp = _base(rng)
    if name == "clean":
        pass
    elif name == "noise-free side, one matrix":
        Vp = np.zeros((3, 3))
    elif name == "noise-free side, per pair":
        V = np.zeros_like(V)
    elif name == "rank-two side, regular sums":
        V[:, 2, :] = V[:, :, 2] = 0.0
    elif name == "asymmetric early, NaN late":  # the numpy order names the early pair
        V[5, 0, 1] += 1e-10
        V[LATE, 1, 1] = np.nan
    elif name == "indefinite late":
        V[LATE] = np.diag([1e-6, -1e-6, 1e-6])
    elif name == "NaN in cov_prime":
        Vp[LATE, 2, 0] = np.nan
    elif name == "bad cov and bad cov_prime":  # cov is tested first, wherever its pair is
        V[LATE, 0, 0] = -1.0
        Vp[3, 0, 1] = 1.0
    elif name == "overflow of the sum":
        V[LATE] = Vp[LATE] = 1.7e308 * np.eye(3)
    elif name == "singular sum late, overflow later":  # per block: the block's overflow first
        V[2 * v._BLOCK + 5] = Vp[2 * v._BLOCK + 5] = np.diag([1e-6, 1e-6, 0.0])
        V[LATE] = Vp[LATE] = 1.7e308 * np.eye(3)
    elif name == "singular sums in two blocks":
        for i in (v._BLOCK + 3, LATE):
            V[i] = Vp[i] = np.diag([0.0, 1e-6, 1e-6])
    elif name == "NaN in r_prime":
        rp[LATE, 1] = np.inf
    elif name == "shared asymmetric":
        Vp = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    elif name == "Fortran order and float32":
        r, V = np.asfortranarray(r), V.astype(np.float32)
    elif name == "strided views":
        r = np.repeat(r, 2, axis=0)[::2]
        V = np.repeat(V, 2, axis=0)[::2]
    elif name == "collinear r":
        r = np.outer(rng.uniform(1, 2, N), [1.0, 2.0, 3.0])
    elif name == "nearly collinear r'":  # off the line by 1e-6: not degenerate
        rp = np.outer(rng.uniform(1, 2, N), [1.0, 2.0, 3.0]) + 1e-6 * rng.normal(size=(N, 3))
    else:
        raise AssertionError(name)
    return r, rp, V, Vp


CASES = ["clean", "noise-free side, one matrix", "noise-free side, per pair", "rank-two side, regular sums",
         "asymmetric early, NaN late", "indefinite late", "NaN in cov_prime", "bad cov and bad cov_prime",
         "overflow of the sum", "singular sum late, overflow later", "singular sums in two blocks",
         "NaN in r_prime", "shared asymmetric", "Fortran order and float32", "strided views", "collinear r",
         "nearly collinear r'"]


def _both(monkeypatch, args, **kwargs):
    """validate_pairs' outcome (("ok", data) or (error text, None)) with the
    numpy tests and with the compiled pass, warnings raised as errors."""
    import warnings

    outcomes = []
    for fused in (False, True):
        monkeypatch.setattr(v, "FUSED", fused)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                d = v.validate_pairs(*args, **kwargs)
            outcomes.append(("ok", d))
        except Exception as exc:  # noqa: BLE001 - any difference counts
            outcomes.append((f"{type(exc).__name__}: {exc}", None))
    return outcomes


@pytest.mark.parametrize("name", CASES)
def test_validate_pairs_gives_the_same_result_or_error_either_way(name, monkeypatch):
    args = _case(name, np.random.default_rng(11))
    (a, da), (b, db) = _both(monkeypatch, args)
    assert a == b
    if da is not None:
        for x, y in zip((da.r, da.rp, da.V, da.Vp), (db.r, db.rp, db.V, db.Vp)):
            np.testing.assert_array_equal(x.view(np.uint64), y.view(np.uint64))  # bit for bit
    expect_ok = name in ("clean", "noise-free side, one matrix", "noise-free side, per pair",
                         "rank-two side, regular sums", "Fortran order and float32", "strided views",
                         "nearly collinear r'")
    assert (a == "ok") == expect_ok, a
    if name == "asymmetric early, NaN late":
        assert "asymmetric one at index 5" in a
    if name == "singular sum late, overflow later":
        assert f"overflow at index {LATE}" in a
    if name == "singular sums in two blocks":
        assert f"singular one at index {v._BLOCK + 3}" in a


def test_the_compiled_pass_is_used_when_installed_and_not_when_switched_off(monkeypatch):
    calls = []
    real = v._fastcheck.accept_pairs

    class Spy:
        @staticmethod
        def accept_pairs(*args):
            calls.append(len(args[5]))
            return real(*args)

    monkeypatch.setattr(v, "_fastcheck", Spy)
    rng = np.random.default_rng(2)
    for n, fused in ((3, True), (50, True), (50, False)):
        monkeypatch.setattr(v, "FUSED", fused)
        r = rng.normal(size=(n, 3))
        v.validate_pairs(r, r, 1e-4 * np.eye(3), 1e-4 * np.eye(3))
    assert calls == [3, 50]
    with pytest.raises(ValueError, match="Expected at least 4 point pairs, got 3"):  # before the pass
        v.validate_pairs(r[:3], r[:3], 1e-4 * np.eye(3), 1e-4 * np.eye(3), min_points=4)


def _inputs_the_pass_does_not_take(name, rng):
    """Inputs that the compiled pass leaves to the numpy path (lists,
    objects, complex numbers, odd min_points), each with an error that comes
    earlier in the numpy path's order, and misaligned arrays, which it copies."""
    n = 300
    r = rng.normal(size=(n, 3))
    rp = r.copy()
    C = np.broadcast_to(1e-4 * np.eye(3), (n, 3, 3)).copy()
    if name == "huge integer in a list, NaN in r_prime":
        rp[5, 0] = np.nan
        Cl = C.tolist()
        Cl[3][0][0] = 10**400
        return (r, rp, Cl, C), {}
    if name == "huge integer in a list, r_prime of the wrong shape":
        Cl = C.tolist()
        Cl[3][0][0] = 10**400
        return (r, rp[:-1], Cl, C), {}
    if name == "complex cov, NaN in r_prime":
        rp[5, 0] = np.nan
        return (r, rp, C.astype(complex), C), {}
    if name == "infinite off-diagonal pair":  # inf - inf in the fast test: no warning, the exact error
        C[10, 0, 1] = C[10, 1, 0] = np.inf
        return (r, rp, C, C), {}
    if name == "min_points None":
        return (r, rp, C, C), {"min_points": None}
    if name == "min_points None, r_prime of the wrong shape":
        return (r, rp[:-1], C, C), {"min_points": None}
    if name == "no pairs, min_points 0":
        return (r[:0], rp[:0], C[:0], C[:0]), {"min_points": 0}
    if name == "misaligned arrays":
        raw = np.zeros(n * 9 * 8 + 1, np.uint8)
        Cm = np.ndarray((n, 3, 3), np.float64, raw.data, offset=1)
        Cm[...] = C
        assert not Cm.flags.aligned
        return (r, rp, Cm, C), {}
    raise AssertionError(name)


@pytest.mark.parametrize("name", [
    "huge integer in a list, NaN in r_prime", "huge integer in a list, r_prime of the wrong shape",
    "complex cov, NaN in r_prime", "infinite off-diagonal pair", "min_points None",
    "min_points None, r_prime of the wrong shape", "no pairs, min_points 0", "misaligned arrays"])
def test_inputs_the_pass_does_not_take_get_the_numpy_outcome(name, monkeypatch):
    args, kwargs = _inputs_the_pass_does_not_take(name, np.random.default_rng(12))
    (a, da), (b, db) = _both(monkeypatch, args, **kwargs)
    assert a == b
    if da is not None:
        for x, y in zip((da.r, da.rp, da.V, da.Vp), (db.r, db.rp, db.V, db.Vp)):
            np.testing.assert_array_equal(x.view(np.uint64), y.view(np.uint64))
    assert (a == "ok") == (name == "misaligned arrays"), a
    if name == "no pairs, min_points 0":
        assert a == "ValueError: Expected at least 1 point pairs, got 0"
    if name == "infinite off-diagonal pair":
        assert a.startswith("ValueError: Expected finite values in `cov`") and "index 10" in a
