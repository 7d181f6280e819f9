"""What the ``fit`` runs (rotation, pose, similarity) share: reading the
file, the estimator's messages in the file's words, the chi-square check and
the fields that close every report."""

from __future__ import annotations

import math
import re
import sys
import warnings
from contextlib import contextmanager

from ._errors import FAILED, CommandError, expected_failures

__all__ = ["read_file", "estimating", "not_converged", "chi_square_check", "fit_fields"]

_INDEX = re.compile(r"\bat index (\d+)")


def read_file(path):
    """The point pairs of ``path`` (:func:`gtsam_rotfit.io.read_pairs`); a
    bad file is a CommandError (status 2)."""
    from ..io import read_pairs

    with expected_failures():
        return read_pairs(path)


def _names(pairs) -> dict:
    """The estimator's names of the data -> the file's (CSV columns or NPZ arrays)."""
    if pairs.lines is None:
        return {"`r`": "'r'", "`r_prime`": "'r_prime'", "`cov`": "'cov'", "`cov_prime`": "'cov_prime'"}
    return {"`r`": "x,y,z", "`r_prime`": "xp,yp,zp", "`cov`": "cov_*", "`cov_prime`": "covp_*"}


def in_file_words(message: str, pairs, path) -> str:
    """The estimator's ``message`` about the data of file ``path``: the
    arguments' names replaced by the file's, 'at index i' by the line of
    pair i (CSV), prefixed by the file (named once)."""
    message = message.replace("All points of `", "All points `")  # 'All points x,y,z lie on one line'
    for a, b in sorted(_names(pairs).items(), key=lambda kv: -len(kv[0])):
        message = message.replace(a, b)
    m = _INDEX.search(message)
    if m and pairs.lines is not None:
        i = int(m.group(1))
        if 0 <= i < len(pairs):
            line = int(pairs.lines[i])
            return f"{path}:{line}: " + _INDEX.sub(f"in the pair on line {line}", message, 1)
    return f"{path}: {message}"


@contextmanager
def estimating(pairs, path):
    """Run an estimator on the pairs of file ``path``: its failures are
    CommandErrors in the file's words (bad data and degenerate geometry:
    status 2; other failures: 1). Non-convergence is reported once, by the
    report's "converged: NO", its note and the exit status
    (:func:`not_converged`), not also by Python's warning line."""
    with expected_failures(lambda exc: in_file_words(str(exc), pairs, path)), warnings.catch_warnings():
        from ..core.exceptions import ConvergenceWarning

        warnings.simplefilter("ignore", ConvergenceWarning)
        yield


def not_converged(path) -> CommandError:
    """The error (status 1) after the report of an estimate that did not
    converge: a script checking $? must not take it for a result."""
    sys.stdout.flush()
    return CommandError(f"{path}: the estimation did not converge (see the note); "
                        "the estimate printed may be inaccurate", status=FAILED)


def chi_square_check(two_j: float, dof: int) -> tuple[float, str]:
    """The chi-square consistency check of an ML fit: 2J ~ chi-square(dof)
    when the covariances are right (dof = 3N minus the parameters).

    Returns the upper-tail p-value (nan when dof <= 0) and a verdict in words.
    """
    from scipy.special import chdtrc  # chi2.sf(x, k) is chdtrc(k, x), without scipy.stats' import

    p = float(chdtrc(dof, two_j)) if dof > 0 else float("nan")
    if not math.isfinite(p):
        verdict = "undetermined"
    elif p < 0.01:
        verdict = "too large: the covariances are too small for the residuals, or there are outliers"
    elif p > 0.99:
        verdict = "too small: the covariances are larger than the residuals suggest"
    else:
        verdict = "consistent with the covariances"
    return p, verdict


def fit_fields(est, two_j: float, dof: int, p: float, verdict: str, max_iter=None) -> dict:
    """The fields that close every ``fit`` report (cost, its chi-square check,
    iterations, convergence), in the order the reports print them;
    ``max_iter``: the limit of each stage (--max-iter), if one applies."""
    return {
        "cost_J": est.cost,
        "two_J": two_j,
        "dof": dof,
        "p_value": p,
        "chi2_check": verdict,
        "iterations": est.iterations,
        "max_iter_per_stage": max_iter,
        "converged": est.converged,
        "message": est.message,
    }


def fit_lines(r: dict, dof_text: str) -> list:
    """The report's closing lines: the cost with its chi-square check, the
    iterations (the estimator's count, summed over its stages; --max-iter
    limits each stage) and convergence."""
    its = f"iterations: {r['iterations']}"
    if r["max_iter_per_stage"] is not None:
        its += f" (summed over the stages in the note; --max-iter {r['max_iter_per_stage']} limits each)"
    lines = [
        f"cost: J = {r['cost_J']:.6g}, 2J = {r['two_J']:.6g} against chi-square with "
        f"{dof_text} = {r['dof']} degrees of freedom: p = {r['p_value']:.3g}, {r['chi2_check']}",
        f"{its}, converged: {'yes' if r['converged'] else 'NO'}",
    ]
    if r["message"]:
        lines.append(f"note: {r['message']}")
    return lines
