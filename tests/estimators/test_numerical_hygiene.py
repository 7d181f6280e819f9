"""Numerical hygiene: float32 and integer inputs are accepted and
computed in float64; input arrays are never modified (also read-only,
non-contiguous and broadcast ones); results are deterministic for a seed.

"Computed in float64" is checked in its strongest form: the result of a
float32 / integer input is bitwise identical to that of the same values
converted to float64 beforehand.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

import gtsam_rotfit as gr

from helpers import make_hard_problem


def _estimators():
    """Every estimator taking (r, r', cov, cov'), and kcr_bound at a fixed R."""
    R = np.array(gr.svd_rotation(*_data()[:2]).R)
    return {
        "svd_rotation": gr.svd_rotation,
        "renormalization": gr.renormalization,
        "fns": gr.fns,
        "fns_unweighted_start": lambda *a: gr.fns(*a, initial="unweighted"),
        "kcr_bound": lambda *a: gr.kcr_bound(*a, R),
        "fit_rotation": gr.fit_rotation,
        "fit_pose": gr.fit_pose,
    }


def _data(n=12, seed=0):
    p = make_hard_problem(np.random.default_rng(seed), n=n, rel_noise=1e-3, cond=1e3, layout="stereo")
    return p["r"], p["rp"], p["V"], p["Vp"]


def _fields(res):
    """The numeric content of any result (RotationEstimate, PoseEstimate, KCRBound)."""
    out = {}
    for k in ("R", "q", "t", "cost", "covariance", "rms", "rms_angle", "iterations", "converged"):
        if hasattr(res, k) and getattr(res, k) is not None:
            out[k] = np.asarray(getattr(res, k))
    return out


def _assert_bitwise_equal(a, b):
    fa, fb = _fields(a), _fields(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k].dtype == fb[k].dtype and fa[k].tobytes() == fb[k].tobytes(), k


def _call(f, *args):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        return f(*args)


@pytest.mark.parametrize("name", list(_estimators()))
@pytest.mark.parametrize("dtype", [np.float32, np.int64, np.int32, "list"])
def test_low_precision_and_integer_inputs_are_computed_in_float64(name, dtype):
    """Inputs as float32 / integers (points in mm as integers, covariances in
    mm^2): the result equals, bit for bit, that of the float64 copies, and
    its arrays are float64."""
    f = _estimators()[name]
    r, rp, V, Vp = _data()
    r, rp, V, Vp = np.round(1000 * r), np.round(1000 * rp), 1e6 * V, 1e6 * Vp
    if dtype == "list":
        conv = [x.tolist() for x in (r, rp, V, Vp)]
    else:
        conv = [x.astype(dtype) for x in (r, rp)]
        # covariances in the given dtype, kept symmetric and positive definite
        c = [np.round(x) if np.dtype(dtype).kind in "iu" else x for x in (V, Vp)]
        c = [x + 1e3 * np.eye(3) if np.dtype(dtype).kind in "iu" else x for x in c]
        conv += [x.astype(dtype) for x in c]
    as64 = [np.array(x, dtype=np.float64) for x in conv]
    a, b = _call(f, *conv), _call(f, *as64)
    _assert_bitwise_equal(a, b)
    for k, v in _fields(a).items():
        if v.dtype.kind == "f":
            assert v.dtype == np.float64, k


def _odd_layouts(r, rp, V, Vp):
    """The same values in read-only, non-contiguous and broadcast arrays."""
    n = len(r)
    big = np.zeros((2 * n, 3))
    big[::2] = r
    r_strided = big[::2]  # non-contiguous rows
    rp_fortran = np.asfortranarray(rp)
    Vt = np.ascontiguousarray(np.swapaxes(V, 1, 2)).swapaxes(1, 2)  # transposed view of V^T (= V)
    shared = np.broadcast_to(Vp[0], (n, 3, 3))  # zero strides, read-only
    out = [r_strided, rp_fortran, Vt, shared]
    for x in out:
        if x.flags.writeable:
            x.flags.writeable = False
    return out


@pytest.mark.parametrize("name", list(_estimators()))
def test_inputs_never_modified_read_only_and_odd_layouts_accepted(name):
    """Read-only, strided, Fortran-order, transposed and zero-stride
    broadcast inputs are accepted, give the result of contiguous copies bit
    for bit, and are left untouched (byte-for-byte, also the writeable
    ones: np.shares_memory guards aliasing)."""
    f = _estimators()[name]
    r, rp, V, Vp = _data()
    odd = _odd_layouts(r, rp, V, Vp)
    before = [np.array(x, copy=True) for x in odd]
    res_odd = _call(f, *odd)
    res_copy = _call(f, *[np.ascontiguousarray(x) for x in odd])
    _assert_bitwise_equal(res_odd, res_copy)
    for x, x0 in zip(odd, before):
        assert x.tobytes() == x0.tobytes()
    # writeable inputs are not modified either, and results do not alias them
    w = [np.array(x) for x in (r, rp, V, Vp)]
    w0 = [x.copy() for x in w]
    res = _call(f, *w)
    for x, x0 in zip(w, w0):
        assert x.tobytes() == x0.tobytes()
    for v in _fields(res).values():
        assert not any(np.shares_memory(v, x) for x in w)


def test_initial_rotation_not_modified():
    r, rp, V, Vp = _data()
    for R0 in [np.array(gr.svd_rotation(r, rp).R), np.array([1.0, 0.0, 0.0, 0.0])]:
        R0.flags.writeable = False
        keep = R0.copy()
        gr.fns(r, rp, V, Vp, initial=R0)
        assert R0.tobytes() == keep.tobytes()


def test_results_are_read_only():
    r, rp, V, Vp = _data()
    for est in (gr.fns(r, rp, V, Vp), gr.renormalization(r, rp, V, Vp), gr.svd_rotation(r, rp, V, Vp)):
        for k in ("R", "q", "covariance"):
            a = getattr(est, k)
            if a is not None:
                with pytest.raises(ValueError):
                    a[0] = 0.0


@pytest.mark.parametrize("name", list(_estimators()))
@pytest.mark.parametrize("n", [12, 10_000])
def test_same_seed_same_result_bitwise(name, n):
    """Generate the data twice from one seed and run twice: bitwise equal
    results (N = 1e4 exercises the multi-threaded BLAS reductions)."""
    f = _estimators()[name]
    a = _call(f, *_data(n, seed=42))
    b = _call(f, *_data(n, seed=42))
    _assert_bitwise_equal(a, b)


_SCRIPT = textwrap.dedent(
    """
    import hashlib, json, sys, warnings
    import numpy as np
    sys.path.insert(0, {tests!r})
    import gtsam_rotfit as gr
    from helpers import make_hard_problem
    warnings.simplefilter("ignore")
    out = {{}}
    for n in (12, 10_000):
        p = make_hard_problem(np.random.default_rng(42), n=n, rel_noise=1e-3, cond=1e6, layout="stereo")
        args = (p["r"], p["rp"], p["V"], p["Vp"])
        for name, f in [("fns", gr.fns), ("renormalization", gr.renormalization), ("svd", gr.svd_rotation)]:
            e = f(*args)
            h = hashlib.sha256(np.asarray(e.R).tobytes() + np.float64(e.cost).tobytes())
            if e.covariance is not None:
                h.update(np.asarray(e.covariance).tobytes())
            out[f"{{name}}-{{n}}"] = h.hexdigest()
    print(json.dumps(out))
    """
)


def test_same_seed_same_result_in_fresh_processes():
    """Two fresh interpreters (different hash seeds) compute bitwise equal
    results, equal to this process's."""
    import os

    tests = os.path.dirname(os.path.dirname(__file__))
    script = _SCRIPT.format(tests=tests)
    runs = [
        subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True,
                       env={**os.environ, "PYTHONHASHSEED": str(seed)}).stdout
        for seed in (1, 2)
    ]
    assert json.loads(runs[0]) == json.loads(runs[1])
    here = {}
    exec(compile(script.replace("print(json.dumps(out))", ""), "<script>", "exec"), here)
    assert here["out"] == json.loads(runs[0])
