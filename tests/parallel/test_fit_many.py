"""fit_many and ``gtsam-rotfit fit`` over many files: batched fits of
problems of mixed sizes, one row each (equal to the single call), bad files
and failed work units reported as rows while the others are kept."""

from __future__ import annotations

import csv
import io
import json
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from contextlib import redirect_stdout

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.cli import main
from gtsam_rotfit.io import write_csv
from gtsam_rotfit.parallel import TABLE_COLUMNS, write_table
from helpers import make_problem


def _problems(seed=0, sizes=(6, 9, 6, 12)):
    rng = np.random.default_rng(seed)
    ps = [make_problem(rng, n=n) for n in sizes]
    return [(p["r"], p["rp"], p["V"], p["Vp"]) for p in ps]


def test_fit_many_rows_equal_single_calls():
    probs = _problems()
    with ThreadPoolExecutor(max_workers=2) as ex:
        for rows in (gr.fit_many(probs), gr.fit_many(probs, executor=ex, unit=1)):
            assert [r["name"] for r in rows] == ["0", "1", "2", "3"]
            for row, p in zip(rows, probs):
                e = gr.fns(*p)
                assert row["converged"] and not row["failed"] and row["pairs"] == len(p[0])
                # the quaternion to round-off of the single call (a few eps: tests/estimators/test_batch.py)
                np.testing.assert_allclose([row["qw"], row["qx"], row["qy"], row["qz"]], e.q, rtol=0, atol=1e-13)
                assert row["cost_J"] == pytest.approx(e.cost, rel=1e-12) and row["iterations"] == e.iterations


class _LosingExecutor(Executor):
    """Runs units in this thread; the second unit is lost."""

    def __init__(self):
        self.calls = 0

    def submit(self, fn, *args, **kwargs):
        self.calls += 1
        f = Future()
        if self.calls == 2:
            f.set_exception(ConnectionError("worker lost"))
        else:
            f.set_result(fn(*args, **kwargs))
        return f


def test_fit_many_reports_a_failed_unit_and_bad_problems():
    probs = _problems()
    bad = list(probs[1])
    bad[0] = bad[0].copy()
    bad[0][2, 0] = np.nan
    rows = gr.fit_many([probs[0], tuple(bad), probs[2], probs[3]])
    assert [r["failed"] for r in rows] == [False, True, False, False]
    assert "Expected finite values in `r`" in rows[1]["message"]
    rows = gr.fit_many(probs, executor=_LosingExecutor(), unit=2)
    assert [r["failed"] for r in rows] == [False, False, True, True]
    assert rows[2]["message"] == "the work unit failed: ConnectionError: worker lost"


def _files(tmp_path):
    tmp_path.mkdir()
    for i, p in enumerate(_problems(1, (5, 8, 5))):
        write_csv(tmp_path / f"p{i}.csv", *p)
    (tmp_path / "zbad.csv").write_text("x,y\n1,2\n")
    return tmp_path


def test_fit_command_over_a_folder_writes_one_table(tmp_path):
    folder = _files(tmp_path / "data")
    out = io.StringIO()
    with redirect_stdout(out):
        status = main(["fit", str(folder), "--no-progress"])
    assert status == 1  # the bad file
    rows = list(csv.DictReader(io.StringIO(out.getvalue())))
    assert list(rows[0]) == list(TABLE_COLUMNS) and len(rows) == 4
    assert [r["failed"] for r in rows] == ["False", "False", "False", "True"]
    assert "missing columns" in rows[3]["message"]
    one = gr.fns(*_problems(1, (5, 8, 5))[1])
    assert float(rows[1]["qw"]) == pytest.approx(one.q[0], abs=1e-13)
    table = tmp_path / "t.json"
    assert main(["fit", str(folder / "p0.csv"), str(folder / "p2.csv"), "--table", str(table),
                 "--method", "renormalization", "--no-progress"]) == 0
    doc = json.loads(table.read_text())
    assert [d["method"] for d in doc] == ["renormalization"] * 2 and all(d["converged"] for d in doc)


def test_write_table_csv_round_trip(tmp_path):
    rows = gr.fit_many(_problems()[:2], method="svd")
    path = write_table(rows, tmp_path / "t.csv")
    back = list(csv.DictReader(path.open()))
    assert [r["name"] for r in back] == ["0", "1"] and back[0]["method"] == "svd"


def test_scheduler_option_runs_fit_and_experiment_on_a_dask_cluster(tmp_path, capsys):
    """``--scheduler ADDRESS`` of ``fit`` (many files) and ``experiment``
    gives what the local run gives; an unreachable address is a one-line
    error with exit 1."""
    try:
        import dask.distributed as distributed
    except ImportError:
        import os

        if os.environ.get("CI") == "true":  # CI installs the test extra, which carries dask[distributed]
            pytest.fail("dask[distributed] missing in CI: the test extra should have installed it")
        pytest.skip("dask[distributed] not installed (pip install 'gtsam_rotfit[dask]')")
    folder = _files(tmp_path / "data")
    exp = ["experiment", "-n", "6", "-s", "0.5,1", "-m", "svd", "fns", "--no-progress", "--no-plot", "--seed", "4"]
    assert main(["fit", str(folder), "--table", str(tmp_path / "local.csv"), "--no-progress"]) == 1
    assert main(exp + ["-o", str(tmp_path / "local")]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert main(["fit", str(folder), "--table", str(tmp_path / "dask.csv"), "--no-progress",
                     "--scheduler", address]) == 1
        assert main(exp + ["-o", str(tmp_path / "dask"), "--scheduler", address]) == 0
    capsys.readouterr()
    assert (tmp_path / "dask.csv").read_text() == (tmp_path / "local.csv").read_text()
    local, remote = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("local", "dask"))
    local.pop("timing"), remote.pop("timing")
    assert remote == local
    assert main(["fit", str(folder), "--no-progress", "--scheduler", "tcp://127.0.0.1:1"]) == 1
    assert "cannot reach the Dask scheduler tcp://127.0.0.1:1" in capsys.readouterr().err
