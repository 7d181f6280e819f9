"""``gtsam-rotfit fit``: R (or R, t) from a point-pair file, and its report
(the options are :mod:`.fit_parser`'s; ``--similarity`` is
:mod:`.fit_similarity`)."""

from __future__ import annotations

import json
import math

from ._errors import CommandError
from ._fit_common import estimating, fit_fields, fit_lines, not_converged, read_file

__all__ = ["run"]


def _estimator(method: str, pose: bool):
    """The library function of ``method`` (one of fit_parser.FIT_METHODS)."""
    if pose:
        from ..factors.fit import fit_pose

        return fit_pose
    if method == "svd":
        from ..estimators.svd import svd_rotation

        return svd_rotation
    if method == "renormalization":
        from ..estimators.renormalization import renormalization

        return renormalization
    if method == "fns":
        from ..estimators.fns import fns

        return fns
    from ..factors.fit import fit_rotation

    return fit_rotation


def _options(method: str, args) -> dict:
    """The keyword arguments of the estimator for --tol and --max-iter;
    an option the method has no use for is a usage error, not ignored."""
    from .fit_parser import DEFAULT_MAX_ITER, DEFAULT_TOL, ITERATIVE_METHODS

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


def run(args) -> int:
    """Run ``gtsam-rotfit fit``; returns the exit status (raises CommandError on failure)."""
    from pathlib import Path

    files = args.file if isinstance(args.file, list) else [args.file]
    if len(files) > 1 or Path(files[0]).is_dir():  # many files: one batched table
        from .fit_many import fit_many_command

        return fit_many_command(args)
    args.file = files[0]
    if args.similarity:
        from .fit_similarity import run as run_similarity

        return run_similarity(args)
    method = args.method or ("gtsam-lm" if args.pose else "fns")
    if args.pose and method != "gtsam-lm":
        raise CommandError(f"--pose is estimated by gtsam-lm only, got --method {method}")
    options = _options(method, args)
    pairs = read_file(args.file)
    with estimating(pairs, args.file):
        est = _estimator(method, args.pose)(pairs.r, pairs.r_prime, pairs.cov, pairs.cov_prime, **options)
    report = _report(est, len(pairs), args)
    print(json.dumps(report, indent=2) if args.json else _text(report))
    if not est.converged:
        raise not_converged(args.file)
    return 0


def _report(est, n: int, args) -> dict:
    import numpy as np

    from ..core.rotation import logmap, matrix_to_quat
    from ._fit_common import chi_square_check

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
        **fit_fields(est, two_j, dof, p, verdict, args.max_iter),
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


def _text(r: dict) -> str:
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
    return "\n".join(lines + fit_lines(r, f"3N - {6 if r['model'] == 'pose' else 3}"))
