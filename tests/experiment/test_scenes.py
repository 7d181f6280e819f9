"""The standard scenes: geometry, noise model and KCR bound of each, checked
against their documented parameters, against kcr_bound, and by Monte Carlo."""

from __future__ import annotations

import math

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.experiment.scenes import SCENES, CubeScene, RangeScene, StereoScene, get_scene, kcr_squared
from gtsam_rotfit.experiment import StereoSource


@pytest.fixture(scope="module")
def draws():
    out = {}
    for name in SCENES:
        sc = get_scene(name)
        out[name] = (sc, sc.draw(sc.small_sigma, 40, np.random.default_rng(3)))
    return out


@pytest.mark.parametrize("name", SCENES)
def test_draw_shapes_and_truth(draws, name):
    sc, d = draws[name]
    n, N = 40, d.n_points
    assert d.r.shape == d.r_prime.shape == d.points.shape == d.points_prime.shape == (n, N, 3)
    assert d.cov.shape == d.cov_prime.shape == (n, N, 3, 3) and d.R.shape == (n, 3, 3) and d.kcr_sq.shape == (n,)
    # proper rotations, r̄' = R r̄ (round-off of a 3-term sum of entries up to ~50: 1e-13)
    assert np.allclose(np.einsum("tji,tjk->tik", d.R, d.R), np.eye(3), atol=1e-14)
    assert np.allclose(np.linalg.det(d.R), 1.0, atol=1e-14)
    assert np.allclose(np.einsum("tij,taj->tai", d.R, d.points), d.points_prime, atol=1e-12)
    # covariances symmetric positive definite
    for c in (d.cov, d.cov_prime):
        assert np.allclose(c, np.swapaxes(c, -1, -2), rtol=0, atol=1e-12 * np.abs(c).max())
        assert (np.linalg.eigvalsh(c) > 0).all()
    assert not d.r.flags.writeable and not d.kcr_sq.flags.writeable
    assert (d.kcr_sq > 0).all() and math.isclose(d.kcr, math.sqrt(d.kcr_sq.mean()))
    desc = sc.describe()
    assert desc["scene"] == name and desc["sigma_unit"] == sc.sigma_unit
    import json

    json.dumps(desc)  # serializable


@pytest.mark.parametrize("name", SCENES)
def test_kcr_matches_kcr_bound(draws, name):
    """The vectorized tr M̄^- equals gtsam_rotfit.kcr_bound at the true values
    (absolute covariances sigma^2 V0), trial by trial; rel. 1e-9 (inverses of
    3x3 matrices with condition up to ~1e4: ~1e-12)."""
    sc, d = draws[name]
    s2 = sc.small_sigma**2
    for t in (0, 17, 39):
        if sc.fixed_geometry:
            tr = sc.truth()
            V, Vp = s2 * tr.V0, s2 * tr.V0_prime
        else:
            V, Vp = d.cov[t], d.cov_prime[t]
        kb = gr.kcr_bound(d.points[t], d.points_prime[t], V, Vp, d.R[t]).rms ** 2
        assert math.isclose(d.kcr_sq[t], kb, rel_tol=1e-9), (t, d.kcr_sq[t], kb)


def test_kcr_squared_scales_with_sigma_and_broadcasts():
    sc = get_scene("lidar-noisy-range")
    t = sc.truth()
    k1 = kcr_squared(t.points, t.R, t.V0, t.V0_prime)
    k2 = kcr_squared(np.stack([t.points] * 2), np.stack([t.R] * 2), 4 * np.stack([t.V0] * 2),
                     4 * np.stack([t.V0_prime] * 2))
    assert k2.shape == (2,) and np.allclose(k2, 4 * k1, rtol=1e-12)
    d1 = sc.draw(1.0, 3, np.random.default_rng(0))
    d2 = sc.draw(2.0, 3, np.random.default_rng(0))
    assert np.allclose(d2.kcr_sq, 4 * d1.kcr_sq, rtol=1e-14)


@pytest.mark.parametrize("name", ["lidar-precise-range", "anisotropic", "anisotropic-per-point", "isotropic"])
def test_errors_have_the_stated_covariances(name):
    """Whitened errors L^-1 (r - r̄) are N(0, I): the mean of |.|^2 over n N
    draws per side is 3 within 4 x sqrt(6 / (n N)) (chi-square(3) variance 6)."""
    sc = get_scene(name)
    n = 200
    d = sc.draw(0.7, n, np.random.default_rng(11))
    for e, c in ((d.r - d.points, d.cov), (d.r_prime - d.points_prime, d.cov_prime)):
        z = np.linalg.solve(np.linalg.cholesky(c), e[..., None])[..., 0]
        m = (z**2).sum(-1).mean()
        assert abs(m - 3.0) < 4 * math.sqrt(6 / z[..., 0].size), m


def test_stereo_errors_follow_the_predicted_covariances():
    """Triangulated points: to first order r - r̄ ~ N(0, cov) with the predicted
    covariance; at 0.25 px the mean whitened |.|^2 is 3 within 4 SE plus 2
    percent for the second-order terms (depth error ~1e-3 of the distance)."""
    sc = get_scene("paper")
    d = sc.draw(0.25, 100, np.random.default_rng(5))
    z = np.linalg.solve(np.linalg.cholesky(d.cov), (d.r - d.points)[..., None])[..., 0]
    m = (z**2).sum(-1).mean()
    assert abs(m - 3.0) < 4 * math.sqrt(6 / z[..., 0].size) + 0.06, m


