"""``gtsam-rotfit fit``: exit status, messages and CSV as people write it.

Exit status (as ``fit --help`` says): 0 only for a converged estimate; 1 for
a failed or non-converged estimation, whose report is still printed; 2 for
bad input or usage, including data whose geometry does not determine the
motion (degenerate). Each problem is said once, in the
command's words: no Python ``ConvergenceWarning`` line (file path, source
line) above the report's ``note:``.
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from helpers import make_problem

from gtsam_rotfit.cli import main
from gtsam_rotfit.io import CSV_COLUMNS, FileFormatError, read_csv, write_csv


def run_fit(path, *extra):
    """Run the command; Python warnings go to stderr as from the console
    script (pytest would otherwise capture them out of sight)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = lambda m, c, f, l, file=None, line=None: err.write(  # noqa: E731
            warnings.formatwarning(m, c, f, l, line))
        status = main(["fit", str(path), *extra])
    return status, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def problem():
    return make_problem(np.random.default_rng(14), n=20)


@pytest.fixture
def csv_file(tmp_path, problem):
    p = tmp_path / "pairs.csv"
    write_csv(p, problem["r"], problem["rp"], problem["V"], problem["Vp"])
    return p


# ---------------------------------------------------------------- exit status
def test_exit_0_for_a_converged_estimate(csv_file):
    status, out, err = run_fit(csv_file)
    assert status == 0 and "converged: yes" in out and err == ""


@pytest.mark.parametrize("fmt", [[], ["--json"]])
def test_exit_1_for_a_non_converged_estimate_and_the_problem_said_once(csv_file, fmt):
    # renormalization has no safeguard: one iteration does not converge
    status, out, err = run_fit(csv_file, "--method", "renormalization", "--max-iter", "1", *fmt)
    assert status == 1
    if fmt:
        assert json.loads(out)["converged"] is False
    else:
        assert "converged: NO" in out and "note: renormalization: max_iter after 1 iterations" in out
    assert "Warning" not in err and ".py:" not in err, err  # no raw Python warning
    assert err.count("\n") == 1 and err.startswith(f"gtsam-rotfit fit: error: {csv_file}: the estimation did not "
                                                   "converge"), err


