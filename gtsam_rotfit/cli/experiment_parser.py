"""The options of ``gtsam-rotfit experiment`` (argparse and the experiment's
names only; the command is :mod:`.experiment`)."""

from __future__ import annotations

import os

from ..experiment.config import METHODS, PEERS, SCENE_NAMES
from .argtypes import DefaultsFormatter, estimator_spec, positive_float, positive_int, sigmas

__all__ = ["add_parser"]


def add_parser(sub):
    """Add the ``experiment`` subcommand to the subparsers ``sub``; returns its parser."""
    e = sub.add_parser(
        "experiment",
        help="reproduce the paper's Monte Carlo experiment (figures 2 and 4)",
        description="Reproduce section 7: a curved grid rotated 10 degrees, seen by a converging stereo "
        "rig (800 x 500 px, f = 600 px); pixel noise sigma; 1000 trials per sigma; the SVD, "
        "renormalization, FNS and GTSAM estimates against the KCR bound. Writes results.json, "
        "summary.csv, trials.csv, rms.png (figure 4) and scene.png (figure 2) into OUTPUT.",
        formatter_class=DefaultsFormatter,
    )
    e.add_argument("-n", "--trials", type=positive_int, default=1000, help="trials per noise level")
    e.add_argument("-s", "--sigmas", type=sigmas, default=None, metavar="SIGMAS",
                   help="noise levels in the scene's unit (pixels for the stereo scenes), 'S1,S2,...' or "
                   "'START:STOP:STEP' (default 0.25:2:0.25)")
    e.add_argument("--seed", type=int, default=0, help="random seed")
    e.add_argument("-o", "--output", default="results", help="output folder")
    e.add_argument("-j", "--jobs", type=positive_int, default=os.cpu_count() or 1,
                   help="worker processes")
    e.add_argument("-m", "--methods", nargs="+", choices=METHODS + PEERS, default=None, metavar="METHOD",
                   help=f"built-in estimators to run, from {', '.join(METHODS)} (default: all) and the peers "
                   f"{', '.join(PEERS)} (open3d-gicp needs open3d: pip install 'gtsam_rotfit[peers]')")
    e.add_argument("-e", "--estimator", action="append", type=estimator_spec, default=None,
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
    g.add_argument("--grid-points", type=positive_int, default=None, help="grid points per side (odd) (default 11, the paper's)")
    g.add_argument("--grid-size", type=positive_float, default=None, help="grid side length (default 10)")
    g.add_argument("--distance", type=positive_float, default=None, help="distance of the cameras from the origin (default 20)")
    g.add_argument("--convergence", type=positive_float, default=None,
                   help="angle between the lines of sight, degrees (default 10; 40 for wide-baseline)")
    e.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the work units on the Dask scheduler ADDRESS (e.g. tcp://host:8786) instead of "
                   "--jobs local processes (pip install 'gtsam_rotfit[dask]')")
    e.add_argument("--no-plot", action="store_true", help="do not draw the figures")
    e.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="show a progress bar (default: when stderr is a terminal)")
    e.add_argument("--no-progress", dest="progress", action="store_false")
    return e
