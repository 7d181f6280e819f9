"""The ``gtsam-rotfit`` command line: start-up, ``fit`` and its file formats, ``plot``."""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from helpers import make_problem

import gtsam_rotfit as gr
from gtsam_rotfit.cli import main
from gtsam_rotfit.cli.progress import ProgressBar
from gtsam_rotfit.io import CSV_COLUMNS, FileFormatError, read_pairs, write_csv


def run(argv, capsys):
    status = main(argv)
    out, err = capsys.readouterr()
    return status, out, err


@pytest.fixture(scope="module")
def problem():
    return make_problem(np.random.default_rng(42), n=25)


@pytest.fixture
def csv_file(problem, tmp_path):
    p = tmp_path / "pairs.csv"
    write_csv(p, problem["r"], problem["rp"], problem["V"], problem["Vp"], comment="test pairs\nr' = R r")
    return p


# ----------------------------------------------------------------- start-up
def test_help_does_not_import_heavy_modules():
    """`gtsam-rotfit --help` (and each subcommand's help) starts without gtsam,
    matplotlib or scipy."""
    code = (
        "import sys\n"
        "from gtsam_rotfit.cli import main\n"
        "for argv in (['--help'], ['experiment', '--help'], ['fit', '--help'], ['plot', '--help']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "heavy = sorted(m for m in ('gtsam', 'matplotlib', 'scipy', 'cv2') if m in sys.modules)\n"
        "print('HEAVY', heavy, file=sys.stderr)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "HEAVY []" in res.stderr, res.stderr
    assert "experiment" in res.stdout and "fit" in res.stdout and "--trials" in res.stdout


def test_console_script_entry_point():
    from importlib.metadata import entry_points

    eps = [e for e in entry_points(group="console_scripts") if e.name == "gtsam-rotfit"]
    assert len(eps) == 1 and eps[0].value == "gtsam_rotfit.cli:main"


def test_no_command_prints_help(capsys):
    status, out, _ = run([], capsys)
    assert status == 2 and "usage: gtsam-rotfit" in out


def test_version(capsys):
    status, out, _ = run(["--version"], capsys)
    assert status == 0 and out.strip() == f"gtsam-rotfit {gr.__version__}"


@pytest.mark.parametrize(
    "argv, match",
    [
        (["experiment", "--trials", "0"], "positive integer"),
        (["experiment", "--sigmas", "a,b"], "noise levels"),
        (["experiment", "--sigmas", "1:0.5:0.1"], "noise levels"),
        (["experiment", "--methods", "lsq"], "invalid choice"),
        (["fit"], "required"),
    ],
)
def test_usage_errors_exit_2(argv, match, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert match in capsys.readouterr().err


def test_sigma_range_syntax():
    from gtsam_rotfit.cli.parser import build_parser

    a = build_parser().parse_args(["experiment", "-s", "0.25:2:0.25"])
    assert a.sigmas == [0.25 * k for k in range(1, 9)]
    a = build_parser().parse_args(["experiment", "-s", "0.5,1"])
    assert a.sigmas == [0.5, 1.0]


# ---------------------------------------------------------------------- fit
def test_fit_csv_matches_fns(csv_file, problem, capsys):
    status, out, err = run(["fit", str(csv_file)], capsys)
    assert status == 0, err
    est = gr.fns(problem["r"], problem["rp"], problem["V"], problem["Vp"])
    assert "25 point pairs, method fns" in out
    qline = next(ln for ln in out.splitlines() if "quaternion" in ln)
    q = np.array([float(v) for v in qline.split(":")[1].split()])
    assert np.allclose(q, est.q, atol=1e-9)  # printed to 9 decimals
    assert "3N - 3 = 72 degrees of freedom" in out
    assert "converged: yes" in out and "1-sigma (deg)" in out


def test_fit_json(csv_file, problem, capsys):
    from scipy.stats import chi2

    status, out, _ = run(["fit", str(csv_file), "--json"], capsys)
    assert status == 0
    doc = json.loads(out)
    est = gr.fns(problem["r"], problem["rp"], problem["V"], problem["Vp"])
    assert np.allclose(doc["matrix"], est.R, atol=1e-12)
    assert np.allclose(doc["quaternion_wxyz"], est.q, atol=1e-12)
    assert math.isclose(doc["two_J"], 2 * est.cost, rel_tol=1e-9)
    assert doc["dof"] == 3 * 25 - 3
    assert math.isclose(doc["p_value"], chi2.sf(2 * est.cost, 72), rel_tol=1e-9)
    assert np.allclose(doc["sigma_deg"], np.degrees(np.sqrt(np.diag(est.covariance))), rtol=1e-9)
    assert doc["model"] == "rotation" and doc["translation"] is None
    assert math.isclose(doc["angle_deg"], math.degrees(est.angle), rel_tol=1e-9)
    assert np.allclose(np.radians(doc["angle_deg"]) * np.array(doc["axis"]), est.rotvec, atol=1e-12)
    assert doc["converged"] is True and doc["iterations"] == est.iterations


def test_fit_npz_same_as_csv(csv_file, problem, tmp_path, capsys):
    p = tmp_path / "pairs.npz"
    np.savez(p, r=problem["r"], r_prime=problem["rp"], cov=problem["V"], cov_prime=problem["Vp"])
    _, a, _ = run(["fit", str(csv_file), "--json"], capsys)
    _, b, _ = run(["fit", str(p), "--json"], capsys)
    da, db = json.loads(a), json.loads(b)
    assert np.allclose(da["matrix"], db["matrix"], atol=1e-14) and math.isclose(da["two_J"], db["two_J"], rel_tol=1e-12)


def test_fit_npz_shared_covariance(problem, tmp_path, capsys):
    p = tmp_path / "shared.npz"
    C = np.diag([1e-4, 1e-4, 4e-4])
    np.savez(p, r=problem["X"], r_prime=problem["Xp"], cov=C, cov_prime=C)
    status, out, _ = run(["fit", str(p), "--json"], capsys)
    doc = json.loads(out)
    assert status == 0 and np.allclose(doc["matrix"], problem["R"], atol=1e-9)


@pytest.mark.parametrize("method", ["renormalization", "svd"])
def test_fit_other_methods(csv_file, problem, method, capsys):
    status, out, _ = run(["fit", str(csv_file), "--method", method, "--json"], capsys)
    doc = json.loads(out)
    assert status == 0 and doc["method"] == method
    ref = {"renormalization": gr.renormalization, "svd": gr.svd_rotation}[method](
        problem["r"], problem["rp"], problem["V"], problem["Vp"]
    )
    assert np.allclose(doc["matrix"], ref.R, atol=1e-12)


def test_fit_gtsam_lm_equals_fns(csv_file, problem, capsys):
    status, out, _ = run(["fit", str(csv_file), "--method", "gtsam-lm", "--json"], capsys)
    doc = json.loads(out)
    est = gr.fns(problem["r"], problem["rp"], problem["V"], problem["Vp"])
    assert status == 0 and doc["method"] == "gtsam-lm" and doc["converged"] is True
    # same ML minimum: rotations agree far below the 1-sigma uncertainty (~1e-2 rad)
    assert np.allclose(doc["matrix"], est.R, atol=1e-8)
    assert math.isclose(doc["two_J"], 2 * est.cost, rel_tol=1e-8)
    # Marginals vs the Fisher information: equal to first order in the noise (fit.py's note)
    C, F = np.asarray(doc["covariance"]), np.asarray(est.covariance)
    assert np.linalg.norm(C - F) < 0.2 * np.linalg.norm(F)


def test_fit_pose(problem, tmp_path, capsys):
    t = np.array([0.5, -1.0, 2.0])
    p = tmp_path / "pose.csv"
    write_csv(p, problem["r"], problem["rp"] + t, problem["V"], problem["Vp"])
    status, out, err = run(["fit", str(p), "--pose", "--json"], capsys)
    assert status == 0, err
    doc = json.loads(out)
    ref = gr.fit_pose(problem["r"], problem["rp"] + t, problem["V"], problem["Vp"])
    assert doc["model"] == "pose" and doc["dof"] == 3 * 25 - 6
    assert np.allclose(doc["translation"], ref.t, atol=1e-12) and np.allclose(doc["matrix"], ref.R, atol=1e-12)
    assert math.isclose(doc["two_J"], 2 * ref.cost, rel_tol=1e-12)
    C = np.asarray(ref.covariance)
    R = np.asarray(ref.R)
    assert np.allclose(doc["sigma_translation"], np.sqrt(np.diag(R @ C[3:, 3:] @ R.T)), rtol=1e-12)
    assert np.allclose(doc["sigma_deg"], np.degrees(np.sqrt(np.diag(C[:3, :3]))), rtol=1e-12)
    # the estimate is within a few sigma of the truth
    assert np.all(np.abs(np.asarray(doc["translation"]) - t) < 5 * np.asarray(doc["sigma_translation"]))
    status, out, _ = run(["fit", str(p), "--pose"], capsys)
    assert "translation t (r' = R r + t)" in out and "3N - 6 = 69" in out and "1-sigma of t" in out
    status, _, err = run(["fit", str(p), "--pose", "--method", "fns"], capsys)
    assert status == 2 and "--pose is estimated by gtsam-lm only" in err


def test_fit_chi2_check_flags_wrong_covariances(problem, tmp_path, capsys):
    """Covariances 100x too small make 2J ~ 100 (3N - 3): p ~ 0, flagged; 100x too large: p ~ 1."""
    for factor, word in ((0.01, "too large"), (100.0, "too small")):
        p = tmp_path / f"f{factor}.csv"
        write_csv(p, problem["r"], problem["rp"], factor * problem["V"], factor * problem["Vp"])
        _, out, _ = run(["fit", str(p), "--json"], capsys)
        assert word in json.loads(out)["chi2_check"]
    _, out, _ = run(["fit", str(tmp_path / "f0.01.csv")], capsys)
    assert "too large" in out


@pytest.mark.filterwarnings("ignore::gtsam_rotfit.core.exceptions.ConvergenceWarning")
@pytest.mark.parametrize("method", ["fns", "renormalization"])
def test_fit_tol_and_max_iter_are_passed_to_the_iterative_methods(csv_file, problem, method, capsys):
    import warnings

    status, out, _ = run(["fit", str(csv_file), "--method", method, "--tol", "1e-3", "--max-iter", "2", "--json"],
                         capsys)
    doc = json.loads(out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        ref = getattr(gr, method)(problem["r"], problem["rp"], problem["V"], problem["Vp"], tol=1e-3, max_iter=2)
    assert status == (0 if ref.converged else 1) and doc["method"] == method  # exit 1: not converged
    assert np.allclose(doc["matrix"], ref.R, atol=1e-15) and doc["iterations"] == ref.iterations
    assert doc["converged"] is ref.converged and doc["message"] == ref.message


@pytest.mark.filterwarnings("ignore::gtsam_rotfit.core.exceptions.ConvergenceWarning")
@pytest.mark.parametrize("pose", [False, True])
def test_fit_max_iter_is_the_lm_iteration_limit_of_gtsam_lm(csv_file, problem, pose, capsys):
    import warnings

    from gtsam_rotfit.factors.fit import default_lm_params

    argv = ["fit", str(csv_file), "--max-iter", "1", "--json"] + (["--pose"] if pose else ["--method", "gtsam-lm"])
    status, out, _ = run(argv, capsys)
    doc = json.loads(out)
    lm = default_lm_params()
    lm.setMaxIterations(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        ref = (gr.fit_pose if pose else gr.fit_rotation)(problem["r"], problem["rp"], problem["V"], problem["Vp"],
                                                         params=lm)
    assert status == (0 if ref.converged else 1) and doc["method"] == "gtsam-lm"  # exit 1: not converged
    assert doc["iterations"] == ref.iterations <= 1 and doc["message"] == ref.message
    # the start is the numpy ML estimate (fns, pose_ml), which LM only verifies
    assert "LM: 0 iterations" in doc["message"]


@pytest.mark.parametrize("argv, match", [
    (["--method", "svd", "--tol", "1e-6"], "--tol do not apply to --method svd"),
    (["--method", "svd", "--max-iter", "5"], "--max-iter do not apply to --method svd"),
    (["--method", "svd", "--tol", "1e-6", "--max-iter", "5"], "--tol and --max-iter do not apply"),
    (["--method", "gtsam-lm", "--tol", "1e-6"], "--tol does not apply to gtsam-lm"),
    (["--pose", "--tol", "1e-6"], "--tol does not apply to gtsam-lm"),
])
def test_fit_options_the_method_does_not_use_are_usage_errors(csv_file, argv, match, capsys):
    """Not silently ignored: exit 2 with one line naming the option."""
    status, out, err = run(["fit", str(csv_file), *argv], capsys)
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("gtsam-rotfit fit: error: ") and match in err


def test_fit_methods_are_the_experiments():
    from gtsam_rotfit.cli.fit import _estimator
    from gtsam_rotfit.cli.fit_parser import FIT_METHODS
    from gtsam_rotfit.cli.parser import build_parser
    from gtsam_rotfit.experiment import METHODS, PEERS
    from gtsam_rotfit.experiment.config import estimator

    assert sorted(FIT_METHODS) == sorted(METHODS) and FIT_METHODS[0] == "fns"
    assert all(_estimator(m, pose=False) is estimator(m) for m in FIT_METHODS)
    sub = build_parser()._subparsers._group_actions[0].choices
    assert tuple(sub["experiment"]._option_string_actions["--methods"].choices) == METHODS + PEERS
    assert tuple(sub["fit"]._option_string_actions["--method"].choices) == FIT_METHODS


def test_csv_columns_in_any_order_with_comments(problem, tmp_path):
    cols = list(CSV_COLUMNS)
    perm = np.random.default_rng(0).permutation(len(cols))
    src = tmp_path / "a.csv"
    write_csv(src, problem["r"], problem["rp"], problem["V"], problem["Vp"])
    rows = [ln.split(",") for ln in src.read_text().splitlines()]
    dst = tmp_path / "b.csv"
    dst.write_text(
        "# shuffled\n\n" + "\n".join(",".join(row[k] for k in perm) for row in rows) + "\n\n# end\n"
    )
    a, b = read_pairs(src), read_pairs(dst)
    for name in ("r", "r_prime", "cov", "cov_prime"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert b.lines.tolist() == list(range(4, 4 + 25))


HEADER = ",".join(CSV_COLUMNS)
ROW = "0.1,0.2,3.0,0.12,0.18,3.01,1e-4,0,0,1e-4,0,2.5e-3,1e-4,0,0,1e-4,0,2.5e-3"


@pytest.mark.parametrize(
    "text, where, match",
    [
        ("", "bad.csv:", "empty file"),
        ("# only a comment\n", "bad.csv:", "empty file"),
        (HEADER + "\n", "bad.csv:1:", "no"),
        (HEADER.replace(",zp", "") + "\n" + ROW + "\n", "bad.csv:1:", "missing column zp"),
        (HEADER.replace("cov_yz", "cov_zy") + "\n", "bad.csv:1:", "unknown column 'cov_zy'"),
        (ROW + "\n" + ROW + "\n", "bad.csv:1:1:", "header"),
        (HEADER + ",x\n", "bad.csv:1:19:", "appears twice"),
        (HEADER + "\n" + ROW + "\n" + ROW.replace("3.01", "abc") + "\n", "bad.csv:3:6:", "column 'zp', got 'abc'"),
        (HEADER + "\n" + ROW + "\n" + ROW.replace("3.01", "nan") + "\n", "bad.csv:3:6:", "finite number in column 'zp'"),
        (HEADER + "\n" + ROW + "\n" + ROW.replace("0.12", "") + "\n", "bad.csv:3:4:", "empty cell"),
        (HEADER + "\n" + ROW + ",1\n", "bad.csv:2:", "expected 18 comma-separated values"),
        (HEADER + "\n" + ROW + "\n" + ROW[:20], "bad.csv:3:", "truncated"),
    ],
)
def test_malformed_csv_one_line_error_exit_2(text, where, match, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(FileFormatError) as e:
        read_pairs("bad.csv")
    assert str(e.value).startswith(where) and match in str(e.value), str(e.value)
    status, out, err = run(["fit", "bad.csv"], capsys)
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("gtsam-rotfit fit: error: " + where) and match in err, err


def test_bad_covariance_names_the_line(problem, tmp_path, capsys):
    V = problem["V"].copy()
    V[7] = -V[7]  # not positive semidefinite
    p = tmp_path / "neg.csv"
    write_csv(p, problem["r"], problem["rp"], V, problem["Vp"], comment="one comment line")
    status, _, err = run(["fit", str(p)], capsys)
    # line 1 comment, line 2 header, pair 7 on line 10
    assert status == 2 and err.count("\n") == 1
    assert f"{p}:10:" in err and "positive semidefinite" in err and "cov_*" in err, err


def test_too_few_pairs(problem, tmp_path, capsys):
    p = tmp_path / "two.csv"
    write_csv(p, problem["r"][:2], problem["rp"][:2], problem["V"][:2], problem["Vp"][:2])
    status, _, err = run(["fit", str(p)], capsys)
    assert status == 2 and "at least 3 point pairs, got 2" in err


def test_degenerate_geometry_is_bad_input_exit_2(tmp_path, capsys):
    """Data whose geometry does not determine R are bad input (exit 2, as the
    help says), and the message names the file once."""
    t = np.linspace(1, 2, 5)[:, None] * np.array([[1.0, 2.0, 3.0]])
    p = tmp_path / "line.csv"
    write_csv(p, t, t, np.eye(3) * 1e-4, np.eye(3) * 1e-4)
    q = tmp_path / "line.npz"
    np.savez(q, r=t, r_prime=t, cov=np.eye(3) * 1e-4, cov_prime=np.eye(3) * 1e-4)
    for path, extra in ((p, []), (q, []), (q, ["--pose"]), (q, ["--similarity"])):
        status, out, err = run(["fit", str(path), *extra], capsys)
        assert status == 2 and out == "" and err.count("\n") == 1, (extra, err)
        assert "one line" in err and err.count(str(path)) == 1, err


def _npz(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "case, match",
    [
        ("missing", "missing array cov_prime"),
        ("shape", "array 'r_prime': expected shape (25, 3) to match 'r', got (24, 3)"),
        ("covshape", "array 'cov': expected shape (25, 3, 3) or (3, 3), got (25, 3)"),
        ("nan", "array 'cov': expected finite numbers, got NaN or inf at index 4"),
        ("text", "array 'r': expected numbers"),
        ("truncated", "truncated or corrupt archive"),
        ("notzip", "not an NPZ archive"),
        ("empty", "empty arrays"),
    ],
)
def test_malformed_npz(case, match, problem, tmp_path, capsys):
    a = dict(r=problem["r"], r_prime=problem["rp"], cov=problem["V"], cov_prime=problem["Vp"])
    p = tmp_path / "bad.npz"
    if case == "missing":
        a.pop("cov_prime")
    elif case == "shape":
        a["r_prime"] = a["r_prime"][:-1]
    elif case == "covshape":
        a["cov"] = a["cov"][:, 0]
    elif case == "nan":
        a["cov"] = a["cov"].copy()
        a["cov"][4, 1, 1] = np.nan
    elif case == "text":
        a["r"] = np.array([["a", "b", "c"]] * 25)
    elif case == "empty":
        a = {k: np.zeros((0, 3)) for k in ("r", "r_prime")} | {k: np.zeros((0, 3, 3)) for k in ("cov", "cov_prime")}
    _npz(p, **a)
    if case == "truncated":
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])
    elif case == "notzip":
        p.write_text("hello")
    status, out, err = run(["fit", str(p)], capsys)
    assert status == 2 and out == "" and err.count("\n") == 1, err
    assert f"{p}: " in err and match in err, err


def test_missing_file_and_directory(tmp_path, capsys):
    status, _, err = run(["fit", str(tmp_path / "nope.csv")], capsys)
    assert status == 2 and "no such file" in err
    status, _, err = run(["fit", str(tmp_path)], capsys)
    assert status == 2 and "directory" in err


def test_malformed_file_via_console_script_has_no_traceback(tmp_path):
    """The installed console script, in a fresh process: one line on stderr, status 2."""
    p = tmp_path / "bad.csv"
    p.write_text(HEADER + "\n" + ROW.replace("0.2,", "x,", 1) + "\n")
    exe = os.path.join(os.path.dirname(sys.executable), "gtsam-rotfit")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "gtsam_rotfit.cli"]
    res = subprocess.run(cmd + ["fit", str(p)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr == f"gtsam-rotfit fit: error: {p}:2:2: expected a number in column 'y', got 'x'\n"


def test_python_dash_m_entry(tmp_path, csv_file):
    res = subprocess.run([sys.executable, "-m", "gtsam_rotfit.cli", "fit", str(csv_file), "--json"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and json.loads(res.stdout)["pairs"] == 25


def test_zipfile_that_is_not_npz(tmp_path, capsys):
    p = tmp_path / "x.npz"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("readme.txt", "hi")
    status, _, err = run(["fit", str(p)], capsys)
    assert status == 2 and "missing arrays r, r_prime, cov, cov_prime" in err


# -------------------------------------------------------------------- plot
@pytest.fixture(scope="module")
def saved_results(tmp_path_factory):
    from tests.experiment.test_runner import GaussianSource

    from gtsam_rotfit.experiment import ExperimentConfig, run_experiment

    res = run_experiment(ExperimentConfig(sigmas=(0.5, 1.0), trials=20, methods=("svd", "fns")),
                         source=GaussianSource())
    folder = tmp_path_factory.mktemp("saved")
    res.save(folder)
    return folder, res


def test_plot_replots_saved_results(saved_results, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    folder, res = saved_results
    status, out, err = run(["plot", str(folder / "results.json"), "-o", str(tmp_path), "--format", "svg"], capsys)
    assert status == 0, err
    assert (tmp_path / "rms.svg").stat().st_size > 1000
    assert res.markdown_table() in out


def test_plot_without_matplotlib_says_what_to_install(saved_results, capsys, monkeypatch):
    from gtsam_rotfit.cli import plot

    monkeypatch.setattr(plot, "matplotlib_available", lambda: False)
    status, _, err = run(["plot", str(saved_results[0])], capsys)
    assert status == 1 and err.count("\n") == 1 and "pip install 'gtsam_rotfit[plot]'" in err


def test_plot_bad_results_file(tmp_path, capsys):
    p = tmp_path / "r.json"
    p.write_text("[]")
    status, _, err = run(["plot", str(p)], capsys)
    assert status == 2 and "expected a results JSON" in err


# ---------------------------------------------------------------- progress
def test_progress_bar():
    buf = io.StringIO()
    bar = ProgressBar("run", stream=buf, width=10, interval=0.0)
    for k in range(5):
        bar(k, 4) if k <= 4 else None
    text = buf.getvalue()
    assert text.endswith("\n") and text.count("\n") == 1
    assert "[##########] 4/4" in text and "[#####.....] 2/4" in text and "ETA" in text
    bar(4, 4)  # after the end: silent
    assert buf.getvalue() == text


def test_progress_bar_is_rate_limited():
    buf = io.StringIO()
    bar = ProgressBar("run", stream=buf, width=10, interval=3600.0)
    for k in range(100):
        bar(k, 100)
    bar(100, 100)
    assert buf.getvalue().count("\r") == 2  # the first draw and the end
