"""The experiment runner and its results object, on a private simulator.

The simulator draws 3-D points directly from Gaussians with known covariances
(no stereo), so the runner's bookkeeping (seeding, blocks, jobs, summaries,
files) is checked apart from the data source; the paper's claims on the real
stereo data are in test_comparison.py.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from helpers import ray_covariances, rotation_about

from gtsam_rotfit.experiment import (
    Draw,
    ExperimentConfig,
    ExperimentResults,
    Truth,
    run_experiment,
)
from gtsam_rotfit.experiment.runner import _rms_and_se


@dataclass(frozen=True, eq=False)
class GaussianSource:
    """Points with stereo-like covariances (depth 5x lateral), cov = sigma^2 V0,
    errors drawn exactly from N(0, cov); viewing axes = the world axes rotated so
    that 'depth' is the line of sight from ``camera``."""

    n: int = 40
    seed: int = 3
    camera: tuple = (0.3, -0.2, -3.0)
    axes_mode: str = "ray"
    draws: list = field(default_factory=list)  # records the sigmas drawn (in-process only)

    def truth(self) -> Truth:
        rng = np.random.default_rng(self.seed)
        X = rng.uniform(-1, 1, (self.n, 3)) * [1.0, 0.7, 0.3]
        R = rotation_about([1.0, 2.0, 2.0], 10.0)
        Xp = X @ R.T
        cam = np.asarray(self.camera)
        V0 = ray_covariances(X, cam, 0.01, 5.0)
        V0p = ray_covariances(Xp, cam, 0.01, 5.0)
        return Truth(X, Xp, R, V0, V0p, self._axes(X, cam), self._axes(Xp, cam))

    @staticmethod
    def _axes(P, cam):
        d = P - cam
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        h = np.cross([0.0, 1.0, 0.0], d)
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        v = np.cross(d, h)
        return np.stack([v, h, d], axis=1)

    def draw(self, sigma, n, rng) -> Draw:
        t = self.truth()
        self.draws.append(sigma)
        L = np.linalg.cholesky(t.V0) * sigma
        Lp = np.linalg.cholesky(t.V0_prime) * sigma
        z = rng.standard_normal((2, n, self.n, 3))
        r = t.points + np.einsum("aij,taj->tai", L, z[0])
        rp = t.points_prime + np.einsum("aij,taj->tai", Lp, z[1])
        cov = np.broadcast_to(sigma**2 * t.V0, (n, self.n, 3, 3))
        covp = np.broadcast_to(sigma**2 * t.V0_prime, (n, self.n, 3, 3))
        return Draw(r, rp, cov, covp)

    def describe(self) -> dict:
        return {"kind": "gaussian", "n": self.n}


METHODS = ("svd", "renormalization", "fns")


@pytest.fixture(scope="module")
def small_run():
    cfg = ExperimentConfig(sigmas=(0.5, 2.0), trials=60, seed=11, methods=METHODS, block=25)
    return run_experiment(cfg, source=GaussianSource())


def test_config_defaults_are_the_papers():
    cfg = ExperimentConfig()
    assert cfg.sigmas == (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
    assert cfg.trials == 1000 and cfg.angle_deg == 10.0
    R = cfg.rotation()
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-15) and np.isclose(np.linalg.det(R), 1.0)
    assert math.isclose(math.degrees(math.acos((np.trace(R) - 1) / 2)), 10.0, rel_tol=1e-12)
    assert np.allclose(R @ np.asarray(cfg.axis), cfg.axis, atol=1e-15)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(sigmas=()), "sigmas"),
        (dict(sigmas=(0.5, -1.0)), "sigmas"),
        (dict(trials=1), "trials"),
        (dict(trials=2.5), "trials"),
        (dict(methods=("fns", "lsq")), "methods"),
        (dict(methods=("fns", "fns")), "methods"),
        (dict(axis=(0, 0, 0)), "axis"),
        (dict(angle_deg=0.0), "angle_deg"),
        (dict(block=0), "block"),
    ],
)
def test_config_invalid_input(kw, match):
    with pytest.raises(ValueError, match=f"Expected .*{match}"):
        ExperimentConfig(**kw)


def test_run_invalid_jobs():
    with pytest.raises(ValueError, match="Expected `jobs`"):
        run_experiment(ExperimentConfig(trials=2, methods=("svd",)), jobs=0, source=GaussianSource())


def test_results_shapes_and_summary(small_run):
    r = small_run
    S, T, M = 2, 60, 3
    assert r.sq_error.shape == r.chi2.shape == r.iterations.shape == r.trial_converged.shape == (S, T, M)
    assert r.rms.shape == r.rms_se.shape == (S, M)
    assert np.isfinite(r.sq_error).all() and (r.sq_error > 0).all()
    E, se = _rms_and_se(r.sq_error)
    assert np.array_equal(E, r.rms) and np.array_equal(se, r.rms_se)
    # eq. (49) by hand, and the delta-method standard error
    e2 = r.sq_error[1, :, 2]
    assert math.isclose(r.rms[1, 2], math.sqrt(e2.mean()), rel_tol=1e-14)
    assert math.isclose(r.rms_se[1, 2], e2.std(ddof=1) / math.sqrt(T) / (2 * math.sqrt(e2.mean())), rel_tol=1e-12)
    assert r.dof == 3 * 40 - 3
    assert np.allclose(r.mean_chi2, r.chi2.mean(axis=1))
    # the KCR bound scales with sigma (eq. 50 with cov = sigma^2 V0)
    assert math.isclose(r.kcr[1] / r.kcr[0], 4.0, rel_tol=1e-12)
    assert r.converged.min() == 1.0 and r.trial_converged.all()
    assert (r.iterations[:, :, 0] == 0).all() and (r.iterations[:, :, 2] >= 1).all()
    for key in ("setup", "data", "svd", "renormalization", "fns"):
        assert key in r.timing["phases"]
    assert r.versions["numpy"] == np.__version__


def test_rotation_error_is_the_projected_quaternion(small_run):
    """|P_q̄ q̂|^2 (eq. 48) equals 1 - (q̄, q̂)^2 and ~ (angle/2)^2 for small errors."""
    import gtsam_rotfit as gr

    src = GaussianSource()
    t = src.truth()
    d = src.draw(1.0, 3, np.random.default_rng(0))
    from gtsam_rotfit.core.rotation import matrix_to_quat
    from gtsam_rotfit.experiment.runner import _quat_error_sq

    qb = matrix_to_quat(t.R)
    for k in range(3):
        est = gr.fns(d.r[k], d.r_prime[k], d.cov[k], d.cov_prime[k])
        e2 = _quat_error_sq(np.asarray(est.q), qb)
        assert math.isclose(e2, 1 - (qb @ est.q) ** 2, rel_tol=1e-6)
        assert math.isclose(e2, _quat_error_sq(-np.asarray(est.q), qb), rel_tol=1e-15)  # sign of q̂ does not matter
        R_err = est.R @ t.R.T
        theta = math.acos(min(1.0, (np.trace(R_err) - 1) / 2))
        assert math.isclose(e2, math.sin(theta / 2) ** 2, rel_tol=1e-6)


def test_same_seed_same_results_and_jobs_do_not_matter(small_run):
    cfg = ExperimentConfig(sigmas=(0.5, 2.0), trials=60, seed=11, methods=METHODS, block=25)
    again = run_experiment(cfg, source=GaussianSource(), jobs=2)
    assert np.array_equal(again.sq_error, small_run.sq_error)
    assert np.array_equal(again.chi2, small_run.chi2)
    assert np.array_equal(again.ellipsoid_measured, small_run.ellipsoid_measured)
    other = run_experiment(
        ExperimentConfig(sigmas=(0.5, 2.0), trials=60, seed=12, methods=METHODS, block=25), source=GaussianSource()
    )
    assert not np.array_equal(other.sq_error, small_run.sq_error)


def test_rng_argument_is_the_only_randomness():
    cfg = ExperimentConfig(sigmas=(1.0,), trials=10, seed=0, methods=("svd",))
    a = run_experiment(cfg, source=GaussianSource(), rng=np.random.default_rng(5))
    b = run_experiment(cfg, source=GaussianSource(), rng=np.random.default_rng(5))
    c = run_experiment(cfg, source=GaussianSource())  # rng from config.seed = 0
    assert np.array_equal(a.sq_error, b.sq_error) and not np.array_equal(a.sq_error, c.sq_error)


def test_progress_callback_counts_units():
    calls = []
    cfg = ExperimentConfig(sigmas=(0.5, 1.0, 2.0), trials=10, methods=("svd",), block=4)
    run_experiment(cfg, source=GaussianSource(), progress=lambda d, t: calls.append((d, t)))
    assert calls == [(k, 3) for k in range(4)]  # 3 sigmas x one unit (its 3 blocks, < 250 trials)
    calls.clear()
    cfg = ExperimentConfig(sigmas=(0.5,), trials=600, methods=("svd",), block=100)
    run_experiment(cfg, source=GaussianSource(), progress=lambda d, t: calls.append((d, t)))
    assert calls == [(k, 3) for k in range(4)]  # units of 2, 2 and 2 blocks of 100 trials


def test_chi2_and_kcr_on_exact_gaussian_data():
    """With exactly Gaussian 3-D errors the first-order theory is exact up to the
    curvature of SO(3): mean 2J = 3N - 3 within the chi-square standard error
    sqrt(2 (3N - 3) / T), and FNS's E within its Monte Carlo error of KCR."""
    T = 300
    cfg = ExperimentConfig(sigmas=(0.5,), trials=T, seed=2, methods=("fns",))
    r = run_experiment(cfg, source=GaussianSource())
    se = math.sqrt(2 * r.dof / T)
    assert abs(r.mean_chi2[0, 0] - r.dof) < 4 * se
    assert abs(r.rms[0, 0] - r.kcr[0]) < 4 * r.rms_se[0, 0]


