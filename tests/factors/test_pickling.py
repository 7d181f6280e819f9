"""Pickle round trips of every factor of the package, and of GTSAM graphs
holding them beside stock factors: the same error and linearization, bit for
bit (the unpickled factor is built from the same numbers and evaluated by the
same code)."""

from __future__ import annotations

import gc
import pickle

import gtsam
import numpy as np
import pytest

import gtsam_rotfit as gr
from helpers import random_rotation, stereo_covariances

N = 6
X = [gtsam.symbol("x", k) for k in range(3)]
S = [gtsam.symbol("s", k) for k in range(2)]
R0 = gtsam.symbol("r", 0)


def _data(rng, n=N):
    r = rng.normal(size=(n, 3))
    rp = rng.normal(size=(n, 3))
    return r, rp, stereo_covariances(rng, n, 0.05), stereo_covariances(rng, n, 0.05)


def _values(rng):
    v = gtsam.Values()
    v.insert(R0, gtsam.Rot3(random_rotation(rng)))
    for k in X:
        v.insert(k, gtsam.Pose3(gtsam.Rot3(random_rotation(rng)), rng.normal(size=3)))
    for k in S:
        v.insert(k, gtsam.Similarity3(gtsam.Rot3(random_rotation(rng)), rng.normal(size=3), 1.2))
    return v


def _track(rng, compressed=None):
    frame = np.array([0, 1, 2, 0, 1, 0, 2, 1, 2])
    landmark = np.array([0, 0, 0, 1, 1, 2, 2, 3, 3])
    pts = rng.normal(size=(frame.size, 3)) + [0.0, 0.0, 5.0]
    return gr.PointTrackFactor(X, frame, landmark, pts, stereo_covariances(rng, frame.size, 0.05),
                               compressed=compressed)


def all_factors(rng):
    """One factor of every class of the package (with the options that
    change their state: weights, compressed rows, a robust loss)."""
    r, rp, V, Vp = _data(rng)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(1.0)
    return [
        gr.PointPairFactor(R0, r[0], rp[0], V[0], Vp[0]),
        gr.PointPairFactor(R0, r[1], rp[1], V[1], Vp[1], loss=huber),
        gr.PointSetFactor(R0, r, rp, V, Vp),
        gr.PointSetFactor(R0, r, rp, V, Vp, weights=rng.uniform(0.5, 1.0, N), compressed=True),
        gr.PosePointPairFactor(X[0], r[0], rp[0], V[0], Vp[0]),
        gr.PosePointSetFactor(X[0], r, rp, V, Vp),
        gr.PosePointSetFactor(X[1], r, rp, V, Vp, compressed=True),
        gr.PointPairBetweenFactor(X[0], X[1], r[0], rp[0], V[0], Vp[0], loss=huber),
        gr.PointSetBetweenFactor(X[0], X[1], r, rp, V, Vp),
        gr.PointSetBetweenFactor(X[1], X[2], r, rp, V, Vp, compressed=True),
        gr.PointSetBetweenFactor(X[1], X[2], r, rp, V, Vp).with_weights(rng.uniform(0.5, 1.0, N)),
        gr.SimilarityPointPairFactor(S[0], r[0], rp[0], V[0], Vp[0]),
        gr.SimilarityPointSetFactor(S[0], r, rp, V, Vp),
        gr.SimilarityPointPairBetweenFactor(S[0], S[1], r[0], rp[0], V[0], Vp[0]),
        gr.SimilarityPointSetBetweenFactor(S[0], S[1], r, rp, V, Vp),
        _track(rng),
        _track(rng, compressed=False),
        _track(rng).with_covariances(stereo_covariances(rng, 9, 0.03)),
    ]


def stock_factors(rng):
    noise6 = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    K = gtsam.Cal3_S2Stereo(700.0, 700.0, 0.0, 600.0, 180.0, 0.5)
    return [
        gtsam.PriorFactorPose3(X[0], gtsam.Pose3(), noise6),
        gtsam.BetweenFactorPose3(X[0], X[1], gtsam.Pose3(gtsam.Rot3.Rz(0.1), [1.0, 0.0, 0.0]), noise6),
        gtsam.PriorFactorRot3(R0, gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)),
        gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(610.0, 580.0, 190.0), gtsam.noiseModel.Isotropic.Sigma(3, 1.0),
                                    X[2], gtsam.symbol("l", 0), K),
    ]


def assert_same_linearization(a, b, values):
    assert a.error(values) == b.error(values)
    ga, gb = a.linearize(values), b.linearize(values)
    (Aa, ba), (Ab, bb) = ga.jacobian(), gb.jacobian()
    assert np.array_equal(Aa, Ab) and np.array_equal(ba, bb)


@pytest.mark.parametrize("index", range(18))
def test_factor_round_trip_is_bitwise(index):
    rng = np.random.default_rng(index)
    f = all_factors(rng)[index]
    v = _values(rng)
    g = pickle.loads(pickle.dumps(f))
    assert type(g) is type(f) and list(g.keys()) == list(f.keys())
    assert_same_linearization(f, g, v)
    assert g._model.__dict__.keys() == f._model.__dict__.keys()


