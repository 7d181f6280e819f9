"""Speed of one linearization of ``PointSetBetweenFactor`` (N landmarks seen
from two poses), in its three forms, at a new state each time:

* ``full``: the 3N whitened rows (``compressed=False``, the reference);
* ``numpy``: the 13 compressed rows from the numpy blocks
  (``whitening.COMPILED = False``): the Cholesky factor of J^T J on the
  complement of the translation gauge, one pass over the blocks;
* ``numpy QR``: the same rows as the compressed factor made them before the
  gauge was known to ``compress`` (J^T J of rank 9 of 12 always took the QR
  rows of [J z], a second pass over the blocks), for comparison;
* ``compiled``: the 13 rows from the sums of one compiled pass over the pairs
  (``factors/_fastnormal.c``, ``between_sums``).

Each time is the median of ``--repeats`` runs of ``graph.linearize(values)``
(one factor; the values alternate between two states, so that the factor's
memo of its last evaluation does not serve a call). Ratios are of times of
the same run; the load average is printed at the start and the end.

Reproduce::

    python setup.py -q build_ext --inplace      # the compiled pass
    python benchmarks/bench_between.py          # N = 10, 121, 1000, 1e4; ~1 min
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import gtsam
import numpy as np

import gtsam_rotfit as gr
from gtsam_rotfit.factors import pose, whitening

KI, KJ = gtsam.symbol("x", 0), gtsam.symbol("x", 1)


def stereo_covariances(rng, n, sigma):
    """Per-landmark covariances: depth sd 5x the lateral, random orientation and scale."""
    Q = np.array([gtsam.Rot3.Expmap(rng.normal(size=3)).matrix() for _ in range(n)])
    s = sigma * np.exp(rng.uniform(-np.log(2), np.log(2), size=n))
    D = np.zeros((n, 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = s**2
    D[:, 2, 2] = (5 * s) ** 2
    return Q @ D @ Q.transpose(0, 2, 1)


def problem(rng, n):
    """Landmarks in front of pose i, seen from pose j 1 m ahead, noisy; two
    states near the truth."""
    Ti = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    Tj = Ti.compose(gtsam.Pose3(gtsam.Rot3.Expmap(0.05 * rng.normal(size=3)), [0.0, 0.0, 1.0]))
    world = np.array([Ti.transformFrom(p) for p in rng.uniform(-5, 5, size=(n, 3)) + [0.0, 0.0, 10.0]])
    Vi, Vj = stereo_covariances(rng, n, 0.02), stereo_covariances(rng, n, 0.02)
    r_i = np.array([Ti.transformTo(p) for p in world]) + np.einsum("nij,nj->ni", np.linalg.cholesky(Vi),
                                                                   rng.normal(size=(n, 3)))
    r_j = np.array([Tj.transformTo(p) for p in world]) + np.einsum("nij,nj->ni", np.linalg.cholesky(Vj),
                                                                   rng.normal(size=(n, 3)))
    states = []
    for _ in range(2):
        v = gtsam.Values()
        v.insert(KI, Ti.retract(1e-3 * rng.normal(size=6)))
        v.insert(KJ, Tj.retract(1e-3 * rng.normal(size=6)))
        states.append(v)
    return (r_i, r_j, Vi, Vj), states


def median_time(graph, states, repeats):
    graph.linearize(states[1])  # (warm)
    times = []
    for k in range(repeats):
        v = states[k % 2]
        t0 = time.perf_counter()
        graph.linearize(v)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 121, 1000, 10000])
    ap.add_argument("--repeats", type=int, default=201, help="timed linearizations per form (median), default 201")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if whitening._fastnormal is None:
        raise SystemExit("the compiled pass is not built: python setup.py -q build_ext --inplace")
    print(f"PointSetBetweenFactor linearization; python {platform.python_version()}, numpy {np.__version__}, "
          f"gtsam {gtsam.__version__ if hasattr(gtsam, '__version__') else '?'}, {platform.machine()}")
    print(f"load average at start: {os.getloadavg()}")
    rng = np.random.default_rng(args.seed)
    print(f"{'N':>6} {'full':>10} {'numpy QR':>10} {'numpy':>10} {'compiled':>10}   full/comp  numpy/comp  QR/numpy")
    span = pose._between_span
    for n in args.sizes:
        data, states = problem(rng, n)
        reps = max(11, min(args.repeats, int(2e5 // n)))
        t = {}
        for name, compressed, compiled, with_span in (("full", False, False, True), ("numpy QR", True, False, False),
                                                       ("numpy", True, False, True), ("compiled", True, True, True)):
            whitening.COMPILED = compiled
            pose._between_span = span if with_span else (lambda Ri, Rj: None)
            g = gtsam.NonlinearFactorGraph()
            g.add(gr.PointSetBetweenFactor(KI, KJ, *data, compressed=compressed))
            t[name] = median_time(g, states, reps)
        whitening.COMPILED, pose._between_span = True, span
        print(f"{n:>6} " + " ".join(f"{1e6 * t[k]:>8.1f}us" for k in ("full", "numpy QR", "numpy", "compiled"))
              + f"   {t['full'] / t['compiled']:>9.2f}  {t['numpy'] / t['compiled']:>10.2f}"
              f"  {t['numpy QR'] / t['numpy']:>8.2f}")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
