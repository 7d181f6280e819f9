"""``gtsam-rotfit odometry``: stereo visual odometry on an image sequence.

:func:`run` imports the library, OpenCV, GTSAM and matplotlib when it runs;
the options are :mod:`.odometry_parser`'s. The engine is
:func:`gtsam_rotfit.odometry.pipeline.run_odometry`; reading, metrics and
plots are :mod:`gtsam_rotfit.odometry`'s.

Exit status: 0 ok; 1 frames were lost or did not converge (the outputs are
still written; the count is printed); 2 bad input (one line).
"""

from __future__ import annotations

__all__ = ["run"]


def _config(args):
    """The OdometryConfig of the command-line options (None: all defaults)."""
    kw = {name: getattr(args, name) for name in ("window", "backend", "sigma", "max_features", "seed")
          if getattr(args, name, None) is not None}
    if getattr(args, "second_order", None) is not None:
        kw["second_order"] = args.second_order
    if not kw:
        return None
    from ..odometry.pipeline import OdometryConfig

    return OdometryConfig(**kw)


def _load(args):
    """Sequence, frame count and ground truth, or CommandError(status 2)."""
    from ..odometry.sequence import open_sequence
    from ..odometry.trajectory import check_length, read_trajectory
    from ._errors import CommandError, expected_failures

    with expected_failures():  # SequenceError, CalibrationError, TrajectoryError: one line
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
    return seq, n, gt, gt_path, stamps


def run(args) -> int:
    """Run ``gtsam-rotfit odometry``; returns the exit status (raises CommandError on failure)."""
    import json
    import sys
    import warnings
    from pathlib import Path

    from ..core.exceptions import ConvergenceWarning, RotfitError
    from ._errors import FAILED, CommandError, expected_failures
    from .progress import ProgressBar

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise CommandError(f"expected an output folder, got the file {out}")
    seq, n, gt, gt_path, stamps = _load(args)
    with expected_failures():  # SequenceError: an unreadable first image
        w, h = seq.image_size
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
    # bad input (SequenceError: an image found unreadable when loaded; bad images) or a failure
    failed = expected_failures(lambda e: f"the odometry failed: {e}" if isinstance(e, RotfitError) else str(e),
                               degenerate=FAILED)
    with failed, warnings.catch_warnings():
        # lost / non-converged frames are counted and reported below, per frame in frames.csv
        warnings.simplefilter("ignore", ConvergenceWarning)
        result = run_odometry(seq.head(n), seq.rig, _config(args), progress=progress)

    out.mkdir(parents=True, exist_ok=True)
    paths = _write(out, result, stamps)
    report = _report(result, gt, gt_path, n)
    with open(out / "metrics.json", "w") as fh:
        json.dump(report, fh, indent=2)
    paths["metrics"] = out / "metrics.json"
    print(_text(report))
    backend_times = getattr(result, "backend_times", ())
    if backend_times:
        import numpy as np

        bt = 1e3 * np.asarray(backend_times)
        print(f"back-end ({getattr(args, 'backend', None) or 'window'}): per frame median {np.median(bt):.1f} ms, "
              f"90% {np.percentile(bt, 90):.1f} ms, max {bt.max():.1f} ms over {bt.size} frames")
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
            status=FAILED,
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
