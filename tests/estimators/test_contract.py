"""The estimator contract, applied to every estimator of the package.

Every estimator -- rotation (``svd_rotation``, ``renormalization``, ``fns``,
``fit_rotation``), pose (``pose_ml``, ``fit_pose``) and similarity
(``umeyama_similarity``, ``similarity_ml``, ``fit_similarity``) -- runs the same
checks, adapted to what it estimates (r' = s R r + t with s = 1 for a pose,
and also t = 0 for a rotation):

- noise-free recovery at edge angles (0, 90, 179.9 and 180 degrees about each
  coordinate axis and a skew one);
- a proper rotation, its quaternion, GTSAM object and frozen result agree;
- equivariance: rotating either side rotates the answer; for a pose and a
  similarity also translating either side; changing the unit of both sides
  (r, r' -> k r, k r', covariances k^2) scales t and leaves R and s; for a
  similarity also scaling one side scales s;
- covariance-scale invariance: covariances x 1e6 leave the estimate,
  divide the cost by 1e6 and multiply the reported covariance by 1e6;
- the isotropic limit: r exact and V0[r'] = sigma^2 I (and, for a rotation
  and a pose, equal isotropic covariances on both sides), where the ML
  estimate is the least-squares one, here an independent SVD solve.

Tolerances (rad for rotations, relative for s, times the lever arm
1 + max |r'| for t, whose error is a rotation error times the distance):

- noise-free recovery: 1e-12 rad and cost < 1e-20. The data are exact to
  ~1e-16 and O(1) in size; every solver ends in 3x3 / 4x4 eigen- or
  Cholesky solves of O(1)-conditioned matrices, a few hundred ulps.
  (The cost is ~|e|^2 / sigma^2 with |e| ~ 1e-15 and sigma ~ 1e-2: 1e-26.)
- agreement between two runs (equivariance, scale invariance, isotropic
  limit): the estimators that iterate stop once a step is below ``tol``
  = 1e-10 rad (relative for s), so each run ends within tol of the
  stationary point (Newton converges quadratically: in practice far
  closer), two runs within 2 tol, the closed forms within round-off;
  ``EQ_TOL`` = 1e-9 leaves 5x. The GTSAM fits stop once the remaining
  Gauss-Newton step is below ``STATIONARITY_TOL`` = 1e-6 standard
  deviations, so two runs agree within 2 STATIONARITY_TOL sqrt(lambda_max C),
  C the reported covariance (~2e-2 here: 4e-8 rad), 5x as well.
- costs: relative 1e-9 (the cost is a sum of positive terms, its round-off
  ~N eps relative; at the stationary point it moves by the square of the
  estimates' difference in standard deviations, <= (1e-5)^2 for the fits,
  against J ~ 20).

These are bounds, not fitted: measured, the largest error of any check is
below 1e-3 of its tolerance (the closed forms and the Newton solvers agree
to round-off, and the fits start from them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest

import gtsam_rotfit as gr
from gtsam_rotfit.factors.fit import STATIONARITY_TOL

from helpers import angle_between, make_similarity, random_rotation, rotation_about

EQ_TOL = 1e-9
AXES = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, -2, 0.5)]
ANGLES = [0.0, 90.0, 179.9, 180.0]
T = np.array([0.3, -0.5, 1.2])


@dataclass(frozen=True)
class Estimator:
    """An estimator of the package and what it estimates ('rotation',
    'pose' or 'similarity'); ``gtsam_fit`` for the factor-graph fits."""

    f: Callable
    kind: str
    gtsam_fit: bool = False

    def __call__(self, p):
        return self.f(p["r"], p["rp"], p["V"], p["Vp"])


ESTIMATORS = {
    "svd_rotation": Estimator(gr.svd_rotation, "rotation"),
    "renormalization": Estimator(gr.renormalization, "rotation"),
    "fns": Estimator(gr.fns, "rotation"),
    "fit_rotation": Estimator(gr.fit_rotation, "rotation", gtsam_fit=True),
    "pose_ml": Estimator(gr.pose_ml, "pose"),
    "fit_pose": Estimator(gr.fit_pose, "pose", gtsam_fit=True),
    "umeyama_similarity": Estimator(gr.umeyama_similarity, "similarity"),
    "similarity_ml": Estimator(gr.similarity_ml, "similarity"),
    "fit_similarity": Estimator(gr.fit_similarity, "similarity", gtsam_fit=True),
}


def _problem(est, rng, R=None, noise=True):
    """Pairs r' = s R X + t (+ noise) of the estimator's kind: s = 1 for a
    pose, s = 1 and t = 0 for a rotation."""
    s, t = {"rotation": (1.0, np.zeros(3)), "pose": (1.0, T), "similarity": (2.0, T)}[est.kind]
    return make_similarity(rng, R=R, s=s, t=t, noise=noise)


def _parts(e):
    """(R, s, t) of any estimate: s = 1 and t = 0 where it is not estimated."""
    return np.asarray(e.R), float(getattr(e, "s", 1.0)), np.asarray(getattr(e, "t", np.zeros(3)))


def _tol(est, e):
    """Agreement of two runs, rad (see the module docstring)."""
    if est.gtsam_fit:
        return 5 * 2 * STATIONARITY_TOL * float(np.sqrt(np.linalg.eigvalsh(e.covariance)[-1]))
    return EQ_TOL


def _assert_same(est, e, R, s, t, p, tol=None):
    """The estimate e is (R, s, t) to the tolerance of two runs."""
    tol = _tol(est, e) if tol is None else tol
    lever = 1.0 + float(np.abs(p["rp"]).max())
    Re, se, te = _parts(e)
    assert angle_between(Re, R) < tol
    assert abs(se - s) < tol * s
    assert np.abs(te - t).max() < tol * lever


@pytest.mark.parametrize("name", ESTIMATORS)
@pytest.mark.parametrize("angle", ANGLES)
@pytest.mark.parametrize("axis", AXES)
def test_no_noise_recovers_the_transform_at_edge_angles(name, angle, axis):
    est = ESTIMATORS[name]
    R = rotation_about(axis, angle)
    p = _problem(est, np.random.default_rng(1), R=R, noise=False)
    e = est(p)
    assert e.converged
    _assert_same(est, e, R, p["s"], p["t"], p, tol=1e-12)
    assert e.cost < 1e-20


@pytest.mark.parametrize("name", ESTIMATORS)
def test_result_is_a_proper_rotation_and_its_forms_agree(name):
    est = ESTIMATORS[name]
    e = est(_problem(est, np.random.default_rng(2)))
    R = np.asarray(e.R)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    assert np.linalg.norm(e.q) == pytest.approx(1.0, abs=1e-15)
    assert e.q[0] >= 0
    rot3 = {"rotation": lambda: e.rot3, "pose": lambda: e.pose3.rotation(),
            "similarity": lambda: e.similarity3.rotation()}[est.kind]()
    np.testing.assert_allclose(rot3.matrix(), R, atol=1e-15)
    q = rot3.toQuaternion()
    np.testing.assert_allclose(np.sign(q.w()) * np.array([q.w(), q.x(), q.y(), q.z()]), e.q, atol=1e-12)
    if est.kind != "rotation":  # GTSAM's object maps a point as the estimate does
        g = e.pose3 if est.kind == "pose" else e.similarity3
        x = np.array([0.4, -1.1, 2.5])
        _, s, t = _parts(e)
        np.testing.assert_allclose(g.transformFrom(x), s * R @ x + t, rtol=0, atol=1e-14)
    with pytest.raises(ValueError):
        e.R[0, 0] = 2.0  # results are frozen


def _moved(p, Q=np.eye(3), c=np.zeros(3), side="rp"):
    """The problem with one side x -> Q x + c (its covariances Q V Q^T)."""
    V = "V" if side == "r" else "Vp"
    return dict(p, **{side: p[side] @ Q.T + c, V: Q @ p[V] @ Q.T})


@pytest.mark.parametrize("name", ESTIMATORS)
def test_equivariance_moving_either_side_moves_the_answer(name):
    """r' -> Q r' + c gives (R, s, t) -> (Q R, s, Q t + c); r -> Q r + c gives
    (R Q^T, s, t - s R Q^T c). A rotation about the origin has no t: only Q."""
    est = ESTIMATORS[name]
    rng = np.random.default_rng(3)
    p = _problem(est, rng)
    e = est(p)
    R, s, t = _parts(e)
    Q = random_rotation(rng)
    c = np.zeros(3) if est.kind == "rotation" else rng.normal(size=3)
    e2 = est(_moved(p, Q, c, "rp"))
    _assert_same(est, e2, Q @ R, s, Q @ t + c, p)
    e3 = est(_moved(p, Q, c, "r"))
    _assert_same(est, e3, R @ Q.T, s, t - s * R @ Q.T @ c, p)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_equivariance_a_change_of_unit_scales_the_translation(name):
    """r, r' -> k r, k r' (covariances k^2) gives (R, s, k t), cost the same;
    for a similarity also r' -> k r' alone gives (R, k s, k t)."""
    est = ESTIMATORS[name]
    p = _problem(est, np.random.default_rng(4))
    e = est(p)
    R, s, t = _parts(e)
    k = 1e3
    e2 = est(dict(p, r=k * p["r"], rp=k * p["rp"], V=k**2 * p["V"], Vp=k**2 * p["Vp"]))
    _assert_same(est, e2, R, s, k * t, dict(p, rp=k * p["rp"]))
    assert e2.cost == pytest.approx(e.cost, rel=1e-9)
    if est.kind == "similarity":
        e3 = est(dict(p, rp=k * p["rp"], Vp=k**2 * p["Vp"]))
        _assert_same(est, e3, R, k * s, k * t, dict(p, rp=k * p["rp"]))
        assert e3.cost == pytest.approx(e.cost, rel=1e-9)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_covariance_scale_invariance(name):
    est = ESTIMATORS[name]
    p = _problem(est, np.random.default_rng(5))
    e = est(p)
    e2 = est(dict(p, V=1e6 * p["V"], Vp=1e6 * p["Vp"]))
    _assert_same(est, e2, *_parts(e), p)
    assert e2.cost == pytest.approx(e.cost / 1e6, rel=1e-9)
    if e.covariance is not None:
        # evaluated at estimates <= 4e-8 rad apart; it changes O(1) relative per rad
        np.testing.assert_allclose(e2.covariance, 1e6 * e.covariance, rtol=1e-6)


def _least_squares(r, rp, kind):
    """min sum |r' - s R r - t|^2 by SVD (Kabsch / Umeyama), independent of
    the package: rotation about the origin, pose, or similarity."""
    mu, mup = (np.zeros(3), np.zeros(3)) if kind == "rotation" else (r.mean(0), rp.mean(0))
    a, b = r - mu, rp - mup
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a * a).sum()) if kind == "similarity" else 1.0
    return R, s, mup - s * R @ mu


@pytest.mark.parametrize("name, sides", [(n, sides) for n, e in ESTIMATORS.items()
                                         for sides in ("r exact", "both") if sides == "r exact" or e.kind != "similarity"])
def test_isotropic_limit_is_least_squares(name, sides):
    """Equal isotropic covariances of the summed error: the ML estimate is the
    least-squares one. With r exact, V0[r'] = sigma^2 I makes every pair's
    Sigma_a = sigma^2 I; with sigma^2 I on both sides Sigma_a = (1 + s^2)
    sigma^2 I, the same for every pair for a rotation and a pose, but for a
    similarity s in the weight makes ML differ from Umeyama (not a limit)."""
    est = ESTIMATORS[name]
    p = _problem(est, np.random.default_rng(6))
    n = len(p["r"])
    I = np.broadcast_to(0.01**2 * np.eye(3), (n, 3, 3))
    p = dict(p, V=np.zeros((n, 3, 3)) if sides == "r exact" else I, Vp=I)
    _assert_same(est, est(p), *_least_squares(p["r"], p["rp"], est.kind), p)
