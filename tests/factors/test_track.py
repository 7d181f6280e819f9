"""PointTrackFactor: landmarks seen from several poses, eliminated.

Checked against an independent reference: a GTSAM graph with the landmarks
as Point3 variables and one CustomFactor per observation on (Pose3, Point3)
with the same whitened residual L_m^-1 (T_k^-1 X_l - p_m) (its own Jacobians
checked numerically here too). Tolerances:

* Jacobians against gtsam's numericalDerivative11 (central differences,
  delta 1e-5): truncation ~delta^2 |f'''| plus eps |f| / delta ~ 1e-10
  relative to the Jacobian's scale; asserted at 1e-7.
* the Schur complement and gradient against the reference graph's
  linearization at the same poses (landmarks at their eliminated value):
  both sum the same products in another order, ~eps sqrt(M) |J^T J|;
  asserted at 1e-10 relative to the largest entry.
* the compiled sums (factors/_fastnormal.c) against the numpy terms: the
  same products in another order, ~eps sqrt(M) relative; asserted at 1e-12
  of the largest entry (the error at 1e-13 relative). The compressed rows'
  tests run with both.
* optima and marginals after LM on both graphs to relative error tolerance
  1e-15: the estimates agree to ~eps cond(H) in standard deviations (1e-6
  asserted), the marginals to 1e-7 relative (cond(H) ~1e6 here).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11, numericalDerivative21, numericalDerivative22

import gtsam_rotfit as gr
from gtsam_rotfit.core.rotation import skew
from gtsam_rotfit.factors import whitening

X = [gtsam.symbol("x", k) for k in range(5)]
Lk = gtsam.symbol_shorthand.L


def _scene(rng, K=4, L=12, sigma=0.05, p_seen=0.7):
    """K poses looking roughly along +z at L landmarks 6-12 m away, each
    landmark seen by >= 2 poses (some by all), anisotropic covariances
    (depth 5x lateral) of unequal sizes, and noisy observations."""
    poses = [gtsam.Pose3(gtsam.Rot3.Expmap(0.05 * rng.normal(size=3)), [0.7 * k, 0.1 * rng.normal(), 0.5 * k])
             for k in range(K)]
    world = rng.uniform([-4, -2, 6], [4, 2, 12], size=(L, 3))
    frame, landmark, pts, covs = [], [], [], []
    for l in range(L):
        seen = rng.uniform(size=K) < p_seen
        seen[rng.choice(K, 2, replace=False)] = True
        for k in np.flatnonzero(seen):
            q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            s = sigma * np.exp(rng.uniform(-0.7, 0.7))
            C = q @ np.diag([s**2, (1.7 * s) ** 2, (5 * s) ** 2]) @ q.T
            frame.append(k)
            landmark.append(10 * l + 3)  # labels need not be 0..L-1
            pts.append(poses[k].transformTo(world[l]) + rng.multivariate_normal(np.zeros(3), C))
            covs.append(C)
    return poses, world, np.array(frame), np.array(landmark), np.array(pts), np.array(covs)


@pytest.fixture(params=["numpy", "compiled"])
def sums(request, monkeypatch):
    """The compressed rows from the numpy terms or from the compiled pass."""
    if request.param == "compiled" and not whitening.COMPILED:
        pytest.skip("the compiled pass is not built (python setup.py build_ext --inplace)")
    monkeypatch.setattr(whitening, "COMPILED", request.param == "compiled")
    return request.param


def _values(poses, rng, scale=0.01):
    v = gtsam.Values()
    for k, T in enumerate(poses):
        v.insert(X[k], T.retract(scale * rng.normal(size=6)))
    return v


class ObservationFactor(gtsam.CustomFactor):
    """The reference: L^-1 (T^-1 X - p) on (Pose3, Point3)."""

    def __init__(self, kp, kl, p, C):
        Li = np.linalg.inv(np.linalg.cholesky(C))

        def err(this, values, H):
            T, Xl = values.atPose3(kp), values.atPoint3(kl)
            R = T.rotation().matrix()
            u = R.T @ (Xl - T.translation())
            if H is not None:
                H[0] = Li @ np.hstack([skew(u), -np.eye(3)])
                H[1] = Li @ R.T
            return Li @ (u - p)

        super().__init__(gtsam.noiseModel.Unit.Create(3), [kp, kl], err)


def _reference_graph(frame, landmark, pts, covs):
    g = gtsam.NonlinearFactorGraph()
    for m in range(frame.size):  # (the reference: one factor per observation)
        g.add(ObservationFactor(X[frame[m]], Lk(int(landmark[m])), pts[m], covs[m]))
    return g


def _with_landmarks(v, factor):
    w = gtsam.Values(v)
    labels, Xs = factor.landmarks(v)
    for lab, x in zip(labels, Xs):
        w.insert(Lk(int(lab)), x)
    return w


def test_reference_factor_jacobians():
    rng = np.random.default_rng(0)
    poses, world, frame, landmark, pts, covs = _scene(rng)
    f = ObservationFactor(X[0], Lk(0), pts[0], covs[0])
    v = gtsam.Values()
    v.insert(X[0], poses[0])
    v.insert(Lk(0), world[0])

    def e(T, x):
        w = gtsam.Values()
        w.insert(X[0], T)
        w.insert(Lk(0), x)
        return f.unwhitenedError(w)

    A, _ = f.linearize(v).jacobian()
    np.testing.assert_allclose(A[:, :6], numericalDerivative21(e, poses[0], world[0]), atol=1e-7 * np.abs(A).max())
    np.testing.assert_allclose(A[:, 6:], numericalDerivative22(e, poses[0], world[0]), atol=1e-7 * np.abs(A).max())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_rows_jacobian_matches_numerical_derivative_for_every_key(seed):
    rng = np.random.default_rng(seed)
    poses, _, frame, landmark, pts, covs = _scene(rng)
    f = gr.PointTrackFactor(X[:4], frame, landmark, pts, covs, compressed=False)
    v = _values(poses, rng)
    A, _ = f.linearize(v).jacobian()
    assert A.shape == (3 * frame.size, 24)
    for i in range(4):
        def e(T, k=X[i]):
            w = gtsam.Values(v)
            w.update(k, T)
            return f.unwhitenedError(w)

        num = numericalDerivative11(e, v.atPose3(X[i]))
        np.testing.assert_allclose(A[:, 6 * i : 6 * i + 6], num, rtol=0, atol=1e-7 * np.abs(A).max())


def test_error_is_the_world_frame_ml_cost_at_the_weighted_means():
    """Independently: X_l = (sum Lambda)^-1 sum Lambda y with
    Lambda = (R C R^T)^-1 by np.linalg.inv, and the cost at it; and X_l is
    the minimum (the reference graph's gradient in the landmarks vanishes)."""
    rng = np.random.default_rng(3)
    poses, _, frame, landmark, pts, covs = _scene(rng)
    f = gr.PointTrackFactor(X[:4], frame, landmark, pts, covs)
    v = _values(poses, rng)
    labels, Xs = f.landmarks(v)
    cost = 0.0
    for j, lab in enumerate(labels):
        ms = np.flatnonzero(landmark == lab)
        Ts = [v.atPose3(X[frame[m]]) for m in ms]
        ys = [T.transformFrom(pts[m]) for T, m in zip(Ts, ms)]
        Lams = [np.linalg.inv(T.rotation().matrix() @ covs[m] @ T.rotation().matrix().T) for T, m in zip(Ts, ms)]
        x = np.linalg.solve(sum(Lams), sum(La @ y for La, y in zip(Lams, ys)))
        np.testing.assert_allclose(Xs[j], x, rtol=1e-12, atol=1e-12 * np.abs(x).max())
        cost += 0.5 * sum((y - x) @ La @ (y - x) for La, y in zip(Lams, ys))
    assert f.error(v) == pytest.approx(cost, rel=1e-12)
    assert f.observation_errors(v).sum() == pytest.approx(cost, rel=1e-12)
    ref = _reference_graph(frame, landmark, pts, covs)
    w = _with_landmarks(v, f)
    assert ref.error(w) == pytest.approx(cost, rel=1e-12)
    # the gradient in each landmark vanishes at X_l
    ordering = gtsam.Ordering()
    for k in X[:4]:
        ordering.push_back(k)
    for lab in labels:
        ordering.push_back(Lk(int(lab)))
    H, g = ref.linearize(w).hessian(ordering)
    assert np.abs(g[24:]).max() <= 1e-10 * np.abs(g).max()


def _schur(ref, w, labels):
    ordering = gtsam.Ordering()
    for k in X[:4]:
        ordering.push_back(k)
    for lab in labels:
        ordering.push_back(Lk(int(lab)))
    H, g = ref.linearize(w).hessian(ordering)
    Hxx, Hxl, Hll = H[:24, :24], H[:24, 24:], H[24:, 24:]
    return Hxx - Hxl @ np.linalg.solve(Hll, Hxl.T), g[:24]


@pytest.mark.parametrize("seed", [0, 4])
def test_compressed_rows_are_the_landmark_graphs_schur_complement(seed, sums):
    rng = np.random.default_rng(seed)
    poses, _, frame, landmark, pts, covs = _scene(rng)
    f = gr.PointTrackFactor(X[:4], frame, landmark, pts, covs, compressed=True)
    full = gr.PointTrackFactor(X[:4], frame, landmark, pts, covs, compressed=False)
    assert f.dim() == 25
    v = _values(poses, rng, 0.02)
    S, g = _schur(_reference_graph(frame, landmark, pts, covs), _with_landmarks(v, f), f.landmarks(v)[0])
    A, b = f.linearize(v).jacobian()
    scale = np.abs(S).max()
    np.testing.assert_allclose(A.T @ A, S, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(A.T @ b, g, rtol=0, atol=1e-10 * np.abs(g).max())
    assert 0.5 * b @ b == pytest.approx(full.error(v), rel=1e-12) and f.error(v) == pytest.approx(full.error(v), rel=1e-12)
    # the full rows: the same gradient; J^T J above the Schur complement by a PSD term of the residuals' order
    Af, bf = full.linearize(v).jacobian()
    np.testing.assert_allclose(Af.T @ bf, g, rtol=0, atol=1e-10 * np.abs(g).max())
    extra = np.linalg.eigvalsh(Af.T @ Af - S)
    assert extra.min() >= -1e-10 * scale


def _optimize(graph, v):
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-15)
    p.setAbsoluteErrorTol(0.0)
    p.setMaxIterations(100)
    return gtsam.LevenbergMarquardtOptimizer(graph, v, p).optimize()


def test_optimum_and_marginals_equal_the_landmark_graph(sums):
    rng = np.random.default_rng(5)
    poses, _, frame, landmark, pts, covs = _scene(rng, K=4, L=20)
    prior = gtsam.PriorFactorPose3(X[0], poses[0], gtsam.noiseModel.Isotropic.Sigma(6, 1e-3))
    f = gr.PointTrackFactor(X[:4], frame, landmark, pts, covs, compressed=True)
    g1 = gtsam.NonlinearFactorGraph()
    g1.add(prior)
    g1.add(f)
    v = _values(poses, rng, 0.01)
    e1 = _optimize(g1, v)
    g2 = _reference_graph(frame, landmark, pts, covs)
    g2.add(prior)
    e2 = _optimize(g2, _with_landmarks(v, f))
    m1, m2 = gtsam.Marginals(g1, e1), gtsam.Marginals(g2, e2)
    for k in X[:4]:
        C = m2.marginalCovariance(k)
        xi = gtsam.Pose3.Logmap(e2.atPose3(k).between(e1.atPose3(k)))
        assert np.sqrt(xi @ np.linalg.solve(C, xi)) < 1e-6
        np.testing.assert_allclose(m1.marginalCovariance(k), C, rtol=1e-7, atol=1e-7 * np.abs(C).max())
    assert g1.error(e1) == pytest.approx(g2.error(e2), rel=1e-9)


def test_full_and_compressed_reach_the_same_optimum(sums):
    rng = np.random.default_rng(6)
    poses, _, frame, landmark, pts, covs = _scene(rng, K=3, L=10)
    prior = gtsam.PriorFactorPose3(X[0], poses[0], gtsam.noiseModel.Isotropic.Sigma(6, 1e-3))
    out = []
    for compressed in (False, True):
        g = gtsam.NonlinearFactorGraph()
        g.add(prior)
        g.add(gr.PointTrackFactor(X[:3], frame, landmark, pts, covs, compressed=compressed))
        out.append(_optimize(g, _values(poses, np.random.default_rng(1))))
    for k in X[:3]:
        np.testing.assert_allclose(out[0].atPose3(k).matrix(), out[1].atPose3(k).matrix(), atol=1e-9)


def test_default_form_and_shared_covariance():
    rng = np.random.default_rng(7)
    poses, _, frame, landmark, pts, covs = _scene(rng)
    f = gr.PointTrackFactor(X[:4], frame, landmark, pts, 0.01 * np.eye(3))
    assert f.dim() == 25  # 6K + 1 < 3M: compressed
    assert f.n == frame.size and f.n_landmarks == 12
    few = gr.PointTrackFactor(X[:4], frame[:4], landmark[:4], pts[:4], covs[:4])
    assert few.dim() == 12


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(frame=np.array([0, 1, 5])), r"`frame` in \[0, 4\)"),
        (dict(frame=np.array([0, 1])), r"`frame` to have shape \(3,\)"),
        (dict(frame=np.array([0.5, 1, 2])), "`frame` to hold integers"),
        (dict(landmark=np.array([0, -1, 0])), "`landmark` >= 0"),
        (dict(points=np.ones((3, 2))), r"`points` to have shape \(M, 3\)"),
        (dict(points=np.array([[0, 0, 1.0], [np.nan, 0, 1], [0, 0, 2]])), "finite `points`"),
        (dict(covariances=np.zeros((3, 3))), "positive definite `covariances`"),
        (dict(covariances=np.ones((2, 3, 3))), r"`covariances` to have shape \(3, 3, 3\) or \(3, 3\)"),
        (dict(keys=[X[0], X[0], X[1], X[2]]), "distinct `keys`"),
        (dict(keys=[]), "at least one key"),
    ],
)
def test_invalid_input(change, match):
    args = dict(keys=X[:4], frame=np.array([0, 1, 2]), landmark=np.array([0, 0, 1]),
                points=np.array([[0, 0, 5.0], [0.1, 0, 5], [1, 1, 6]]), covariances=0.01 * np.eye(3))
    args.update(change)
    with pytest.raises(ValueError, match=match):
        gr.PointTrackFactor(args["keys"], args["frame"], args["landmark"], args["points"], args["covariances"])


