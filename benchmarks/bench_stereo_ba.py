"""Landmark-free stereo graphs against GTSAM's stereo bundle adjustment.

Reproduce (from the repository root):

    python benchmarks/bench_stereo_ba.py                 # synthetic (2 sigmas x 3 seeds) + KITTI-00, a few minutes
    python benchmarks/bench_stereo_ba.py --seeds 10      # more seeds
    python benchmarks/bench_stereo_ba.py --no-kitti --sigmas 0.1 0.25 0.5
    python benchmarks/bench_stereo_ba.py --perturbed-seeds 3   # BA from a perturbed start on more seeds
    python benchmarks/bench_stereo_ba.py --all-settings  # the five stereo settings (which part of the bias each removes)
    python benchmarks/bench_stereo_ba.py --no-tracks --no-isam2   # without the landmark-track part

Synthetic (``kitti_like_tracks``: KITTI's rig, 30 frames 1 m apart with
gentle yaw, 3200 landmarks at 4-60 m each seen in 15 consecutive frames,
~48,000 observations (uL, uR, v) with Gaussian noise sigma on each):

- ``chain``: ``PointSetBetweenFactor(X(k), X(k+1))`` over the landmarks seen
  in both frames, a prior on X(0), LM;
- ``graph``: links k -> k+1 and k -> k+2 (weights 1), LM;
- ``BA``: GTSAM's ``GenericStereoFactor3D`` bundle adjustment (landmarks as
  variables), started from the corrected graph's solution, and once per
  seed from a realistic start (at the largest sigma): the true poses perturbed by 5 cm / 0.1 deg
  (per axis, Gaussian) with landmarks triangulated from their first
  observation (iterations and time are reported).

Each landmark-free method is run in the stereo settings below (by default
``first-order`` and ``default``; ``--all-settings`` for the five):

- ``first-order``: ``stereo.triangulate(rig, (uL, v), (uR, v), sigma,
  second_order=False)``, the paper's stereo layer as it was (the row counted
  twice: its vertical variance half the truth);
- ``rectified-1st``: ``triangulate_rectified(..., second_order=False)``: the
  exact rectified model (one row), covariances at the noisy points;
- ``debias``: rectified, points de-biased (second order), covariances at the
  noisy points;
- ``fused-cov``: rectified, covariances re-evaluated at the fused points
  (``triangulate_rectified(..., second_order=False)`` and
  ``stereo_between_factor(..., fused_covariances=True)``), points not de-biased;
- ``default``: the package default (``triangulate_rectified`` and
  ``stereo_between_factor`` as the README's example: both).

Reported per method: mean step-length error per frame (mm; over all frames
and seeds) with its standard error (sd / sqrt(#steps)) and t = mean / SE;
translation RPE per frame (RMS, mm), rotation RPE (deg), ATE after SE(3)
alignment (cm), and the solve time.

KITTI-00 (``read_gtsam_vo``: the gtsam wheel's 135 poses, 88,781
observations): BA converged from GTSAM's VO poses (the files' initial
estimate, as ``StereoVOExample_large``), its pixel sigma estimated from its
residuals, ``gtsam.Marginals`` of its poses; then the distance of each
landmark-free trajectory (links k -> k+1 and k -> k+2, observations with
disparity >= ``--min-disparity`` px, default 4: at the residual sigma of
0.36 px the relative depth error sqrt(2) sigma / d is at most 13%, the
second-order point bias 2 sigma^2 / d^2 at most 1.6% and the next order
~0.1%; depth <= 97 m) from the BA, per pose as the 6-dof
Mahalanobis distance in the BA's marginal covariance (reported per degree of
freedom, "sd units": RMS over the poses, median and worst pose) and in
metres / degrees, and the mean difference of the step lengths from the BA's
(the scale bias).

Landmark tracks (``benchmarks/bench_tracks.py``, after the tables above):
the track-factor graph (every landmark eliminated, covariances at the fused
landmarks) against BA from the same start on the synthetic sequence
(``--track-seeds``) and on KITTI-00, and ISAM2 on landmark tracks frame by
frame (``--relinearize``).

The machine may be shared: times are wall-clock in one run; the load is
printed. OpenBLAS runs single-threaded (``OPENBLAS_NUM_THREADS=1`` unless set:
the numpy side's matrices are small).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # noqa: E402 -- before numpy

import time
import warnings

import gtsam
import numpy as np

import gtsam_rotfit as gr
from gtsam_rotfit import stereo
from gtsam_rotfit.odometry import kitti_like_tracks, read_gtsam_vo
from gtsam_rotfit.core.rotation import invert_rigid
from gtsam_rotfit.odometry.metrics import absolute_trajectory_error, relative_pose_error

from ba_reference import perturbed, pose_distances, solve_ba

X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
HAS_SECOND_ORDER = hasattr(stereo, "triangulate_rectified")


# ------------------------------------------------------------ the stereo frames
def frame_points(tracks, sigma, setting):
    """Per frame: (landmark ids sorted, StereoPoints) in the given stereo setting."""
    rig = tracks.rig()
    out = []
    for k in range(tracks.n_frames):
        idx = tracks.in_frame(k)
        px = tracks.pixels[idx]
        if setting == "first-order":
            kw = {"second_order": False} if HAS_SECOND_ORDER else {}
            sp = stereo.triangulate(rig, px[:, [0, 2]], px[:, [1, 2]], sigma, **kw)
        else:
            sp = stereo.triangulate_rectified(rig, px, sigma, second_order=(setting in ("debias", "default")))
        out.append((tracks.landmark[idx], sp))
    return out


def link_factor(frames, k, l, setting):
    """The factor between frames k and l over their common landmarks (None if < 3)."""
    ids_k, a = frames[k]
    ids_l, b = frames[l]
    _, ia, ib = np.intersect1d(ids_k, ids_l, assume_unique=True, return_indices=True)
    if ia.size < 3:
        return None
    if setting in ("fused-cov", "default"):
        return gr.stereo_between_factor(X(k), X(l), a[ia], b[ib], fused_covariances=True)
    return gr.PointSetBetweenFactor(X(k), X(l), a.points[ia], b.points[ib], a.covariances[ia], b.covariances[ib])


def chain_start(frames, T0):
    """Dead reckoning of the per-link exact ML (pose_ml) from T0."""
    T = [np.asarray(T0, dtype=float)]
    for k in range(len(frames) - 1):
        ids_k, a = frames[k]
        ids_l, b = frames[k + 1]
        _, ia, ib = np.intersect1d(ids_k, ids_l, assume_unique=True, return_indices=True)
        est = gr.pose_ml(a.points[ia], b.points[ib], a.covariances[ia], b.covariances[ib])
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = est.R, est.t     # r_{k+1} = R r_k + t = T_{k+1}^-1 T_k r_k
        T.append(T[-1] @ invert_rigid(M))
    return np.array(T)


def solve_links(frames, T0, setting, hops=(1,)):
    """LM on the landmark-free graph of links k -> k + h (h in hops); returns (poses, seconds)."""
    t0 = time.perf_counter()
    K = len(frames)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    for h in hops:
        for k in range(K - h):
            f = link_factor(frames, k, k + h, setting)
            if f is not None:
                graph.add(f)
    start = chain_start(frames, T0)
    values = gtsam.Values()
    for k in range(K):
        values.insert(X(k), gtsam.Pose3(start[k]))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    poses = np.array([result.atPose3(X(k)).matrix() for k in range(K)])
    return poses, time.perf_counter() - t0


def fused_landmarks(frames, poses, n_landmarks):
    """World landmarks: the information-weighted mean of each landmark's points over its frames."""
    info = np.zeros((n_landmarks, 3, 3))
    vec = np.zeros((n_landmarks, 3))
    for k, (ids, sp) in enumerate(frames):
        R, t = poses[k][:3, :3], poses[k][:3, 3]
        w = np.linalg.inv(np.einsum("ij,njk,lk->nil", R, sp.covariances, R))
        info[ids] += w
        vec[ids] += np.einsum("nij,nj->ni", w, sp.points @ R.T + t)
    return np.linalg.solve(info, vec[..., None])[..., 0]


