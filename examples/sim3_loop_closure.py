"""A monocular-style Sim(3) pose graph with a loop closure.

    python examples/sim3_loop_closure.py [--keyframes 16] [--landmarks 40] [--seed 0]

A camera drives once around a circle of radius 10 m. Monocular visual
odometry gives consecutive relative poses whose scale silently drifts (each
keyframe's local map is 2.5% larger than the previous one's, while the
odometry claims no scale change), so the dead-reckoned loop does not close
and comes back at the wrong size. At the last keyframe the landmarks seen at
the first keyframe are recognised: each landmark is known in both
keyframes' local (drifted) units, with depth-elongated covariances
(monocular/stereo depth error 6x lateral, growing with depth^2).

Keyframe poses are ``gtsam.Similarity3`` (world-from-keyframe: X = S_k p_k for
a point p_k in keyframe k's local units). The graph: a prior on S_0, stock
``BetweenFactorSimilarity3`` odometry, and the loop closure as

(a) nothing (dead reckoning),
(b) :class:`gtsam_rotfit.SimilarityPointSetBetweenFactor` on the landmarks
    with their covariances (the exact ML loop-closure term),
(c) a stock ``BetweenFactorSimilarity3`` from the Umeyama alignment of the
    landmarks with a fixed isotropic noise (the common practice),
(d) a stock ``BetweenFactorSimilarity3`` from :func:`gtsam_rotfit.similarity_ml`
    with its 7x7 covariance (the ML estimate as a Gaussian measurement).
"""

from __future__ import annotations

import argparse
import math

import gtsam
import numpy as np

import gtsam_rotfit as gr


def yaw(theta) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ray_covariances(p, lateral, depth_ratio):
    """Covariances of points p (N, 3) in a camera frame (camera at the origin):
    lateral sd ``lateral * (depth / 5)^2``, ``depth_ratio`` times that along the ray."""
    dist = np.linalg.norm(p, axis=1)
    u = p / dist[:, None]
    sl = lateral * (dist / 5.0) ** 2
    sd = depth_ratio * sl
    return sl[:, None, None] ** 2 * np.eye(3) + (sd**2 - sl**2)[:, None, None] * np.einsum("ni,nj->nij", u, u)


def sample(rng, V):
    return np.einsum("nij,nj->ni", np.linalg.cholesky(V), rng.standard_normal(V.shape[:2]))


def positions(values, keys):
    """Keyframe centres in the world: S_k applied to the local origin."""
    return np.array([values.atSimilarity3(k).transformFrom(np.zeros(3)) for k in keys])


def lm_params():
    """LM settings as the package's fits use them (relative tolerance 1e-10, no absolute one)."""
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(0.0)
    p.setMaxIterations(100)
    return p


def main(keyframes=16, landmarks=40, seed=0):
    rng = np.random.default_rng(seed)
    n = keyframes
    X = gtsam.symbol_shorthand.X
    # ground truth: camera k at angle 2 pi k / n on the circle (last one back
    # near the start), looking outwards (x forward); local scale drift 1.025^k
    theta = 2 * math.pi * np.arange(n) / n * (1 - 0.5 / n)
    centres = np.stack([10 * np.cos(theta), 10 * np.sin(theta), np.zeros(n)], axis=1)
    Rk = [yaw(th) for th in theta]
    drift = 1.025 ** np.arange(n)
    truth = [gtsam.Similarity3(gtsam.Rot3(Rk[k]), centres[k] / drift[k], drift[k]) for k in range(n)]

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorSimilarity3(X(0), truth[0], gtsam.noiseModel.Isotropic.Sigma(7, 1e-6)))
    odo_sd = np.r_[[0.003] * 3, [0.02] * 3, 0.03]  # rad, local units, log-scale
    odo_noise = gtsam.noiseModel.Diagonal.Sigmas(odo_sd)
    initial = gtsam.Values()
    initial.insert(X(0), truth[0])
    est = truth[0]
    for k in range(n - 1):
        rel = truth[k].between(truth[k + 1])
        # the odometry misses the scale drift (claims s = 1) and is noisy
        meas = gtsam.Similarity3(rel.rotation(), rel.translation() * rel.scale(), 1.0)
        meas = meas.retract(rng.normal(size=7) * odo_sd * 0.3)
        graph.add(gtsam.BetweenFactorSimilarity3(X(k), X(k + 1), meas, odo_noise))
        est = est.compose(meas)
        initial.insert(X(k + 1), est)

    # loop closure: landmarks ahead of camera 0, also seen by the last camera
    Pw = centres[0] + Rk[0] @ np.array([6.0, 0.0, 0.0]) + rng.uniform(-1, 1, (landmarks, 3)) * [1.5, 3.0, 1.5]
    local = [np.array([truth[k].inverse().transformFrom(p) for p in Pw]) for k in (0, n - 1)]
    covs = [ray_covariances(p, 0.01 / s, 6.0) for p, s in zip(local, (drift[0], drift[-1]))]
    obs = [p + sample(rng, V) for p, V in zip(local, covs)]

    ml = gr.similarity_ml(obs[1], obs[0], covs[1], covs[0])  # r_0 = S_0^-1 S_last r_last
    um = gr.umeyama_similarity(obs[1], obs[0])
    variants = {
        "(a) odometry only": [],
        "(b) SimilarityPointSetBetweenFactor": [gr.SimilarityPointSetBetweenFactor(X(0), X(n - 1), obs[0], obs[1],
                                                                                   covs[0], covs[1])],
        "(c) Umeyama + isotropic Between": [gtsam.BetweenFactorSimilarity3(
            X(0), X(n - 1), um.similarity3, gtsam.noiseModel.Diagonal.Sigmas(np.r_[[0.01] * 3, [0.05] * 3, 0.01]))],
        "(d) similarity_ml + its covariance": [gtsam.BetweenFactorSimilarity3(
            X(0), X(n - 1), ml.similarity3, gtsam.noiseModel.Gaussian.Covariance(np.array(ml.covariance)))],
    }
    true_rel = truth[0].between(truth[-1])
    print(f"{n} keyframes around a 10 m circle, scale drift 2.5%/keyframe (x{drift[-1]:.3f} at the end), "
          f"{landmarks} loop-closure landmarks")
    print(f"loop-closure similarity (last -> first keyframe): true s = {true_rel.scale():.5f}; "
          f"ML s = {ml.s:.5f} +- {ml.s * math.sqrt(ml.covariance[6, 6]):.5f}, Umeyama s = {um.s:.5f}")
    print(f"\n{'loop closure':40s} {'RMS position error (m)':>24s} {'last keyframe scale':>20s}")
    for name, extra in variants.items():
        g = gtsam.NonlinearFactorGraph(graph)
        for f in extra:
            g.add(f)
        out = gtsam.LevenbergMarquardtOptimizer(g, initial, lm_params()).optimize() if extra else initial
        err = np.linalg.norm(positions(out, [X(k) for k in range(n)]) - centres, axis=1)
        s_last = out.atSimilarity3(X(n - 1)).scale()
        print(f"{name:40s} {math.sqrt(np.mean(err**2)):24.4f} {s_last:14.4f} (true {drift[-1]:.4f})")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keyframes", type=int, default=16)
    p.add_argument("--landmarks", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    main(a.keyframes, a.landmarks, a.seed)
