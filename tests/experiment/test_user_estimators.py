"""Your estimators and the standard scenes in the experiment: run_experiment's
``estimators``, ``ExperimentConfig.scene_name``, failures per trial, jobs, and
the command line (``--estimator``, ``--scene``, peers by name)."""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest

import user_estimators as ue

from gtsam_rotfit.cli import main
from gtsam_rotfit.experiment import ExperimentConfig, ExperimentResults, run_experiment
from gtsam_rotfit.experiment.config import SCENE_NAMES
from gtsam_rotfit.experiment.scenes import SCENES, get_scene

USER = ("mine=user_estimators:weighted_svd", "flaky=user_estimators:flaky")


def _cfg(**kw):
    base = dict(sigmas=(0.5, 1.0), trials=24, seed=4, methods=("svd", "fns"), scene_name="anisotropic", block=10)
    base.update(kw)
    return ExperimentConfig(**base)


@pytest.fixture(scope="module")
def with_user():
    return run_experiment(_cfg(estimators=USER))


def test_scene_names_are_the_scenes():
    assert SCENE_NAMES == SCENES


def test_user_estimators_beside_the_builtins(with_user, tmp_path):
    r = with_user
    assert r.methods == ("svd", "fns", "mine", "flaky") and r.sq_error.shape == (2, 24, 4)
    k = r.method_index("flaky")
    assert r.failures[:, :3].sum() == 0 and r.failures[:, k].sum() == r.trial_failed[:, :, k].sum() > 0
    assert np.isnan(r.sq_error[:, :, k][r.trial_failed[:, :, k]]).all()
    assert np.isfinite(r.rms).all()
    # the flaky estimator is weighted_svd where it does not fail: same errors there
    ok = ~r.trial_failed[:, :, k]
    assert np.allclose(r.sq_error[:, :, k][ok], r.sq_error[:, :, 2][ok], rtol=1e-9)
    assert "flaky estimator gave up" in r.failure_messages["flaky"]
    table = r.markdown_table()
    assert "| mine | flaky |" in table and "failed)" in table and "flaky: " in table
    assert r.config["estimators"] == list(USER)
    # 2J of a bare matrix is the ML cost at it (eq. 7), finite and above FNS's minimum
    assert (r.chi2[:, :, 2] >= r.chi2[:, :, 1] - 1e-9).all()
    back = ExperimentResults.load(r.save(tmp_path)["json"])
    assert back.methods == r.methods and np.array_equal(back.failures, r.failures)
    assert np.array_equal(back.trial_failed, r.trial_failed)
    assert np.array_equal(back.sq_error, r.sq_error, equal_nan=True)
    assert back.markdown_table() == table
    d, se = r.paired_difference("flaky", "fns")  # failed trials left out
    assert np.isfinite(d).all() and np.isfinite(se).all()


def test_adding_an_estimator_does_not_change_the_others(with_user):
    alone = run_experiment(_cfg())
    assert alone.methods == ("svd", "fns")
    assert np.array_equal(alone.sq_error, with_user.sq_error[:, :, :2])
    assert np.array_equal(alone.chi2, with_user.chi2[:, :, :2])
    assert np.array_equal(alone.kcr, with_user.kcr)


def test_jobs_do_not_change_the_numbers_with_user_estimators(with_user):
    two = run_experiment(_cfg(estimators=USER), jobs=2)
    assert np.array_equal(two.sq_error, with_user.sq_error, equal_nan=True)
    assert np.array_equal(two.failures, with_user.failures) and np.array_equal(two.kcr, with_user.kcr)


def test_callables_and_names_as_estimators():
    r = run_experiment(_cfg(trials=4, methods=("fns",)), estimators={"ws": ue.weighted_svd, "bad": ue.always_fails})
    assert r.methods == ("fns", "ws", "bad") and r.failures[:, 2].tolist() == [4, 4]
    assert np.isnan(r.rms[:, 2]).all() and np.isfinite(r.rms[:, :2]).all()
    assert r.config["estimators"] == ["ws=user_estimators:weighted_svd", "bad=user_estimators:always_fails"]
    with pytest.raises(ValueError, match="importable by name"):
        run_experiment(_cfg(trials=4), estimators=[lambda *a: np.eye(3)], jobs=2)
    with pytest.raises(ValueError, match="distinct names"):
        run_experiment(_cfg(trials=4), estimators={"fns": ue.weighted_svd})
    with pytest.raises(ValueError, match="timing phases"):
        run_experiment(_cfg(trials=4), estimators={"data": ue.weighted_svd})


