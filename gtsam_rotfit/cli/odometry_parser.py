"""The options of ``gtsam-rotfit odometry`` (argparse only; the command is
:mod:`.odometry`)."""

from __future__ import annotations

import argparse

from .argtypes import non_negative_int, positive_float, positive_int

__all__ = ["add_parser"]

_DESCRIPTION = """\
Stereo visual odometry on a rectified stereo sequence: features matched along
the epipolar lines and over time, triangulated with their covariances by the
optimal stereo noise model, motion by the robust ML pose fit and a windowed
back-end. Writes the trajectory (KITTI and TUM formats), a per-frame report
and, with ground truth, the errors (RPE, ATE) and a top-view picture."""

_EPILOG = """\
sequence layouts:
  SEQUENCE/image_0/ image_1/ calib.txt [poses.txt] [times.txt]   (KITTI odometry, P0:/P1:)
  SEQUENCE/image_l/ image_r/ calib.txt [poses.txt]               (unlabelled calib.txt too)
  --left DIR --right DIR --calib FILE                            (KITTI text or OpenCV YAML/XML
                                                                  with P1/P2 of stereoRectify)
outputs in OUTPUT:
  trajectory_kitti.txt, trajectory_tum.txt        the estimate (camera-to-world, left camera)
  frame_to_frame_kitti.txt, frame_to_frame_tum.txt  chained frame-to-frame motions alone
  frames.csv   per frame: converged, lost, inliers, matches, sigma, message
  metrics.json RPE (deg/frame, m/frame RMS, evo_rpe --delta 1) and ATE (m RMS after SE(3)
               alignment, evo_ape --align) with ground truth
  trajectory.png  top view (x-z) against the ground truth, the estimates SE(3)-aligned to it
                  as for the ATE
evaluate with evo:  evo_ape kitti poses.txt OUTPUT/trajectory_kitti.txt --align
exit status: 0 ok, 1 frames lost or not converged, 2 bad input or usage.
"""


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``odometry`` subcommand to the subparsers ``sub``; returns its parser."""
    o = sub.add_parser(
        "odometry",
        help="stereo visual odometry on a rectified image sequence (KITTI layout)",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    o.add_argument("sequence", nargs="?", default=None, metavar="SEQUENCE",
                   help="sequence folder (image_0/ image_1/ calib.txt, or image_l/ image_r/ calib.txt)")
    o.add_argument("--left", default=None, metavar="DIR", help="folder of the left images (overrides SEQUENCE's)")
    o.add_argument("--right", default=None, metavar="DIR", help="folder of the right images")
    o.add_argument("--calib", default=None, metavar="FILE",
                   help="calibration: KITTI calib.txt or OpenCV FileStorage YAML/XML (overrides SEQUENCE's)")
    o.add_argument("--gt", default=None, metavar="POSES",
                   help="ground truth, KITTI or TUM format, one pose per frame (default: SEQUENCE/poses.txt)")
    o.add_argument("-o", "--output", default="odometry", metavar="OUTPUT", help="output folder (default: odometry)")
    o.add_argument("-n", "--frames", type=positive_int, default=None, metavar="N",
                   help="use only the first N frames")
    g = o.add_argument_group("engine (gtsam_rotfit.odometry.OdometryConfig)")
    g.add_argument("--window", type=non_negative_int, default=None, metavar="K",
                   help="frames in the sliding-window back-end (0 or 1: frame-to-frame only; default 3)")
    g.add_argument("--backend", choices=("window", "isam2"), default=None,
                   help="back-end: the sliding window (default) or ISAM2 over all frames on landmark tracks")
    g.add_argument("--sigma", type=positive_float, default=None, metavar="PX",
                   help="pixel noise of the features (default: estimated per frame from the stereo residuals)")
    g.add_argument("--max-features", type=positive_int, default=None, metavar="N",
                   help="landmarks kept per frame (default 1500)")
    g.add_argument("--seed", type=int, default=None, help="seed of the RANSAC generator (default 0)")
    g.add_argument("--first-order", dest="second_order", action="store_false", default=None,
                   help="the first-order engine: motions from the ML points with covariances at the noisy "
                        "points (steps shortened by O(sigma^2); default: second order, unbiased)")
    o.add_argument("--no-plot", action="store_true", help="do not draw trajectory.png")
    o.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="show a progress bar (default: when stderr is a terminal)")
    o.add_argument("--no-progress", dest="progress", action="store_false")
    return o
