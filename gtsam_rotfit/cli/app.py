"""Entry point of ``gtsam-rotfit`` (and, through :mod:`.__main__`, of
``python -m gtsam_rotfit.cli``).

Parses the arguments and runs the subcommand's module (``.experiment``,
``.plot``, ``.fit``, ``.odometry``; imported only then, so that ``--help``
starts fast) through :func:`._errors.run_command`, which turns expected
failures into one-line messages with the exit status of :mod:`._errors`.
"""

from __future__ import annotations

import importlib

__all__ = ["main"]


def main(argv=None) -> int:
    """Run ``gtsam-rotfit`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    from ._errors import BAD_INPUT, run_command
    from .parser import build_parser

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from importlib import metadata

        print(f"gtsam-rotfit {metadata.version('gtsam_rotfit')}")
        return 0
    if args.command is None:
        parser.print_help()
        return BAD_INPUT
    command = importlib.import_module(f".{args.command}", __package__)
    return run_command(args.command, command.run, args)
