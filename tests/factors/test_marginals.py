"""Monte Carlo: the covariance of the GTSAM estimates agrees with the
Marginals covariance and with the KCR bound within Monte Carlo error.

Statistic: with C the predicted covariance and S = (1/n) sum delta delta^T the
Monte Carlo second moment of the errors delta = Log(R_true^T R_hat) (right
tangent; the ML bias is O(sigma^2), negligible against the spread), the
diagonal of C^-1/2 S C^-1/2 has entries distributed as chi-square(n)/n: mean
1, standard deviation sqrt(2/n). Each must be within 4 sqrt(2/n) of 1 (a
per-entry false-alarm probability of 6e-5); the same statistic rejects a
covariance 30% too large or too small (checked, so the test has power).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

import gtsam_rotfit as gr

from helpers import Scene


def _whitened_diag(S, C):
    W = np.linalg.inv(np.linalg.cholesky(C))
    return np.diag(W @ S @ W.T)


def _agrees(S, C, n):
    return bool(np.all(np.abs(_whitened_diag(S, C) - 1.0) < 4.0 * np.sqrt(2.0 / n)))


def _rotation_mc(n, seed=0, N=50, sigma=0.005):
    rng = np.random.default_rng(seed)
    scene = Scene(rng, N, sigma=sigma)
    deltas, covs = [], []
    for _ in range(n):
        r, rp, V, Vp = scene.data(rng)
        est = gr.fit_rotation(r, rp, V, Vp)
        deltas.append(gtsam.Rot3.Logmap(gtsam.Rot3(scene.R.T @ est.R)))
        covs.append(est.covariance)
    d = np.array(deltas)
    kcr = gr.kcr_bound(scene.pts, scene.pts_prime, scene.V, scene.Vp, scene.R).covariance
    return d.T @ d / n, np.mean(covs, axis=0), kcr


def _check_rotation(n, seed):
    S, C_marg, C_kcr = _rotation_mc(n, seed)
    assert _agrees(S, C_marg, n), _whitened_diag(S, C_marg)
    assert _agrees(S, C_kcr, n), _whitened_diag(S, C_kcr)
    # power: a covariance 30% off is rejected by the same statistic
    assert not _agrees(S, 1.3 * C_marg, n) and not _agrees(S, C_marg / 1.3, n)


def test_mc_rotation_covariance_matches_marginals_and_kcr():
    _check_rotation(1000, seed=0)  # ~4 s


@pytest.mark.slow
def test_mc_rotation_covariance_matches_marginals_and_kcr_large():
    _check_rotation(10000, seed=1)


def _pose_mc(n, seed, N=30):
    rng = np.random.default_rng(seed)
    scene = Scene(rng, N, t=[0.5, -0.3, 0.2], spread=3.0)
    T = gtsam.Pose3(gtsam.Rot3(scene.R), scene.t)
    deltas, covs = [], []
    for _ in range(n):
        r, rp, V, Vp = scene.data(rng)
        est = gr.fit_pose(r, rp, V, Vp)
        deltas.append(gtsam.Pose3.Logmap(T.between(est.pose3)))  # Pose3 tangent (omega, v)
        covs.append(est.covariance)
    d = np.array(deltas)
    return d.T @ d / n, np.mean(covs, axis=0)


def test_mc_pose_covariance_matches_marginals():
    n = 600
    S, C = _pose_mc(n, seed=3)
    assert _agrees(S, C, n), _whitened_diag(S, C)
    assert not _agrees(S, 1.3 * C, n)


@pytest.mark.slow
def test_mc_pose_covariance_matches_marginals_large():
    n = 6000
    S, C = _pose_mc(n, seed=4)
    assert _agrees(S, C, n), _whitened_diag(S, C)