def _mixed_graph(rng):
    g = gtsam.NonlinearFactorGraph()
    ours, stock = all_factors(rng), stock_factors(rng)
    for k, f in enumerate(ours):
        g.add(f)
        if k < len(stock):
            g.add(stock[k])
        if k == 3:
            g.push_back(None)  # a null slot (e.g. a factor removed by ISAM2)
    return g


def test_graph_with_every_factor_and_stock_factors_round_trips():
    rng = np.random.default_rng(7)
    g = _mixed_graph(rng)
    v = _values(rng)
    v.insert(gtsam.symbol("l", 0), gtsam.Point3(0.5, 0.2, 8.0))
    gc.collect()  # the Python objects of the graph's factors are gone: the graph holds bare CustomFactors
    h = pickle.loads(pickle.dumps(g))
    assert h.size() == g.size()
    for i in range(g.size()):
        a, b = g.at(i), h.at(i)
        assert (a is None) == (b is None)
        if a is not None:
            assert type(a) is type(b) and list(a.keys()) == list(b.keys())
            assert a.error(v) == b.error(v)
    assert_same_linearization(g, h, v)
    # and again from the unpickled graph
    assert_same_linearization(g, pickle.loads(pickle.dumps(h)), v)


def test_graph_round_trip_optimizes_the_same():
    rng = np.random.default_rng(3)
    r, rp, V, Vp = _data(rng, 40)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(X[0], gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    g.add(gr.PointSetBetweenFactor(X[0], X[1], r, rp, V, Vp))
    v = gtsam.Values()
    v.insert(X[0], gtsam.Pose3())
    v.insert(X[1], gtsam.Pose3(gtsam.Rot3.Rz(0.05), [0.1, 0.0, 0.0]))
    h, w = pickle.loads(pickle.dumps((g, v)))
    a = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    b = gtsam.LevenbergMarquardtOptimizer(h, w).optimize()
    assert np.array_equal(a.atPose3(X[1]).matrix(), b.atPose3(X[1]).matrix())


def test_values_round_trip():
    rng = np.random.default_rng(2)
    v = _values(rng)
    w = pickle.loads(pickle.dumps(v))
    assert w.keys() == v.keys()
    for k in X:
        assert np.array_equal(w.atPose3(k).matrix(), v.atPose3(k).matrix())
    for k in S:  # gtsam 4.3 does not serialize Similarity3: the reducer takes them out
        assert np.array_equal(w.atSimilarity3(k).matrix(), v.atSimilarity3(k).matrix())
    assert np.array_equal(w.atRot3(R0).matrix(), v.atRot3(R0).matrix())
    S0 = v.atSimilarity3(S[0])
    assert np.array_equal(pickle.loads(pickle.dumps(S0)).matrix(), S0.matrix())


def test_bare_custom_factor_in_a_graph_is_refused():
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [X[0]], lambda this, values, H: np.zeros(1)))
    with pytest.raises(pickle.PicklingError, match="bare gtsam.CustomFactor at index 0"):
        pickle.dumps(g)


def test_registry_forgets_dead_factors():
    from gtsam_rotfit.factors import pickling

    rng = np.random.default_rng(4)
    gc.collect()
    before = len(pickling._LIVE)
    g = gtsam.NonlinearFactorGraph()
    for f in all_factors(rng):
        g.add(f)
    del f
    gc.collect()
    assert len(pickling._LIVE) == before + g.size()  # held by the graph
    del g
    gc.collect()
    assert len(pickling._LIVE) == before


# The package's CustomFactor classes that users never hold: the base of the
# guarded factors, and the batched fit's per-problem factor, which lives in
# a graph that fit_rotation on stacks builds and discards.
_INTERNAL_FACTORS = {"GuardedFactor", "SharedRowsFactor"}


def _package_factor_classes():
    import importlib
    import pkgutil

    import gtsam_rotfit.factors as factors

    found = set()
    for info in pkgutil.iter_modules(factors.__path__, factors.__name__ + "."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if isinstance(obj, type) and issubclass(obj, gtsam.CustomFactor) and obj.__module__ == module.__name__:
                found.add(obj)
    return found


def test_every_public_factor_class_is_round_tripped_here():
    """A factor class added to the package without a round trip in
    all_factors fails here (the internal ones are named above)."""
    covered = {type(f) for f in all_factors(np.random.default_rng(0))}
    classes = _package_factor_classes()
    assert {c.__name__ for c in classes} >= _INTERNAL_FACTORS
    missing = sorted(c.__name__ for c in classes - covered if c.__name__ not in _INTERNAL_FACTORS)
    assert not missing, f"factor classes without a pickle round trip in all_factors: {missing}"
    assert all(hasattr(gr, c.__name__) for c in covered)
