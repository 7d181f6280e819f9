"""Expected failures of the commands and their exit status, in one place.

Every command of ``gtsam-rotfit`` exits with

- 0 (:data:`OK`): success (for ``fit``: a converged estimate);
- 1 (:data:`FAILED`): the estimation failed or did not converge, or an
  optional dependency is missing;
- 2 (:data:`BAD_INPUT`): bad input or usage (as argparse), including data
  whose geometry does not determine the motion (all points on one line).

A command raises :class:`CommandError` for an expected failure, or runs the
library inside :func:`expected_failures`, which turns the library's
exceptions into a :class:`CommandError` with the status above;
:func:`run_command` prints it as one line, ``gtsam-rotfit COMMAND: error:
MESSAGE``, and returns the status. Anything else keeps its traceback: it is
a bug.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager

__all__ = ["CommandError", "expected_failures", "run_command", "OK", "FAILED", "BAD_INPUT"]

OK, FAILED, BAD_INPUT = 0, 1, 2


class CommandError(Exception):
    """An expected failure to report in one line: ``message`` and exit ``status``
    (:data:`FAILED` or :data:`BAD_INPUT`)."""

    def __init__(self, message: str, status: int = BAD_INPUT):
        super().__init__(message)
        self.status = status


def exit_status(exc: BaseException) -> int | None:
    """The exit status of an expected failure ``exc``, or None for a bug:
    bad input (``ValueError``: the readers' and validators' errors) and
    degenerate geometry are :data:`BAD_INPUT`; the other failures of the
    algorithms (:class:`~gtsam_rotfit.core.exceptions.RotfitError`) and a
    missing optional dependency (``ImportError``) are :data:`FAILED`."""
    from ..core.exceptions import DegenerateGeometryError, RotfitError

    if isinstance(exc, CommandError):
        return exc.status
    if isinstance(exc, (ValueError, DegenerateGeometryError)):
        return BAD_INPUT
    if isinstance(exc, (RotfitError, ImportError)):
        return FAILED
    return None


@contextmanager
def expected_failures(message=str, *, import_error: int = FAILED, degenerate: int = BAD_INPUT):
    """Run the library: its expected failures leave as :class:`CommandError`
    with :func:`exit_status`'s status and the text ``message(exc)``
    (default ``str(exc)``). ``import_error`` is the status of an
    ``ImportError`` (:data:`BAD_INPUT` where the user named the module),
    ``degenerate`` that of degenerate geometry (:data:`FAILED` where the
    geometry is not the user's input, e.g. a frame of a sequence)."""
    from ..core.exceptions import DegenerateGeometryError

    try:
        yield
    except CommandError:
        raise
    except (ValueError, RuntimeError, ImportError) as exc:
        if isinstance(exc, ImportError):
            status = import_error
        elif isinstance(exc, DegenerateGeometryError):
            status = degenerate
        else:
            status = exit_status(exc)
        if status is None:
            raise
        raise CommandError(message(exc), status=status) from None


def run_command(name: str, command, args) -> int:
    """Run ``command(args)`` of the subcommand ``name``; returns its exit
    status, printing an expected failure as one line on stderr."""
    try:
        return int(command(args) or OK)
    except CommandError as exc:
        sys.stdout.flush()
        print(f"gtsam-rotfit {name}: error: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:
        print(f"gtsam-rotfit {name}: interrupted", file=sys.stderr)
        return 130