def test_exit_1_console_script_prints_no_python_warning(csv_file):
    """The real interpreter's warning machinery (not pytest's), started as the
    console script starts it."""
    script = "import sys; from gtsam_rotfit.cli import main; sys.exit(main())"
    res = subprocess.run([sys.executable, "-c", script, "fit", str(csv_file), "--method",
                          "renormalization", "--max-iter", "1"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr
    assert "ConvergenceWarning" not in res.stderr and "warnings.warn" not in res.stderr, res.stderr
    assert res.stderr.count("\n") == 1 and "converged: NO" in res.stdout


def test_exit_2_for_degenerate_geometry_names_the_file_not_the_argument(tmp_path):
    t = np.linspace(1, 2, 5)[:, None] * np.array([[1.0, 2.0, 3.0]])
    p = tmp_path / "line.csv"
    write_csv(p, t, t, np.eye(3) * 1e-4, np.eye(3) * 1e-4)
    status, out, err = run_fit(p)
    assert status == 2 and out == "" and err.count("\n") == 1
    assert f"{p}: All points x,y,z lie on one line through the origin" in err and "`r`" not in err, err
    assert err.count(str(p)) == 1, err
    q = tmp_path / "line.npz"
    np.savez(q, r=t, r_prime=t, cov=np.eye(3) * 1e-4, cov_prime=np.eye(3) * 1e-4)
    status, _, err = run_fit(q)
    assert status == 2 and f"{q}: All points 'r' lie" in err and err.count(str(q)) == 1, err


def test_exit_2_for_bad_input_and_usage(tmp_path, csv_file, capsys):
    p = tmp_path / "bad.csv"
    p.write_text("x,y\n1,2\n")
    status, out, err = run_fit(p)
    assert status == 2 and out == "" and err.count("\n") == 1
    with pytest.raises(SystemExit) as e:
        main(["fit", str(csv_file), "--no-such-option"])
    assert e.value.code == 2
    capsys.readouterr()


def test_help_states_the_exit_status(capsys):
    with pytest.raises(SystemExit):
        main(["fit", "--help"])
    out = capsys.readouterr().out
    assert "0 a converged estimate" in out and "1 the estimation failed or did not converge" in out


def test_fit_pose_on_georeferenced_file_exit_0(tmp_path):
    """The issue's case through the command: offset 1e6 m, 1-sigma reported."""
    rng = np.random.default_rng(2)
    d = rng.uniform(-10, 10, (50, 3))
    o = np.array([4.5e6, 5.3e6, 120.0])
    V = np.eye(3) * 0.02**2
    dp = d + np.array([1.0, -2.0, 0.5]) + rng.normal(size=(50, 3)) * 0.02 * np.sqrt(2)
    p = tmp_path / "utm.csv"
    write_csv(p, d + o, dp + o, V, V)
    status, out, err = run_fit(p, "--pose")
    assert status == 0, (out, err)
    assert "converged: yes" in out and "1-sigma of t" in out and "Indeterminate" not in out


# ------------------------------------------------------------ CSV as written
def _canonical(path, problem):
    pairs = read_csv(path)
    np.testing.assert_array_equal(pairs.r, problem["r"])
    np.testing.assert_array_equal(pairs.r_prime, problem["rp"])
    return pairs


def _table(problem):
    """Header and rows (strings) in CSV_COLUMNS order."""
    n = problem["r"].shape[0]
    C = np.broadcast_to(problem["V"], (n, 3, 3))
    Cp = np.broadcast_to(problem["Vp"], (n, 3, 3))
    idx = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    cols = [problem["r"], problem["rp"], np.stack([C[:, i, j] for i, j in idx], 1),
            np.stack([Cp[:, i, j] for i, j in idx], 1)]
    rows = [[repr(float(v)) for v in row] for row in np.concatenate(cols, axis=1)]
    return list(CSV_COLUMNS), rows


def _write(path, header, rows, sep=",", end="", comment=None):
    lines = [sep.join(header) + end]
    for k, row in enumerate(rows):
        line = sep.join(row) + end
        if comment:
            line += f"  # {comment} {k}"
        lines.append(line)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_csv_upper_case_headers(tmp_path, problem):
    header, rows = _table(problem)
    _canonical(_write(tmp_path / "u.csv", [h.upper() for h in header], rows), problem)
    _canonical(_write(tmp_path / "m.csv", [h.capitalize() for h in header], rows), problem)


def test_csv_trailing_delimiter(tmp_path, problem):
    header, rows = _table(problem)
    _canonical(_write(tmp_path / "t.csv", header, rows, end=","), problem)
    # only the rows, or only the header
    p = tmp_path / "t2.csv"
    p.write_text(",".join(header) + "\n" + "\n".join(",".join(r) + "," for r in rows) + "\n")
    _canonical(p, problem)


@pytest.mark.parametrize("sep", [";", "\t"])
def test_csv_sniffed_delimiter(tmp_path, problem, sep):
    header, rows = _table(problem)
    _canonical(_write(tmp_path / "s.csv", header, rows, sep=sep), problem)
    _canonical(_write(tmp_path / "s2.csv", [h.upper() for h in header], rows, sep=sep, end=sep), problem)


def test_csv_inline_comments(tmp_path, problem):
    header, rows = _table(problem)
    p = _write(tmp_path / "c.csv", header, rows, comment="pair")
    p.write_text("# a file comment\n" + p.read_text().replace(header[-1], header[-1] + "  # header comment", 1))
    pairs = _canonical(p, problem)
    assert pairs.lines[0] == 3  # lines still counted from the file's first


def test_csv_same_estimate_whatever_the_style(tmp_path, problem, csv_file):
    header, rows = _table(problem)
    p = _write(tmp_path / "eu.csv", [h.upper() for h in header], rows, sep=";", end=";", comment="x")
    s0, out0, _ = run_fit(csv_file, "--json")
    s1, out1, _ = run_fit(p, "--json")
    a, b = json.loads(out0), json.loads(out1)
    assert s0 == s1 == 0 and a["matrix"] == b["matrix"] and a["cost_J"] == b["cost_J"]


def _error(path):
    with pytest.raises(FileFormatError) as e:
        read_csv(path)
    status, out, err = run_fit(path)
    assert status == 2 and out == "" and err.count("\n") == 1
    return str(e.value)


def test_csv_rejected_mixed_delimiters_say_what_was_seen(tmp_path, problem):
    header, rows = _table(problem)
    p = tmp_path / "mixed.csv"
    p.write_text(",".join(header) + "\n" + "\n".join(";".join(r) for r in rows) + "\n")
    msg = _error(p)
    assert "expected 18 comma-separated values" in msg and "found ';' separators" in msg, msg


def test_csv_rejected_space_separated_header_says_what_was_seen(tmp_path, problem):
    header, rows = _table(problem)
    msg = _error(_write(tmp_path / "sp.csv", header, rows, sep=" "))
    assert "separated by ',', ';' or tab" in msg and "found space separators" in msg, msg


def test_csv_rejected_decimal_comma_says_so(tmp_path, problem):
    header, rows = _table(problem)
    rows = [[v.replace(".", ",") for v in row] for row in rows]
    msg = _error(_write(tmp_path / "dc.csv", header, rows, sep=";"))
    assert "decimal comma" in msg, msg


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le", "utf-16-be"])
def test_csv_utf16_is_an_error_with_a_clear_message(tmp_path, csv_file, encoding):
    p = tmp_path / "w.csv"
    p.write_bytes(csv_file.read_text().encode(encoding))
    msg = _error(p)
    assert "expected UTF-8 text" in msg and "UTF-16" in msg, msg


# ------------------------------------------------------------ small messages
@pytest.mark.parametrize("which", [0, 1, 2, 3])
def test_none_argument_is_named_none(which, problem):
    import gtsam_rotfit as gr

    args = [problem["r"], problem["rp"], problem["V"], problem["Vp"]]
    names = ["r", "r_prime", "cov", "cov_prime"]
    args[which] = None
    for f, extra in ((gr.fns, ()), (gr.fit_rotation, ()), (gr.fit_pose, ()), (gr.kcr_bound, (np.eye(3),))):
        with pytest.raises(ValueError, match=rf"Expected `{names[which]}` .*got None$"):
            f(*args, *extra)


def test_experiment_help_states_one_default_per_option(capsys):
    import inspect
    import re

    from gtsam_rotfit.stereo import paper_scene

    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    out = capsys.readouterr().out
    text = " ".join(out.split())
    assert "(default: None)" not in text and "(default: False)" not in text
    options = re.split(r"\s(?=-{1,2}[a-z])", text)
    for opt in options:
        assert opt.count("(default") <= 1, opt
    assert "(default 0.25:2:0.25)" in text and "(default: all)" in text and "(default 1 2 2)" in text
    # the scene defaults quoted (literally, so that --help stays light) are paper_scene's
    sig = inspect.signature(paper_scene).parameters
    for flag, name in (("--grid-points", "grid_points"), ("--grid-size", "grid_size"), ("--distance", "distance"),
                       ("--convergence", "convergence_deg")):
        m = re.search(re.escape(flag) + r" [A-Z_]+ .*?\(default ([0-9.]+)", text)
        assert m and float(m.group(1)) == float(sig[name].default), (flag, m and m.group(1))


def test_python_dash_m_runs_without_runpy_warning():
    """``python -m gtsam_rotfit.cli`` used to warn that the package had
    imported its own ``__main__`` ("found in sys.modules ... unpredictable
    behaviour"); with warnings as errors it now runs cleanly."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-W", "error", "-m", "gtsam_rotfit.cli", "--version"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stderr == ""
    assert out.stdout.startswith("gtsam-rotfit ")


@pytest.mark.parametrize(
    "content, got",
    [
        (b"x,y,z,xp,yp,zp\n1,2,3,1,2,3\n", "got a text file starting 'x,y,z,xp,yp,zp'"),
        (b"", "got an empty file"),
        (bytes(range(128, 160)), "got a binary file starting"),
    ],
)
def test_npz_that_is_not_an_archive_is_said_so_never_allow_pickle(tmp_path, content, got):
    """A file named .npz that is no archive: exit 2, one line saying it is not
    an NPZ archive (numpy's own error advises allow_pickle: never pass that on)."""
    p = tmp_path / "pairs.npz"
    p.write_bytes(content)
    status, out, err = run_fit(p)
    assert status == 2 and out == "" and err.count("\n") == 1, err
    assert f"{p}: expected a .npz archive made by numpy.savez, {got}" in err, err
    assert "not an NPZ archive" in err and "pickle" not in err, err


def test_max_iter_says_what_it_counts(tmp_path):
    """--max-iter limits each stage of the estimator; the printed count is the
    estimator's, summed over its stages, and the report says so (the help too)."""
    rng = np.random.default_rng(3)
    d = make_problem(rng, n=10)
    p = tmp_path / "pairs.csv"
    write_csv(p, d["r"], d["rp"], d["V"], d["Vp"])
    status, out, _ = run_fit(p, "--max-iter", "1")
    line = next(s for s in out.splitlines() if s.startswith("iterations: "))
    assert "summed over the stages in the note; --max-iter 1 limits each" in line, line
    status, out, _ = run_fit(p, "--max-iter", "1", "--json")
    doc = json.loads(out)
    assert doc["max_iter_per_stage"] == 1 and doc["iterations"] >= 1
    res = subprocess.run([sys.executable, "-m", "gtsam_rotfit.cli", "fit", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert "limits each stage" in res.stdout and "summed" in res.stdout, res.stdout
