"""Fit many problems at once: point-pair files or arrays, in work units on
any ``concurrent.futures.Executor``, one results table.

A work unit is a plain, picklable list of items (file paths as strings, or
(r, r_prime, cov, cov_prime) arrays) and the method's name; the worker reads
the files, groups the problems by size (:func:`~gtsam_rotfit.core.batch_validation.group_by_size`)
and solves each group with one batched call of the estimator
(:mod:`gtsam_rotfit.estimators.batch`). Each problem gives one row of the
table; a problem that cannot be read or solved gives a row with
``failed=True`` and the reason, and a unit whose execution fails (a lost
worker) gives such rows for its problems: the others are kept.
"""

from __future__ import annotations

import csv
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np

__all__ = ["fit_many", "write_table", "TABLE_COLUMNS", "expand_items", "run_unit"]

#: The columns of the results table, in order.
TABLE_COLUMNS = ("name", "pairs", "method", "qw", "qx", "qy", "qz", "angle_deg", "sigma_angle_deg", "cost_J",
                 "two_J", "dof", "iterations", "converged", "failed", "message")

#: The methods fit_many runs (batched).
METHODS = ("fns", "renormalization", "svd")

_FILE_SUFFIXES = (".csv", ".npz", ".txt")


def expand_items(problems) -> list:
    """The items of ``problems`` with folders expanded to their point-pair
    files (``*.csv``, ``*.npz``, ``*.txt``, sorted by name): (name, item)
    with item a path string or a tuple of four arrays."""
    out = []
    for i, p in enumerate(problems):
        if isinstance(p, (str, os.PathLike)):
            path = Path(p)
            if path.is_dir():
                files = sorted(f for f in path.iterdir() if f.suffix.lower() in _FILE_SUFFIXES and f.is_file())
                if not files:
                    raise ValueError(f"Expected point-pair files (.csv, .npz) in the directory {path}, got none")
                out += [(str(f), str(f)) for f in files]
            else:
                out.append((str(path), str(path)))
        elif isinstance(p, (tuple, list)) and len(p) == 4:
            out.append((str(i), tuple(np.asarray(a, dtype=float) for a in p)))
        elif hasattr(p, "r") and hasattr(p, "cov_prime"):  # io.PointPairs
            out.append((str(i), (p.r, p.r_prime, p.cov, p.cov_prime)))
        else:
            raise ValueError(f"Expected a file, a folder, PointPairs or (r, r_prime, cov, cov_prime) at index {i}, "
                             f"got {type(p).__name__}")
    return out


def _failed_row(name: str, n, method: str, message: str) -> dict:
    row = dict.fromkeys(TABLE_COLUMNS)
    row.update(name=name, pairs=n, method=method, converged=False, failed=True, message=message)
    return row


def _row(name: str, est, n: int, method: str) -> dict:
    from ..core.rotation import logmap

    angle = float(np.linalg.norm(logmap(np.asarray(est.R))))
    C = est.covariance
    two_j = 2.0 * float(est.cost)
    q = [float(v) for v in est.q]
    return {"name": name, "pairs": n, "method": method, "qw": q[0], "qx": q[1], "qy": q[2], "qz": q[3],
            "angle_deg": math.degrees(angle),
            "sigma_angle_deg": None if C is None or method == "svd" else math.degrees(math.sqrt(float(np.trace(C)))),
            "cost_J": float(est.cost), "two_J": two_j, "dof": 3 * n - 3, "iterations": int(est.iterations),
            "converged": bool(est.converged), "failed": False, "message": est.message}


