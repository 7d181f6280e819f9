"""The options of ``gtsam-rotfit plot`` (argparse only; the command is :mod:`.plot`)."""

from __future__ import annotations

from .argtypes import positive_float

__all__ = ["add_parser"]


def add_parser(sub):
    """Add the ``plot`` subcommand to the subparsers ``sub``; returns its parser."""
    pl = sub.add_parser(
        "plot",
        help="re-plot (and re-tabulate) a saved experiment",
        description="Draw figure 4 (RMS error vs sigma, KCR dotted) and figure 2 (scene with error "
        "ellipsoids) from a saved results.json (or its folder), and print its tables.",
    )
    pl.add_argument("results", metavar="RESULTS", help="results.json or the folder holding it")
    pl.add_argument("-o", "--output", default=None, help="folder for the figures (default: beside RESULTS)")
    pl.add_argument("--format", default="png", choices=("png", "pdf", "svg"), help="image format")
    pl.add_argument("--ellipsoid-scale", type=positive_float, default=None,
                    help="magnification of the error ellipsoids in the scene picture (default: automatic)")
    return pl
