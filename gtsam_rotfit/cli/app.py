"""Entry point of ``gtsam-rotfit`` (and, through :mod:`.__main__`, of
``python -m gtsam_rotfit.cli``).

Parses the arguments, runs the subcommand from :mod:`.runner` (imported only
then) and turns expected failures into one-line messages with an exit status:
0 success (for ``fit``: a converged estimate), 1 the estimation failed or
did not converge (degenerate data, optional dependency missing), 2 bad input
or usage (as argparse). Unexpected errors keep their
traceback: they are bugs.
"""

from __future__ import annotations

import sys

__all__ = ["main"]


def main(argv=None) -> int:
    """Run ``gtsam-rotfit`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    from .parser import build_parser

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from importlib import metadata

        print(f"gtsam-rotfit {metadata.version('gtsam_rotfit')}")
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    from . import runner
    from ._errors import CommandError

    command = {"experiment": runner.experiment, "plot": runner.plot, "fit": runner.fit,
               "odometry": runner.odometry}[args.command]
    try:
        return int(command(args) or 0)
    except CommandError as exc:
        print(f"gtsam-rotfit {args.command}: error: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:
        print(f"gtsam-rotfit {args.command}: interrupted", file=sys.stderr)
        return 130

