"""``gtsam-rotfit fit --similarity``."""

from __future__ import annotations

import json

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.cli import main
from gtsam_rotfit.io import write_csv

from helpers import make_similarity


def run(argv, capsys):
    status = main(argv)
    out, err = capsys.readouterr()
    return status, out, err


@pytest.fixture(scope="module")
def data():
    return make_similarity(np.random.default_rng(7), n=20, s=2.5)


@pytest.fixture
def csv_file(data, tmp_path):
    p = tmp_path / "pairs.csv"
    write_csv(p, data["r"], data["rp"], data["V"], data["Vp"], comment="r' = s R r + t")
    return p


def test_fit_similarity_text(csv_file, data, capsys):
    status, out, _ = run(["fit", "--similarity", str(csv_file)], capsys)
    assert status == 0
    est = gr.similarity_ml(data["r"], data["rp"], data["V"], data["Vp"])
    assert "similarity r' = s R r + t" in out and f"{est.s:.12g}" in out
    assert "3N - 7 = 53 degrees of freedom" in out and "converged: yes" in out
    assert "1-sigma of s" in out


@pytest.mark.parametrize("method,expect", [(None, "ml"), ("gtsam-lm", "gtsam-lm"), ("svd", "umeyama")])
def test_fit_similarity_json(csv_file, data, capsys, method, expect):
    argv = ["fit", "--similarity", "--json", str(csv_file)] + (["--method", method] if method else [])
    status, out, _ = run(argv, capsys)
    assert status == 0
    rep = json.loads(out)
    assert rep["model"] == "similarity" and rep["method"] == expect and rep["dof"] == 3 * 20 - 7
    est = gr.similarity_ml(data["r"], data["rp"], data["V"], data["Vp"])
    tol = 1e-9 if expect != "umeyama" else 0.05  # Umeyama: a different estimate, within a few sd
    assert abs(rep["scale"] / est.s - 1) < tol
    if expect == "umeyama":
        assert rep["covariance"] is None and rep["sigma_scale_ppm"] is None
    else:
        assert np.asarray(rep["covariance"]).shape == (7, 7)
        np.testing.assert_allclose(rep["sigma_translation"], np.sqrt(np.diag(est.translation_covariance)), rtol=0.05)


def test_fit_similarity_usage_errors(csv_file, capsys):
    status, _, err = run(["fit", "--similarity", "--pose", str(csv_file)], capsys)
    assert status == 2 and "--pose and --similarity exclude each other" in err
    status, _, err = run(["fit", "--similarity", "--method", "renormalization", str(csv_file)], capsys)
    assert status == 2 and "--similarity is estimated by" in err


def test_fit_similarity_degenerate_and_bad_files(tmp_path, capsys):
    n = 6
    r = np.outer(np.arange(n, dtype=float), [1.0, 2.0, 2.0])  # one line
    V = np.tile(np.eye(3) * 1e-4, (n, 1, 1))
    p = tmp_path / "line.csv"
    write_csv(p, r, 2.0 * r + 1.0 + np.random.default_rng(0).normal(size=(n, 3)), V, V)
    status, _, err = run(["fit", "--similarity", str(p)], capsys)
    assert status == 2 and "one line" in err and "unobservable" in err and err.count(str(p)) == 1
    V[3] = -V[3]
    q = tmp_path / "bad.csv"
    write_csv(q, np.random.default_rng(1).normal(size=(n, 3)), np.random.default_rng(2).normal(size=(n, 3)), V,
              np.abs(V))
    status, _, err = run(["fit", "--similarity", str(q)], capsys)
    assert status == 2 and "positive semidefinite" in err and "line" in err


def test_fit_similarity_not_converged_exits_1_with_the_report(csv_file, capsys):
    status, out, err = run(["fit", "--similarity", "--max-iter", "1", str(csv_file)], capsys)
    assert status == 1 and "converged: NO" in out and "did not converge" in err
    assert "ConvergenceWarning" not in err  # reported once, not also as a Python warning
