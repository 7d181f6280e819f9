"""The options of ``gtsam-rotfit fit`` (argparse only; the command is :mod:`.fit`)."""

from __future__ import annotations

import argparse

from .argtypes import positive_float, positive_int

__all__ = ["add_parser", "FIT_METHODS", "ITERATIVE_METHODS", "DEFAULT_TOL", "DEFAULT_MAX_ITER"]

#: The estimators of ``fit``, the default first (:mod:`.fit` maps them to
#: the library's functions).
FIT_METHODS = ("fns", "svd", "renormalization", "gtsam-lm")
#: The methods that take --tol and --max-iter as their own ``tol`` and ``max_iter``.
ITERATIVE_METHODS = ("fns", "renormalization")
DEFAULT_TOL = 1e-10
DEFAULT_MAX_ITER = 100

_EPILOG = """\
file formats (see gtsam_rotfit.io):
  CSV  a header row, then one row per pair; columns in any order:
         x,y,z  xp,yp,zp  cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz
         covp_xx,covp_xy,covp_xz,covp_yy,covp_yz,covp_zz
       (r' = R r; covariances absolute, upper triangle). '#' lines are comments.
  NPZ  numpy.savez(path, r=(N,3), r_prime=(N,3), cov=(N,3,3) or (3,3),
       cov_prime=(N,3,3) or (3,3))
with --pose the model is r' = R r + t (same formats).
iterations: the report's count is the estimator's, summed over its stages (fns or
  renormalization, then the Newton safeguard where it runs; the note lists each
  stage's count; gtsam-lm: Levenberg-Marquardt's); --max-iter limits each stage.
exit status: 0 a converged estimate, 1 the estimation failed or did not converge
  (the report is still printed), 2 bad input or usage, also data whose geometry
  does not determine the motion (all points on one line).
"""


def add_parser(sub):
    """Add the ``fit`` subcommand to the subparsers ``sub``; returns its parser."""
    f = sub.add_parser(
        "fit",
        help="estimate the rotation from your point pairs with covariances",
        description="Estimate R with r' = R r from point pairs with covariances (CSV or NPZ) and print "
        "the rotation, its 1-sigma uncertainty, the cost with a chi-square check, iterations "
        "and convergence.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    f.add_argument("file", metavar="FILE", nargs="+",
                   help="point pairs: .csv or .npz; several files or a folder (its .csv/.npz files) give one "
                   "results table, fitted batched (fns, renormalization, svd)")
    f.add_argument("--method", choices=FIT_METHODS, default=None,
                   help="estimator (default fns; with --pose only gtsam-lm)")
    f.add_argument("--pose", action="store_true",
                   help="estimate a rigid motion r' = R r + t (GTSAM LM, 3N - 6 degrees of freedom)")
    f.add_argument("--similarity", action="store_true",
                   help="estimate a similarity r' = s R r + t (7-parameter Helmert; exact ML by default, "
                   "--method svd for Umeyama, gtsam-lm; 3N - 7 degrees of freedom)")
    f.add_argument("--json", action="store_true", help="print machine-readable JSON")
    f.add_argument("--tol", type=positive_float, default=None,
                   help=f"convergence tolerance of fns and renormalization (default {DEFAULT_TOL:g}); "
                   "an error with svd and gtsam-lm")
    f.add_argument("--max-iter", type=positive_int, default=None,
                   help=f"iteration limit of each stage of fns and renormalization (their own iteration, "
                   f"the Newton safeguard, a second start) and of gtsam-lm's Levenberg-Marquardt "
                   f"(default {DEFAULT_MAX_ITER}); an error with svd. The report's iterations are summed "
                   "over the stages")
    m = f.add_argument_group("many files (several FILEs or a folder)")
    m.add_argument("--table", default=None, metavar="PATH",
                   help="write the results table to PATH (.csv, or .json) instead of CSV on stdout")
    m.add_argument("-j", "--jobs", type=positive_int, default=1,
                   help="worker processes for the work units (default 1: in this process)")
    m.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the work units on the Dask scheduler ADDRESS (e.g. tcp://host:8786; "
                   "pip install 'gtsam_rotfit[dask]')")
    m.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="show a progress bar (default: when stderr is a terminal)")
    m.add_argument("--no-progress", dest="progress", action="store_false")
    return f
