"""The experiment's batched estimators and its work units on any executor:
the batched SVD / renormalization / FNS columns equal the per-trial calls to
round-off; the results do not depend on the executor (a thread pool, a Dask
LocalCluster of 2 workers: the same results.json); a failed unit is
reported and the others kept."""

from __future__ import annotations

import json
import os
from concurrent.futures import Executor, Future, ThreadPoolExecutor

import numpy as np
import pytest

from gtsam_rotfit.experiment import ExperimentConfig, run_experiment
from gtsam_rotfit.experiment import runner

SMALL = ExperimentConfig(trials=6, sigmas=(0.5, 2.0), block=3, methods=("svd", "renormalization", "fns"))


def test_batched_columns_equal_per_trial_calls():
    """The same methods by their import paths run trial by trial (the runner
    batches only the built-in names). Both solve the same draws; the
    rotations agree to round-off (a few eps of the estimate's ~1e-3 error:
    sq_error ~1e-6 to a relative 1e-9 is ~1e-15 absolute in q), the
    iterations and convergence exactly."""
    cfg = ExperimentConfig(trials=8, sigmas=(1.0,), block=4, methods=("svd", "renormalization", "fns"),
                           estimators=("svd1=gtsam_rotfit.estimators.svd:svd_rotation",
                                       "renorm1=gtsam_rotfit.estimators.renormalization:renormalization",
                                       "fns1=gtsam_rotfit.estimators.fns:fns"))
    res = run_experiment(cfg)
    for k in range(3):
        np.testing.assert_allclose(res.sq_error[..., k], res.sq_error[..., k + 3], rtol=1e-9, atol=0)
        np.testing.assert_allclose(res.chi2[..., k], res.chi2[..., k + 3], rtol=1e-12, atol=0)
        np.testing.assert_array_equal(res.iterations[..., k], res.iterations[..., k + 3])
        np.testing.assert_array_equal(res.trial_converged[..., k], res.trial_converged[..., k + 3])


def _doc(res, tmp_path, name):
    folder = tmp_path / name
    res.save(folder)
    doc = json.loads((folder / "results.json").read_text())
    doc.pop("timing")
    return doc


def test_any_executor_gives_the_same_results(tmp_path):
    local = run_experiment(SMALL)
    with ThreadPoolExecutor(max_workers=2) as ex:
        threads = run_experiment(SMALL, executor=ex)
    assert threads.timing["jobs"] == "ThreadPoolExecutor"
    assert _doc(local, tmp_path, "local") == _doc(threads, tmp_path, "threads")


class _FailingExecutor(Executor):
    """Runs units in this thread; the unit of sigma index 1 starting at trial 3 raises."""

    def submit(self, fn, *args, **kwargs):
        f = Future()
        _, _, sigma_index, _, blocks = args
        if sigma_index == 1 and blocks[0][0] == 3:
            f.set_exception(RuntimeError("worker lost"))
        else:
            f.set_result(fn(*args, **kwargs))
        return f


def test_failed_unit_is_reported_and_the_rest_kept(monkeypatch):
    monkeypatch.setattr(runner, "_UNIT_TRIALS", 3)  # one block per unit
    res = run_experiment(SMALL, executor=_FailingExecutor())
    ok = run_experiment(SMALL)
    assert res.trial_failed[1, 3:].all() and not res.trial_failed[0].any() and not res.trial_failed[1, :3].any()
    assert np.isnan(res.sq_error[1, 3:]).all()
    np.testing.assert_array_equal(res.sq_error[0], ok.sq_error[0])
    assert "trials 3-5 of sigma 2: the work unit failed: RuntimeError: worker lost" in res.failure_messages["fns"]


def test_dask_local_cluster_gives_the_same_results(tmp_path):
    """The experiment's results.json and fit_many's rows through a Dask
    LocalCluster of 2 worker processes equal the local pool's / in-process ones."""
    try:
        import dask.distributed as distributed
    except ImportError:
        if os.environ.get("CI") == "true":  # CI installs the test extra, which carries dask[distributed]
            pytest.fail("dask[distributed] missing in CI: the test extra should have installed it")
        pytest.skip("dask[distributed] not installed (pip install 'gtsam_rotfit[dask]')")
    import gtsam_rotfit as gr
    from helpers import make_problem

    rng = np.random.default_rng(0)
    problems = [tuple(make_problem(rng, n=n)[k] for k in ("r", "rp", "V", "Vp")) for n in (5, 7, 5, 9)]
    local = run_experiment(SMALL, jobs=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        remote = run_experiment(SMALL, executor=client.get_executor())
        rows = gr.fit_many(problems, executor=client.get_executor(), unit=2)
    assert _doc(local, tmp_path, "local") == _doc(remote, tmp_path, "dask")
    assert rows == gr.fit_many(problems)
