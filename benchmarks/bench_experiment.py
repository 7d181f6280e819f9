"""Time the full default experiment (the target: at most 60 s on a 2-core machine).

Reproduce (from the repository root, package installed):

    python benchmarks/bench_experiment.py                 # the default run, all CPUs
    python benchmarks/bench_experiment.py --jobs 1        # one process
    python benchmarks/bench_experiment.py --trials 200    # quicker look

Runs :func:`gtsam_rotfit.experiment.run_experiment` with the defaults of
``gtsam-rotfit experiment`` (8 noise levels 0.25-2 px, 1000 trials, every
available method, seed 0), without writing files or figures, and prints the
wall time, the time per phase summed over the worker processes (data =
pixel noise + correction + triangulation + covariances, vectorized over each
block of trials; then each estimator, called once per trial) and the time per
trial of each method. Exit status 1 if the wall time exceeds ``--budget``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--budget", type=float, default=60.0, help="seconds allowed for the wall time")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    from gtsam_rotfit.experiment import ExperimentConfig, run_experiment

    t_import = time.perf_counter() - t0
    cfg = ExperimentConfig(trials=args.trials)
    res = run_experiment(cfg, jobs=args.jobs)
    t = res.timing
    total = sum(t["phases"].values())
    print(f"{len(cfg.sigmas)} sigmas x {cfg.trials} trials, methods {', '.join(cfg.methods)}, "
          f"{args.jobs} job(s) on {os.cpu_count()} CPU(s)")
    print(f"wall time {t['wall']:.1f} s (+ {t_import:.2f} s import)")
    print(f"worker time {total:.1f} s, by phase:")
    for k, v in sorted(t["phases"].items(), key=lambda kv: -kv[1]):
        per = f"  {t['per_trial_ms'][k]:.2f} ms/trial" if k in t["per_trial_ms"] else ""
        print(f"  {k:<16} {v:7.2f} s  {100 * v / total:5.1f} %{per}")
    print(f"process start-up and transfer (wall x jobs - worker time): {t['wall'] * args.jobs - total:.1f} s")
    ok = t["wall"] <= args.budget
    print(f"{'OK' if ok else 'OVER BUDGET'}: {t['wall']:.1f} s against {args.budget:g} s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
