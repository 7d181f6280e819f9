"""``gtsam-rotfit experiment`` end to end (tiny run on the real stereo pipeline)."""

from __future__ import annotations

import json

import numpy as np


from gtsam_rotfit.cli import main
from gtsam_rotfit.experiment import ExperimentResults


def test_experiment_writes_results_tables_and_figures(tmp_path, capsys):
    out = tmp_path / "exp"
    status = main(["experiment", "-n", "6", "-s", "0.5,1", "-m", "svd", "fns", "-j", "1", "-o", str(out),
                   "--no-progress", "--seed", "3"])
    stdout, stderr = capsys.readouterr()
    assert status == 0, stderr
    for name in ("results.json", "summary.csv", "trials.csv"):
        assert (out / name).exists()
    doc = json.loads((out / "results.json").read_text())
    assert doc["config"]["trials"] == 6 and doc["config"]["seed"] == 3 and doc["methods"] == ["svd", "fns"]
    assert doc["n_points"] == 121 and doc["scene"]["kind"] == "stereo"
    res = ExperimentResults.load(out)
    assert res.markdown_table() in stdout
    assert "predicted (eq. 47)" in stdout and "vertical : horizontal : depth" in stdout
    assert "wall time" in stdout
    if (out / "rms.png").exists():  # matplotlib installed
        assert (out / "scene.png").stat().st_size > 10_000
        assert (out / "rms.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the same seed on two jobs gives the same trials
    status = main(["experiment", "-n", "6", "-s", "0.5,1", "-m", "svd", "fns", "-j", "2", "-o", str(tmp_path / "b"),
                   "--no-progress", "--seed", "3", "--no-plot"])
    capsys.readouterr()
    assert status == 0
    assert np.array_equal(ExperimentResults.load(tmp_path / "b").sq_error, res.sq_error)
    assert not (tmp_path / "b" / "rms.png").exists()


def test_experiment_progress_bar_on_request(tmp_path, capsys):
    status = main(["experiment", "-n", "3", "-s", "1", "-m", "svd", "-j", "1", "-o", str(tmp_path), "--progress",
                   "--no-plot"])
    _, err = capsys.readouterr()
    assert status == 0 and "experiment [" in err and "1/1" in err


def test_experiment_bad_scene_is_a_one_line_error(tmp_path, capsys):
    status = main(["experiment", "-n", "3", "-s", "1", "-m", "svd", "-o", str(tmp_path), "--grid-points", "4",
                   "--no-plot", "--no-progress"])
    _, err = capsys.readouterr()
    assert status == 2 and err.strip().splitlines()[-1].startswith("gtsam-rotfit experiment: error: Expected an odd")


def test_experiment_output_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    status = main(["experiment", "-n", "3", "-s", "1", "-o", str(f)])
    assert status == 2 and "expected an output folder" in capsys.readouterr().err