def run_unit(items: list, method: str) -> list:
    """One work unit: the rows of ``items`` [(name, path or arrays), ...]
    solved by ``method`` (batched within the unit)."""
    from ..core.batch_validation import group_by_size
    from ..core.exceptions import ConvergenceWarning
    from ..experiment.config import estimator
    from ..io import FileFormatError, read_pairs

    f = estimator(method)
    rows: list = [None] * len(items)
    problems, where = [], []
    for k, (name, item) in enumerate(items):
        if isinstance(item, str):
            try:
                p = read_pairs(item)
            except FileFormatError as exc:
                rows[k] = _failed_row(name, None, method, f"FileFormatError: {exc}")
                continue
            item = (p.r, p.r_prime, p.cov, p.cov_prime)
        r = np.asarray(item[0])
        if r.ndim != 2 or r.shape[-1] != 3:
            rows[k] = _failed_row(name, None, method, f"ValueError: Expected `r` to have shape (N, 3), got {r.shape}")
            continue
        problems.append(item)
        where.append(k)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # per row: converged and message
        for idx, arrays in group_by_size(problems):
            todo = list(idx)
            while todo:  # bad input in one problem: that row fails, the group is solved without it
                try:
                    res = f(*(a[[list(idx).index(i) for i in todo]] for a in arrays))
                except ValueError as exc:
                    text = str(exc)
                    if not text.startswith("problem "):
                        raise
                    j = int(text.split(":", 1)[0].split()[1])
                    k = where[todo[j]]
                    rows[k] = _failed_row(items[k][0], arrays[0].shape[1], method,
                                          f"ValueError: {text.split(': ', 1)[1]}")
                    del todo[j]
                    continue
                for j, i in enumerate(todo):
                    k = where[i]
                    n = arrays[0].shape[1]
                    rows[k] = (_failed_row(items[k][0], n, method, res.message[j]) if res.failed[j]
                               else _row(items[k][0], res[j], n, method))
                break
    return rows


def fit_many(problems, *, method: str = "fns", executor=None, unit: int = 256, progress=None) -> list:
    """Fit the rotation of many problems, batched, on any executor.

    Parameters
    ----------
    problems : sequence
        Point-pair files (CSV or NPZ, :func:`gtsam_rotfit.io.read_pairs`),
        folders (their ``*.csv``, ``*.npz`` files, by name), PointPairs, or
        tuples (r, r_prime, cov, cov_prime) of arrays (N_i, 3) and
        (N_i, 3, 3) or (3, 3); sizes may differ.
    method : {'fns', 'renormalization', 'svd'}
    executor : concurrent.futures.Executor, optional
        Runs the work units (e.g. a ``ProcessPoolExecutor``, or a Dask
        cluster's ``distributed.Client(address).get_executor()``). Default
        None: in this process (the batched estimators already vectorize
        over the problems).
    unit : int
        Problems per work unit (default 256).
    progress : callable(done, total), optional
        Called as the units come back.

    Returns
    -------
    list of dict
        One row per problem (folders expanded), in input order, with the
        keys :data:`TABLE_COLUMNS`: ``name`` (the file, or the index of an
        array problem), the quaternion (w, x, y, z), the angle, the RMS
        1-sigma angle from the covariance, J, 2J and its 3N - 3 degrees of
        freedom, iterations, ``converged``, ``failed`` and the message.
        Write it with :func:`write_table`.
    """
    if method not in METHODS:
        raise ValueError(f"Expected `method` from {', '.join(METHODS)}, got {method!r}")
    if int(unit) != unit or unit < 1:
        raise ValueError(f"Expected `unit` to be a positive integer, got {unit!r}")
    items = expand_items(problems)
    units = [items[k:k + int(unit)] for k in range(0, len(items), int(unit))]
    out: list = [None] * len(units)
    if progress is not None:
        progress(0, len(units))
    if executor is None:
        for k, u in enumerate(units):
            out[k] = run_unit(u, method)
            if progress is not None:
                progress(k + 1, len(units))
    else:
        from concurrent.futures import as_completed

        futs = {executor.submit(run_unit, u, method): k for k, u in enumerate(units)}
        for done, fut in enumerate(as_completed(futs), 1):
            k = futs[fut]
            try:
                out[k] = fut.result()
            except Exception as exc:  # noqa: BLE001 - a failed unit is reported, the others kept
                out[k] = [_failed_row(name, None, method, f"the work unit failed: {type(exc).__name__}: {exc}")
                          for name, _ in units[k]]
            if progress is not None:
                progress(done, len(units))
    return [row for rows in out for row in rows]


def write_table(rows: list, path) -> Path:
    """Write :func:`fit_many`'s rows as CSV (any extension but ``.json``) or
    JSON (a list of objects); returns the path."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        path.write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
        return path
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=TABLE_COLUMNS)
        w.writeheader()
        for row in rows:
            w.writerow({k: "" if row[k] is None else row[k] for k in TABLE_COLUMNS})
    return path
