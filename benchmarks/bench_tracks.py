"""Stereo back-ends on landmark tracks, in one run: GTSAM's stereo BA against
our pose graphs of 3-D factors, and ISAM2 on landmark tracks frame by frame.

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_tracks.py            # both data sets
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_tracks.py --only kitti --max-depth 40

Methods (the same start for all; Levenberg-Marquardt with GTSAM's default
parameters, except where said):

``ba``
    GTSAM's stereo bundle adjustment: ``GenericStereoFactor3D`` per
    observation (sigma px on uL, uR, v), the landmarks as ``Point3``
    variables started at their first observation's triangulation
    (``odometry.tracks.stereo_ba_graph``), first pose held.
``track``
    One ``PointTrackFactor`` per start frame of the tracks (every landmark
    eliminated exactly), 3-D points from the closed-form rectified
    triangulation with the first-order covariance of GTSAM's pixel model,
    observations up to ``--max-depth`` m (``odometry.track_graph``), first
    pose held.
``pairs``
    ``PointSetBetweenFactor(compressed=True)`` links k -> k+1 and k -> k+2 on
    the same 3-D points (each landmark's links weighted to its n - 1
    independent differences).
``chain``
    The k -> k+1 links alone.

Reference: the BA optimum, BA run to convergence (relative decrease 1e-10)
from the truth (synthetic) or from its own converged estimate (KITTI), with
``gtsam.Marginals`` covariances per pose. Columns: wall time, LM
iterations, the worst distance to the BA optimum over the poses in BA
marginal standard deviations (sqrt(xi^T C^-1 xi), xi = Log(T_ba^-1 T) in the
Pose3 tangent; 6 degrees of freedom), its median, and the ATE (RMS position
error after the rigid alignment, metres) against the truth (synthetic) or
the BA optimum (KITTI).

Data: the synthetic KITTI-like sequence (``odometry.tracks.kitti_like_tracks``,
30 frames 1 m apart, sigma 0.5 px, 3200 landmarks each seen in 15 frames)
from a realistic start: the truth with a random-walk drift of each relative
motion (``--drift-rot`` rad and ``--drift-trans`` m per frame, per axis);
and the KITTI-00 stereo observations shipped in the gtsam wheel (135 poses,
88,781 observations; GTSAM's ``StereoVOExample_large``), started at the
files' VO poses, sigma 1 px (as GTSAM's example).

ISAM2: ``odometry.isam2.Isam2Tracks`` fed the KITTI-00 observations frame by
frame (the files' poses as the front-end's), the wall time of each frame's
update (median, 90 %, max), and its final distance to the batch track
graph's optimum.

Timings are of one run on a possibly shared machine; compare the ratios.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # noqa: E402 -- before numpy: small LAPACK calls, no thread churn

import argparse
import platform
import time

import gtsam
import numpy as np

from gtsam_rotfit.odometry import track_graph as tg
from gtsam_rotfit.odometry.isam2 import Isam2Tracks
from gtsam_rotfit.odometry.metrics import absolute_trajectory_error
from gtsam_rotfit.odometry.tracks import kitti_like_tracks, read_gtsam_vo, stereo_ba_graph

X = gtsam.symbol_shorthand.X


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _lm(graph, values, rel_tol=None, max_iter=None):
    p = gtsam.LevenbergMarquardtParams()
    if rel_tol is not None:
        p.setRelativeErrorTol(rel_tol)
        p.setAbsoluteErrorTol(0.0)
    if max_iter is not None:
        p.setMaxIterations(max_iter)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, p)
    est = opt.optimize()
    return est, time.perf_counter() - t0, int(opt.iterations())


def _poses(values, n):
    return np.array([values.atPose3(X(k)).matrix() for k in range(n)])


def drifted(truth, rng, rot, trans):
    """The truth with a random-walk drift of each relative motion."""
    out = [truth[0]]
    for k in range(1, len(truth)):
        rel = np.linalg.solve(truth[k - 1], truth[k])
        noise = gtsam.Pose3.Expmap(np.r_[rot * rng.normal(size=3), trans * rng.normal(size=3)]).matrix()
        out.append(out[-1] @ rel @ noise)
    return np.array(out)


def _distance_sd(P, ref, covs):
    """sqrt(xi^T C^-1 xi) per pose (pose 0 held: skipped)."""
    d = []
    for k in range(1, len(P)):
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(ref[k]).between(gtsam.Pose3(P[k])))
        d.append(float(np.sqrt(xi @ np.linalg.solve(covs[k], xi))))
    return np.array(d)


def compare(name, tracks, start, sigma, max_depth, truth=None, ba_ref_start=None):
    n = tracks.n_frames
    print(f"\n== {name}: {n} poses, {len(tracks)} observations, {tracks.n_landmarks} landmarks, sigma {sigma} px, "
          f"3-D methods up to {max_depth} m ({tg.track_observations(tracks, max_depth=max_depth)[0].size} obs)")
    rows = {}
    g, v = stereo_ba_graph(tracks, sigma=sigma, initial_poses=start)
    est, t, it = _lm(g, v)
    rows["ba"] = (_poses(est, n), t, it)
    # the BA optimum and its marginals
    if ba_ref_start is None:
        ref0 = est
    else:
        g0, ref0 = stereo_ba_graph(tracks, sigma=sigma, initial_poses=ba_ref_start[0],
                                   initial_landmarks=ba_ref_start[1])
    t0 = time.perf_counter()
    ref, _, it_ref = _lm(g, ref0, rel_tol=1e-10, max_iter=200)
    m = gtsam.Marginals(g, ref)
    covs = [m.marginalCovariance(X(k)) for k in range(n)]
    t_ref = time.perf_counter() - t0
    P_ref = _poses(ref, n)
    print(f"BA optimum: {it_ref} more iterations, error {g.error(ref):.6g}, with marginals {t_ref:.1f} s")
    for label, kw in (("track", None), ("pairs", (1, 2)), ("chain", (1,))):
        t0 = time.perf_counter()
        if kw is None:
            gg, vv = tg.track_graph(tracks, initial_poses=start, max_depth=max_depth, sigma=sigma)
        else:
            gg, vv = tg.pairwise_graph(tracks, steps=kw, initial_poses=start, max_depth=max_depth, sigma=sigma)
        t_build = time.perf_counter() - t0
        e2, t, it = _lm(gg, vv)
        rows[label] = (_poses(e2, n), t_build + t, it)
    base = rows["ba"][1]
    target = truth if truth is not None else P_ref
    print(f"{'method':8s} {'time s':>8s} {'/BA':>6s} {'iters':>5s} {'worst sd':>9s} {'median sd':>9s} "
          f"{'ATE m':>9s}  (ATE against {'truth' if truth is not None else 'the BA optimum'})")
    out = {}
    for label, (P, t, it) in rows.items():
        d = _distance_sd(P, P_ref, covs)
        ate = absolute_trajectory_error(P, target).rms
        out[label] = dict(time=t, iterations=it, worst_sd=float(d.max()), median_sd=float(np.median(d)), ate=ate)
        print(f"{label:8s} {t:8.2f} {t / base:6.3f} {it:5d} {d.max():9.3g} {np.median(d):9.3g} {ate:9.4g}")
    ate_ref = absolute_trajectory_error(P_ref, target).rms if truth is not None else 0.0
    print(f"{'BA opt':8s} {'':8s} {'':6s} {'':5s} {0:9.3g} {0:9.3g} {ate_ref:9.4g}")
    out["ba_optimum_ate"] = ate_ref
    return out


def isam2_run(tracks, sigma, max_depth, relinearize_threshold, updates):
    idx, pts, covs = tg.track_observations(tracks, max_depth=max_depth, sigma=sigma)
    fr, lm = tracks.frame[idx], tracks.landmark[idx]
    groups = [np.flatnonzero(fr == k) for k in range(tracks.n_frames)]
    warm = Isam2Tracks()  # imports and first calls outside the timing
    s = groups[0]
    warm.add(0, tracks.poses[0], lm[s], pts[s], covs[s])
    b = Isam2Tracks(relinearize_threshold=relinearize_threshold, updates=updates)
    t0 = time.perf_counter()
    for k, s in enumerate(groups):
        b.add(k, tracks.poses[k], lm[s], pts[s], covs[s])
    total = time.perf_counter() - t0
    ms = 1e3 * np.array(b.frame_times)
    cpu = 1e3 * np.array(b.frame_cpu_times)
    est = b.poses()
    g, v = tg.track_graph(tracks, max_depth=max_depth, sigma=sigma)
    batch, _, _ = _lm(g, v, rel_tol=1e-10, max_iter=200)
    m = gtsam.Marginals(g, batch)
    P = np.array([est[k] for k in range(tracks.n_frames)])
    d = _distance_sd(P, _poses(batch, tracks.n_frames),
                     [m.marginalCovariance(X(k)) for k in range(tracks.n_frames)])
    print(f"\n== ISAM2 on landmark tracks, KITTI-00 frame by frame (relinearize {relinearize_threshold}, "
          f"{updates} update(s) per frame): per frame median {np.median(ms):.1f} ms, 90% "
          f"{np.percentile(ms, 90):.1f} ms, max {ms.max():.1f} ms (process CPU time: median {np.median(cpu):.1f} ms, "
          f"90% {np.percentile(cpu, 90):.1f} ms); total {total:.2f} s for {len(ms)} frames; "
          f"final distance to the batch track optimum: worst {d.max():.3g} sd, median {np.median(d):.3g} sd")
    return dict(median_ms=float(np.median(ms)), median_cpu_ms=float(np.median(cpu)), p90_ms=float(np.percentile(ms, 90)), max_ms=float(ms.max()),
                worst_sd=float(d.max()))


def isam2_ba_run(tracks, sigma, relinearize_threshold):
    """The baseline in the same run: GTSAM's ISAM2 on the stereo BA factors,
    frame by frame (a landmark enters at its first observation, started at
    its triangulation from the frame's start pose)."""
    L = gtsam.symbol_shorthand.L
    K = gtsam.Cal3_S2Stereo(tracks.fx, tracks.fy, 0.0, tracks.cx, tracks.cy, tracks.baseline)
    noise = gtsam.noiseModel.Isotropic.Sigma(3, float(sigma))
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
        v.insert(X(k), gtsam.Pose3(T))
        for m in s:  # (the baseline's graph is built per observation)
            uL, uR, vv = tracks.pixels[m]
            j = int(tracks.landmark[m])
            g.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(uL, uR, vv), noise, X(k), L(j), K))
            if not seen[j]:
                seen[j] = True
                v.insert(L(j), gtsam.Point3(T[:3, :3] @ P[m] + T[:3, 3]))
        isam.update(g, v)
        ms.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.process_time() - c0))
    ms, cpu = np.array(ms), np.array(cpu)
    print(f"== baseline: ISAM2 on GTSAM's stereo BA factors, frame by frame (relinearize {relinearize_threshold}): "
          f"per frame median {np.median(ms):.1f} ms, 90% {np.percentile(ms, 90):.1f} ms (process CPU time: median "
          f"{np.median(cpu):.1f} ms, 90% {np.percentile(cpu, 90):.1f} ms)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", choices=("synthetic", "kitti", "isam2"), default=None)
    ap.add_argument("--max-depth", type=float, default=tg.DEFAULT_MAX_DEPTH)
    ap.add_argument("--drift-rot", type=float, default=1e-3)
    ap.add_argument("--drift-trans", type=float, default=0.01)
    ap.add_argument("--relinearize", type=float, default=1e-3)
    ap.add_argument("--updates", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    print(f"CPU: {_cpu()}, {os.cpu_count()} cores; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}; "
          f"gtsam {gtsam.__version__ if hasattr(gtsam, '__version__') else '?'}; load average "
          f"{os.getloadavg()[0]:.1f} at start (a shared machine: compare ratios)")
    if a.only in (None, "synthetic"):
        rng = np.random.default_rng(a.seed)
        tr = kitti_like_tracks(rng, n_frames=30, sigma=0.5)
        start = drifted(tr.true_poses, rng, a.drift_rot, a.drift_trans)
        compare("synthetic KITTI-like", tr, start, 0.5, a.max_depth, truth=tr.true_poses,
                ba_ref_start=(tr.true_poses, tr.true_landmarks))
    if a.only in (None, "kitti", "isam2"):
        tr = read_gtsam_vo()
        if a.only != "isam2":
            compare("KITTI-00 (gtsam wheel)", tr, tr.poses, 1.0, a.max_depth)
        isam2_run(tr, 1.0, a.max_depth, a.relinearize, a.updates)
        isam2_ba_run(tr, 1.0, a.relinearize)


if __name__ == "__main__":
    main()
