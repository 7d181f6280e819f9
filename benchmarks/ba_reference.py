"""The reference of the stereo benchmarks: GTSAM's stereo bundle adjustment
(``GenericStereoFactor3D``, landmarks as variables) solved from a given
start, the realistic start (the truth perturbed), and the distance of a
trajectory from the BA's poses in the BA's marginal covariances. Used by
``bench_stereo_ba.py`` and its landmark-track part ``bench_tracks.py``."""

from __future__ import annotations

import time

import gtsam
import numpy as np

from gtsam_rotfit.core.rotation import invert_rigid
from gtsam_rotfit.odometry import stereo_ba_graph

X = gtsam.symbol_shorthand.X


def solve_ba(tracks, sigma, initial_poses, initial_landmarks=None, max_iter=100):
    """GTSAM's stereo BA from the given start; returns (poses, iterations, seconds, result, graph)."""
    t0 = time.perf_counter()
    graph, values = stereo_ba_graph(tracks, sigma=sigma, initial_poses=initial_poses,
                                    initial_landmarks=initial_landmarks)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iter)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    poses = np.array([result.atPose3(X(k)).matrix() for k in range(tracks.n_frames)])
    return poses, opt.iterations(), time.perf_counter() - t0, result, graph


def perturbed(truth, rng, pos=0.05, rot_deg=0.1):
    """The realistic start: every pose but the first moved by a random motion
    of ``pos`` m and ``rot_deg`` degrees per axis (sd), on the right."""
    out = truth.copy()
    for k in range(1, truth.shape[0]):
        d = gtsam.Pose3.Expmap(np.concatenate([np.radians(rot_deg) * rng.standard_normal(3),
                                               pos * rng.standard_normal(3)]))
        out[k] = truth[k] @ d.matrix()
    return out


def pose_distances(poses, ref, covs):
    """Per pose: 6-dof Mahalanobis d^2 of Local(ref, pose) in the ref's marginal covariance; metres; degrees."""
    d2, dm, dd = [], [], []
    for k in range(1, poses.shape[0]):
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(invert_rigid(ref[k]) @ poses[k]))
        d2.append(xi @ np.linalg.solve(covs[k], xi))
        dm.append(np.linalg.norm(poses[k][:3, 3] - ref[k][:3, 3]))
        dd.append(np.degrees(np.linalg.norm(xi[:3])))
    return np.array(d2), np.array(dm), np.array(dd)
