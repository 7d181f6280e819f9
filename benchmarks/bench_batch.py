"""Batched estimators against a Python loop of single calls, in one run.

Reproduce (from the repository root, package importable):

    python benchmarks/bench_batch.py                       # B = 1e2, 1e3, 1e4; N = 10, 121
    python benchmarks/bench_batch.py --batches 100 1000 --sizes 10 --loop 300

For each (B, N) and estimator (fns, renormalization, svd_rotation,
kcr_bound, pose_ml, fit_rotation from its default FNS start and from the
SVD estimates as the experiment starts it) it times one batched call on B problems (validation, start,
iteration, checks and covariance included, as a user calls it) and a
Python loop of single calls. The loop's cost per problem does not depend on
B, so it is timed on the first min(B, --loop) problems and scaled to B
(said in the table: "looped on"); the ratio is loop / batched per problem.
The problems are the test suite's stereo-like pairs (per-point
covariances, depth error 5x lateral), one random rotation each.

The thresholds (printed as PASS/FAIL): batched fns at least 20x faster
than the loop at B = 1e4, N = 10, and at least 5x at B = 1e3, N = 121.

``--experiment`` (after the table, or alone with ``--experiment-only``)
times the experiment (``--trials`` per noise level, default the command's
1000) on the local process pool (2 jobs) and on a Dask ``LocalCluster`` of
2 worker processes (``pip install 'gtsam_rotfit[dask]'``), one after the
other in this run, and says whether the two ``results.json`` are the same
but for their timing. Its wall time against the unbatched code: pair
``gtsam-rotfit experiment`` of two checkouts with ``farm-bench``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import gtsam_rotfit as gr  # noqa: E402
from helpers import make_problem  # noqa: E402

THRESHOLDS = {(10000, 10): 20.0, (1000, 121): 5.0}


def problems(rng, B: int, n: int):
    ps = [make_problem(rng, n=n) for _ in range(B)]
    return tuple(np.stack([p[k] for p in ps]) for k in ("r", "rp", "V", "Vp", "R"))


def best_time(f, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def experiment_on_executors(trials: int) -> None:
    """The experiment on the local pool and on a Dask LocalCluster: wall
    times and whether the results (without timing) are equal."""
    import json
    import tempfile

    from gtsam_rotfit.experiment import ExperimentConfig, run_experiment

    try:
        import dask.distributed as distributed
    except ImportError:
        print("experiment on Dask: skipped, dask[distributed] is not installed (pip install 'gtsam_rotfit[dask]')")
        return
    cfg = ExperimentConfig(trials=trials)

    def doc(res, folder):
        res.save(folder)
        d = json.loads((Path(folder) / "results.json").read_text())
        d.pop("timing")
        return d

    t0 = time.perf_counter()
    local = run_experiment(cfg, jobs=2)
    t_local = time.perf_counter() - t0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        t0 = time.perf_counter()
        remote = run_experiment(cfg, executor=client.get_executor())
        t_dask = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        same = doc(local, Path(tmp) / "local") == doc(remote, Path(tmp) / "dask")
    print(f"experiment, {trials} trials x {len(cfg.sigmas)} noise levels: local pool (2 jobs) {t_local:.1f} s, "
          f"Dask LocalCluster (2 workers, started before the clock) {t_dask:.1f} s; "
          f"results.json {'the same' if same else 'DIFFERENT'} but for timing; load average {os.getloadavg()}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 121])
    ap.add_argument("--loop", type=int, default=500, help="problems the loop is timed on (default 500)")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many batched calls (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--experiment", action="store_true",
                    help="also the experiment on the local pool and on a Dask LocalCluster")
    ap.add_argument("--experiment-only", action="store_true", help="only that")
    ap.add_argument("--trials", type=int, default=1000, help="the experiment's trials per noise level")
    args = ap.parse_args(argv)
    if args.experiment_only:
        experiment_on_executors(args.trials)
        return
    warnings.simplefilter("ignore", gr.ConvergenceWarning)
    rng = np.random.default_rng(args.seed)
    methods = [("fns", gr.fns), ("renormalization", gr.renormalization), ("svd_rotation", gr.svd_rotation),
               ("kcr_bound", gr.kcr_bound), ("pose_ml", gr.pose_ml), ("fit_rotation", gr.fit_rotation),
               ("fit_rotation svd0", gr.fit_rotation)]
    print(f"{'B':>6} {'N':>4} {'method':>16} {'batched ms':>11} {'us/problem':>11} {'loop us/problem':>16} "
          f"{'looped on':>9} {'ratio':>7}")
    verdicts = []
    for n in args.sizes:
        data = problems(rng, max(args.batches), n)
        for B in args.batches:
            r, rp, V, Vp, R = (x[:B] for x in data)
            m = min(B, args.loop)
            R0 = np.asarray(gr.svd_rotation(r, rp).R)  # the GTSAM column's starts in the experiment
            for name, f in methods:
                extra = (R,) if name == "kcr_bound" else ()
                kw = {"initial": R0} if name == "fit_rotation svd0" else {}
                tb = best_time(lambda: f(r, rp, V, Vp, *extra, **kw), args.repeats)
                t0 = time.perf_counter()
                for b in range(m):
                    f(r[b], rp[b], V[b], Vp[b], *(x[b] for x in extra), **{k: v[b] for k, v in kw.items()})
                tl = (time.perf_counter() - t0) / m
                ratio = tl / (tb / B)
                print(f"{B:>6} {n:>4} {name:>16} {1e3 * tb:>11.1f} {1e6 * tb / B:>11.1f} {1e6 * tl:>16.1f} "
                      f"{m:>9} {ratio:>7.1f}", flush=True)
                need = THRESHOLDS.get((B, n))
                if name == "fns" and need is not None:
                    verdicts.append(f"fns B={B} N={n}: {ratio:.1f}x (need >= {need:g}x): "
                                    f"{'PASS' if ratio >= need else 'FAIL'}")
    for v in verdicts:
        print(v)
    if args.experiment:
        experiment_on_executors(args.trials)


if __name__ == "__main__":
    main()
