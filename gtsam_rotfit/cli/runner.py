"""The subcommands of ``gtsam-rotfit``: glue between parsed arguments and the library.

Each function takes the argparse namespace, prints its report and returns the
exit status; expected failures raise :class:`CommandError`. Heavy imports
(the estimators, scipy, matplotlib) happen inside the functions.
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

from ._errors import CommandError

__all__ = ["experiment", "plot", "fit", "odometry"]

_MISSING_MPL = "matplotlib is not installed: install the plot extra, pip install 'gtsam_rotfit[plot]'"


def _matplotlib_available() -> bool:
    from importlib.util import find_spec

    return find_spec("matplotlib") is not None


# ------------------------------------------------------------- experiment
def experiment(args) -> int:
    import os

    from ..experiment import METHODS, ExperimentConfig, default_sigmas, run_experiment
    from ..experiment.peers import resolve
    from .progress import ProgressBar

    methods = tuple(args.methods) if args.methods else METHODS
    scene = {}
    for key, name in (("grid_points", "grid_points"), ("grid_size", "grid_size"), ("distance", "distance"),
                      ("convergence", "convergence_deg")):
        v = getattr(args, key)
        if v is not None:
            scene[name] = v
    if scene and args.scene not in ("paper", "wide-baseline"):
        raise CommandError(f"the grid options apply to the stereo scenes (paper, wide-baseline), got --scene {args.scene}")
    # As with `python -m`: estimators in the current folder are importable (the workers inherit sys.path).
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    kept = []
    for m in methods:  # a peer whose optional package is missing is skipped with a note; the rest runs
        try:
            resolve(m)
            kept.append(m)
        except ImportError as exc:
            print(f"note: {m} skipped: {exc}", file=sys.stderr)
    kw = {}
    if args.axis is not None:
        kw["axis"] = tuple(args.axis)
    try:
        config = ExperimentConfig(
            sigmas=tuple(args.sigmas) if args.sigmas else default_sigmas(), trials=args.trials, seed=args.seed,
            methods=tuple(kept), estimators=tuple(args.estimator or ()), scene_name=args.scene,
            angle_deg=args.angle, scene=scene, **kw,
        )
        for e in config.estimators:
            resolve(e)  # import errors now, as usage errors
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise CommandError(f"expected an output folder, got the file {out}")
    show = sys.stderr.isatty() if args.progress is None else args.progress
    progress = ProgressBar("experiment") if show else None
    plot = not args.no_plot
    if plot and not _matplotlib_available():
        print(f"note: figures skipped, {_MISSING_MPL}", file=sys.stderr)
        plot = False
    names = list(config.methods) + [e.partition("=")[0] for e in config.estimators]
    print(
        f"experiment: scene {config.scene_name}, {len(config.sigmas)} noise levels x {config.trials} trials, "
        f"methods {', '.join(names)}, seed {config.seed}, {args.jobs} job(s)",
        file=sys.stderr,
    )
    try:
        results = run_experiment(config, jobs=args.jobs, progress=progress)
    except (ValueError, ImportError) as exc:
        raise CommandError(str(exc)) from None
    paths = results.save(out)
    _print_report(results)
    if plot:
        paths.update(_draw(results, out, "png", None))
    print()
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def _print_report(results) -> None:
    print(results.markdown_table())
    print()
    if all(math.isfinite(v) for v in results.ellipsoid_predicted):  # scenes with viewing axes (stereo)
        print(results.ellipsoid_table())
        print()
    if "fns" in results.methods:
        k = results.method_index("fns")
        print(
            f"mean 2J (FNS) over trials vs 3N - 3 = {results.dof}: "
            + ", ".join(f"{c:.1f}" for c in results.mean_chi2[:, k])
            + f"  (standard error {math.sqrt(2 * results.dof / results.config['trials']):.1f})"
        )
    if results.timing:
        print(results.timing_summary())


def _draw(results, folder: Path, fmt: str, ellipsoid_scale) -> dict:
    from ..experiment import plotting

    folder.mkdir(parents=True, exist_ok=True)
    paths = {"rms_plot": folder / f"rms.{fmt}"}
    plotting.plot_rms(results, paths["rms_plot"])
    if results.scene.get("kind") == "stereo":
        paths["scene_plot"] = folder / f"scene.{fmt}"
        plotting.plot_scene(results, paths["scene_plot"], ellipsoid_scale=ellipsoid_scale)
    return paths


# ------------------------------------------------------------------- plot
def plot(args) -> int:
    from ..experiment import ExperimentResults

    try:
        results = ExperimentResults.load(args.results)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if not _matplotlib_available():
        raise CommandError(_MISSING_MPL, status=1)
    src = Path(args.results)
    folder = Path(args.output) if args.output else (src if src.is_dir() else src.parent)
    _print_report(results)
    paths = _draw(results, folder, args.format, args.ellipsoid_scale)
    print()
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


# -------------------------------------------------------------------- fit
_INDEX = re.compile(r"\bat index (\d+)")


def _locate(message: str, pairs, path) -> str:
    """Replace 'at index i' in a validation message by the file line of pair i."""
    m = _INDEX.search(message)
    if m and pairs.lines is not None:
        i = int(m.group(1))
        if 0 <= i < len(pairs):
            return f"{path}:{int(pairs.lines[i])}: " + _INDEX.sub(f"in the pair on line {int(pairs.lines[i])}", message, 1)
    return f"{path}: {message}"


def _collinear_names(message: str, file: str, csv: bool) -> str:
    """'All points of `r` ...' -> 'All points x,y,z of FILE ...' (the
    estimator names its arguments; the command's user knows the file)."""
    sides = {"`r`": "x,y,z" if csv else "'r'", "`r_prime`": "xp,yp,zp" if csv else "'r_prime'"}
    for name, cols in sides.items():
        message = message.replace(f"All points of {name}", f"All points {cols} of {file}")
    return message


def _fit_options(method: str, args) -> dict:
    """The keyword arguments of the estimator for --tol and --max-iter;
    an option the method has no use for is a usage error, not ignored."""
    from .parser import DEFAULT_MAX_ITER, DEFAULT_TOL, ITERATIVE_METHODS

    given = [opt for opt, v in (("--tol", args.tol), ("--max-iter", args.max_iter)) if v is not None]
    if method in ITERATIVE_METHODS:
        return {"tol": DEFAULT_TOL if args.tol is None else args.tol,
                "max_iter": DEFAULT_MAX_ITER if args.max_iter is None else args.max_iter}
    if method == "svd" and given:
        raise CommandError(f"{' and '.join(given)} do not apply to --method svd (a closed form)")
    if method == "gtsam-lm":
        if args.tol is not None:
            raise CommandError(
                "--tol does not apply to gtsam-lm (it stops at a stationary point, see "
                "gtsam_rotfit.factors.fit.STATIONARITY_TOL); use --max-iter for its iteration limit"
            )
        if args.max_iter is not None:
            from ..factors.fit import default_lm_params

            lm = default_lm_params()
            lm.setMaxIterations(args.max_iter)
            return {"params": lm}
    return {}


def fit(args) -> int:
    if getattr(args, "similarity", False):
        from .fit_similarity import fit_similarity_command

        return fit_similarity_command(args, _locate)
    import warnings

    from ..core.exceptions import ConvergenceWarning, RotfitError
    from ..io import FileFormatError, read_pairs

    method = args.method or ("gtsam-lm" if args.pose else "fns")
    if args.pose and method != "gtsam-lm":
        raise CommandError(f"--pose is estimated by gtsam-lm only, got --method {method}")
    options = _fit_options(method, args)
    try:
        pairs = read_pairs(args.file)
    except FileFormatError as exc:
        raise CommandError(str(exc)) from None
    # The names of the data in the estimator's messages are the file's.
    rename = {"`r`": "x,y,z", "`r_prime`": "xp,yp,zp", "`cov`": "cov_*", "`cov_prime`": "covp_*"}
    if pairs.lines is None:
        rename = {"`r`": "'r'", "`r_prime`": "'r_prime'", "`cov`": "'cov'", "`cov_prime`": "'cov_prime'"}
    # non-convergence is reported once, by the report's "converged: NO" and
    # note (the estimator's message) and the exit status, not also by
    # Python's warning line with a file path and source line
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            est = _estimator(method, args.pose)(pairs.r, pairs.r_prime, pairs.cov, pairs.cov_prime, **options)
    except RotfitError as exc:
        raise CommandError(f"{args.file}: {_collinear_names(str(exc), args.file, pairs.lines is not None)}",
                           status=1) from None
    except ValueError as exc:
        msg = str(exc)
        for a, b in sorted(rename.items(), key=lambda kv: -len(kv[0])):
            msg = msg.replace(a, b)
        raise CommandError(_locate(msg, pairs, args.file)) from None
    report = _fit_report(est, len(pairs), args)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(_fit_text(report))
    if not est.converged:
        # exit status 1 (the help's "the estimation failed"): a script checking
        # $? must not take a non-converged estimate for a result
        sys.stdout.flush()
        print(f"gtsam-rotfit fit: error: {args.file}: the estimation did not converge (see the note); "
              "the estimate printed may be inaccurate", file=sys.stderr)
        return 1
    return 0


def _estimator(method: str, pose: bool):
    from ..experiment.config import estimator

    if pose:
        from ..factors.fit import fit_pose

        return fit_pose
    return estimator(method)


def _fit_report(est, n: int, args) -> dict:
    import numpy as np
    from ._report import chi_square_check, fit_fields

    from ..core.rotation import logmap, matrix_to_quat

    pose = bool(args.pose)
    # 2J ~ chi-square with 3N - 3 (rotation: 3 parameters) or 3N - 6 (pose) degrees of freedom
    dof = 3 * n - (6 if pose else 3)
    two_j = 2.0 * est.cost
    p, verdict = chi_square_check(two_j, dof)
    R = np.asarray(est.R)
    rv = logmap(R)
    angle = float(np.linalg.norm(rv))
    axis = (rv / angle).tolist() if angle > 0 else [0.0, 0.0, 0.0]
    report = {
        "file": str(args.file),
        "pairs": n,
        "model": "pose" if pose else "rotation",
        "method": est.method,
        "quaternion_wxyz": matrix_to_quat(R).tolist(),
        "matrix": R.tolist(),
        "axis": axis,
        "angle_deg": math.degrees(angle),
        "rotvec_rad": rv.tolist(),
        "translation": np.asarray(est.t).tolist() if pose else None,
        "covariance": None,
        "sigma_deg": None,
        "sigma_angle_deg": None,
        "sigma_translation": None,
        **fit_fields(est, two_j, dof, p, verdict),
    }
    if est.covariance is not None and est.method != "svd":
        C = np.asarray(est.covariance)
        report["covariance"] = C.tolist()  # Rot3 (3x3) or Pose3 (omega, v) (6x6) right tangent
        Cw = C[:3, :3]
        report["sigma_deg"] = np.degrees(np.sqrt(np.diag(Cw))).tolist()
        report["sigma_angle_deg"] = math.degrees(math.sqrt(float(np.trace(Cw))))
        if pose:
            # T Exp(omega, v) moves t by R v: world-frame translation covariance R C_vv R^T
            Ct = R @ C[3:, 3:] @ R.T
            report["sigma_translation"] = np.sqrt(np.diag(Ct)).tolist()
    return report


def _fit_text(r: dict) -> str:
    q = r["quaternion_wxyz"]
    M = r["matrix"]
    lines = [
        f"{r['file']}: {r['pairs']} point pairs, method {r['method']}",
        "rotation r' = R r + t:" if r["model"] == "pose" else "rotation r' = R r:",
        "  quaternion (w, x, y, z): " + "  ".join(f"{v:+.9f}" for v in q),
        "  matrix:",
        *("    [" + "  ".join(f"{v:+.9f}" for v in row) + "]" for row in M),
        "  axis-angle: axis (" + ", ".join(f"{v:+.6f}" for v in r["axis"]) + f"), angle {r['angle_deg']:.6f} deg",
    ]
    if r["translation"] is not None:
        lines.append("translation t (r' = R r + t): " + "  ".join(f"{v:+.9g}" for v in r["translation"]))
    if r["sigma_deg"] is not None:
        lines.append(
            "  1-sigma (deg) about the body axes x, y, z: " + ", ".join(f"{v:.4g}" for v in r["sigma_deg"])
            + f"; RMS angle {r['sigma_angle_deg']:.4g}"
        )
        if r["sigma_translation"] is not None:
            lines.append("  1-sigma of t (world x, y, z): " + ", ".join(f"{v:.4g}" for v in r["sigma_translation"]))
    else:
        lines.append("  1-sigma: not available for this method")
    lines += [
        f"cost: J = {r['cost_J']:.6g}, 2J = {r['two_J']:.6g} against chi-square with "
        f"3N - {6 if r['model'] == 'pose' else 3} = {r['dof']} "
        f"degrees of freedom: p = {r['p_value']:.3g}, {r['chi2_check']}",
        f"iterations: {r['iterations']}, converged: {'yes' if r['converged'] else 'NO'}",
    ]
    if r["message"]:
        lines.append(f"note: {r['message']}")
    return "\n".join(lines)


# --------------------------------------------------------------- odometry
def odometry(args) -> int:
    """``gtsam-rotfit odometry``: see :mod:`.odometry`."""
    from .odometry import run

    return run(args)
