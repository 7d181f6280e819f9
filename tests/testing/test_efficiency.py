"""The comparison suite as a user sees it: only the public API
(``gtsam_rotfit`` and ``gtsam_rotfit.testing``), as in the README.

Tolerances are Monte Carlo standard errors computed from the trials
themselves (k = 4); the seeds are fixed, so the outcomes are deterministic.
The default run uses 200 trials per scene (SE of E / E_KCR ~3 percent); the
``slow`` variant 2000.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.testing import SCENES, Efficiency, assert_efficient, efficiency

ANISOTROPIC = tuple(s for s in SCENES if s != "isotropic")


T = 300  # trials of the default run: SE of E / E_KCR ~2.5 percent


@functools.lru_cache(maxsize=None)
def _fns(scene, trials=T, seed=7):
    return assert_efficient(gr.fns, scene, trials=trials, seed=seed)


@pytest.mark.parametrize("scene", SCENES)
def test_fns_attains_the_bound_on_every_scene(scene):
    res = _fns(scene, T, 7)
    assert isinstance(res, Efficiency) and res.failures == 0 and res.not_converged == 0
    assert res.estimator == "fns" and res.scene == scene and res.trials == T


def _check_svd_worse(scene, trials, seed, k=4.0):
    """Paired on the same draws, SVD's mean |Δq|^2 exceeds FNS's by more than
    k standard errors of the paired difference."""
    svd = efficiency(gr.svd_rotation, scene, trials=trials, seed=seed)
    fns = _fns(scene, trials, seed)
    d, se = svd.paired_difference(fns)
    assert d > k * se, (scene, d, se, svd.ratio, fns.ratio)
    assert svd.ratio > fns.ratio
    return svd


@pytest.mark.parametrize("scene", ANISOTROPIC)
def test_svd_is_clearly_worse_than_fns_on_anisotropic_scenes(scene):
    _check_svd_worse(scene, T, 7)


def test_svd_is_rejected_against_fns():
    with pytest.raises(AssertionError, match="no significant loss against fns"):
        assert_efficient(gr.svd_rotation, "lidar-precise-range", trials=100, seed=7, against=gr.fns)


@pytest.mark.slow
@pytest.mark.parametrize("scene", SCENES)
def test_fns_and_svd_on_every_scene_slow(scene):
    """2000 trials: FNS at the bound within 4 SE (SE 0.5-0.8 / sqrt(T) for
    |Δq|^2 ~ a weighted chi-square with 3 dof: 1.1-1.8 percent); SVD above FNS
    by more than 8 paired SE on the anisotropic scenes."""
    res = _fns(scene, 2000, 8)
    assert res.se < 0.02
    if scene != "isotropic":
        _check_svd_worse(scene, 2000, 8, k=8.0)


@pytest.mark.parametrize("scene", ["paper", "lidar-precise-range", "lidar-noisy-range"])
def test_svd_is_rejected_by_the_bound_check(scene):
    with pytest.raises(AssertionError, match="within 4 standard errors of 1"):
        assert_efficient(gr.svd_rotation, scene, trials=100, seed=3)


def test_svd_attains_the_bound_on_the_isotropic_scene():
    """Identical isotropic covariances: SVD is the ML estimator, equal to FNS."""
    res = assert_efficient(gr.svd_rotation, "isotropic", trials=200, seed=7)
    assert_efficient(gr.svd_rotation, "isotropic", trials=200, seed=7, against="fns")
    fns = efficiency("fns", "isotropic", trials=200, seed=7)
    # FNS stops within |δq| ~ 1e-10 of the SVD solution: |Δq|^2 (~2e-5) changes by
    # 2 |Δq| |δq| < 1e-11 per trial
    assert np.allclose(res.sq_error, fns.sq_error, rtol=0, atol=1e-11)


def _biased(r, r_prime, cov, cov_prime):
    """FNS followed by a fixed rotation of 1.5 mrad: |Δq| grows by ~0.75e-3,
    about twice E_KCR of the paper scene at 0.25 px (0.48e-3)."""
    R = np.asarray(gr.fns(r, r_prime, cov, cov_prime).R)
    c, s = np.cos(1.5e-3), np.sin(1.5e-3)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R


def test_biased_estimator_is_rejected():
    with pytest.raises(AssertionError, match="within 4 standard errors"):
        assert_efficient(_biased, "paper", trials=60, seed=1)
    with pytest.raises(AssertionError, match="no significant loss"):
        assert_efficient(_biased, "paper", trials=60, seed=1, against="fns")


def test_every_output_form_gives_the_same_numbers():
    """Matrix, RotationEstimate, gtsam.Rot3, scipy Rotation and quaternion
    (scaled: normalized) are one rotation: identical errors per trial up to
    the conversions' round-off."""
    from scipy.spatial.transform import Rotation

    forms = {
        "estimate": gr.fns,
        "matrix": lambda *a: np.asarray(gr.fns(*a).R),
        "rot3": lambda *a: gr.fns(*a).rot3,
        "scipy": lambda *a: Rotation.from_matrix(gr.fns(*a).R),
        "quaternion": lambda *a: 3.0 * np.asarray(gr.fns(*a).q),
        "negated quaternion": lambda *a: -np.asarray(gr.fns(*a).q),
    }
    ref = efficiency(forms["estimate"], "anisotropic", trials=15, seed=2)
    for name, f in forms.items():
        res = efficiency(f, "anisotropic", trials=15, seed=2, name=name)
        assert res.failures == 0 and res.estimator == name
        # |Δq|^2 ~ 1e-5; conversions change q by ~1e-16, so |Δq|^2 by ~1e-19
        assert np.allclose(res.sq_error, ref.sq_error, rtol=1e-8, atol=1e-15), name


