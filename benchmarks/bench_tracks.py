"""The landmark-track part of ``benchmarks/bench_stereo_ba.py`` (run it from
there; it reuses that benchmark's BA, starts and distances).

Methods, each from the same start:

``BA``
    GTSAM's stereo bundle adjustment (``GenericStereoFactor3D``, landmarks
    as variables started at their first observation's triangulation), with
    GTSAM's default LM parameters (the time a user waits for its answer) and
    to convergence (relative decrease 1e-10, at most ``--ba-max-iter``
    iterations; the synthetic run of the main table);
``track``
    ``odometry.track_graph.solve_track_graph``: one ``PointTrackFactor`` per
    four start frames of the tracks (every landmark eliminated exactly), the
    points of ``triangulate_rectified`` (de-biased, as the README's stereo
    example), and passes of covariances at the landmarks fused at the current
    poses, each followed by an LM iteration; ``track 1st``: the paper's
    first-order points and covariances, LM to convergence.

Synthetic (sigma 0.5 px, the main table's seeds): start = the truth
perturbed by 5 cm / 0.1 deg, the main table's realistic start; the BA optimum
(BA converged from the truth); ATE against the truth. KITTI-00: start = the
files' VO poses; distance of each trajectory from the converged BA of the
main table, per pose, in its marginal sd (scaled to the residual sigma): per
degree of freedom sqrt(d^2 / 6) as the main table, and the 6-dof Mahalanobis
distance sqrt(d^2) itself (worst pose of each).

ISAM2 (``odometry.isam2.Isam2Tracks``) on the KITTI-00 observations frame by
frame (the files' poses as the front-end's, de-biased points with their
covariances at the triangulated points): wall and process CPU time per
frame's update (median, 90 %, max) and the final distance to the batch
optimum of the same factors; beside it GTSAM's ISAM2 on the stereo BA
factors fed the same way.
"""

from __future__ import annotations

import os
import time

import gtsam
import numpy as np

import ba_reference as sba
from gtsam_rotfit.odometry import kitti_like_tracks, stereo_ba_graph
from gtsam_rotfit.odometry import track_graph as tg
from gtsam_rotfit.odometry.isam2 import Isam2Tracks
from gtsam_rotfit.odometry.metrics import absolute_trajectory_error

X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L


def _load() -> str:
    return "load average " + ", ".join(f"{x:.1f}" for x in os.getloadavg())


def _ba_default(tracks, sigma, start):
    """BA with GTSAM's default LM parameters: (poses, iterations, seconds)."""
    t0 = time.perf_counter()
    graph, values = stereo_ba_graph(tracks, sigma=sigma, initial_poses=start)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams())
    res = opt.optimize()
    return np.array([res.atPose3(X(k)).matrix() for k in range(tracks.n_frames)]), opt.iterations(), \
        time.perf_counter() - t0


def tracks_synthetic(args, perturbed_runs):
    """The track graph against BA from the main table's realistic start
    (``perturbed_runs``: {seed: (iterations, seconds)} of its converged BA)."""
    sigma = 0.5 if 0.5 in args.sigmas else max(args.sigmas)
    seeds = range(args.track_seeds)
    print(f"\n### landmark tracks, synthetic, sigma = {sigma} px, from the truth perturbed by 5 cm / 0.1 deg "
          f"({_load()})\n")
    print("| seed | method | time (s) | / BA (defaults) | LM iterations | ATE (cm) | ATE / BA optimum's |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for seed in seeds:
        tracks = kitti_like_tracks(np.random.default_rng(1000 + seed), sigma=sigma)
        truth = tracks.true_poses
        start = sba.perturbed(truth, np.random.default_rng(2000 + seed))
        opt, _, _, _, _ = sba.solve_ba(tracks, sigma, truth, tracks.true_landmarks)
        ate_opt = absolute_trajectory_error(opt, truth).rms
        P, its, t_ba = _ba_default(tracks, sigma, start)
        rows = [("BA, GTSAM's defaults", P, t_ba, its)]
        if seed in perturbed_runs:
            its_c, t_c, ate_c = perturbed_runs[seed]
            rows.append(("BA, to convergence (main table)", None, t_c, its_c))
        for name, so in (("track", True), ("track 1st", False)):
            s = tg.solve_track_graph(tracks, initial_poses=start, sigma=sigma, second_order=so)
            rows.append((name, s.poses, s.seconds, s.iterations))
        for name, P, t, its in rows:
            ate = absolute_trajectory_error(P, truth).rms if P is not None else ate_c
            print(f"| {seed} | {name} | {t:.2f} | {t / t_ba:.3f} | {its} | {ate * 100:.3f} | {ate / ate_opt:.2f} |")
        print(f"| {seed} | BA optimum (from the truth) | - | - | - | {ate_opt * 100:.3f} | 1 |")
    print(f"\n({_load()} at the end of the table)")


def tracks_kitti(args, ba):
    """The track graph against the main table's converged BA on KITTI-00
    (``ba``: what :func:`bench_stereo_ba.kitti` returns)."""
    tracks, poses_ba, covs, sigma = ba["tracks"], ba["poses"], ba["covs"], ba["sigma"]
    P, its, t_ba = _ba_default(tracks, sigma, tracks.poses)
    print(f"\n### landmark tracks, KITTI-00, from the files' VO poses, sigma {sigma:.3f} px ({_load()})\n")
    print("| method | time (s) | / BA (defaults) | LM iterations | per dof: worst | median | 6-dof Mahalanobis: "
          "worst | median | worst pose |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows = [("BA, GTSAM's defaults", P, t_ba, its), ("BA, to convergence (main table)", poses_ba, ba["seconds"],
                                                     ba["iterations"])]
    for name, so in (("track", True), ("track 1st", False)):
        s = tg.solve_track_graph(tracks, sigma=sigma, second_order=so)
        rows.append((name, s.poses, s.seconds, s.iterations))
    for name, P, t, its in rows:
        d2, _, _ = sba.pose_distances(P, poses_ba, covs)
        d = np.sqrt(d2)
        print(f"| {name} | {t:.2f} | {t / t_ba:.3f} | {its} | {d.max() / np.sqrt(6):.2f} | "
              f"{np.median(d) / np.sqrt(6):.2f} | {d.max():.2f} | {np.median(d):.2f} | {np.argmax(d) + 1} |")
    print(f"\n({_load()} at the end of the table)")
    return sigma


