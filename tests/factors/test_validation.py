"""Input validation of the factors and fitting functions, and the guards that
keep bad arrays away from GTSAM (a mis-sized Jacobian crashes the
interpreter, so those cases run in a subprocess)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import gtsam
import numpy as np
import pytest

import gtsam_rotfit as gr

K = gtsam.symbol("x", 0)
I3 = 1e-4 * np.eye(3)


def _pts(n=4, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3))


SET_FACTORS = [gr.PointSetFactor, gr.PosePointSetFactor]


@pytest.mark.parametrize("cls", SET_FACTORS)
def test_set_factor_invalid_points(cls):
    r = _pts()
    with pytest.raises(ValueError, match=r"Expected `r` to have shape \(N, 3\), got \(4, 2\)"):
        cls(K, r[:, :2], r, I3, I3)
    with pytest.raises(ValueError, match=r"Expected `r_prime` to have shape \(4, 3\)"):
        cls(K, r, r[:3], I3, I3)
    bad = r.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="Expected finite values in `r_prime`"):
        cls(K, r, bad, I3, I3)


@pytest.mark.parametrize("cls", SET_FACTORS)
def test_set_factor_invalid_covariances(cls):
    r = _pts()
    with pytest.raises(ValueError, match=r"Expected `cov` to have shape \(4, 3, 3\) or \(3, 3\)"):
        cls(K, r, r, np.eye(2), I3)
    asym = np.array(I3)
    asym[0, 1] = 1e-5
    with pytest.raises(ValueError, match="symmetric"):
        cls(K, r, r, I3, asym)
    with pytest.raises(ValueError, match="positive semidefinite"):
        cls(K, r, r, -I3, I3)
    with pytest.raises(ValueError, match="singular"):
        cls(K, r, r, np.zeros((3, 3)), np.zeros((3, 3)))


def test_set_factor_accepts_one_noise_free_side():
    r = _pts()
    f = gr.PointSetFactor(K, r, r, np.zeros((3, 3)), I3)
    v = gtsam.Values()
    v.insert(K, gtsam.Rot3())
    assert f.error(v) == pytest.approx(0.0, abs=1e-20)


def test_between_factor_messages_name_its_arguments():
    r = _pts()
    with pytest.raises(ValueError, match=r"Expected `r_j` to have shape \(4, 3\)"):
        gr.PointSetBetweenFactor(1, 2, r, r[:2], I3, I3)
    with pytest.raises(ValueError, match="cov_i"):
        gr.PointSetBetweenFactor(1, 2, r, r, np.eye(2), I3)
    with pytest.raises(ValueError, match="two different keys"):
        gr.PointSetBetweenFactor(1, 1, r, r, I3, I3)
    with pytest.raises(ValueError, match=r"Expected `r_i` to have shape \(3,\)"):
        gr.PointPairBetweenFactor(1, 2, r[:2], r[0], I3, I3)


@pytest.mark.parametrize("cls", [gr.PointPairFactor, gr.PosePointPairFactor])
def test_pair_factor_wants_one_pair(cls):
    r = _pts()
    with pytest.raises(ValueError, match=r"Expected `r` to have shape \(3,\) \(one point\), got \(4, 3\)"):
        cls(K, r, r, I3, I3)
    with pytest.raises(ValueError, match=r"Expected `cov_prime` to have shape \(3, 3\)"):
        cls(K, r[0], r[0], I3, np.stack([I3, I3]))
    with pytest.raises(ValueError, match="Expected finite values"):
        cls(K, r[0], np.array([np.inf, 0, 0]), I3, I3)


@pytest.mark.parametrize("key", [1.5, "x0", None, True])
def test_non_integer_key_raises_type_error(key):
    r = _pts()
    with pytest.raises(TypeError, match="Expected `key` to be an integer gtsam key"):
        gr.PointSetFactor(key, r, r, I3, I3)


def test_negative_key_raises():
    r = _pts()
    with pytest.raises(ValueError, match=r"Expected `key` in \[0, 2\*\*64\)"):
        gr.PointSetFactor(-1, r, r, I3, I3)


@pytest.mark.parametrize("key, expected", [
    (np.int64(3), 3),
    (gtsam.symbol("R", 7), gtsam.symbol("R", 7)),
    (gtsam.Symbol("R", 7), gtsam.symbol("R", 7)),  # the object, as GTSAM users pass it
])
def test_numpy_integer_and_symbol_keys_are_accepted(key, expected):
    r = _pts()
    R = gtsam.Rot3.Rz(0.3)
    values = gtsam.Values()
    values.insert(expected, R)
    for f in (gr.PointSetFactor(key, r, r @ R.matrix().T, I3, I3),
              gr.PointPairFactor(key, r[0], R.matrix() @ r[0], I3, I3)):
        assert list(f.keys()) == [expected]
        assert f.error(values) == pytest.approx(0.0, abs=1e-20)  # noise-free pairs at their rotation
    T = gtsam.Pose3(R, np.ones(3))
    pose = gr.PosePointSetFactor(key, r, r @ R.matrix().T + 1.0, I3, I3)
    assert list(pose.keys()) == [expected]
    vals = gtsam.Values()
    vals.insert(expected, T)
    assert pose.error(vals) == pytest.approx(0.0, abs=1e-20)
    between = gr.PointSetBetweenFactor(key, gtsam.Symbol("x", 1), r, r, I3, I3)
    assert list(between.keys()) == [expected, gtsam.symbol("x", 1)]


def test_other_objects_are_still_refused_as_keys():
    r = _pts()
    with pytest.raises(TypeError, match=r"or a gtsam.Symbol .*got Rot3"):
        gr.PointSetFactor(gtsam.Rot3(), r, r, I3, I3)


def test_weights_validation():
    r = _pts()
    with pytest.raises(ValueError, match=r"Expected `weights` to have shape \(4,\), got \(3,\)"):
        gr.PointSetFactor(K, r, r, I3, I3, weights=np.ones(3))
    with pytest.raises(ValueError, match="non-negative"):
        gr.PointSetFactor(K, r, r, I3, I3, weights=[1, -1, 1, 1])
    f = gr.PointSetFactor(K, r, r, I3, I3)
    with pytest.raises(ValueError, match="non-negative"):
        f.with_weights([1, np.nan, 1, 1])


def test_loss_validation():
    r = _pts()
    with pytest.raises(TypeError, match="Expected `loss`"):
        gr.PointPairFactor(K, r[0], r[0], I3, I3, loss="cauchy")
    non_unit = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(1.0), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
    )
    with pytest.raises(ValueError, match="already whitened"):
        gr.PointPairFactor(K, r[0], r[0], I3, I3, loss=non_unit)


def test_wrong_value_type_at_key_is_a_python_type_error():
    r = _pts()
    f = gr.PointSetFactor(K, r, r, I3, I3)
    v = gtsam.Values()
    v.insert(K, gtsam.Pose3())
    with pytest.raises(TypeError, match="Expected the value at key x0 to be a gtsam.Rot3 for PointSetFactor"):
        f.error(v)
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    with pytest.raises(TypeError, match="gtsam.Rot3"):
        gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    fp = gr.PointSetBetweenFactor(1, 2, r, r, I3, I3)
    v2 = gtsam.Values()
    v2.insert(1, gtsam.Pose3())
    v2.insert(2, gtsam.Rot3())
    with pytest.raises(TypeError, match="to be a gtsam.Pose3 for PointSetBetweenFactor"):
        fp.error(v2)


def test_missing_key_is_a_key_error():
    r = _pts()
    f = gr.PosePointSetFactor(K, r, r, I3, I3)
    with pytest.raises(KeyError, match="no such key"):
        f.error(gtsam.Values())


def test_non_finite_state_is_rejected():
    r = _pts()
    f = gr.PosePointSetFactor(K, r, r, I3, I3)
    v = gtsam.Values()
    v.insert(K, gtsam.Pose3(gtsam.Rot3(), np.array([np.nan, 0.0, 0.0])))
    with pytest.raises(ValueError, match="Expected a finite Pose3"):
        f.error(v)


def test_covariance_singular_at_the_current_rotation_is_an_error_not_nan():
    # both sides singular along different directions: fine at R = I, singular
    # at the rotation that aligns them
    V = np.diag([0.0, 1.0, 1.0]) * 1e-4
    Vp = np.diag([1.0, 0.0, 1.0]) * 1e-4
    f = gr.PointPairFactor(K, np.ones(3), np.ones(3), V, Vp)
    v = gtsam.Values()
    v.insert(K, gtsam.Rot3.Rz(np.pi / 2))  # R V R^T = diag(1, 0, 1): singular sum
    with pytest.raises(ValueError, match="positive definite at the current estimate"):
        f.error(v)


_GUARD_SCRIPT = textwrap.dedent(
    """
    import numpy as np, gtsam, gtsam_rotfit as gr
    r = np.random.default_rng(0).normal(size=(5, 3))
    f = gr.PointSetFactor(0, r, r, 1e-4 * np.eye(3), 1e-4 * np.eye(3))
    v = gtsam.Values(); v.insert(0, gtsam.Rot3())
    model = f._model
    good = model.evaluate
    outcomes = []
    def wrong_jacobian(states, jac):
        z, Hs = good(states, jac)
        return z, ([Hs[0][:, :2]] if jac else None)
    def wrong_residual(states, jac):
        z, Hs = good(states, jac)
        return z[:-1], Hs
    def nan_jacobian(states, jac):
        z, Hs = good(states, jac)
        return z, ([Hs[0] * np.nan] if jac else None)
    for name, fn in [("jacobian", wrong_jacobian), ("residual", wrong_residual), ("nan", nan_jacobian)]:
        model.evaluate = fn
        try:
            f.linearize(v)
            outcomes.append(name + ":no error")
        except (RuntimeError, ValueError) as exc:
            outcomes.append(name + ":" + type(exc).__name__)
    print(";".join(outcomes))
    """
)


def test_bad_jacobian_never_reaches_gtsam():
    # in a subprocess: if a guard failed, GTSAM would crash the interpreter
    out = subprocess.run([sys.executable, "-c", _GUARD_SCRIPT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "jacobian:RuntimeError;residual:RuntimeError;nan:ValueError"


def test_fit_validation():
    r = _pts(5)
    with pytest.raises(ValueError, match="Expected at least 3 point pairs"):
        gr.fit_rotation(r[:2], r[:2], I3, I3)
    with pytest.raises(TypeError, match="Expected `params`"):
        gr.fit_rotation(r, r, I3, I3, params={"maxIterations": 3})
    with pytest.raises(ValueError, match="Expected `robust`"):
        gr.fit_rotation(r, r, I3, I3, robust="huber")
    with pytest.raises(TypeError, match="Expected `robust`"):
        gr.fit_pose(r, r, I3, I3, robust=3.0)
    with pytest.raises(ValueError, match="Expected `initial`"):
        gr.fit_pose(r, r, I3, I3, initial=np.eye(3))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0]) + [1.0, 0.0, 0.0]  # a line not through the origin
    with pytest.raises(gr.DegenerateGeometryError, match="on one line"):
        gr.fit_pose(line, line, I3, I3)
    gr.fit_rotation(line, line, I3, I3)  # the rotation about the origin is observable
    through_origin = np.outer(np.arange(1.0, 6.0), [1.0, 2.0, 3.0])
    with pytest.raises(gr.DegenerateGeometryError, match="through the origin"):
        gr.fit_rotation(through_origin, through_origin, I3, I3)


def test_gnc_params_validation():
    with pytest.raises(ValueError, match="inlier_probability"):
        gr.GncTlsParams(inlier_probability=1.0)
    with pytest.raises(ValueError, match="mu_step"):
        gr.GncTlsParams(mu_step=1.0)
    with pytest.raises(ValueError, match="threshold"):
        gr.GncTlsParams(threshold=-1.0)
    assert gr.GncTlsParams(threshold=9.0).c2 == 9.0
    # chi-square(3) 0.99 quantile, scipy.stats.chi2.ppf(0.99, 3) = 11.3449 (tables: 11.345)
    assert gr.GncTlsParams().c2 == pytest.approx(11.3449, abs=1e-4)
