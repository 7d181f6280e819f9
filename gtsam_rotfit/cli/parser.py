"""The argument parser of ``gtsam-rotfit`` (argparse and the experiment's
settings only: imports neither gtsam, scipy, OpenCV nor matplotlib)."""

from __future__ import annotations

import argparse
import os

from ..experiment.config import METHODS, PEERS, SCENE_NAMES

__all__ = ["build_parser", "FIT_METHODS", "ITERATIVE_METHODS", "DEFAULT_TOL", "DEFAULT_MAX_ITER"]

#: Estimators of ``fit``: the experiment's, the default (fns) first.
FIT_METHODS = ("fns",) + tuple(m for m in METHODS if m != "fns")
#: The methods that take --tol and --max-iter as their own ``tol`` and ``max_iter``.
ITERATIVE_METHODS = ("fns", "renormalization")
DEFAULT_TOL = 1e-10
DEFAULT_MAX_ITER = 100

_EPILOG_FIT = """\
file formats (see gtsam_rotfit.io):
  CSV  a header row, then one row per pair; columns in any order:
         x,y,z  xp,yp,zp  cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz
         covp_xx,covp_xy,covp_xz,covp_yy,covp_yz,covp_zz
       (r' = R r; covariances absolute, upper triangle). '#' lines are comments.
  NPZ  numpy.savez(path, r=(N,3), r_prime=(N,3), cov=(N,3,3) or (3,3),
       cov_prime=(N,3,3) or (3,3))
with --pose the model is r' = R r + t (same formats).
exit status: 0 a converged estimate, 1 the estimation failed or did not converge
  (the report is still printed), 2 bad input or usage.
"""


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text}")
    return v


def _sigmas(text: str) -> list[float]:
    """'0.5', '0.25,0.5,1' or 'START:STOP:STEP' (inclusive)."""
    try:
        if ":" in text:
            a, b, c = (float(v) for v in text.split(":"))
            if not (c > 0 and b >= a > 0):
                raise ValueError
            n = int(round((b - a) / c))
            vals = [round(a + k * c, 12) for k in range(n + 1)]
        else:
            vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected noise levels as 'S1,S2,...' or 'START:STOP:STEP', got {text!r}"
        ) from None
    if not vals or not all(v > 0 and v != float("inf") for v in vals):
        raise argparse.ArgumentTypeError(f"expected positive noise levels, got {text!r}")
    return vals