def isam2_kitti(args, tracks, sigma):
    """ISAM2 on landmark tracks, frame by frame, and GTSAM's ISAM2 on the BA factors."""
    idx, sp = tg.track_observations(tracks, sigma=sigma)
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    groups = [np.flatnonzero(fr == k) for k in range(tracks.n_frames)]
    warm = Isam2Tracks()  # imports and first calls outside the timing
    warm.add(0, tracks.poses[0], lm[groups[0]], sp.points[groups[0]], sp.covariances[groups[0]])
    load0 = _load()
    b = Isam2Tracks(relinearize_threshold=args.relinearize)
    for k, s in enumerate(groups):
        b.add(k, tracks.poses[k], lm[s], sp.points[s], sp.covariances[s])
    load1 = _load()
    ms, cpu = 1e3 * np.array(b.frame_times), 1e3 * np.array(b.frame_cpu_times)
    est = b.poses()
    g, v = tg.track_graph(tracks, sigma=sigma)
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(0.0)
    batch = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
    m = gtsam.Marginals(g, batch)
    P = np.array([est[k] for k in range(tracks.n_frames)])
    ref = np.array([batch.atPose3(X(k)).matrix() for k in range(tracks.n_frames)])
    d2, _, _ = sba.pose_distances(P, ref, [m.marginalCovariance(X(k)) for k in range(tracks.n_frames)])
    print(f"\n### ISAM2 on landmark tracks, KITTI-00 frame by frame (relinearize {args.relinearize})\n")
    print(f"per frame: wall median {np.median(ms):.1f} ms, 90% {np.percentile(ms, 90):.1f} ms, max {ms.max():.1f} ms; "
          f"process CPU median {np.median(cpu):.1f} ms, 90% {np.percentile(cpu, 90):.1f} ms; {len(ms)} frames "
          f"({load0} before, {load1} after); final distance to the batch optimum of the same factors: worst "
          f"{np.sqrt(d2.max()):.3g}, median {np.sqrt(np.median(d2)):.3g} (6-dof Mahalanobis)")
    out = _isam2_ba(tracks, sigma, args.relinearize)
    if out is not None:
        ms, cpu = out
        print(f"baseline, GTSAM's ISAM2 on the stereo BA factors fed the same way: wall median {np.median(ms):.1f} "
              f"ms, 90% {np.percentile(ms, 90):.1f} ms; process CPU median {np.median(cpu):.1f} ms ({_load()})")


def _isam2_ba(tracks, sigma, relinearize_threshold):
    """GTSAM's ISAM2 on the stereo BA factors frame by frame: a landmark
    enters at its first observation (its triangulation from the frame's start
    pose) with a weak prior there (100 m: far points seen once are nearly
    indeterminate, which ISAM2's Cholesky refuses), the same weak link to the
    previous frame as Isam2Tracks'. None if ISAM2 still fails."""
    K = gtsam.Cal3_S2Stereo(tracks.fx, tracks.fy, 0.0, tracks.cx, tracks.cy, tracks.baseline)
    noise = gtsam.noiseModel.Isotropic.Sigma(3, float(sigma))
    link = gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0, 1.0, 1.0, 10.0, 10.0, 10.0]))
    weak = gtsam.noiseModel.Isotropic.Sigma(3, 100.0)
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(relinearize_threshold)
    p.relinearizeSkip = 1
    isam = gtsam.ISAM2(p)
    P = tracks.points_in_camera()
    seen = np.zeros(tracks.n_landmarks, bool)
    ms, cpu = [], []
    for k in range(tracks.n_frames):
        t0, c0 = time.perf_counter(), time.process_time()
        s = np.flatnonzero(tracks.frame == k)
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            T = tracks.poses[0]
            g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        else:
            rel = np.linalg.solve(tracks.poses[k - 1], tracks.poses[k])
            T = isam.calculateEstimatePose3(X(k - 1)).matrix() @ rel
            g.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(rel), link))
        v.insert(X(k), gtsam.Pose3(T))
        for m in s:  # (the baseline's graph is built per observation)
            uL, uR, vv = tracks.pixels[m]
            j = int(tracks.landmark[m])
            g.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(uL, uR, vv), noise, X(k), L(j), K))
            if not seen[j]:
                seen[j] = True
                x = gtsam.Point3(T[:3, :3] @ P[m] + T[:3, 3])
                v.insert(L(j), x)
                g.add(gtsam.PriorFactorPoint3(L(j), x, weak))
        try:
            isam.update(g, v)
        except RuntimeError as exc:
            print(f"(GTSAM's ISAM2 on the BA factors failed at frame {k}: {str(exc).strip().splitlines()[0]})")
            return None
        ms.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.process_time() - c0))
    return np.array(ms), np.array(cpu)
