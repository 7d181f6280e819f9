"""``gtsam-rotfit odometry``: stereo visual odometry on an image sequence.

:func:`add_parser` (argparse only, for :mod:`.parser`) and :func:`run` (for
:mod:`.runner`; imports the library, OpenCV, GTSAM and matplotlib when it runs).
The engine is :func:`gtsam_rotfit.odometry.pipeline.run_odometry`; reading,
metrics and plots are :mod:`gtsam_rotfit.odometry`'s.

Exit status: 0 ok; 1 frames were lost or did not converge (the outputs are
still written; the count is printed); 2 bad input (one line).
"""

from __future__ import annotations

import argparse
import math

__all__ = ["add_parser", "run"]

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
  trajectory.png  top view (x-z) against the ground truth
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
    o.add_argument("-n", "--frames", type=_positive_int, default=None, metavar="N",
                   help="use only the first N frames")
    g = o.add_argument_group("engine (gtsam_rotfit.odometry.OdometryConfig)")
    g.add_argument("--window", type=_non_negative_int, default=None, metavar="K",
                   help="frames in the sliding-window back-end (0 or 1: frame-to-frame only; default 5)")
    g.add_argument("--backend", choices=("window", "isam2"), default=None,
                   help="back-end: the sliding window (default) or ISAM2 over all frames on landmark tracks")
    g.add_argument("--sigma", type=_positive_float, default=None, metavar="PX",
                   help="pixel noise of the features (default: estimated per frame from the stereo residuals)")
    g.add_argument("--max-features", type=_positive_int, default=None, metavar="N",
                   help="landmarks kept per frame (default 1500)")
    g.add_argument("--seed", type=int, default=None, help="seed of the RANSAC generator (default 0)")
    o.add_argument("--no-plot", action="store_true", help="do not draw trajectory.png")
    o.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="show a progress bar (default: when stderr is a terminal)")
    o.add_argument("--no-progress", dest="progress", action="store_false")
    return o


def _number(kind, minimum, what):
    """An argparse type: ``kind(text)`` finite and >= ``minimum`` (> 0 for ``minimum=None``).

    (Not the parser's helpers: :mod:`.parser` imports this module, so this
    module does not import it back.)
    """

    def convert(text: str):
        try:
            v = kind(text)
        except ValueError:
            v = None
        if v is None or not math.isfinite(v) or (v <= 0 if minimum is None else v < minimum):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    return convert


_positive_int = _number(int, None, "a positive integer")
_non_negative_int = _number(int, 0, "a non-negative integer")
_positive_float = _number(float, None, "a positive finite number")


# ------------------------------------------------------------------- run
def _config(args):
    """The OdometryConfig of the command-line options (None: all defaults)."""
    kw = {name: getattr(args, name) for name in ("window", "backend", "sigma", "max_features", "seed")
          if getattr(args, name, None) is not None}
    if not kw:
        return None
    from ..odometry.pipeline import OdometryConfig

    return OdometryConfig(**kw)


def _load(args):
    """Sequence, frame count and ground truth, or CommandError(status 2)."""
    from ..odometry.sequence import open_sequence
    from ..odometry.trajectory import check_length, read_trajectory
    from ._errors import CommandError

    try:
        seq = open_sequence(args.sequence, left=args.left, right=args.right, calib=args.calib)
        seq.check_files()
        n = len(seq) if args.frames is None else min(args.frames, len(seq))
        if n < 2:
            raise CommandError(f"expected at least 2 frames for odometry, got {n}")
        gt_path = args.gt if args.gt is not None else seq.ground_truth_path
        gt = None
        if gt_path is not None:
            gt = check_length(read_trajectory(gt_path), len(seq), gt_path)[:n]
        stamps = seq.timestamps()[:n]
    except ValueError as exc:  # SequenceError, CalibrationError, TrajectoryError: one line
        raise CommandError(str(exc)) from None
    return seq, n, gt, gt_path, stamps


def run(args) -> int:
    """Run ``gtsam-rotfit odometry``; returns the exit status (raises CommandError on failure)."""
    import json
    import sys
    import warnings
    from pathlib import Path

    from ..core.exceptions import ConvergenceWarning, RotfitError
    from ..odometry.sequence import SequenceError
    from ._errors import CommandError
    from .progress import ProgressBar

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise CommandError(f"expected an output folder, got the file {out}")
    seq, n, gt, gt_path, stamps = _load(args)
    try:
        w, h = seq.image_size
    except SequenceError as exc:
        raise CommandError(str(exc)) from None
    c1 = seq.rig.camera1
    src = seq.root if seq.root is not None else Path(seq.left[0]).parent
    print(
        f"sequence {src}: {n} of {len(seq)} frames, {w} x {h} px, f = {c1.K[0, 0]:.6g} px, "
        f"baseline {seq.rig.baseline:.4g} m (calibration {seq.calib_path})",
        flush=True,
    )

    from ..odometry.pipeline import run_odometry

    show = sys.stderr.isatty() if args.progress is None else args.progress
    progress = ProgressBar("odometry") if show else None
    try:
        with warnings.catch_warnings():
            # lost / non-converged frames are counted and reported below, per frame in frames.csv
            warnings.simplefilter("ignore", ConvergenceWarning)
            result = run_odometry(seq.head(n), seq.rig, _config(args), progress=progress)
    except ValueError as exc:  # SequenceError: an image found unreadable when loaded; bad images
        raise CommandError(str(exc)) from None
    except RotfitError as exc:
        raise CommandError(f"the odometry failed: {exc}", status=1) from None

    out.mkdir(parents=True, exist_ok=True)
    paths = _write(out, result, stamps)
    report = _report(result, gt, gt_path, n)
    with open(out / "metrics.json", "w") as fh:
        json.dump(report, fh, indent=2)
    paths["metrics"] = out / "metrics.json"
    print(_text(report))
    if result.backend_times:
        import numpy as np

        bt = 1e3 * np.asarray(result.backend_times)
        print(f"back-end ({_config(args).backend if _config(args) else 'window'}): per frame median "
              f"{np.median(bt):.1f} ms, 90% {np.percentile(bt, 90):.1f} ms, max {bt.max():.1f} ms over {bt.size} frames")
    if not args.no_plot:
        from importlib.util import find_spec

        if find_spec("matplotlib") is None:
            print("note: trajectory.png skipped, matplotlib is not installed (pip install 'gtsam_rotfit[plot]')",
                  file=sys.stderr)
        else:
            from ..odometry.plot import plot_trajectory

            paths["plot"] = plot_trajectory(
                out / "trajectory.png",
                {"estimate": result.poses, "frame-to-frame": result.frame_to_frame},
                gt,
                title=f"{src.name}: {n} frames",
            )
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    lost, failed = report["frames"]["lost"], report["frames"]["not_converged"]
    if lost or failed:
        raise CommandError(
            f"{len(lost)} of {n} frames lost{_list(lost)}, {len(failed)} not converged{_list(failed)}",
            status=1,
        )
    return 0


