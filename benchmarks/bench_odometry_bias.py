"""The odometry engine's step-length bias: second order (the default) against
first order (``OdometryConfig(second_order=False)``), with ground truth.

Usage::

    python benchmarks/bench_odometry_bias.py [--sigma 0.5] [--seeds 8] [--frames 30]

Each seed is one simulated KITTI-like sequence (``tests/helpers/feature_world.py``:
the truth of :func:`gtsam_rotfit.odometry.tracks.kitti_like_tracks`, KITTI-00's
rig, frames 1 m apart with a gently swinging yaw, landmarks at 4-60 m each
seen over half of the frames; observations x, y, x', y' with independent
Gaussian noise of ``--sigma`` pixels) run through
:func:`gtsam_rotfit.odometry.run_odometry` with its image front-end replaced
by look-ups in the simulation; everything after it (triangulation, noise
level, RANSAC and ML motion, the sliding window) is the engine's own. Both
settings run on the same observations.

Columns, for the windowed poses (``OdometryResult.poses``) and the
frame-to-frame chain (``frame_to_frame``): the mean step-length error per
frame (estimated minus true |t| of each k-1 -> k step) with its standard
error from the spread of the runs' means (independent runs) and its ratio z;
the RMS translation (m/frame) and rotation (deg/frame) relative pose error
over all runs' steps; the mean ATE (RMS position error after a rigid
alignment, metres); seconds per run. The machine load (1-minute average) is
printed with the times.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from helpers.feature_world import FeatureWorld, step_errors  # noqa: E402

from gtsam_rotfit.odometry.metrics import absolute_trajectory_error, relative_pose_error  # noqa: E402
from gtsam_rotfit.odometry.pipeline import OdometryConfig, run_odometry  # noqa: E402


def run(world, second_order):
    t0 = time.perf_counter()
    with world.patched(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_odometry(world.frames(), world.rig, OdometryConfig(second_order=second_order))
    dt = time.perf_counter() - t0
    out = {}
    for name, P in (("window", res.poses), ("f2f", res.frame_to_frame)):
        e = relative_pose_error(P, world.true_poses)
        out[name] = dict(step=step_errors(P, world.true_poses), rpe_t=np.asarray(e.translation),
                         rpe_r=np.asarray(e.rotation_deg), ate=absolute_trajectory_error(P, world.true_poses).rms)
    out["time"], out["lost"] = dt, int(res.lost.sum())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sigma", type=float, nargs="+", default=[0.5], help="pixel noise (px), one table each")
    ap.add_argument("--seeds", type=int, default=8, help="independent sequences")
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=30)
    a = ap.parse_args(argv)
    for sigma in a.sigma:
        rows = {True: [], False: []}
        for s in range(a.first_seed, a.first_seed + a.seeds):
            world = FeatureWorld(np.random.default_rng(s), sigma=sigma, n_frames=a.frames)
            for so in (True, False):
                rows[so].append(run(world, so))
        load = os.getloadavg()[0]
        print(f"\nsigma = {sigma} px, {a.seeds} sequences of {a.frames} frames (1 m steps), "
              f"load average {load:.2f} (2-core AMD EPYC, shared)")
        print(f"{'setting':<14}{'poses':<8}{'mean step err (mm)':>20}{'SE':>7}{'z':>7}{'RPE t (cm/fr)':>15}"
              f"{'RPE r (deg/fr)':>16}{'ATE (cm)':>10}{'s/run':>7}{'lost':>6}")
        for so in (True, False):
            R = rows[so]
            for name in ("window", "f2f"):
                means = np.array([r[name]["step"].mean() for r in R])
                se = means.std(ddof=1) / np.sqrt(len(means)) if len(means) > 1 else float("nan")
                rt = np.sqrt(np.mean(np.concatenate([r[name]["rpe_t"] for r in R]) ** 2))
                rr = np.sqrt(np.mean(np.concatenate([r[name]["rpe_r"] for r in R]) ** 2))
                ate = np.mean([r[name]["ate"] for r in R])
                print(f"{'second order' if so else 'first order':<14}{name:<8}{1e3 * means.mean():>20.2f}"
                      f"{1e3 * se:>7.2f}{means.mean() / se:>7.1f}{100 * rt:>15.3f}{rr:>16.4f}{100 * ate:>10.2f}"
                      f"{np.mean([r['time'] for r in R]):>7.1f}{sum(r['lost'] for r in R):>6}")


if __name__ == "__main__":
    main()