def test_paper_scene_is_the_experiments_source():
    """Same seed, same numbers as run_experiment's StereoSource."""
    sc = get_scene("paper")
    d = sc.draw(0.5, 5, np.random.default_rng(9))
    s = StereoSource().draw(0.5, 5, np.random.default_rng(9))
    assert np.array_equal(d.r, s.r) and np.array_equal(d.cov_prime, s.cov_prime)
    assert np.array_equal(sc.truth().V0, StereoSource().truth().V0)


def test_wide_baseline_geometry():
    """40-degree convergence: baseline 2 d sin 20 deg; depth error ~3x the
    lateral (paper: ~12x), from the eigenvalues of V0."""
    paper, wide = get_scene("paper"), get_scene("wide-baseline")
    assert math.isclose(wide.source._setup[0].rig.baseline, 2 * 20 * math.sin(math.radians(20)), rel_tol=1e-12)
    ratios = []
    for sc in (paper, wide):
        ev = np.sqrt(np.linalg.eigvalsh(sc.truth().V0))
        ratios.append((ev[:, 2] / ev[:, 1]).mean())
    assert ratios[0] > 10 and 2 < ratios[1] < 4, ratios
    assert wide.describe()["paper_scene"] == {"convergence_deg": 40.0}


@pytest.mark.parametrize("name, ratio", [("lidar-precise-range", 0.1), ("lidar-noisy-range", 10.0)])
def test_range_scene_noise_model(name, ratio):
    """Along the ray from the sensor: s_r = ratio x 1 mrad x mean range; across
    it: 1 mrad x range (at sigma = 1), exactly (rel. 1e-12)."""
    sc = get_scene(name)
    t = sc.truth()
    c = np.asarray(sc.sensor)
    for P, V in ((t.points, t.V0), (t.points_prime, t.V0_prime)):
        d = P - c
        rho = np.linalg.norm(d, axis=1)
        u = d / rho[:, None]
        along = np.einsum("ai,aij,aj->a", u, V, u)
        s_r = ratio * 1e-3 * np.linalg.norm(t.points - c, axis=1).mean()
        assert np.allclose(along, s_r**2, rtol=1e-12)
        w = np.cross(u, [0.0, 0.0, 1.0])
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        across = np.einsum("ai,aij,aj->a", w, V, w)
        assert np.allclose(across, (1e-3 * rho) ** 2, rtol=1e-12)
    desc = sc.describe()
    assert desc["range_ratio"] == ratio and 10 < desc["range_min"] < desc["range_max"] < 40


@pytest.mark.parametrize("orientation", ["global", "per-point"])
def test_cube_scene_protocol(orientation):
    """N = 50 in the 100-unit cube, covariance eigenvalues sigma^2 (0.5, 0.5, 2),
    one orientation per side and trial ('global') or per point."""
    sc = CubeScene(orientation=orientation)
    d = sc.draw(2.0, 30, np.random.default_rng(4))
    assert d.n_points == 50 and np.abs(d.points).max() <= 50.0 and np.abs(d.points).max() > 45.0
    ev = np.linalg.eigvalsh(d.cov)
    assert np.allclose(ev, 4.0 * np.array([0.5, 0.5, 2.0]), rtol=1e-12)
    same = np.allclose(d.cov, d.cov[:, :1], rtol=1e-12)
    assert same == (orientation == "global")
    assert not np.allclose(d.cov[:, 0], d.cov_prime[:, 0])  # independent sides
    assert not np.allclose(d.cov[0, 0], d.cov[1, 0])        # new in every trial
    assert not np.allclose(d.R[0], d.R[1])
    with pytest.raises(ValueError, match="fixed geometry"):
        sc.truth()


def test_random_rotations_are_uniform():
    """The mean of a uniform random rotation matrix is 0 (each entry has
    variance 1/3): |mean| < 4 sqrt(1/3 / n) for all entries at n = 4000."""
    d = CubeScene().draw(1.0, 4000, np.random.default_rng(0))
    assert np.abs(d.R.mean(axis=0)).max() < 4 * math.sqrt(1 / 3 / 4000)


def test_same_rng_same_draw():
    for name in SCENES:
        sc = get_scene(name)
        a = sc.draw(1.0, 3, np.random.default_rng(1))
        b = sc.draw(1.0, 3, np.random.default_rng(1))
        c = sc.draw(1.0, 3, np.random.default_rng(2))
        assert np.array_equal(a.r, b.r) and np.array_equal(a.cov, b.cov), name
        assert not np.array_equal(a.r, c.r), name


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: get_scene("moon"), "Expected a scene from"),
        (lambda: get_scene("paper", name="x"), "without `name`"),
        (lambda: get_scene("paper", colour=1), "parameters of the 'paper' scene"),
        (lambda: get_scene(CubeScene(), n_points=4), "only with a scene name"),
        (lambda: get_scene(42), "scene object"),
        (lambda: RangeScene(range_ratio=0.0), "range_ratio"),
        (lambda: RangeScene(n_points=2), "n_points"),
        (lambda: RangeScene(extent=(1, 1)), "extent"),
        (lambda: RangeScene(sensor=(0, 0, 1)), "outside the object"),
        (lambda: CubeScene(eigenvalues=(1, 1, 0)), "eigenvalues"),
        (lambda: CubeScene(orientation="local"), "orientation"),
        (lambda: CubeScene(side=-1), "side"),
        (lambda: CubeScene().draw(0.0, 3, np.random.default_rng(0)), "sigma"),
        (lambda: CubeScene().draw(1.0, 0, np.random.default_rng(0)), "`n`"),
        (lambda: CubeScene().draw(1.0, 3, 7), "Generator"),
        (lambda: StereoScene().draw(1.0, 3, np.random.RandomState(0)), "Generator"),
    ],
)
def test_invalid_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()
