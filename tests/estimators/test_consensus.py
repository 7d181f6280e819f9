"""The batched geometry of the consensus (estimators/hypotheses.py) and its
adaptive count (estimators/consensus.py): closed forms and distances against
independent per-hypothesis solves, Gauss-Newton against the weighted
least-squares minimum, the hypothesis count formula, bad parameters."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtsam_rotfit.estimators.consensus import RansacParams, required_hypotheses
from gtsam_rotfit.estimators.hypotheses import MODELS, align_batch, mahalanobis2_batch, refine_batch

EPS = np.finfo(float).eps


def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, 3, 3))
    return scale * (A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3))


def _angle(Ra, Rb):
    return np.linalg.norm(Rotation.from_matrix(Ra @ Rb.T).as_rotvec())


@pytest.mark.parametrize("model", sorted(MODELS))
def test_align_batch_recovers_noise_free_models(model):
    """Umeyama/Kabsch closed forms, batched: exact on noise-free samples (to
    ~eps times the condition of the sample)."""
    rng = np.random.default_rng(1)
    H, m = 50, MODELS[model][1] + 2
    R = Rotation.random(H, random_state=2).as_matrix()
    t = np.zeros((H, 3)) if model == "rotation" else rng.normal(size=(H, 3))
    s = rng.uniform(0.5, 2.0, H) if model == "similarity" else np.ones(H)
    A = rng.normal(size=(H, m, 3))
    B = s[:, None, None] * np.einsum("hij,hmj->hmi", R, A) + t[:, None]
    Re, te, se = align_batch(A, B, model)
    assert max(_angle(Re[h], R[h]) for h in range(H)) < 1e3 * EPS
    np.testing.assert_allclose(te, t, atol=1e3 * EPS)
    np.testing.assert_allclose(se, s, rtol=1e3 * EPS)


def test_mahalanobis2_batch_matches_a_solve_per_pair():
    rng = np.random.default_rng(3)
    H, n = 5, 9
    R = Rotation.random(H, random_state=4).as_matrix()
    t, s = rng.normal(size=(H, 3)), rng.uniform(0.5, 2.0, H)
    r, rp = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    V, Vp = _spd(rng, n), _spd(rng, n)
    d2 = mahalanobis2_batch(R, t, s, r, rp, V, Vp)
    for h in range(H):
        for a in range(n):
            e = rp[a] - s[h] * R[h] @ r[a] - t[h]
            ref = e @ np.linalg.solve(Vp[a] + s[h] ** 2 * R[h] @ V[a] @ R[h].T, e)
            assert d2[h, a] == pytest.approx(ref, rel=1e4 * EPS)


@pytest.mark.parametrize("model", sorted(MODELS))
def test_refine_batch_reaches_the_weighted_least_squares_minimum(model):
    """With V0[r] = 0 the weights do not depend on the model, so Gauss-Newton
    converges to the minimum of the weighted cost: no step of 1e-6 in any
    parameter direction lowers it (independent check by perturbation)."""
    rng = np.random.default_rng(5)
    H, m = 4, 6
    R = Rotation.random(H, random_state=6).as_matrix()
    t = np.zeros((H, 3)) if model == "rotation" else rng.normal(size=(H, 3))
    s = rng.uniform(0.5, 2.0, H) if model == "similarity" else np.ones(H)
    A = rng.normal(size=(H, m, 3))
    Vp = _spd(rng, H * m, 0.01).reshape(H, m, 3, 3)
    B = s[:, None, None] * np.einsum("hij,hmj->hmi", R, A) + t[:, None] + 0.05 * rng.normal(size=(H, m, 3))
    R0, t0, s0 = align_batch(A, B, model)
    R1, t1, s1 = refine_batch(R0, t0, s0, A, B, 0 * Vp, Vp, model, 10)
    dim = MODELS[model][0]
    for h in range(H):
        def cost(Rh, th, sh):
            e = B[h] - sh * A[h] @ Rh.T - th
            return np.einsum("ai,aij,aj->", e, np.linalg.inv(Vp[h]), e)

        f0 = cost(R1[h], t1[h], s1[h])
        for k in range(dim):
            for sign in (-1.0, 1.0):
                d = np.zeros(7)
                d[k] = sign * 1e-6
                Rp = Rotation.from_rotvec(d[:3]).as_matrix() @ R1[h]
                assert cost(Rp, t1[h] + d[3:6], s1[h] * np.exp(d[6])) > f0 - 1e-9 * max(f0, 1.0)


def test_required_hypotheses_formula_and_edges():
    # k = log(1 - p) / log(1 - w^m): w = 0.5, m = 3, p = 0.999 -> 51.7 -> 52
    assert required_hypotheses(0.5, 3, 0.999, 10_000) == 52
    assert required_hypotheses(1.0, 3, 0.999, 100) == 1
    assert required_hypotheses(0.0, 3, 0.999, 100) == 100
    assert required_hypotheses(0.01, 3, 0.999, 2000) == 2000


def test_ransac_params_reject_bad_values():
    with pytest.raises(ValueError, match="Expected `confidence` in"):
        RansacParams(confidence=1.0)
    with pytest.raises(ValueError, match="Expected `max_hypotheses`"):
        RansacParams(max_hypotheses=0)
    with pytest.raises(ValueError, match="Expected `threshold` > 0"):
        RansacParams(threshold=-1.0)
    assert RansacParams(threshold=4.0).c2 == 4.0
