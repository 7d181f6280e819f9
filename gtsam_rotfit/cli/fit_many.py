"""``gtsam-rotfit fit`` over many files (several FILEs or a folder): one
batched fit per group of equal size, on the executor of ``--jobs`` or
``--scheduler``, one results table (CSV on stdout or ``--table``, JSON with
``--json``)."""

from __future__ import annotations

import json
import sys

from ._errors import CommandError

__all__ = ["fit_many_command"]


def fit_many_command(args) -> int:
    import csv

    from ..parallel import TABLE_COLUMNS, fit_many, write_table
    from .executors import executor_for
    from .progress import ProgressBar

    if args.pose or getattr(args, "similarity", False):
        raise CommandError("many files are fitted for the rotation only (fns, renormalization, svd); "
                           "fit one file at a time for --pose or --similarity")
    method = args.method or "fns"
    if method == "gtsam-lm":
        raise CommandError("many files are fitted by the batched numpy methods fns, renormalization or svd, "
                           "got --method gtsam-lm")
    if args.tol is not None or args.max_iter is not None:
        raise CommandError("--tol and --max-iter apply to one file; many files use the defaults")
    show = sys.stderr.isatty() if args.progress is None else args.progress
    progress = ProgressBar("fit") if show else None
    try:
        with executor_for(args.scheduler, args.jobs, pool=True) as ex:
            rows = fit_many(args.file, method=method, executor=ex, progress=progress)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if args.table:
        write_table(rows, args.table)
        print(f"wrote {args.table} ({len(rows)} rows)", file=sys.stderr)
    if args.json:
        print(json.dumps(rows, indent=2))
    elif not args.table:
        w = csv.DictWriter(sys.stdout, fieldnames=TABLE_COLUMNS, lineterminator="\n")
        w.writeheader()
        for row in rows:
            w.writerow({k: "" if row[k] is None else row[k] for k in TABLE_COLUMNS})
    bad = [r["name"] for r in rows if r["failed"] or not r["converged"]]
    if bad:
        sys.stdout.flush()
        print(f"gtsam-rotfit fit: error: {len(bad)} of {len(rows)} fits failed or did not converge "
              f"(first: {bad[0]}; see the table's message column)", file=sys.stderr)
        return 1
    return 0
