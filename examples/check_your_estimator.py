"""Check your estimator against the KCR bound on the standard scenes.

    python examples/check_your_estimator.py                    # 300 trials per scene
    python examples/check_your_estimator.py --trials 2000 --methods fns svd open3d-gicp

Prints E / E_KCR +- its Monte Carlo standard error for every method on every
standard scene at the scene's small noise level (where ML attains the bound),
as a Markdown table. ``my_estimator`` below stands for yours: any callable
``f(r, r_prime, cov, cov_prime)`` returning a 3x3 rotation matrix (or a
RotationEstimate, gtsam.Rot3, scipy Rotation, scalar-first quaternion). Peers
whose optional package is missing (open3d) are reported and skipped.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gtsam_rotfit.testing import SCENES, efficiency, get_scene


def my_estimator(r, r_prime, cov, cov_prime):
    """Example: inverse-trace weighted SVD (weights 1 / tr(cov + cov')), a
    common heuristic between the isotropic SVD and ML."""
    w = 1.0 / np.trace(np.asarray(cov) + np.asarray(cov_prime), axis1=1, axis2=2)
    M = (w[:, None] * np.asarray(r_prime)).T @ np.asarray(r)     # sum_a w_a r'_a r_a^T
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", nargs="+",
                   default=["fns", "renormalization", "svd", "scipy-align", "fixed-weight", "open3d-gicp", "mine"])
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    a = p.parse_args(argv)
    methods = []
    for m in a.methods:
        est = my_estimator if m == "mine" else m
        try:
            efficiency(est, "isotropic", trials=2)  # resolves the name; fails early for a missing extra
        except ImportError as exc:
            print(f"skipping {m}: {exc}")
            continue
        methods.append((m, est))
    print(f"E / E_KCR +- MC standard error, {a.trials} trials per scene, seed {a.seed}, at each scene's small sigma\n")
    print("| scene | sigma | " + " | ".join(m for m, _ in methods) + " |")
    print("|---|---:|" + "---:|" * len(methods))
    t0 = time.perf_counter()
    for scene in a.scenes:
        cells = []
        for m, est in methods:
            r = efficiency(est, scene, trials=a.trials, seed=a.seed, name=m)
            fail = f" ({r.failures} failed)" if r.failures else ""
            cells.append(f"{r.ratio:.3f} ± {r.se:.3f}{fail}")
        print(f"| {scene} | {r.sigma:g} {get_scene(scene).sigma_unit} | " + " | ".join(cells) + " |",
              flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
