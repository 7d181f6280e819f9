"""Peers (scipy-align, fixed-weight, open3d-gicp), estimator resolution and
the one place that turns an estimator's output into a rotation."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from helpers import angle_between, make_problem

import gtsam_rotfit as gr
from gtsam_rotfit.experiment import peers as _peers
from gtsam_rotfit.experiment.peers import as_rotation, fixed_weight, resolve, scipy_align


def _has_open3d():
    try:
        _peers.import_open3d()
        return True
    except ImportError:
        return False


needs_open3d = pytest.mark.skipif(not _has_open3d(), reason="open3d not installed (pip install open3d libusb-package)")


@pytest.fixture(scope="module")
def problem():
    return make_problem(np.random.default_rng(21), n=40)


# ----------------------------------------------------------------- outputs
def test_as_rotation_accepts_every_form():
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    est = gr.svd_rotation(np.eye(3), R.T)  # r' = R r with r = I rows... columns: R.T rows = R e_i
    import gtsam

    q = Rotation.from_matrix(R).as_quat()[[3, 0, 1, 2]]  # scalar first
    for out in (R, est, gtsam.Rot3(R), Rotation.from_matrix(R), q, -2.5 * q, R.tolist()):
        assert np.allclose(as_rotation(out), R, atol=1e-12), type(out)
    # round-off is projected away: a float32 matrix comes back orthonormal to 1e-15
    R32 = as_rotation(R.astype(np.float32))
    assert np.abs(R32.T @ R32 - np.eye(3)).max() < 1e-14


@pytest.mark.parametrize(
    "out, match",
    [
        (np.diag([1.0, 1.0, -1.0]), "proper rotation"),
        (2.0 * np.eye(3), "proper rotation"),
        (np.eye(3) + 1e-4, "proper rotation"),
        (np.zeros(4), "non-zero quaternion"),
        (np.array([1.0, np.nan, 0.0, 0.0]), "non-zero quaternion"),
        (np.full((3, 3), np.nan), "finite"),
        (np.eye(4), "shape"),
        (None, "return a rotation"),
        ("identity", "return a rotation"),
    ],
)
def test_as_rotation_rejects(out, match):
    with pytest.raises(ValueError, match=match):
        as_rotation(out, "mine")


# ----------------------------------------------------------------- resolution
def test_resolve_names_and_import_paths():
    assert resolve("fns").func is gr.fns and resolve("fns").spec == "fns"
    e = resolve("mine=gtsam_rotfit.experiment.peers:fixed_weight")
    assert e.name == "mine" and e.func is fixed_weight and e.spec == "gtsam_rotfit.experiment.peers:fixed_weight"
    assert resolve("gtsam_rotfit:svd_rotation").name == "svd_rotation"
    # a module-level callable gets its import path, so worker processes can re-import it
    assert resolve(scipy_align).spec == "gtsam_rotfit.experiment.peers:scipy_align"
    assert resolve(lambda *a: np.eye(3)).spec is None
    assert resolve(resolve("svd"), name="iso").name == "iso"


@pytest.mark.parametrize(
    "spec, match",
    [
        ("lsq", "Expected a method from"),
        ("=gtsam_rotfit:fns", "NAME=package.module:function"),
        ("a:b:c", "package.module:function"),
        ("no_such_module_xyz:f", "importable module"),
        ("gtsam_rotfit:no_such_function", "no such attribute"),
        ("gtsam_rotfit:__version__", "callable"),
        (3.0, "Expected an estimator"),
    ],
)
def test_resolve_rejects(spec, match):
    with pytest.raises(ValueError, match=match):
        resolve(spec)


# ----------------------------------------------------------------- peers
def test_scipy_align_equals_svd(problem):
    """Same loss, another algorithm: the same rotation to round-off (1e-10 rad)."""
    p = problem
    a = scipy_align(p["r"], p["rp"], p["V"], p["Vp"])
    b = gr.svd_rotation(p["r"], p["rp"], p["V"], p["Vp"])
    assert angle_between(a.R, b.R) < 1e-10 and a.method == "scipy-align"
    assert np.isclose(a.cost, b.cost, rtol=1e-8)
    assert angle_between(scipy_align(p["r"], p["rp"]), b.R) < 1e-10  # no covariances: a matrix


def _fixed_weight_reference(r, rp, V, Vp, R0):
    """Independent solve: scipy least squares over the rotation vector of
    sum e^T W e with W = (Vp + R0 V R0^T)^-1 frozen, whitened by chol(W)."""
    W = np.linalg.inv(Vp + np.einsum("ij,ajk,lk->ail", R0, V, R0))
    L = np.linalg.cholesky(W)  # W = L L^T: e^T W e = |L^T e|^2

    def res(x):
        R = Rotation.from_rotvec(x).as_matrix() @ R0
        e = rp - r @ R.T
        return np.einsum("aji,aj->ai", L, e).ravel()

    sol = least_squares(res, np.zeros(3), xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    return Rotation.from_rotvec(sol.x).as_matrix() @ R0


def test_fixed_weight_against_independent_solve(problem):
    """Converged fixed-weight = the minimizer of the frozen-weight cost found by
    scipy (1e-9 rad: both converge to ~1e-12; the cost's curvature is ~1/KCR^2);
    it differs from FNS by second-order terms (much less than the noise) and
    from SVD by first-order ones."""
    p = problem
    R0 = gr.svd_rotation(p["r"], p["rp"]).R
    fw = fixed_weight(p["r"], p["rp"], p["V"], p["Vp"])
    ref = _fixed_weight_reference(p["r"], p["rp"], p["V"], p["Vp"], np.asarray(R0))
    assert fw.converged and fw.method == "fixed-weight" and fw.iterations >= 2
    assert angle_between(fw.R, ref) < 1e-9
    fns = gr.fns(p["r"], p["rp"], p["V"], p["Vp"])
    kcr = gr.kcr_bound(p["r"], p["rp"], p["V"], p["Vp"], fns.R).rms_angle
    assert angle_between(fw.R, fns.R) < 0.2 * kcr < angle_between(R0, fns.R)
    assert fw.cost >= fns.cost - 1e-12 * fns.cost  # FNS minimizes J
    one = fixed_weight(p["r"], p["rp"], p["V"], p["Vp"], steps=1)
    assert one.iterations == 1 and one.converged and angle_between(one.R, fw.R) < 0.1 * kcr


def test_fixed_weight_noise_free_and_invalid():
    p = make_problem(np.random.default_rng(2), n=10, noise=False)
    fw = fixed_weight(p["X"], p["Xp"], p["V"], p["Vp"])
    assert angle_between(fw.R, p["R"]) < 1e-12
    with pytest.raises(ValueError, match="steps"):
        fixed_weight(p["X"], p["Xp"], p["V"], p["Vp"], steps=0)
    with pytest.raises(ValueError, match="tol"):
        fixed_weight(p["X"], p["Xp"], p["V"], p["Vp"], tol=0.0)
    with pytest.raises(ValueError, match="cov"):
        fixed_weight(p["X"], p["Xp"], p["V"][:3], p["Vp"])


def test_fixed_weight_non_convergence_is_reported(problem):
    p = problem
    with pytest.warns(gr.ConvergenceWarning, match="did not converge"):
        fw = fixed_weight(p["r"], p["rp"], p["V"], p["Vp"], max_iter=1, tol=1e-300)
    assert not fw.converged


def test_missing_open3d_is_a_clear_message_and_the_rest_runs():
    """In a process where open3d cannot be imported: resolve('open3d-gicp')
    raises ImportError naming the packages to install; the other peers run."""
    code = (
        "import sys; sys.modules['open3d'] = None\n"
        "from gtsam_rotfit.experiment.peers import resolve\n"
        "from gtsam_rotfit.testing import efficiency\n"
        "try:\n    resolve('open3d-gicp')\nexcept ImportError as e:\n    print('ERR', e)\n"
        "print('OK', efficiency('fixed-weight', 'isotropic', trials=5).failures)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "ERR Expected open3d" in out.stdout and "pip install open3d libusb-package" in out.stdout
    assert "OK 0" in out.stdout


def _gicp_reference(r, rp, V, Vp, R0):
    """Independent fixed point of iterated frozen-weight Gauss-Newton on the
    pose: repeat {W = (Vp + R V R^T)^-1 at the current R; minimize
    sum d^T W d, d = R r + t - r', over (R, t) by scipy} until R stops moving."""
    R, t = R0, np.zeros(3)
    for _ in range(100):
        W = np.linalg.inv(Vp + np.einsum("ij,ajk,lk->ail", R, V, R))
        L = np.linalg.cholesky(W)

        def res(x, R=R, L=L):
            Rn = Rotation.from_rotvec(x[:3]).as_matrix() @ R
            d = r @ Rn.T + x[3:] - rp
            return np.einsum("aji,aj->ai", L, d).ravel()

        sol = least_squares(res, np.r_[np.zeros(3), t], xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
        R_new = Rotation.from_rotvec(sol.x[:3]).as_matrix() @ R
        step = angle_between(R_new, R)
        R, t = R_new, sol.x[3:]
        if step < 1e-13:
            break
    return R, t


@needs_open3d
def test_open3d_gicp_noise_free_and_against_independent_solve(problem):
    p0 = make_problem(np.random.default_rng(2), n=10, noise=False)
    est = _peers.open3d_gicp(p0["X"], p0["Xp"], p0["V"], p0["Vp"])
    assert est.converged and angle_between(est.R, p0["R"]) < 1e-9
    p = problem
    est = _peers.open3d_gicp(p["r"], p["rp"], p["V"], p["Vp"])
    R0 = np.asarray(gr.svd_rotation(p["r"], p["rp"]).R)
    ref, _ = _gicp_reference(p["r"], p["rp"], p["V"], p["Vp"], R0)
    # both converge to ~1e-10 rad; Open3D solves its 6x6 normal equations in float64
    assert est.converged and est.method == "open3d-gicp" and angle_between(est.R, ref) < 1e-8
    ident = _peers.open3d_gicp(p["r"], p["rp"], p["V"], p["Vp"], initial="identity")
    assert angle_between(ident.R, est.R) < 1e-8
    with pytest.raises(ValueError, match="initial"):
        _peers.open3d_gicp(p["r"], p["rp"], p["V"], p["Vp"], initial="fns")


@needs_open3d
def test_open3d_gicp_in_the_comparison():
    """Through the public API (by name): no failure on the paper scene."""
    from gtsam_rotfit.testing import efficiency

    res = efficiency("open3d-gicp", "paper", trials=20, seed=0)
    assert res.failures == 0 and res.estimator == "open3d-gicp" and res.ratio > 0.5