def test_ellipsoid_ratios_predicted_and_measured(small_run):
    """Depth 5x lateral by construction (at the mean distance; the ratio is the
    same for every point): predicted 1 : 1 : 5 exactly, measured within 4 SE."""
    r = small_run
    assert np.allclose(r.ellipsoid_predicted, [1.0, 1.0, 5.0], rtol=1e-10)
    for i in range(2):
        dev = np.abs(r.ellipsoid_measured[i] - r.ellipsoid_predicted)
        assert (dev[1:] < 4 * r.ellipsoid_measured_se[i, 1:]).all(), (r.ellipsoid_measured[i], r.ellipsoid_measured_se[i])
        # SE from 1/sqrt(2T) per point, averaged over 2N = 80 independent points: about 1 percent
        assert 0.002 < r.ellipsoid_measured_se[i, 2] / 5.0 < 0.03


def test_paired_difference(small_run):
    d, se = small_run.paired_difference("fns", "svd")
    manual = small_run.sq_error[:, :, 2] - small_run.sq_error[:, :, 0]
    assert np.allclose(d, manual.mean(axis=1)) and np.allclose(se, manual.std(axis=1, ddof=1) / math.sqrt(60))
    assert (d < 0).all()  # svd is much worse on anisotropic data
    with pytest.raises(ValueError, match="Expected a method"):
        small_run.paired_difference("fns", "lsq")