# ------------------------------------------------------------------ metrics
def step_errors(poses, truth):
    est = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    ref = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)
    return est - ref


def metrics(poses, truth):
    rpe = relative_pose_error(poses, truth)
    ate = absolute_trajectory_error(poses, truth)
    return step_errors(poses, truth), rpe.translation_rms, rpe.rotation_rms_deg, ate.rms


# ------------------------------------------------------------------ synthetic
def synthetic(args):
    """The tables above; returns {seed: (iterations, seconds, ATE)} of the
    BA runs from the perturbed start (for the landmark-track part)."""
    perturbed_runs = {}
    settings = _settings(args)
    methods = [(s, "chain", (1,)) for s in settings] + [(s, "graph", (1, 2)) for s in settings]
    for sigma in args.sigmas:
        acc = {m: {"step": [], "rpe_t": [], "rpe_r": [], "ate": [], "time": []} for m in methods + ["BA"]}
        pert = []
        for seed in range(args.seeds):
            tracks = kitti_like_tracks(np.random.default_rng(1000 + seed), sigma=sigma)
            truth = tracks.true_poses
            sols = {}
            for setting in settings:
                frames = frame_points(tracks, sigma, setting)
                for name, hops in (("chain", (1,)), ("graph", (1, 2))):
                    poses, dt = solve_links(frames, truth[0], setting, hops)
                    sols[(setting, name)] = (poses, frames)
                    st, rt, rr, ate = metrics(poses, truth)
                    a = acc[(setting, name, hops)]
                    a["step"].append(st); a["rpe_t"].append(rt); a["rpe_r"].append(rr)
                    a["ate"].append(ate); a["time"].append(dt)
            best = ("default" if HAS_SECOND_ORDER else "first-order", "graph")
            poses0, frames0 = sols[best]
            lm0 = fused_landmarks(frames0, poses0, tracks.n_landmarks)
            poses, its, dt, _, _ = solve_ba(tracks, sigma, poses0, lm0)
            st, rt, rr, ate = metrics(poses, truth)
            a = acc["BA"]
            a["step"].append(st); a["rpe_t"].append(rt); a["rpe_r"].append(rr); a["ate"].append(ate)
            a["time"].append(dt)
            a.setdefault("its", []).append(its)
            if seed < args.perturbed_seeds and sigma == max(args.sigmas):
                p0 = perturbed(truth, np.random.default_rng(2000 + seed))
                poses, its, dtp, _, _ = solve_ba(tracks, sigma, p0, max_iter=args.ba_max_iter)
                _, rtp, _, atep = metrics(poses, truth)
                pert.append((seed, its, dtp, rtp, atep))
        print(f"\n### synthetic, sigma = {sigma} px, {args.seeds} seeds ({len(tracks)} observations each)\n")
        print("| method | stereo setting | mean step error (mm) | sd (mm) | SE (mm) | mean/SE | RPE trans (mm) "
              "| RPE trans / BA | RPE rot (deg) | ATE (cm) | time (s) |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        ba_rpe = float(np.sqrt(np.mean(np.square(acc["BA"]["rpe_t"]))))
        for m in methods + ["BA"]:
            a = acc[m]
            s = np.concatenate(a["step"]) * 1e3
            se = s.std(ddof=1) / np.sqrt(s.size)
            rpe = float(np.sqrt(np.mean(np.square(a["rpe_t"]))))
            label = ("GTSAM stereo BA (from the graph)", "-") if m == "BA" else (m[1], m[0])
            print(f"| {label[0]} | {label[1]} | {s.mean():+.3f} | {s.std(ddof=1):.3f} | {se:.3f} | "
                  f"{s.mean() / se:+.1f} | {rpe * 1e3:.3f} | {rpe / ba_rpe:.2f} | "
                  f"{np.sqrt(np.mean(np.square(a['rpe_r']))):.4f} | {np.sqrt(np.mean(np.square(a['ate']))) * 100:.2f} "
                  f"| {np.median(a['time']):.2f} |")
        print(f"\nBA from the graph's solution: iterations {acc['BA']['its']}")
        for seed, its, dtp, rtp, atep in pert:
            print(f"BA from truth perturbed by 5 cm / 0.1 deg (seed {seed}): {its} iterations, {dtp:.1f} s, "
                  f"RPE trans {rtp * 1e3:.2f} mm, ATE {atep * 100:.2f} cm")
            if sigma == (0.5 if 0.5 in args.sigmas else max(args.sigmas)):  # the track part's sigma
                perturbed_runs[seed] = (its, dtp, atep)
    return perturbed_runs


# ------------------------------------------------------------------ KITTI-00
def kitti(args):
    tracks = read_gtsam_vo()
    disp = tracks.pixels[:, 0] - tracks.pixels[:, 1]
    print(f"\n### KITTI-00 (gtsam wheel): {tracks.n_frames} poses, {len(tracks)} observations, "
          f"{tracks.n_landmarks} landmarks; disparity {disp.min():.2f}..{disp.max():.1f} px")
    t0 = time.perf_counter()
    poses_ba, its, dt, result, graph = solve_ba(tracks, 1.0, tracks.poses, max_iter=args.ba_max_iter)
    err = graph.error(result)
    dof = 3 * len(tracks) - 6 * (tracks.n_frames - 1) - 3 * tracks.n_landmarks
    sigma = float(np.sqrt(2 * err / dof))
    print(f"BA from the files' VO poses (landmarks from first observations): {its} iterations, {dt:.1f} s; "
          f"residual sigma {sigma:.3f} px (2E / dof, dof = {dof})")
    # the residuals per coordinate: is the noise iid on uL, uR and v, as the model (and the bias 2 sigma^2/d^2) says?
    lm = np.array([result.atPoint3(L(int(j))) for j in range(tracks.n_landmarks)])
    T = poses_ba[tracks.frame]
    pc = np.einsum("mji,mj->mi", T[:, :3, :3], lm[tracks.landmark] - T[:, :3, 3])
    pred = np.stack([tracks.fx * pc[:, 0] / pc[:, 2] + tracks.cx,
                     tracks.fx * (pc[:, 0] - tracks.baseline) / pc[:, 2] + tracks.cx,
                     tracks.fy * pc[:, 1] / pc[:, 2] + tracks.cy], 1)
    res = tracks.pixels - pred
    rms = np.sqrt(np.mean(res**2, axis=0))
    dres = res[:, 0] - res[:, 1]
    print(f"BA residual RMS (px): uL {rms[0]:.3f}, uR {rms[1]:.3f}, v {rms[2]:.3f}; disparity / sqrt(2) "
          f"{np.sqrt(np.mean(dres**2) / 2):.3f}; correlation of the uL and uR residuals "
          f"{np.corrcoef(res[:, 0], res[:, 1])[0, 1]:+.2f}")
    t0 = time.perf_counter()
    marg = gtsam.Marginals(graph, result)
    covs = np.array([marg.marginalCovariance(X(k)) * sigma**2 for k in range(tracks.n_frames)])
    print(f"Marginals of the poses (scaled to sigma^2): {time.perf_counter() - t0:.1f} s; median position sd "
          f"{np.median(np.sqrt(np.trace(covs[1:, 3:, 3:], axis1=1, axis2=2))) * 100:.1f} cm")
    sel = tracks.select(disp >= args.min_disparity)
    print(f"landmark-free graphs use disparity >= {args.min_disparity} px (depth <= "
          f"{tracks.fx * tracks.baseline / args.min_disparity:.0f} m): {len(sel)} observations")
    settings = _settings(args)
    print("\n| graph | stereo setting | RMS Mahalanobis per dof (BA sd units) | median | worst | RMS position (m) | "
          "RMS rotation (deg) | step length - BA's (mm/frame, +- SE) | time (s) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for setting in settings:
        frames = frame_points(sel, sigma, setting)
        for name, hops in (("chain", (1,)), ("graph", (1, 2))):
            poses, dtg = solve_links(frames, tracks.poses[0], setting, hops)
            d2, dm, dd = pose_distances(poses, poses_ba, covs)
            ds = step_errors(poses, poses_ba) * 1e3
            print(f"| {name} | {setting} | {np.sqrt(np.mean(d2) / 6):.2f} | {np.sqrt(np.median(d2) / 6):.2f} | "
                  f"{np.sqrt(d2.max() / 6):.2f} | {np.sqrt(np.mean(dm**2)):.3f} | {np.sqrt(np.mean(dd**2)):.3f} | "
                  f"{ds.mean():+.2f} +- {ds.std(ddof=1) / np.sqrt(ds.size):.2f} | {dtg:.2f} |")
    d2, dm, dd = pose_distances(tracks.poses, poses_ba, covs)
    ds = step_errors(tracks.poses, poses_ba) * 1e3
    print(f"| the files' VO poses (BA's start) | - | {np.sqrt(np.mean(d2) / 6):.2f} | {np.sqrt(np.median(d2) / 6):.2f} "
          f"| {np.sqrt(d2.max() / 6):.2f} | {np.sqrt(np.mean(dm**2)):.3f} | {np.sqrt(np.mean(dd**2)):.3f} | "
          f"{ds.mean():+.2f} +- {ds.std(ddof=1) / np.sqrt(ds.size):.2f} | - |")
    return dict(tracks=tracks, poses=poses_ba, covs=covs, sigma=sigma, seconds=dt, iterations=its)


def _settings(args):
    if not HAS_SECOND_ORDER:
        return ["first-order"]
    if args.all_settings:
        return ["first-order", "rectified-1st", "debias", "fused-cov", "default"]
    return ["first-order", "default"]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.25, 0.5])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--perturbed-seeds", type=int, default=1, help="seeds with BA from a perturbed start (per sigma)")
    p.add_argument("--ba-max-iter", type=int, default=100)
    p.add_argument("--min-disparity", type=float, default=4.0)
    p.add_argument("--all-settings", action="store_true", help="all five stereo settings (default: first-order, default)")
    p.add_argument("--no-kitti", action="store_true")
    p.add_argument("--no-synthetic", action="store_true")
    p.add_argument("--track-seeds", type=int, default=3, help="seeds of the landmark-track comparison")
    p.add_argument("--relinearize", type=float, default=0.01, help="ISAM2's relinearization threshold")
    p.add_argument("--no-tracks", action="store_true", help="without the landmark-track comparison")
    p.add_argument("--no-isam2", action="store_true", help="without ISAM2 on landmark tracks")
    args = p.parse_args()
    print(f"load average at start: {os.getloadavg()}")
    warnings.simplefilter("ignore")
    perturbed_runs, ba = {}, None
    if not args.no_synthetic:
        perturbed_runs = synthetic(args)
    if not args.no_kitti:
        ba = kitti(args)
    import bench_tracks  # the landmark-track part (it imports this module's BA and distances)

    if not args.no_tracks and not args.no_synthetic:
        bench_tracks.tracks_synthetic(args, perturbed_runs)
    if not args.no_kitti and not args.no_tracks:
        bench_tracks.tracks_kitti(args, ba)
    if not args.no_kitti and not args.no_isam2:
        bench_tracks.isam2_kitti(args, ba["tracks"], ba["sigma"])
    print(f"\nload average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
