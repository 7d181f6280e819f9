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
from scipy.stats import chi2

from ..core.alignment import umeyama_alignment
from ..core.rotation import expmap, skew
from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError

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
        Inliers of the best RANSAC hypothesis.
    message : str
    """

    T: np.ndarray
    inliers: np.ndarray
    converged: bool
    cost: float
    covariance: np.ndarray | None
    ransac_inliers: int
    message: str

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


def mahalanobis2(R, t, r, rp, cov, covp) -> np.ndarray:
    """d_a^2 at the motion (R, t) for all pairs, shape (N,) (exact: the covariance
    V'_a + R V_a R^T)."""
    e = rp - r @ R.T - t
    S = covp + np.einsum("ij,ajk,lk->ail", R, cov, R)
    return np.einsum("ai,ai->a", e, np.linalg.solve(S, e[..., None])[..., 0])


def gauss_newton_motion(R, t, r, rp, cov, covp, iterations: int = 3):
    """Batched Gauss-Newton steps on the anisotropic cost for many motions at once.

    Minimizes sum_a e_a^T (V'_a + R V_a R^T)^-1 e_a, e_a = r'_a - R r_a - t,
    for each of H motions on its own m pairs; the weights are frozen at each
    step's R (their derivative is dropped: the steps are for hypotheses, the
    exact ML fit comes after). Perturbation R <- Exp(w) R, t <- t + dt, so
    de/dw = [R r]x, de/dt = -I.

    Parameters
    ----------
    R, t : ndarray (H, 3, 3), (H, 3)
    r, rp : ndarray (H, m, 3)
    cov, covp : ndarray (H, m, 3, 3)

    Returns
    -------
    R, t : refined, same shapes.
    """
    for _ in range(int(iterations)):
        s = np.einsum("hij,haj->hai", R, r)
        e = rp - s - t[:, None]
        W = np.linalg.inv(covp + np.einsum("hij,hajk,hlk->hail", R, cov, R))
        J = np.concatenate([skew(s), np.broadcast_to(-np.eye(3), s.shape + (3,))], axis=-1)  # (H,m,3,6)
        JW = np.einsum("haki,hakl->hail", J, W)                       # J^T W, (H, m, 6, 3)
        A = np.einsum("haik,hakj->hij", JW, J)
        g = np.einsum("haik,hak->hi", JW, e)
        A += 1e-12 * np.trace(A, axis1=1, axis2=2)[:, None, None] * np.eye(6)
        try:
            d = -np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        R = expmap(d[:, :3]) @ R
        t = t + d[:, 3:]
    return R, t


def ransac_motion(r, rp, cov, covp, *, threshold: float, iterations: int = 200, rng=None, R0=None, t0=None,
                  isotropic: float | None = None, sample_size: int = 3, refine: int = 2):
    """RANSAC over minimal-sample hypotheses, scored on all pairs at once.

    Hypotheses: the rigid alignment (Umeyama without scale) of ``sample_size`` random pairs, then (anisotropic
    scoring) ``refine`` batched Gauss-Newton steps on the same pairs with their
    full covariances (:func:`gauss_newton_motion`): the isotropic alignment of stereo
    points is biased by the depth errors (a 0.4 degree rotation error on KITTI
    samples, which moves a 50 m point by 0.35 m laterally, many lateral
    standard deviations). The prediction (R0, t0), if given, is one more
    hypothesis.

    Parameters
    ----------
    r, rp : ndarray (N, 3)
    cov, covp : ndarray (N, 3, 3)
    threshold : float
        Inlier bound on d_a^2, Mahalanobis with V'_a + R0 V_a R0^T (the
        predicted rotation ``R0`` replaces each hypothesis' R in the
        covariance, so the inverses are computed once; the frame rotation of
        VO is a few degrees).
    iterations : int
        Hypotheses.
    rng : numpy.random.Generator or None
    R0, t0 : predicted motion or None
    isotropic : float or None
        If given, plain rigid-alignment hypotheses scored by the Euclidean distance
        |e_a| <= ``isotropic`` (the isotropic 3-D to 3-D baseline).
    sample_size : int, default 3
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
    m = int(min(sample_size, n))
    # m distinct indices per hypothesis: the m smallest of n uniform keys
    idx = np.argpartition(rng.random((iterations, n)), m - 1, axis=1)[:, :m]
    Rh, th = _rigid_alignment(r[idx], rp[idx])                                  # (H, 3, 3), (H, 3)
    if isotropic is None:
        if refine:
            Rh, th = gauss_newton_motion(Rh, th, r[idx], rp[idx], cov[idx], covp[idx], refine)
        if R0 is not None and t0 is not None:
            Rh = np.concatenate([Rh, np.asarray(R0, float)[None]])
            th = np.concatenate([th, np.asarray(t0, float)[None]])
        R0 = np.eye(3) if R0 is None else np.asarray(R0, float)
        W = np.linalg.inv(covp + np.einsum("ij,ajk,lk->ail", R0, cov, R0))

        def score(e_):
            return np.einsum("...ai,aij,...aj->...a", e_, W, e_)

        thr = threshold
    else:
        def score(e_):
            return np.einsum("...ai,...ai->...a", e_, e_)

        thr = isotropic**2
    e = rp[None] - np.einsum("hij,aj->hai", Rh, r) - th[:, None]      # (H, N, 3)
    d2 = score(e)
    inl = d2 <= thr
    cnt = inl.sum(axis=1)
    # ties: the smaller truncated cost
    cost = np.where(inl, d2, thr).sum(axis=1)
    best = int(np.lexsort((cost, -cnt))[0])
    R, t, mask = Rh[best], th[best], inl[best]
    for _ in range(4):  # local optimization: refit on the inliers, re-score
        if mask.sum() < 3:
            break
        if isotropic is None:
            Rb, tb = gauss_newton_motion(R[None], t[None], r[mask][None], rp[mask][None], cov[mask][None],
                                         covp[mask][None], 2)
            R, t = Rb[0], tb[0]
        else:
            R, t = _rigid_alignment(r[mask], rp[mask])
        new = score(rp - r @ R.T - t) <= thr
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


def estimate_motion(r, rp, cov, covp, *, inlier_probability: float = 0.99, ransac_iterations: int = 200,
                    rng=None, R0=None, t0=None, min_inliers: int = 10, robust: str = "ransac",
                    max_rounds: int = 4, stereo=None) -> MotionEstimate:
    """Robust ML motion r' = R r + t from stereo points with covariances.

    1. :func:`ransac_motion` (3-point hypotheses refined on their sample with
       the covariances, Mahalanobis scoring, the prediction (R0, t0) as one
       more hypothesis) gives a start and an inlier set.
    2. ``robust="ransac"`` (default): :func:`gtsam_rotfit.fit_pose` (exact ML)
       on the inliers, the inliers re-classified at the ML motion (d_a^2 <=
       the ``inlier_probability`` quantile of chi-square(3)), refitted until
       the set is stable (at most ``max_rounds`` fits).
       ``robust="gnc-tls"``: ``fit_pose(..., robust="gnc-tls")`` on all pairs
       from the RANSAC motion (its inliers are GNC's; about 10x slower, the
       same motions on KITTI).
    3. ``stereo`` given (second order): on the settled inliers, the final
       motion is the ML fit of the de-biased points with their covariances
       evaluated at the fused points
       (:func:`~gtsam_rotfit.stereo.link_covariances`), from the motion of
       step 2; the inlier set is not re-classified. Without it (first
       order) the motion of step 2 is final: its covariances, evaluated at
       the noisy points, bias the motion by O(sigma^2) (``docs/derivations.md``,
       section "Second order").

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
    c2 = float(chi2.ppf(inlier_probability, 3))
    R, t, mask = ransac_motion(r, rp, cov, covp, threshold=c2, iterations=ransac_iterations, rng=rng, R0=R0, t0=t0)
    n_ransac = int(mask.sum())
    if n_ransac < min_inliers:
        raise DegenerateGeometryError(f"Expected at least {min_inliers} RANSAC inliers, got {n_ransac} of {n}")
    notes = [f"RANSAC: {n_ransac} of {n} inliers"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported through `converged`
        if robust == "gnc-tls":
            est = fit_pose(r, rp, cov, covp, robust="gnc-tls", initial=_pose(R, t))
            R, t, mask = np.array(est.R), np.array(est.t), np.asarray(est.inliers, bool).copy()
            notes.append(est.message.split("; ")[-1] if est.message else "gnc-tls")
        else:
            for k in range(int(max_rounds)):
                est = fit_pose(r[mask], rp[mask], cov[mask], covp[mask], initial=_pose(R, t))
                R, t = np.array(est.R), np.array(est.t)
                new = mahalanobis2(R, t, r, rp, cov, covp) <= c2
                if np.array_equal(new, mask) or new.sum() < min_inliers:
                    break
                mask = new
            notes.append(f"ML fit: {k + 1} rounds, {int(mask.sum())} inliers within chi2_3 {inlier_probability:g}")
        converged = est.converged
        d2 = mahalanobis2(R, t, r, rp, cov, covp)
    if mask.sum() < min_inliers:
        raise DegenerateGeometryError(f"Expected at least {min_inliers} inliers of the ML fit, got {int(mask.sum())}")
    fitted = (r[mask], rp[mask], cov[mask], covp[mask])   # the final fit's data
    if stereo is not None:
        est, fitted = _second_order_fit(stereo, mask, R, t)
        R, t, converged = np.array(est.R), np.array(est.t), est.converged
        notes.append("second order: de-biased points, covariances at the fused points")
    if not converged:
        step = _stationary(R, t, *fitted)
        if step <= MOTION_ACCEPT_TOL:
            converged = True
            notes.append(f"ML fit stationary to {step:.2g} standard deviations")
        else:
            notes.append("ML fit not converged: " + est.message)
    cost = 0.5 * float(mahalanobis2(R, t, *fitted).sum()) if stereo is not None else 0.5 * float(d2[mask].sum())
    return MotionEstimate(_pose(R, t), mask, bool(converged), cost, est.covariance, n_ransac, "; ".join(notes))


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