def test_markdown_table(small_run):
    t = small_run.markdown_table()
    rows = [ln for ln in t.splitlines() if ln.startswith("| ")]
    assert len(rows) == 3  # header + 2 sigmas
    assert rows[0].count("|") == rows[1].count("|") == rows[2].count("|")
    assert "KCR bound" in rows[0] and "FNS (ML)" in rows[0]
    assert rows[1].startswith("| 0.5 | ")
    assert f"{1e3 * small_run.kcr[0]:.4f}" in rows[1]


def test_save_and_load_round_trip(small_run, tmp_path):
    paths = small_run.save(tmp_path / "out")
    assert {p.name for p in paths.values()} == {"results.json", "summary.csv", "trials.csv"}
    doc = json.loads(paths["json"].read_text())
    assert doc["config"]["trials"] == 60 and doc["versions"]["numpy"] == np.__version__
    back = ExperimentResults.load(tmp_path / "out")
    for name in ("sigmas", "kcr", "rms", "rms_se", "mean_chi2", "ellipsoid_measured", "sq_error", "chi2",
                 "iterations", "trial_converged"):
        assert np.array_equal(getattr(back, name), getattr(small_run, name)), name
    assert back.methods == small_run.methods and back.markdown_table() == small_run.markdown_table()
    lines = paths["summary"].read_text().splitlines()
    assert len(lines) == 1 + 2 * 3
    assert len(paths["trials"].read_text().splitlines()) == 1 + 2 * 60 * 3
    # without the trials file: summaries only
    paths["trials"].unlink()
    summary_only = ExperimentResults.load(paths["json"])
    assert summary_only.sq_error is None and np.array_equal(summary_only.rms, small_run.rms)
    with pytest.raises(ValueError, match="per-trial"):
        summary_only.paired_difference("fns", "svd")


def test_load_rejects_other_files(tmp_path):
    with pytest.raises(ValueError, match="no such results file"):
        ExperimentResults.load(tmp_path / "nope.json")
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="expected a results JSON"):
        ExperimentResults.load(p)
    p.write_text(json.dumps({"a": 1}))
    with pytest.raises(ValueError, match="expected a results JSON"):
        ExperimentResults.load(p)
    p.write_text(json.dumps({"format": "gtsam_rotfit.experiment", "format_version": 99}))
    with pytest.raises(ValueError, match="format version"):
        ExperimentResults.load(p)
    p.write_text(json.dumps({"format": "gtsam_rotfit.experiment", "format_version": 1, "sigmas": [1]}))
    with pytest.raises(ValueError, match="malformed"):
        ExperimentResults.load(p)


def test_truncated_trials_file_is_an_error(small_run, tmp_path):
    paths = small_run.save(tmp_path)
    lines = paths["trials"].read_text().splitlines()
    paths["trials"].write_text("\n".join(lines[:-5]) + "\n")
    with pytest.raises(ValueError, match="fewer"):
        ExperimentResults.load(tmp_path)
