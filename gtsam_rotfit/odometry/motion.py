"""Frame-to-frame motion from triangulated stereo points: RANSAC with a
minimal 3-point solver, then the exact ML fit (:func:`gtsam_rotfit.fit_pose`)
on the inliers.

Symbols
-------
r_a, r'_a   the landmark in the new and in the previous left-camera frame
V_a, V'_a   their stereo covariances (:func:`gtsam_rotfit.stereo.triangulate`)
T = (R, t)  the motion r' = R r + t, i.e. the pose of the new frame in the
            previous one (camera-to-camera)
d_a^2       e_a^T (V'_a + R V_a R^T)^-1 e_a, e_a = r'_a - R r_a - t: chi-square(3)
            for an inlier at the true motion
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..core.alignment import umeyama_alignment
from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError
from ..estimators.consensus import RansacParams, search
from ..estimators.hypotheses import mahalanobis2, refine_batch

__all__ = ["MotionEstimate", "ransac_motion", "estimate_motion", "mahalanobis2"]


@dataclass(frozen=True, eq=False)
class MotionEstimate:
    """A frame-to-frame motion r' = R r + t.

    Attributes
    ----------
    T : ndarray (4, 4)
        The motion as a homogeneous matrix (pose of the new frame in the
        previous one).
    inliers : ndarray (N,) bool
    converged : bool
        The ML fit reached a stationary point (and GNC settled).
    cost : float
        The ML cost J over the inliers (2J ~ chi-square(3 n - 6)).
    covariance : ndarray (6, 6) or None
        GTSAM Pose3 tangent (omega, v) covariance of T.
    ransac_inliers : int
        Inliers of the consensus.
    message : str
    diagnostics : RobustDiagnostics or None
        The consensus' support, second consensus and tests.
    """

    T: np.ndarray
    inliers: np.ndarray
    converged: bool
    cost: float
    covariance: np.ndarray | None
    ransac_inliers: int
    message: str
    diagnostics: object = None

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def consistency(self) -> float:
        """2J / (3n - 6): about 1 when the covariances are right."""
        n = self.n_inliers
        return float(2.0 * self.cost / (3 * n - 6)) if n > 2 else float("nan")


def _rigid_alignment(A: np.ndarray, B: np.ndarray):
    """Batched least-squares rigid motions B ~ R A + t of (..., m, 3) samples
    (:func:`gtsam_rotfit.core.alignment.umeyama_alignment` without scale and
    without the rank check: a collinear sample gives the SVD's choice, a
    hypothesis scored like any other)."""
    R, t, _ = umeyama_alignment(A, B, check_rank=False)
    return R, t


def gauss_newton_motion(R, t, r, rp, cov, covp, iterations: int = 3):
    """Batched Gauss-Newton steps on the anisotropic cost for many motions at
    once, each on its own m pairs (the weights frozen at each step's R):
    :func:`gtsam_rotfit.estimators.consensus.refine_batch` for the pose.

    R, t : ndarray (H, 3, 3), (H, 3); r, rp : (H, m, 3); cov, covp : (H, m, 3, 3).
    Returns the refined R, t.
    """
    R, t, _ = refine_batch(R, t, np.ones(len(R)), r, rp, cov, covp, "pose", iterations)
    return R, t


def ransac_motion(r, rp, cov, covp, *, threshold: float, iterations: int = 200, rng=None, R0=None, t0=None,
                  isotropic: float | None = None, sample_size: int = 3, refine: int = 2):
    """RANSAC over minimal-sample hypotheses, scored on all pairs at once.

    Anisotropic (default): the consensus search of the fits
    (:func:`gtsam_rotfit.estimators.consensus.search`: 3-pair rigid-alignment
    hypotheses, ``refine`` batched Gauss-Newton steps on their sample with the
    covariances -- the isotropic alignment of stereo points is biased by the depth
    errors, a 0.4 degree rotation error on KITTI samples --, MSAC scoring with
    each hypothesis' exact covariance, an adaptive count), then Gauss-Newton on
    the inliers, re-scored. The prediction (R0, t0), if given, is one more
    hypothesis.

    Parameters
    ----------
    r, rp : ndarray (N, 3)
    cov, covp : ndarray (N, 3, 3)
    threshold : float
        Inlier bound on d_a^2 (with V'_a + R V_a R^T of each hypothesis).
    iterations : int
        Hypotheses: the upper bound of the adaptive count (confidence 0.999);
        for the isotropic baseline, all of them.
    rng : numpy.random.Generator or None
    R0, t0 : predicted motion or None
    isotropic : float or None
        If given, plain rigid-alignment hypotheses scored by the Euclidean distance
        |e_a| <= ``isotropic`` (the isotropic 3-D to 3-D baseline).
    sample_size : int, default 3
        Of the isotropic baseline.
    refine : int, default 2

    Returns
    -------
    R, t, inliers
        The best hypothesis refined on its inliers (Gauss-Newton with the
        covariances, or the rigid alignment when isotropic) and re-scored.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    n = len(r)
    if n < 3:
        raise DegenerateGeometryError(f"Expected at least 3 pairs for RANSAC, got {n}")
    if isotropic is None:
        # the consensus search of the fits (estimators.consensus), adaptive up to `iterations`
        params = RansacParams(threshold=threshold, max_hypotheses=int(iterations), refine=int(refine))
        extra = [(np.asarray(R0, float), np.asarray(t0, float), 1.0)] if R0 is not None and t0 is not None else ()
        (R, t, _), d2, _ = search(r, rp, cov, covp, "pose", params, rng, extra=extra)
        mask = d2 <= threshold
        for _ in range(4):  # local optimization: refit on the inliers, re-score
            if mask.sum() < 3:
                break
            R, t = gauss_newton_motion(R[None], t[None], r[mask][None], rp[mask][None], cov[mask][None],
                                       covp[mask][None], 2)
            R, t = R[0], t[0]
            new = mahalanobis2(R, t, r, rp, cov, covp) <= threshold
            if np.array_equal(new, mask):
                break
            mask = new
        return R, t, mask
    # the isotropic baseline: plain Kabsch hypotheses, Euclidean scoring
    m = int(min(sample_size, n))
    idx = np.argpartition(rng.random((iterations, n)), m - 1, axis=1)[:, :m]
    Rh, th = _rigid_alignment(r[idx], rp[idx])                                  # (H, 3, 3), (H, 3)
    thr = isotropic**2
    e = rp[None] - np.einsum("hij,aj->hai", Rh, r) - th[:, None]      # (H, N, 3)
    d2 = np.einsum("...ai,...ai->...a", e, e)
    inl = d2 <= thr
    cnt = inl.sum(axis=1)
    cost = np.where(inl, d2, thr).sum(axis=1)  # ties: the smaller truncated cost
    best = int(np.lexsort((cost, -cnt))[0])
    R, t, mask = Rh[best], th[best], inl[best]
    for _ in range(4):
        if mask.sum() < 3:
            break
        R, t = _rigid_alignment(r[mask], rp[mask])
        new = np.einsum("ai,ai->a", rp - r @ R.T - t, rp - r @ R.T - t) <= thr
        if np.array_equal(new, mask):
            break
        mask = new
    return R, t, mask


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


# A frame's ML fit that stopped short of fit_pose's own convergence criterion
# (the remaining Gauss-Newton step below STATIONARITY_TOL = 1e-6 standard
# deviations) is still accepted as a motion when that step is below this:
# the same measure, a looser meaning. LM's round-off floor reaches only
# ~5e-6 on some frames, and 1e-3 standard deviations is far below any effect
# on a trajectory.
MOTION_ACCEPT_TOL = 1e-3


def _stationary(R, t, r, rp, cov, covp) -> float:
    import gtsam

    from ..factors.fit import stationarity
    from ..factors.pose import PosePointSetFactor

    g = gtsam.NonlinearFactorGraph()
    key = gtsam.symbol("x", 0)
    g.add(PosePointSetFactor(key, r, rp, cov, covp))
    v = gtsam.Values()
    v.insert(key, gtsam.Pose3(gtsam.Rot3(R), t))
    return stationarity(g, v)[0]


def estimate_motion(r, rp, cov, covp, *, inlier_probability: float = 0.99, ransac_iterations: int = 2000,
                    rng=None, R0=None, t0=None, min_inliers: int = 10, robust: str = "ransac",
                    max_rounds: int = 10, stereo=None) -> MotionEstimate:
    """Robust ML motion r' = R r + t from stereo points with covariances:
    :func:`gtsam_rotfit.fit_pose` with ``robust="ransac"`` (default) or
    ``"gnc-tls"`` (GNC-TLS from the consensus), the prediction (R0, t0) as one
    more hypothesis.

    The consensus (:mod:`gtsam_rotfit.factors.robust_fit`): 3-point
    hypotheses refined on their sample with the covariances, Mahalanobis
    scoring, an adaptive count up to ``ransac_iterations`` hypotheses, then
    the exact ML on the inliers (d_a^2 <= the ``inlier_probability`` quantile
    of chi-square(3)), re-classified until stable (at most ``max_rounds``
    fits). ``converged`` is the fit's, except for its kept-pairs chi-square
    test, which is left to :attr:`MotionEstimate.consistency` (the engine's
    pixel sigma is estimated from the stereo matches of one frame, the
    temporal errors are not in it); a support too small to test the motion
    or a second disjoint consensus (another moving object) does make it
    False, with the reason in the message.

    With ``stereo`` (second order), on the settled inliers the final motion
    is the exact ML fit of the de-biased points with their covariances
    evaluated at the fused points (:func:`~gtsam_rotfit.stereo.link_covariances`),
    started at the robust motion; the inlier set is not re-classified.
    Without it (first order) the robust motion is final: its covariances,
    evaluated at the noisy points, bias it by O(sigma^2)
    (``docs/derivations.md``, section "Second order").

    Parameters
    ----------
    stereo : (StereoPoints, StereoPoints) or None
        The rows of ``r`` and of ``rp`` as de-biased
        :class:`~gtsam_rotfit.stereo.StereoPoints` (e.g.
        :attr:`~gtsam_rotfit.odometry.frontend.StereoMatches.stereo`), or None.

    Raises
    ------
    DegenerateGeometryError
        Fewer than ``min_inliers`` inliers (the frame is lost).
    """
    from ..factors.fit import fit_pose

    if robust not in ("ransac", "gnc-tls"):
        raise ValueError(f"Expected `robust` to be 'ransac' or 'gnc-tls', got {robust!r}")
    r, rp = np.asarray(r, float), np.asarray(rp, float)
    cov, covp = np.asarray(cov, float), np.asarray(covp, float)
    n = len(r)
    if stereo is not None:
        stereo = _checked_stereo(stereo, n)
    if n < max(min_inliers, 3):
        raise DegenerateGeometryError(f"Expected at least {max(min_inliers, 3)} tracked stereo points, got {n}")
    params = RansacParams(inlier_probability=inlier_probability, max_hypotheses=int(ransac_iterations),
                          max_rounds=int(max_rounds))
    mode = params
    if robust == "gnc-tls":
        from ..factors.robust import GncTlsParams

        mode = GncTlsParams(inlier_probability=inlier_probability)
    initial = _pose(R0, t0) if R0 is not None and t0 is not None else None
    rng = np.random.default_rng(0) if rng is None else rng
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported through `converged`
        try:
            est = fit_pose(r, rp, cov, covp, robust=mode, initial=initial, rng=rng)
        except DegenerateGeometryError as exc:
            raise DegenerateGeometryError(f"Expected a motion from {n} stereo points, got: {exc}") from exc
    R, t, mask = np.array(est.R), np.array(est.t), np.asarray(est.inliers, bool).copy()
    diag = est.diagnostics
    if mask.sum() < min_inliers:
        raise DegenerateGeometryError(f"Expected at least {min_inliers} inliers of the ML fit, got {int(mask.sum())}")
    others = [k for k in diag.failed if k != "chi2"]
    notes = [f"{robust}: {diag.support} of {n} inliers ({diag.hypotheses} hypotheses, {diag.rounds} ML fits)"]
    fitted, covariance, final = (r[mask], rp[mask], cov[mask], covp[mask]), est.covariance, None
    if stereo is not None:
        final, fitted = _second_order_fit(stereo, mask, R, t)
        R, t, covariance = np.array(final.R), np.array(final.t), final.covariance
        others = [k for k in others if k != "stationary"] + ([] if final.converged else ["stationary"])
        notes.append("second order: de-biased points, covariances at the fused points")
    if others == ["stationary"]:
        step = _stationary(R, t, *fitted)
        if step <= MOTION_ACCEPT_TOL:
            others = []
            notes.append(f"ML fit stationary to {step:.2g} standard deviations")
    if final is not None and "stationary" in others:
        notes.append("second-order ML fit not converged: " + final.message)
    notes.extend(why for k, why in zip(diag.failed, diag.reasons)
                 if k in others and not (final is not None and k == "stationary"))
    converged = not others
    if final is None:
        d2 = mahalanobis2(R, t, r, rp, cov, covp)
        cost = 0.5 * float(d2[mask].sum())
    else:
        cost = 0.5 * float(mahalanobis2(R, t, *fitted).sum())
    return MotionEstimate(_pose(R, t), mask, bool(converged), cost, covariance, diag.support,
                          "; ".join(notes), diag)


def _checked_stereo(stereo, n):
    from ..stereo import StereoPoints

    try:
        a, b = stereo
    except (TypeError, ValueError):
        raise ValueError(f"Expected `stereo` to be a pair of StereoPoints, got {type(stereo).__name__}") from None
    if not (isinstance(a, StereoPoints) and isinstance(b, StereoPoints)):
        raise ValueError(f"Expected `stereo` to be two StereoPoints, got {type(a).__name__} and {type(b).__name__}")
    if not len(a) == len(b) == n:
        raise ValueError(f"Expected `stereo` to hold the {n} rows of `r` and `rp`, got {len(a)} and {len(b)}")
    return a, b


def _second_order_fit(stereo, mask, R, t):
    """The final fit on the inliers ``mask``: de-biased points, covariances at
    the fused points (:func:`~gtsam_rotfit.stereo.link_covariances`), the
    exact ML started at (R, t). Returns the estimate and its data (r, rp,
    cov, covp)."""
    from ..factors.fit import fit_pose
    from ..stereo import link_covariances

    sel = np.flatnonzero(mask)
    a, b = stereo[0][sel], stereo[1][sel]
    lc = link_covariances(a, b)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported through `converged`
        est = fit_pose(a.points, b.points, lc.cov_i, lc.cov_j, initial=_pose(R, t))
    return est, (np.asarray(a.points), np.asarray(b.points), lc.cov_i, lc.cov_j)


def _expand(mask, sub):
    out = np.zeros_like(mask)
    out[np.flatnonzero(mask)[np.asarray(sub, bool)]] = True
    return out
