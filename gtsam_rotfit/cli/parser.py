"""The argument parser of ``gtsam-rotfit``: the subcommands' parsers
(``<command>_parser.py``, argparse and the experiment's names only: imports
neither gtsam, scipy, OpenCV nor matplotlib)."""

from __future__ import annotations

import argparse

from . import experiment_parser, fit_parser, odometry_parser, plot_parser

__all__ = ["build_parser", "COMMANDS"]

#: The subcommands; each is the module ``.<command>`` with ``run(args)``
#: (imported only when it runs) and the parser ``.<command>_parser``.
COMMANDS = ("experiment", "plot", "fit", "odometry")


def build_parser() -> argparse.ArgumentParser:
    """The ``gtsam-rotfit`` parser with subcommands ``experiment``, ``plot``, ``fit`` and ``odometry``."""
    p = argparse.ArgumentParser(
        prog="gtsam-rotfit",
        description="Optimal 3-D rotation from point pairs with inhomogeneous, anisotropic noise "
        "(Hara, Niitsuma, Kanatani): reproduce the paper's experiment, or fit your data.",
    )
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for module in (experiment_parser, plot_parser, fit_parser, odometry_parser):
        module.add_parser(sub)
    return p
