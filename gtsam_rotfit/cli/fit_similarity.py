"""``gtsam-rotfit fit --similarity``: r' = s R r + t from a point-pair file.

Called by :func:`gtsam_rotfit.cli.runner.fit` when ``--similarity`` is given;
the file formats are those of ``fit`` (:mod:`gtsam_rotfit.io`).
"""

from __future__ import annotations

import json
import math
import sys
import warnings

from ._errors import CommandError

__all__ = ["fit_similarity_command"]

# --method for --similarity: the numpy exact ML by default (as fns is for a
# rotation), Umeyama's closed form as the isotropic 'svd', or GTSAM LM.
_METHODS = {None: "ml", "fns": "ml", "svd": "umeyama", "gtsam-lm": "gtsam-lm"}


def fit_similarity_command(args, locate) -> int:
    """Run ``fit --similarity``; ``locate(message, pairs, path)`` (the
    runner's) turns "at index i" into the file line of pair i."""
    from ..core.exceptions import ConvergenceWarning, RotfitError
    from ..io import FileFormatError, read_pairs

    if args.pose:
        raise CommandError("--pose and --similarity exclude each other (a pose is a similarity with s = 1)")
    if args.method not in _METHODS:
        raise CommandError(f"--similarity is estimated by fns (the exact ML, default), svd (Umeyama) or gtsam-lm, "
                           f"got --method {args.method}")
    method = _METHODS[args.method]
    try:
        pairs = read_pairs(args.file)
    except FileFormatError as exc:
        raise CommandError(str(exc)) from None
    # the names of the data in the estimator's messages are the file's
    rename = {"`r`": "x,y,z", "`r_prime`": "xp,yp,zp", "`cov`": "cov_*", "`cov_prime`": "covp_*"}
    if pairs.lines is None:
        rename = {"`r`": "'r'", "`r_prime`": "'r_prime'", "`cov`": "'cov'", "`cov_prime`": "'cov_prime'"}
    sides = {k: rename[k] for k in ("`r`", "`r_prime`")}
    data = (pairs.r, pairs.r_prime, pairs.cov, pairs.cov_prime)
    # non-convergence is reported once, as for a rotation: by the report's
    # "converged: NO" and note, and by the exit status
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            est = _estimate(method, data, args)
    except RotfitError as exc:
        msg = str(exc)
        for name, cols in sides.items():  # the estimator names its arguments; the user knows the file
            msg = msg.replace(f"All points of {name}", f"All points {cols} of {args.file}")
        raise CommandError(f"{args.file}: {msg}", status=1) from None
    except ValueError as exc:
        msg = str(exc)
        for a, b in sorted(rename.items(), key=lambda kv: -len(kv[0])):
            msg = msg.replace(a, b)
        raise CommandError(locate(msg, pairs, args.file)) from None
    report = similarity_report(est, len(pairs), str(args.file))
    print(json.dumps(report, indent=2) if args.json else similarity_text(report))
    if not est.converged:
        sys.stdout.flush()
        print(f"gtsam-rotfit fit: error: {args.file}: the estimation did not converge (see the note); "
              "the estimate printed may be inaccurate", file=sys.stderr)
        return 1
    return 0


def _estimate(method: str, data, args):
    from ..estimators.similarity import similarity_ml, umeyama_similarity

    if method == "umeyama":
        return umeyama_similarity(*data)
    if method == "gtsam-lm":
        from ..factors.fit_similarity import fit_similarity

        return fit_similarity(*data)
    return similarity_ml(*data, tol=1e-10 if args.tol is None else args.tol,
                         max_iter=100 if args.max_iter is None else args.max_iter)


def similarity_report(est, n: int, file: str) -> dict:
    import numpy as np
    from ._report import chi_square_check, fit_fields

    from ..core.rotation import logmap

    dof = 3 * n - 7  # 2J ~ chi-square(3N - 7): 7 parameters (R, s, t)
    two_j = 2.0 * est.cost
    p, verdict = chi_square_check(two_j, dof)
    if est.method == "umeyama":
        verdict = "not tested (isotropic estimate)"
    R = np.asarray(est.R)
    rv = logmap(R)
    angle = float(np.linalg.norm(rv))
    report = {
        "file": file,
        "pairs": n,
        "model": "similarity",
        "method": est.method,
        "scale": est.s,
        "scale_ppm": (est.s - 1.0) * 1e6,
        "quaternion_wxyz": est.q.tolist(),
        "matrix": R.tolist(),
        "axis": (rv / angle).tolist() if angle > 0 else [0.0, 0.0, 0.0],
        "angle_deg": math.degrees(angle),
        "rotvec_rad": rv.tolist(),
        "rotvec_arcsec": (np.degrees(rv) * 3600.0).tolist(),
        "translation": np.asarray(est.t).tolist(),
        "covariance": None,
        "sigma_deg": None,
        "sigma_scale_ppm": None,
        "sigma_translation": None,
        **fit_fields(est, two_j, dof, p, verdict),
    }
    if est.covariance is not None:
        C = np.asarray(est.covariance)
        report["covariance"] = C.tolist()  # Similarity3 tangent (omega, u, lambda)
        report["sigma_deg"] = np.degrees(np.sqrt(np.diag(C[:3, :3]))).tolist()
        report["sigma_scale_ppm"] = float(est.s * math.sqrt(C[6, 6]) * 1e6)
        report["sigma_translation"] = np.sqrt(np.diag(est.translation_covariance)).tolist()
    return report


def similarity_text(r: dict) -> str:
    lines = [
        f"{r['file']}: {r['pairs']} point pairs, method {r['method']}",
        "similarity r' = s R r + t:",
        f"  scale s: {r['scale']:.12g}  ({r['scale_ppm']:+.6g} ppm)",
        "  quaternion (w, x, y, z): " + "  ".join(f"{v:+.12f}" for v in r["quaternion_wxyz"]),
        "  matrix R:",
        *("    [" + "  ".join(f"{v:+.12f}" for v in row) + "]" for row in r["matrix"]),
        "  axis-angle: axis (" + ", ".join(f"{v:+.6f}" for v in r["axis"]) + f"), angle {r['angle_deg']:.9f} deg",
        "  rotation vector (arc-seconds): " + ", ".join(f"{v:+.6g}" for v in r["rotvec_arcsec"]),
        "  translation t: " + "  ".join(f"{v:+.9g}" for v in r["translation"]),
    ]
    if r["sigma_deg"] is not None:
        lines += [
            "  1-sigma (deg) about the body axes x, y, z: " + ", ".join(f"{v:.4g}" for v in r["sigma_deg"]),
            f"  1-sigma of s: {r['sigma_scale_ppm']:.4g} ppm",
            "  1-sigma of t (x, y, z): " + ", ".join(f"{v:.4g}" for v in r["sigma_translation"]),
        ]
    else:
        lines.append("  1-sigma: not available for this method")
    lines += [
        f"cost: J = {r['cost_J']:.6g}, 2J = {r['two_J']:.6g} against chi-square with 3N - 7 = {r['dof']} "
        f"degrees of freedom: p = {r['p_value']:.3g}, {r['chi2_check']}",
        f"iterations: {r['iterations']}, converged: {'yes' if r['converged'] else 'NO'}",
    ]
    if r["message"]:
        lines.append(f"note: {r['message']}")
    return "\n".join(lines)
