"""``gtsam-rotfit fit --similarity``: r' = s R r + t from a point-pair file.

Called by :func:`gtsam_rotfit.cli.fit.run` when ``--similarity`` is given;
the file formats are those of ``fit`` (:mod:`gtsam_rotfit.io`).
"""

from __future__ import annotations

import json
import math

from ._errors import CommandError
from ._fit_common import chi_square_check, estimating, fit_fields, fit_lines, not_converged, read_file

__all__ = ["run", "similarity_report", "similarity_text"]

# --method for --similarity: the numpy exact ML by default (as fns is for a
# rotation), Umeyama's closed form as the isotropic 'svd', or GTSAM LM.
_METHODS = {None: "ml", "fns": "ml", "svd": "umeyama", "gtsam-lm": "gtsam-lm"}


def run(args) -> int:
    """Run ``fit --similarity`` (called by :func:`.fit.run`); returns the exit status."""
    if args.pose:
        raise CommandError("--pose and --similarity exclude each other (a pose is a similarity with s = 1)")
    if args.method not in _METHODS:
        raise CommandError(f"--similarity is estimated by fns (the exact ML, default), svd (Umeyama) or gtsam-lm, "
                           f"got --method {args.method}")
    method = _METHODS[args.method]
    pairs = read_file(args.file)
    with estimating(pairs, args.file):
        est = _estimate(method, (pairs.r, pairs.r_prime, pairs.cov, pairs.cov_prime), args)
    report = similarity_report(est, len(pairs), str(args.file), args.max_iter)
    print(json.dumps(report, indent=2) if args.json else similarity_text(report))
    if not est.converged:
        raise not_converged(args.file)
    return 0


def _estimate(method: str, data, args):
    from ..estimators.similarity import similarity_ml, umeyama_similarity

    if method == "umeyama":
        return umeyama_similarity(*data)
    if method == "gtsam-lm":
        from ..factors.fit_similarity import fit_similarity

        return fit_similarity(*data)
    from .fit_parser import DEFAULT_MAX_ITER, DEFAULT_TOL

    return similarity_ml(*data, tol=DEFAULT_TOL if args.tol is None else args.tol,
                         max_iter=DEFAULT_MAX_ITER if args.max_iter is None else args.max_iter)


def similarity_report(est, n: int, file: str, max_iter=None) -> dict:
    import numpy as np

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
        **fit_fields(est, two_j, dof, p, verdict, max_iter),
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
    return "\n".join(lines + fit_lines(r, "3N - 7"))
