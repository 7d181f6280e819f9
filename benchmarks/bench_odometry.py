"""Stereo odometry on real sequences: our engine against the usual baselines,
on the same features and frames, in one run.

Usage::

    python benchmarks/bench_odometry.py SEQUENCE [SEQUENCE ...]
    GTSAM_ROTFIT_KITTI_DIR=DIR python benchmarks/bench_odometry.py

Without SEQUENCE arguments the sequences are ``KITTI_sequence_1`` and
``KITTI_sequence_2`` in the folder named by the environment variable
``GTSAM_ROTFIT_KITTI_DIR`` (the KITTI snippets of
github.com/niconielsen32/VisualSLAM, CC BY-NC-SA, not in this repository).

A SEQUENCE is a directory with ``image_l/`` (or ``image_0/``), ``image_r/``
(or ``image_1/``), ``calib.txt`` (two 3x4 projection matrices, labelled
``P0:``/``P1:`` or not) and ``poses.txt`` (KITTI ground truth, 12 numbers a
line, camera-to-world of the left camera), read by
:func:`gtsam_rotfit.odometry.sequence.open_sequence`.

One run of :func:`gtsam_rotfit.odometry.pipeline.run_odometry` produces the
features: for every frame, the landmarks tracked from the previous frame with
their stereo points and covariances in both frames and their left pixels in
the new frame. On exactly those correspondences:

``pnp``
    ``cv2.solvePnPRansac`` (3-D points of the previous frame to 2-D left pixels
    of the new one; ``--pnp-threshold`` px, 200 iterations, confidence 0.999)
    then ``cv2.solvePnPRefineLM`` on its inliers: what a VO user picks today.
``svd``
    Kabsch/Umeyama (no scale) inside RANSAC on the 3-D points (isotropic:
    inliers within ``--svd-threshold`` metres), then Kabsch on the inliers.
``f2f``
    Ours, frame to frame: RANSAC + ``fit_pose(robust="gnc-tls")`` with the
    stereo covariances (``OdometryResult.frame_to_frame``).
``window``
    Ours, the sliding-window back-end (``OdometryResult.poses``).

Columns: RPE rotation (deg/frame) and translation (m/frame) RMS over all
consecutive frame pairs, ATE (RMS position error after the rigid alignment
of the whole trajectory, metres), time per sequence (the estimator alone for
the baselines; our engine: the whole run, front-end included, and the
back-end share), the ratios of the RPE of PnP to each method (> 1: better
than PnP), and the sigma consistency: the mean over frames of 2J/(3N - 6) of
the ML cost J (eq. 7 with translation) at each method's motion over its
inliers with our stereo covariances (about 1 when the estimated sigma
explains the frame-to-frame residuals, for the ML fit; for the window, at its relative
motions over the frame-to-frame inliers). The machine load
(1-minute average) is printed with the times.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import cv2
import numpy as np

from gtsam_rotfit.core.exceptions import ConvergenceWarning
from gtsam_rotfit.odometry.metrics import absolute_trajectory_error, relative_pose_error
from gtsam_rotfit.core.alignment import umeyama_alignment
from gtsam_rotfit.odometry.motion import mahalanobis2, ransac_motion
from gtsam_rotfit.odometry.pipeline import OdometryConfig, run_odometry
from gtsam_rotfit.odometry.sequence import open_sequence
from gtsam_rotfit.stereo import StereoRig


def load_sequence(d, disparity_offset=0.0):
    """Frames (read once, outside the timings), rig and ground truth of a sequence
    folder, by the package's reader (:func:`gtsam_rotfit.odometry.open_sequence`).
    ``disparity_offset`` (px) is added to the right camera's principal point x, so
    to every disparity (see ``--disparity-offset``)."""
    seq = open_sequence(d)
    frames = list(seq)
    G = seq.ground_truth()
    if G is None:
        sys.exit(f"error: {d}: no poses.txt (ground truth) in the sequence folder")
    rig = seq.rig
    if disparity_offset:
        c1, c2 = rig.camera1, rig.camera2
        K2 = np.array(c2.K)
        K2[0, 2] += disparity_offset          # disparities (x_l - x_r) + offset
        rig = StereoRig.from_opencv(np.array(c1.K), K2, np.eye(3), -(c2.t - c1.t), image_size=c1.image_size,
                                    f0=rig.f0)
    return frames, rig, G


def inv(T):
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def rpe(P, G):
    """RMS rotation (deg) and translation (m) of the per-frame relative pose error."""
    e = relative_pose_error(P, G)
    return e.rotation_rms_deg, e.translation_rms


def ate(P, G):
    """RMS position error after the least-squares rigid alignment (no scale), evo_ape --align."""
    return absolute_trajectory_error(P, G).rms


def chain(n, rels):
    P = np.tile(np.eye(4), (n, 1, 1))
    for k, (ref, T) in sorted(rels.items()):
        P[k] = P[ref] @ T
    return P


def pnp(c, K, threshold):
    ok, rvec, tvec, inl = cv2.solvePnPRansac(c.r_ref.astype(np.float64), c.x_left.astype(np.float64), K, None,
                                             iterationsCount=200, reprojectionError=threshold, confidence=0.999,
                                             flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inl is None or len(inl) < 6:
        raise RuntimeError(f"solvePnPRansac failed at frame {c.index}")
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(c.r_ref[inl], c.x_left[inl], K, None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    mask = np.zeros(len(c.r), bool)
    mask[inl] = True
    return inv(T), mask          # T maps ref points into the new camera: invert


def svd(c, threshold, rng):
    R, t, mask = ransac_motion(c.r, c.r_ref, None, None, threshold=0.0, iterations=200, rng=rng,
                               isotropic=threshold)
    if mask.sum() >= 3:
        R, t, _ = umeyama_alignment(c.r[mask], c.r_ref[mask], check_rank=False)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T, mask


def consistency(c, T, mask):
    d2 = mahalanobis2(T[:3, :3], T[:3, 3], c.r[mask], c.r_ref[mask], c.cov[mask], c.cov_ref[mask])
    return float(d2.sum() / (3 * mask.sum() - 6))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequences", nargs="*",
                    help="sequence folders (default: KITTI_sequence_1 and _2 in $GTSAM_ROTFIT_KITTI_DIR)")
    ap.add_argument("--pnp-threshold", type=float, default=1.0, help="solvePnPRansac reprojection error, px")
    ap.add_argument("--svd-threshold", type=float, default=0.2, help="SVD-RANSAC inlier distance, m")
    ap.add_argument("--window", type=int, default=OdometryConfig().window)
    ap.add_argument("--trend-degree", type=int, default=OdometryConfig().trend_degree,
                    help="polynomial trend removed from the vertical disparities before sigma (-1: none)")
    ap.add_argument("--robust", default=OdometryConfig().robust, choices=("ransac", "gnc-tls"))
    ap.add_argument("--disparity-offset", type=float, default=0.0,
                    help="px added to the right principal point x, i.e. to every disparity (a calibration "
                         "correction; 0: as given)")
    a = ap.parse_args(argv)
    if not a.sequences:
        root = os.environ.get("GTSAM_ROTFIT_KITTI_DIR")
        if not root:
            ap.error("expected SEQUENCE folders, or GTSAM_ROTFIT_KITTI_DIR naming the folder of "
                     "KITTI_sequence_1/ and KITTI_sequence_2/ (the KITTI snippets of "
                     "github.com/niconielsen32/VisualSLAM)")
        a.sequences = [os.path.join(root, f"KITTI_sequence_{k}") for k in (1, 2)]
    print(f"cv2 {cv2.__version__}, threads {cv2.getNumThreads()}, CPUs {os.cpu_count()}")
    for d in a.sequences:
        frames, rig, G = load_sequence(d, a.disparity_offset)
        n = len(frames)
        if len(G) != n:
            sys.exit(f"error: {len(G)} ground-truth poses for {n} frames in {d}")
        load0 = os.getloadavg()[0]
        cpu0 = time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            res = run_odometry(frames, rig, OdometryConfig(window=a.window, keep_correspondences=True,
                                                           trend_degree=a.trend_degree, robust=a.robust))
        load1 = os.getloadavg()[0]
        cpu = time.process_time() - cpu0
        K = np.array(rig.camera1.K)
        rng = np.random.default_rng(0)
        rows = {}
        for name in ("pnp", "svd"):
            rels, cons, t0 = {}, [], time.perf_counter()
            masks = {}
            for c in res.correspondences:
                T, mask = pnp(c, K, a.pnp_threshold) if name == "pnp" else svd(c, a.svd_threshold, rng)
                rels[c.index] = (c.ref_index, T)
                masks[c.index] = mask
            dt = time.perf_counter() - t0
            cons = [consistency(c, rels[c.index][1], masks[c.index]) for c in res.correspondences]
            P = chain(n, rels)
            if name == "pnp":
                pnp_rels = rels
            rows[name] = (*rpe(P, G), ate(P, G), dt, float(np.mean(cons)))
        cons = [float(2 * c.cost / (3 * c.inliers.sum() - 6)) for c in res.correspondences]
        tm = res.timings
        rows["f2f"] = (*rpe(res.frame_to_frame, G), ate(res.frame_to_frame, G), res.time - tm["backend"],
                       float(np.mean(cons)))
        Pw = res.poses
        cons_w = [consistency(c, inv(Pw[c.ref_index]) @ Pw[c.index], np.asarray(c.inliers, bool))
                  for c in res.correspondences]
        rows["window"] = (*rpe(Pw, G), ate(Pw, G), res.time, float(np.mean(cons_w)))
        lost = len(res.lost)
        print(f"\n{d}: {n} frames, sigma = {res.sigma:.3f} px (estimated), {lost} lost, "
              f"mean inliers {np.mean([f.inliers for f in res.frames[1:]]):.0f} of "
              f"{np.mean([f.matches for f in res.frames[1:]]):.0f} matches; "
              f"engine {res.time:.2f} s (front-end {tm['frontend']:.2f}, motion {tm['motion']:.2f}, "
              f"back-end {tm['backend']:.2f}), CPU time {cpu:.2f} s, load {load0:.1f} -> {load1:.1f}")
        # diagnostics: what the ML covariance predicts for our frame-to-frame RPE, and how
        # far our motions and PnP's are from each other (an error both share -- the
        # ground truth's own, or the features' -- is below neither)
        C = [c.covariance for c in res.correspondences if c.covariance is not None]
        pred_rot = np.degrees(np.sqrt(np.mean([np.trace(x[:3, :3]) for x in C])))
        pred_tr = np.sqrt(np.mean([np.trace(x[3:, 3:]) for x in C]))
        P_pnp = chain(n, pnp_rels)
        d_rot, d_tr = rpe(res.frame_to_frame, P_pnp)
        print(f"f2f predicted by its ML covariance: {pred_rot:.4f} deg/frame, {pred_tr:.4f} m/frame; "
              f"f2f vs pnp: {d_rot:.4f} deg/frame, {d_tr:.4f} m/frame")
        p_rot, p_tr = rows["pnp"][0], rows["pnp"][1]
        print(f"{'method':<8} {'RPE rot':>9} {'RPE trans':>10} {'ATE':>7} {'time':>7} {'PnP/rot':>8} {'PnP/trans':>9}"
              f" {'2J/(3N-6)':>9}")
        print(f"{'':<8} {'deg/fr':>9} {'m/fr':>10} {'m':>7} {'s':>7}")
        for name, (rr, rt, at, dt, cs) in rows.items():
            print(f"{name:<8} {rr:9.4f} {rt:10.4f} {at:7.3f} {dt:7.2f} {p_rot / rr:8.2f} {p_tr / rt:9.2f} {cs:9.3f}")


if __name__ == "__main__":
    main()