def test_bad_values_are_reported():
    f = gr.PointTrackFactor(X[:2], [0, 1], [0, 0], [[0, 0, 5.0], [0.1, 0, 5]], 0.01 * np.eye(3))
    v = gtsam.Values()
    v.insert(X[0], gtsam.Pose3())
    with pytest.raises(KeyError, match="no such key"):
        f.error(v)
    v.insert(X[1], gtsam.Rot3())
    with pytest.raises(TypeError, match="Pose3"):
        f.error(v)


def test_dense_and_pair_sums_of_the_schur_complement_agree(monkeypatch):
    """The landmarks' term of the Schur complement by dense BLAS (-F^T F) or
    by the pairs' 6x6 blocks: the same H to round-off (1e-12 relative)."""
    from gtsam_rotfit.factors import track

    monkeypatch.setattr(whitening, "COMPILED", False)
    rng = np.random.default_rng(8)
    poses, _, frame, landmark, pts, covs = _scene(rng, K=5, L=15)
    v = _values(poses, rng)
    out = []
    for cost in (1e30, 0.0):  # dense always, pairs always
        monkeypatch.setattr(track, "_PAIR_COST", cost)
        f = gr.PointTrackFactor(X[:5], frame, landmark, pts, covs, compressed=True)
        A, b = f.linearize(v).jacobian()
        out.append((A.T @ A, A.T @ b))
    np.testing.assert_allclose(out[1][0], out[0][0], rtol=0, atol=1e-12 * np.abs(out[0][0]).max())
    np.testing.assert_allclose(out[1][1], out[0][1], rtol=0, atol=1e-12 * np.abs(out[0][1]).max())