class _DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends "(default: X)" only where the help does not state its default
    already and there is a default to state (not None or False): one default
    per option, e.g. not "(default 0.25:2:0.25) (default: None)"."""

    def _get_help_string(self, action):
        h = action.help or ""
        if "default" in h or action.default is None or action.default is False or action.default is argparse.SUPPRESS:
            return h
        return super()._get_help_string(action)


def _estimator_spec(text: str) -> str:
    name, _, path = text.partition("=")
    if not name.strip() or path.count(":") != 1 or not all(path.split(":")):
        raise argparse.ArgumentTypeError(f"expected NAME=package.module:function, got {text!r}")
    return f"{name.strip()}={path.strip()}"


def build_parser() -> argparse.ArgumentParser:
    """The ``gtsam-rotfit`` parser with subcommands ``experiment``, ``plot``, ``fit`` and ``odometry``."""
    p = argparse.ArgumentParser(
        prog="gtsam-rotfit",
        description="Optimal 3-D rotation from point pairs with inhomogeneous, anisotropic noise "
        "(Hara, Niitsuma, Kanatani): reproduce the paper's experiment, or fit your data.",
    )
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    e = sub.add_parser(
        "experiment",
        help="reproduce the paper's Monte Carlo experiment (figures 2 and 4)",
        description="Reproduce section 7: a curved grid rotated 10 degrees, seen by a converging stereo "
        "rig (800 x 500 px, f = 600 px); pixel noise sigma; 1000 trials per sigma; the SVD, "
        "renormalization, FNS and GTSAM estimates against the KCR bound. Writes results.json, "
        "summary.csv, trials.csv, rms.png (figure 4) and scene.png (figure 2) into OUTPUT.",
        formatter_class=_DefaultsFormatter,
    )
    e.add_argument("-n", "--trials", type=_positive_int, default=1000, help="trials per noise level")
    e.add_argument("-s", "--sigmas", type=_sigmas, default=None, metavar="SIGMAS",
                   help="noise levels in the scene's unit (pixels for the stereo scenes), 'S1,S2,...' or "
                   "'START:STOP:STEP' (default 0.25:2:0.25)")
    e.add_argument("--seed", type=int, default=0, help="random seed")
    e.add_argument("-o", "--output", default="results", help="output folder")
    e.add_argument("-j", "--jobs", type=_positive_int, default=os.cpu_count() or 1,
                   help="worker processes")
    e.add_argument("-m", "--methods", nargs="+", choices=METHODS + PEERS, default=None, metavar="METHOD",
                   help=f"built-in estimators to run, from {', '.join(METHODS)} (default: all) and the peers "
                   f"{', '.join(PEERS)} (open3d-gicp needs open3d: pip install 'gtsam_rotfit[peers]')")
    e.add_argument("-e", "--estimator", action="append", type=_estimator_spec, default=None,
                   metavar="NAME=MODULE:FUNCTION",
                   help="your estimator f(r, r_prime, cov, cov_prime) -> rotation, importable from the current "
                   "folder or the Python path, shown as NAME beside the methods (repeatable)")
    e.add_argument("--scene", choices=SCENE_NAMES, default="paper",
                   help="standard scene (gtsam_rotfit.experiment.scenes); the grid options below apply to "
                   "paper and wide-baseline, --axis and --angle to all but the cube scenes "
                   "(anisotropic*, isotropic), which draw a random rotation per trial")
    e.add_argument("--axis", nargs=3, type=float, default=None, metavar=("X", "Y", "Z"),
                   help="rotation axis through the origin (default 1 2 2)")
    e.add_argument("--angle", type=float, default=10.0, help="rotation angle, degrees")
    g = e.add_argument_group("scene (gtsam_rotfit.stereo.paper_scene)")
    g.add_argument("--grid-points", type=_positive_int, default=None, help="grid points per side (odd) (default 11, the paper's)")
    g.add_argument("--grid-size", type=_positive_float, default=None, help="grid side length (default 10)")
    g.add_argument("--distance", type=_positive_float, default=None, help="distance of the cameras from the origin (default 20)")
    g.add_argument("--convergence", type=_positive_float, default=None,
                   help="angle between the lines of sight, degrees (default 10; 40 for wide-baseline)")
    e.add_argument("--no-plot", action="store_true", help="do not draw the figures")
    e.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="show a progress bar (default: when stderr is a terminal)")
    e.add_argument("--no-progress", dest="progress", action="store_false")

    pl = sub.add_parser(
        "plot",
        help="re-plot (and re-tabulate) a saved experiment",
        description="Draw figure 4 (RMS error vs sigma, KCR dotted) and figure 2 (scene with error "
        "ellipsoids) from a saved results.json (or its folder), and print its tables.",
    )
    pl.add_argument("results", metavar="RESULTS", help="results.json or the folder holding it")
    pl.add_argument("-o", "--output", default=None, help="folder for the figures (default: beside RESULTS)")
    pl.add_argument("--format", default="png", choices=("png", "pdf", "svg"), help="image format")
    pl.add_argument("--ellipsoid-scale", type=_positive_float, default=None,
                    help="magnification of the error ellipsoids in the scene picture (default: automatic)")

    f = sub.add_parser(
        "fit",
        help="estimate the rotation from your point pairs with covariances",
        description="Estimate R with r' = R r from point pairs with covariances (CSV or NPZ) and print "
        "the rotation, its 1-sigma uncertainty, the cost with a chi-square check, iterations "
        "and convergence.",
        epilog=_EPILOG_FIT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    f.add_argument("file", metavar="FILE", help="point pairs: .csv or .npz")
    f.add_argument("--method", choices=FIT_METHODS, default=None,
                   help="estimator (default fns; with --pose only gtsam-lm)")
    f.add_argument("--pose", action="store_true",
                   help="estimate a rigid motion r' = R r + t (GTSAM LM, 3N - 6 degrees of freedom)")
    f.add_argument("--similarity", action="store_true",
                   help="estimate a similarity r' = s R r + t (7-parameter Helmert; exact ML by default, "
                   "--method svd for Umeyama, gtsam-lm; 3N - 7 degrees of freedom)")
    f.add_argument("--json", action="store_true", help="print machine-readable JSON")
    f.add_argument("--tol", type=_positive_float, default=None,
                   help=f"convergence tolerance of fns and renormalization (default {DEFAULT_TOL:g}); "
                   "an error with svd and gtsam-lm")
    f.add_argument("--max-iter", type=_positive_int, default=None,
                   help=f"iteration limit of fns, renormalization and gtsam-lm's Levenberg-Marquardt "
                   f"(default {DEFAULT_MAX_ITER}); an error with svd")

    # odometry: its options live in cli/odometry.py (argparse only at import)
    from .odometry import add_parser as _add_odometry

    _add_odometry(sub)
    return p