def _list(idx) -> str:
    if not idx:
        return ""
    return " (frames " + ", ".join(str(i) for i in idx[:10]) + (" ..." if len(idx) > 10 else "") + ")"


def _write(out, result, stamps) -> dict:
    import csv

    from ..odometry.trajectory import write_kitti_poses, write_tum

    paths = {
        "kitti": write_kitti_poses(out / "trajectory_kitti.txt", result.poses),
        "tum": write_tum(out / "trajectory_tum.txt", result.poses, stamps),
        "f2f_kitti": write_kitti_poses(out / "frame_to_frame_kitti.txt", result.frame_to_frame),
        "f2f_tum": write_tum(out / "frame_to_frame_tum.txt", result.frame_to_frame, stamps),
    }
    with open(out / "frames.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["frame", "converged", "lost", "inliers", "matches", "sigma_px", "message"])
        for f in result.frames:
            wr.writerow([f.index, int(bool(f.converged)), int(bool(f.lost)), f.inliers, f.matches,
                         f"{f.sigma:.6g}", f.message])
    paths["frames"] = out / "frames.csv"
    return paths


def _report(result, gt, gt_path, n) -> dict:
    import numpy as np

    from ..odometry.metrics import absolute_trajectory_error, relative_pose_error

    frames = result.frames
    # frame 0 is the reference: "lost"/"not converged" count the motion estimates of frames 1..F-1
    lost = [int(f.index) for f in frames if f.lost]
    failed = [int(f.index) for f in frames if not f.converged and not f.lost and f.index != 0]
    inl = np.array([f.inliers for f in frames[1:]], dtype=float)
    mat = np.array([f.matches for f in frames[1:]], dtype=float)
    P = np.asarray(result.poses)
    length = float(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum())
    report = {
        "frames": {
            "count": n,
            "lost": lost,
            "not_converged": failed,
            "median_inliers": float(np.median(inl)) if inl.size else 0.0,
            "median_matches": float(np.median(mat)) if mat.size else 0.0,
        },
        "sigma_px": float(result.sigma),
        "path_length_m": length,
        "ground_truth": None if gt_path is None else str(gt_path),
        "metrics": None,
    }
    if gt is not None:
        m = {}
        for name, poses in (("estimate", result.poses), ("frame_to_frame", result.frame_to_frame)):
            rpe = relative_pose_error(poses, gt, delta=1)
            ate = absolute_trajectory_error(poses, gt, align=True)
            m[name] = {
                "rpe_rotation_deg_per_frame": rpe.rotation_rms_deg,
                "rpe_translation_m_per_frame": rpe.translation_rms,
                "ate_m": ate.rms,
            }
        Q = np.asarray(gt)
        m["ground_truth_path_length_m"] = float(np.linalg.norm(np.diff(Q[:, :3, 3], axis=0), axis=1).sum())
        report["metrics"] = m
    return report


def _text(r: dict) -> str:
    f = r["frames"]
    lines = [
        f"frames: {f['count']}, lost {len(f['lost'])}{_list(f['lost'])}, not converged "
        f"{len(f['not_converged'])}{_list(f['not_converged'])}; median {f['median_inliers']:.0f} inliers of "
        f"{f['median_matches']:.0f} matches per frame; estimated sigma {r['sigma_px']:.3g} px",
        f"path length {r['path_length_m']:.4g} m",
    ]
    m = r["metrics"]
    if m is None:
        lines.append("no ground truth (--gt or poses.txt in SEQUENCE): no errors computed")
    else:
        lines += [
            f"against {r['ground_truth']} (path length {m['ground_truth_path_length_m']:.4g} m):",
            "  trajectory       RPE rot (deg/frame)  RPE trans (m/frame)  ATE (m, SE(3)-aligned)",
        ]
        for name, label in (("estimate", "estimate"), ("frame_to_frame", "frame-to-frame")):
            e = m[name]
            lines.append(
                f"  {label:<15}  {e['rpe_rotation_deg_per_frame']:19.4g}  {e['rpe_translation_m_per_frame']:19.4g}"
                f"  {e['ate_m']:22.4g}"
            )
    return "\n".join(lines)