@pytest.mark.skipif(not whitening.COMPILED, reason="the compiled pass is not built (python setup.py build_ext --inplace)")
@pytest.mark.parametrize("twice", [False, True])
def test_compiled_sums_equal_the_numpy_terms(monkeypatch, twice):
    """The compiled pass against the numpy terms: the same error, H and
    gradient to round-off, also with a landmark seen twice from one frame;
    where it declines (a landmark near the singularity test: here every one,
    by a huge margin) the numpy terms give the rows."""
    from gtsam_rotfit.factors import track

    rng = np.random.default_rng(9)
    poses, _, frame, landmark, pts, covs = _scene(rng, K=5, L=15)
    if twice:  # a second observation of landmark landmark[0] from frame[0]
        frame, landmark = np.r_[frame, frame[0]], np.r_[landmark, landmark[0]]
        pts, covs = np.r_[pts, pts[:1] + 0.01], np.r_[covs, covs[:1]]
    v = _values(poses, rng)
    out = {}
    for name, compiled, margin in (("numpy", False, 4.0), ("compiled", True, 4.0), ("declined", True, 1e13)):
        monkeypatch.setattr(whitening, "COMPILED", compiled)
        monkeypatch.setattr(track, "_SINGULAR_MARGIN", margin)
        f = gr.PointTrackFactor(X[:5], frame, landmark, pts, covs, compressed=True)
        if name == "compiled":
            assert f._model.compiled_sums(*f._poses(v), True) is not None
        if name == "declined":
            assert f._model.compiled_sums(*f._poses(v), True) is None
        A, b = f.linearize(v).jacobian()
        out[name] = (f.error(v), A.T @ A, A.T @ b)
    e0, H0, g0 = out["numpy"]
    for name in ("compiled", "declined"):
        e, H, g = out[name]
        assert e == pytest.approx(e0, rel=1e-13)
        np.testing.assert_allclose(H, H0, rtol=0, atol=1e-12 * np.abs(H0).max())
        np.testing.assert_allclose(g, g0, rtol=0, atol=1e-12 * np.abs(g0).max())


