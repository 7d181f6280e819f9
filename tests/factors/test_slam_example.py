"""The stereo SLAM example runs, and the anisotropic between factors beat the
same graph with isotropic point noise against ground truth."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "slam_stereo.py"


def _load():
    spec = importlib.util.spec_from_file_location("slam_stereo", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_slam_example_beats_isotropic_point_noise():
    out = _load().main(n_poses=8, n_landmarks=100, trials=3, seed=1, verbose=False)
    a, i, o, e = out["anisotropic"], out["isotropic"], out["odometry"], out["exact (stock)"]
    # RMS over 3 trials; measured ratios ~0.3 (see the example's docstring),
    # asserted with a wide margin
    assert a[0] < 0.8 * i[0] and a[1] < 0.8 * i[1], out
    assert a[0] < 0.2 * o[0], out  # the landmarks do help
    assert e[0] <= 1.5 * a[0], out  # the exact ML reference is at least as good, roughly


@pytest.mark.slow
def test_slam_example_default_size():
    out = _load().main(verbose=False)
    a, i = out["anisotropic"], out["isotropic"]
    assert a[0] < 0.5 * i[0] and a[1] < 0.5 * i[1], out