def test_failing_estimator_is_recorded_not_fatal():
    calls = []

    def flaky(r, r_prime, cov, cov_prime):
        calls.append(1)
        if len(calls) % 3 == 0:
            raise RuntimeError("solver blew up")
        if len(calls) % 3 == 1:
            return gr.fns(r, r_prime, cov, cov_prime)
        return np.eye(3) * 2.0  # not a rotation

    res = efficiency(flaky, "isotropic", trials=30, seed=0)
    assert res.failures == 20 and np.isnan(res.sq_error).sum() == 20 and np.isfinite(res.ratio)
    assert "trial 1: ValueError: Expected `flaky` to return a proper rotation matrix" in res.message
    with pytest.raises(AssertionError, match="20 of 30 trials failed"):
        assert_efficient(flaky, "isotropic", trials=30, seed=0)


def test_same_seed_same_draws():
    a = efficiency("svd", "anisotropic", trials=40, seed=5)
    b = efficiency(gr.svd_rotation, "anisotropic", trials=40, seed=5)
    c = efficiency("svd", "anisotropic", trials=40, seed=6)
    assert np.array_equal(a.sq_error, b.sq_error) and np.array_equal(a.kcr_sq, b.kcr_sq)
    assert not np.array_equal(a.sq_error, c.sq_error)
    with pytest.raises(ValueError, match="same draws"):
        a.paired_difference(c)


def test_standard_error_matches_the_spread_over_seeds():
    """The delta-method SE of E / E_KCR (ratio of means, per-trial bounds)
    against the standard deviation of the ratio over 40 independent seeds:
    their quotient is 1 within 4 x 1/sqrt(2 x 39) = 0.45 (the relative SE of a
    sample standard deviation from 40 values)."""
    runs = [efficiency("svd", "anisotropic-per-point", trials=50, seed=s) for s in range(40)]
    spread = np.std([r.ratio for r in runs], ddof=1)
    se = np.mean([r.se for r in runs])
    assert 0.55 < spread / se < 1.45, (spread, se)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(scene="moon"), "Expected a scene from"),
        (dict(trials=1), "trials"),
        (dict(sigma=-1.0), "sigma"),
        (dict(scene="lidar-noisy-range", range_ratio=-1.0), "range_ratio"),
        (dict(scene="anisotropic", colour="red"), "parameters of the 'anisotropic' scene"),
    ],
)
def test_invalid_arguments(kw, match):
    with pytest.raises(ValueError, match=match):
        efficiency("fns", **kw)


def test_invalid_estimators():
    with pytest.raises(ValueError, match="Expected a method from"):
        efficiency("lsq")
    with pytest.raises(ValueError, match="importable module"):
        efficiency("no_such_module_xyz:f")
    with pytest.raises(ValueError, match="Expected an estimator"):
        efficiency(42)
    with pytest.raises(ValueError, match="trials"):
        assert_efficient("fns", trials=10)