def test_with_covariances_is_the_factor_built_afresh_and_pickles(sums):
    """with_covariances reuses the observations' grouping: the same error and
    rows, bit for bit, as the constructor on the new covariances; a pickle
    round trip keeps them; and its landmarks (compiled or numpy) are the
    numpy terms' to round-off."""
    import pickle

    rng = np.random.default_rng(10)
    poses, _, frame, landmark, pts, covs = _scene(rng, K=4, L=12)
    v = _values(poses, rng)
    f = gr.PointTrackFactor(X[:4], frame, landmark, pts, covs)
    other = covs * np.exp(rng.uniform(-0.5, 0.5, size=frame.size))[:, None, None]
    g, h = f.with_covariances(other), gr.PointTrackFactor(X[:4], frame, landmark, pts, other)
    back = pickle.loads(pickle.dumps(g))
    for k in (g, back):
        assert k.error(v) == h.error(v)
        A, b = k.linearize(v).jacobian()
        A0, b0 = h.linearize(v).jacobian()
        np.testing.assert_array_equal(A, A0)
        np.testing.assert_array_equal(b, b0)
    labels, Xl = g.landmarks(v)
    Rs, ts = g._poses(v)
    np.testing.assert_allclose(Xl, g._model.landmarks(Rs, ts)[3], rtol=0, atol=1e-12 * np.abs(Xl).max())
    with pytest.raises(ValueError, match="positive definite `covariances`"):
        f.with_covariances(np.zeros((frame.size, 3, 3)))