def test_fns_at_the_bound_on_a_per_trial_scene():
    """The cube scene draws its geometry per trial: E_KCR = sqrt(mean tr M̄^-)
    over the run's trials; FNS is within 4 SE of it at sigma = 1."""
    r = run_experiment(_cfg(sigmas=(1.0,), trials=200, methods=("fns",), block=50))
    assert abs(r.rms[0, 0] - r.kcr[0]) < 4 * r.rms_se[0, 0], (r.rms, r.kcr, r.rms_se)
    # the bound is that of the draws: recompute it from the same block seeds
    rng = np.random.default_rng(4)
    seeds = rng.integers(0, 2**63 - 1, size=(1, 4))
    sc = get_scene("anisotropic")
    kcr_sq = np.concatenate([sc.draw(1.0, 50, np.random.default_rng(int(s))).kcr_sq for s in seeds[0]])
    assert math.isclose(r.kcr[0], math.sqrt(kcr_sq.mean()), rel_tol=1e-12)
    assert r.scene["scene"] == "anisotropic" and "points" not in r.scene and r.n_points == 50


def test_fixed_geometry_scene_matches_the_scene():
    r = run_experiment(_cfg(scene_name="lidar-noisy-range", sigmas=(2.0,), trials=4, methods=("svd",)))
    sc = get_scene("lidar-noisy-range")
    d = sc.draw(2.0, 1, np.random.default_rng(0))
    assert math.isclose(r.kcr[0], d.kcr, rel_tol=1e-9) and r.n_points == 60
    assert r.scene["sigma_unit"] == "mrad" and "sigma (mrad)" in r.markdown_table()


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(scene_name="moon"), "scene_name"),
        (dict(estimators=("mine",)), "NAME=package.module:function"),
        (dict(estimators=("svd=user_estimators:weighted_svd",)), "distinct"),
        (dict(methods=("svd", "lsq")), "methods"),
        (dict(methods=(), estimators=()), "at least one"),
    ],
)
def test_config_rejects(kw, match):
    with pytest.raises(ValueError, match=match):
        _cfg(**kw)


# ------------------------------------------------------------------ command line
def _cli(tmp_path, name, *extra):
    out = tmp_path / name
    argv = ["experiment", "-n", "12", "-s", "0.5,1", "-m", "svd", "fns", "--scene", "anisotropic", "--seed", "5",
            "-o", str(out), "--no-progress", *extra]
    try:
        return out, main(argv)
    except SystemExit as exc:  # argparse's usage errors
        return out, exc.code


def test_cli_user_estimator_jobs_1_and_2(tmp_path, capsys):
    out1, s1 = _cli(tmp_path, "a", "-j", "1", "-e", USER[0], "--estimator", USER[1])
    o1, e1 = capsys.readouterr()
    out2, s2 = _cli(tmp_path, "b", "-j", "2", "-e", USER[0], "--estimator", USER[1], "--no-plot")
    capsys.readouterr()
    assert s1 == s2 == 0, e1
    a, b = ExperimentResults.load(out1), ExperimentResults.load(out2)
    assert a.methods == ("svd", "fns", "mine", "flaky")
    assert np.array_equal(a.sq_error, b.sq_error, equal_nan=True)
    assert (out1 / "trials.csv").read_text() == (out2 / "trials.csv").read_text()
    assert "| mine | flaky |" in o1
    assert "failed)" in o1 and "scene anisotropic" in o1 and "predicted (eq. 47)" not in o1
    doc = json.loads((out1 / "results.json").read_text())
    assert doc["config"]["scene_name"] == "anisotropic" and doc["config"]["estimators"] == list(USER)
    if (out1 / "rms.png").exists():  # matplotlib installed: the figure, not the scene picture
        assert (out1 / "rms.png").stat().st_size > 10_000 and not (out1 / "scene.png").exists()


@pytest.mark.parametrize(
    "extra, match",
    [
        (["-e", "mine"], "expected NAME=package.module:function"),
        (["-e", "mine=no_such_module_xyz:f"], "importable module"),
        (["--grid-points", "5"], "grid options apply to the stereo scenes"),
    ],
)
def test_cli_bad_estimator_is_a_usage_error(tmp_path, capsys, extra, match):
    _, status = _cli(tmp_path, "x", "-j", "1", "--no-plot", *extra)
    err = capsys.readouterr().err
    assert status == 2 and match in err


def test_cli_missing_peer_is_a_note_and_the_rest_runs(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # as if open3d were not installed
    out, status = _cli(tmp_path, "p", "-j", "1", "--no-plot", "-m", "fns", "fixed-weight", "open3d-gicp")
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert "note: open3d-gicp skipped" in captured.err and "pip install open3d libusb-package" in captured.err
    assert ExperimentResults.load(out).methods == ("fns", "fixed-weight")
