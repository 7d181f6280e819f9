"""Optimal correction of correspondences, triangulation and the 3-D covariances.

Symbols (the paper's, used inside the functions)
------------------------------------------------
=========  ===================================================================
f0         scale constant (pixels) making image coordinates O(1)       (eq. 35)
x, x'      (x/f0, y/f0, 1): points in images 1 and 2                  (eq. 35)
X          (r, 1): homogeneous world point                            (eq. 35)
P, P'      3x4 projection matrices, x ~ P X; for the paper's camera
           P = diag(f/f0, f/f0, 1) (R^T, -R^T t), here
           P = diag(1/f0, 1/f0, 1) K (R^T, -R^T t)                     (eq. 36)
P~         left 3x3 block of P
F          fundamental matrix, x^T F x' = 0
x^, x^'    corrected points, exactly on x^T F x' = 0
x~, x~'    corrections x - x^, x' - x^' (third components 0)
P_k        diag(1, 1, 0)
V0[.]      normalized covariance: covariance = sigma^2 V0 (sigma in pixels)
V0[x^], V0[x^, x^']   covariances of the corrected points          (eq. 37)
A, B       first-order relation A dr^ = B (dx^; dx^')               (eq. 45)
V0[r^]     A^-1 B V0[x^ (+) x^'] B^T A^-T                             (eq. 47)
=========  ===================================================================

References
----------
H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D rotation from
space data with inhomogeneous noise distributions", IPSJ (Okayama Univ.),
section 6.
K. Kanatani, Y. Sugaya, H. Niitsuma, "Triangulation from two views revisited:
Hartley-Sturm vs. optimal correction", BMVC 2008.
R. Hartley, P. Sturm, "Triangulation", CVIU 68(2), 1997.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..core import linalg as la
from ..core.exceptions import ConvergenceWarning, DegenerateGeometryError
from . import _kernels as _k
from ._inputs import as_f0, as_matrix, as_pixels, as_sigma, normalized
from .camera import DEFAULT_F0, StereoRig
from .second_order import covariances_at, triangulation_bias

__all__ = ["StereoPoints", "Correction", "TriangulationError", "correct_matches", "triangulate"]

# Stopping tolerance of the correction, pixels. An update of size d leaves an
# error of ~d^2 / L (Gauss-Newton on a bilinear constraint; L ~ the image size
# in pixels; measured on the paper scene: updates 1e-3 px -> 2e-10 px -> 2e-13
# px), so the point after an update below 1e-9 px is exact to round-off; 1e-9
# is still ~500x above the spacing of doubles at 1e4 px (1.8e-12), so
# round-off cannot keep a point from stopping. Usually 3 iterations.
DEFAULT_TOL = 1e-9
DEFAULT_MAX_ITER = 20
# Rays closer to parallel than ~1e-8 rad (sin^2 < 1e-16) meet at "infinity":
# the depth would carry no significant digits.
_PARALLEL_SIN2 = 1e-16
# Both points of a pair within 1e-10 f0 (6e-8 px at f0 = 600) of their
# epipoles: the epipolar constraint has no usable normal there.
_EPIPOLE_DIST = 1e-10


class TriangulationError(DegenerateGeometryError, ValueError):
    """Correspondences that cannot be triangulated as given.

    Raised for points that triangulate behind a camera, on parallel rays
    (at infinity) or at an epipole. It is a :class:`ValueError` (the input is
    inconsistent with the rig) and a
    :class:`~gtsam_rotfit.core.exceptions.DegenerateGeometryError`.

    Attributes
    ----------
    indices : ndarray of int
        The offending correspondences; drop them and call again.
    """

    def __init__(self, message: str, indices):
        super().__init__(message, axis=None)
        self.indices = np.asarray(indices, dtype=np.int64)



# ------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class Correction:
    """Correspondences corrected onto the epipolar constraint.

    Attributes
    ----------
    x1, x2 : ndarray, shape (N, 2)
        Corrected pixels (read-only).
    squared_error : ndarray, shape (N,)
        |x1 - x1_obs|^2 + |x2 - x2_obs|^2, pixels^2: the minimized reprojection
        error; divided by sigma^2 it is chi-square with one degree of freedom.
    iterations : ndarray of int, shape (N,)
        Iterations used per point (the correction usually needs 3-4).
    converged : ndarray of bool, shape (N,)
    """

    x1: np.ndarray
    x2: np.ndarray
    squared_error: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray


@dataclass(frozen=True, eq=False)
class StereoPoints:
    """Triangulated points with their covariances (the result of :func:`triangulate`).

    Attributes
    ----------
    points : ndarray, shape (N, 3)
        The points in the world frame (camera 1's for
        :meth:`StereoRig.from_opencv`): the ML triangulation r^ less its
        second-order bias (``r^ - bias``) when ``second_order``, else r^.
    covariances : ndarray, shape (N, 3, 3)
        sigma^2 V0[r^] (eq. 47), world units squared: pass as ``cov`` to
        :func:`gtsam_rotfit.fns`.
    x1, x2 : ndarray, shape (N, 2)
        Corrected (undistorted) pixels; the rays through them meet at r^.
    pixel_covariances : ndarray, shape (N, 4, 4)
        Covariance of (x^1, y^1, x^2, y^2) in pixels^2: sigma^2 f0^2 times the
        blocks V0[x^], V0[x^, x^'], V0[x^'] of eq. (37) (rank 3: the
        correction removes the component along the epipolar normal; with
        distortion, eq. 37 in the metric of the undistorted noise).
    depths : ndarray, shape (N, 2)
        Depth of each point in front of camera 1 and camera 2.
    squared_error, iterations, converged : ndarray, shape (N,)
        As in :class:`Correction` (``squared_error`` in undistorted pixels; the
        chi-square reading holds without distortion).
    sigma : float or ndarray, shape (N,)
        The pixel noise the covariances were computed for.
    bias : ndarray, shape (N, 3)
        The second-order bias subtracted from r^ (zeros unless
        ``second_order``): :func:`~gtsam_rotfit.stereo.triangulation_bias`.
    rig : StereoRig or None
        The rig, for :meth:`covariances_at`.
    model : {"two-view", "rectified"}
        The measurement model (:mod:`gtsam_rotfit.stereo.second_order`).
    metric : ndarray, shape (N, 4, 4), or None
        Relative covariance of the undistorted pixels (lens distortion), None
        for the identity.
    second_order : bool
        Whether the points are de-biased to second order; consumers that
        know the stereo model (:func:`gtsam_rotfit.stereo_between_factor`)
        then also evaluate the covariances at fused points.
    """

    points: np.ndarray
    covariances: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    pixel_covariances: np.ndarray
    depths: np.ndarray
    squared_error: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    sigma: float | np.ndarray
    bias: np.ndarray | None = None
    rig: StereoRig | None = None
    model: str = "two-view"
    metric: np.ndarray | None = None
    second_order: bool = False

    def __len__(self) -> int:
        return self.points.shape[0]

    def __getitem__(self, index) -> "StereoPoints":
        """The points ``index`` (an integer array, a boolean mask or a slice) as a StereoPoints."""
        if isinstance(index, (int, np.integer)):
            raise ValueError(f"Expected an index array, mask or slice, got the integer {index}")
        n = len(self)

        def pick(a):
            if a is None or np.ndim(a) == 0 or np.shape(a)[0] != n:
                return a
            out = np.ascontiguousarray(np.asarray(a)[index])
            out.setflags(write=False)
            return out

        return StereoPoints(pick(self.points), pick(self.covariances), pick(self.x1), pick(self.x2),
                            pick(self.pixel_covariances), pick(self.depths), pick(self.squared_error),
                            pick(self.iterations), pick(self.converged), pick(self.sigma), pick(self.bias),
                            self.rig, self.model, pick(self.metric), self.second_order)

    def covariances_at(self, points) -> np.ndarray:
        """The covariances of these observations as if their points were ``points`` (N, 3), shape (N, 3, 3).

        The first-order covariance of the same measurement model (eq. 47, or
        the rectified sigma^2 J J^T) at the given world points, e.g. at an
        estimate of the true points that is independent of these
        observations' noise (:func:`gtsam_rotfit.stereo_between_factor`).
        """
        if self.rig is None:
            raise ValueError("Expected StereoPoints made by triangulate or triangulate_rectified, got no rig")
        points = np.asarray(points, dtype=np.float64)
        if points.shape != (len(self), 3):
            raise ValueError(f"Expected `points` of shape ({len(self)}, 3), got {points.shape}")
        return covariances_at(self.rig, points, self.sigma, model=self.model, metric=self.metric)


def _readonly(*arrays):
    for a in arrays:
        if isinstance(a, np.ndarray):
            a.setflags(write=False)


# ------------------------------------------------------------------ the work
def _jjt_rows(J: np.ndarray) -> np.ndarray:
    """(xx, xy, yy) rows of J J^T for (N, 2, 2) Jacobians -> (3, N)."""
    return np.stack([(J[:, 0] * J[:, 0]).sum(1), (J[:, 0] * J[:, 1]).sum(1), (J[:, 1] * J[:, 1]).sum(1)])


def _check_settings(tol, max_iter):
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"Expected a positive finite `tol` (pixels), got {tol}")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"Expected `max_iter` to be a positive integer, got {max_iter!r}")
    return tol, int(max_iter)


def _epipole_error(idx):
    return TriangulationError(
        f"Expected correspondences away from the epipoles, got {idx.size} at the epipoles of both "
        f"images (indices {idx[:10].tolist()}{' ...' if idx.size > 10 else ''}), where the epipolar "
        "constraint has no normal and the correction is undefined: drop them",
        idx,
    )


@dataclass(frozen=True, eq=False)
class _Corrected:
    """The corrected points ``hat`` (4, N), f0-scaled, and per point the
    squared correction (px^2), the iterations and whether they converged."""

    hat: np.ndarray
    squared_error: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray


def _run_correction(F_paper, x1, x2, f0, tol, max_iter, W=None) -> _Corrected:
    """The correction of observed pixels x1, x2 (N, 2) onto x^T F_paper x' = 0."""
    obs = np.stack([x1[:, 0], x1[:, 1], x2[:, 0], x2[:, 1]]) / f0   # eq. (35)
    # The normal n = (P_k F x', P_k F^T x) of the constraint vanishes only with
    # both points at their epipoles; |n| >= s2 * (distance to them), s2 the
    # smaller non-zero singular value of F (unit norm). Closer than
    # _EPIPOLE_DIST (f0-scaled) the iteration has no direction to follow.
    s2 = np.linalg.svd(F_paper, compute_uv=False)[1]
    n = _k.epipolar_normals(F_paper, obs)
    at_epipole = ~(np.sqrt((n * n).sum(axis=0)) > _EPIPOLE_DIST * s2)
    if at_epipole.any():
        raise _epipole_error(np.flatnonzero(at_epipole))
    hat, iterations, converged = _k.correct(F_paper, obs, tol / f0, max_iter, W)
    sq = ((hat - obs) ** 2).sum(axis=0) * (f0 * f0)
    bad = ~np.isfinite(hat).all(axis=0)
    if bad.any():
        raise _epipole_error(np.flatnonzero(bad))
    if not converged.all():
        idx = np.flatnonzero(~converged)
        warnings.warn(
            f"The optimal correction did not reach tol = {tol:g} px within {max_iter} iterations for "
            f"{idx.size} correspondences (indices {idx[:10].tolist()}); see `converged`",
            ConvergenceWarning,
            stacklevel=3,
        )
    return _Corrected(hat, sq, iterations, converged)


def correct_matches(
    F, x1, x2, *, f0: float = DEFAULT_F0, tol: float = DEFAULT_TOL, max_iter: int = DEFAULT_MAX_ITER
) -> Correction:
    """Optimal correction of correspondences onto the epipolar constraint.

    A vectorized replacement for ``cv2.correctMatches``: the same minimizer of
    the squared pixel displacement (Hartley-Sturm), computed by the iteration of
    Kanatani, Sugaya and Niitsuma (2008) for all points at once.

    Parameters
    ----------
    F : array-like, shape (3, 3)
        Fundamental matrix in OpenCV's convention, x2^T F x1 = 0 in homogeneous
        pixels (``rig.fundamental_matrix("opencv")``; any scale).
    x1, x2 : array-like, shape (N, 2)
        Observed pixels in images 1 and 2 (also accepted: OpenCV's (1, N, 2)).
    f0 : float, default 600
        Scale constant (pixels); does not affect the result.
    tol : float, default 1e-9
        Per point, stop after the update that moved the correction by at most
        ``tol`` pixels (that update is applied).
    max_iter : int, default 20
        Iteration limit; points that hit it are flagged in ``converged`` and a
        :class:`~gtsam_rotfit.core.exceptions.ConvergenceWarning` is issued.

    Returns
    -------
    Correction

    Raises
    ------
    ValueError
        On wrong shapes, non-finite values or mismatched counts.
    TriangulationError
        For points at an epipole.
    """
    F = as_matrix(F, "F", (3, 3))
    if not np.linalg.norm(F) > 0:
        raise ValueError("Expected a non-zero fundamental matrix `F`, got zeros")
    x1 = as_pixels(x1, "x1")
    x2 = as_pixels(x2, "x2", len(x1))
    f0 = as_f0(f0)
    tol, max_iter = _check_settings(tol, max_iter)
    Sinv = np.diag([f0, f0, 1.0])
    F_paper = normalized(Sinv @ F.T @ Sinv)  # paper convention, f0-scaled
    cr = _run_correction(F_paper, x1, x2, f0, tol, max_iter)
    hat, sq, it, conv = cr.hat, cr.squared_error, cr.iterations, cr.converged
    c1 = np.ascontiguousarray(hat[:2].T) * f0
    c2 = np.ascontiguousarray(hat[2:].T) * f0
    _readonly(c1, c2, sq, it, conv)
    return Correction(c1, c2, sq, it, conv)


def triangulate(
    rig: StereoRig,
    x1,
    x2,
    sigma=1.0,
    *,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
    second_order: bool = True,
) -> StereoPoints:
    """3-D points and their covariances from pixel correspondences.

    Undistorts (if the cameras have distortion), corrects each pair optimally
    onto the epipolar constraint, intersects the rays and propagates the pixel
    noise to the corrected points (eq. 37) and the 3-D points (eq. 39-47).

    Parameters
    ----------
    rig : StereoRig
    x1, x2 : array-like, shape (N, 2)
        Observed pixels in images 1 and 2 (as the cameras see them, distorted
        if the cameras have distortion coefficients).
    sigma : float or array-like, shape (N,), default 1
        Standard deviation of the pixel noise per coordinate.
    tol, max_iter
        Of the correction, as in :func:`correct_matches`.
    second_order : bool, default True
        Subtract the point's second-order bias (Box's formula,
        :func:`~gtsam_rotfit.stereo.triangulation_bias`; the curvature of the
        projection, not of the lens distortion), so that the points are
        unbiased to O(sigma^2). False: the paper's first-order triangulation
        r^ (the ML point; the reproduced experiment uses it).

    Returns
    -------
    StereoPoints
        ``points`` (N, 3) in the world frame and ``covariances`` (N, 3, 3),
        ready for ``gtsam_rotfit.fns(r, r_prime, cov, cov_prime)``.

    Raises
    ------
    ValueError
        On wrong shapes, non-finite values, mismatched counts or a bad sigma.
    TriangulationError
        (a ValueError) for points behind a camera, on parallel rays or at an
        epipole; its ``indices`` attribute lists them.

    Notes
    -----
    The covariance is first order: it equals the Cramer-Rao bound
    sigma^2 (J^T J)^-1 of the pixel projection Jacobian J = d(x, y, x', y')/dr,
    and its relative error is of order (depth error / depth)^2.

    Examples
    --------
    >>> import gtsam_rotfit as gr
    >>> from gtsam_rotfit.stereo import paper_scene, triangulate
    >>> scene = paper_scene()
    >>> x1, x2 = scene.rig.project(scene.points)
    >>> sp = triangulate(scene.rig, x1, x2, sigma=1.0)
    >>> sp.points.shape, sp.covariances.shape
    ((121, 3), (121, 3, 3))
    """
    if not isinstance(rig, StereoRig):
        raise ValueError(f"Expected `rig` to be a StereoRig, got {type(rig).__name__}")
    x1 = as_pixels(x1, "x1")
    n = len(x1)
    x2 = as_pixels(x2, "x2", n)
    sigma = as_sigma(sigma, n)
    tol, max_iter = _check_settings(tol, max_iter)
    c1, c2 = rig.camera1, rig.camera2
    W = None
    if c1.dist is not None or c2.dist is not None:
        # iid pixel noise on the observed (distorted) pixels becomes
        # sigma^2 J J^T on the undistorted ones, J = d(undistorted)/d(observed)
        x1, J1 = c1.undistort(x1, return_jacobian=True)
        x2, J2 = c2.undistort(x2, return_jacobian=True)
        W = np.concatenate([_jjt_rows(J1), _jjt_rows(J2)])
    f0 = rig.f0

    F = rig.fundamental_matrix("paper")
    cr = _run_correction(F, x1, x2, f0, tol, max_iter, W)
    hat, sq, iterations, converged = cr.hat, cr.squared_error, cr.iterations, cr.converged

    # rays: world direction R K^-1 diag(f0, f0, 1) x^ with unit camera z
    Sinv = np.diag([f0, f0, 1.0])
    M1 = c1.R @ np.linalg.inv(c1.K) @ Sinv
    M2 = c2.R @ np.linalg.inv(c2.K) @ Sinv
    X, d1, d2, sin2 = _k.intersect_rays(M1, c1.t, M2, c2.t, hat)  # eq. (38)
    parallel = ~(sin2 > _PARALLEL_SIN2)
    if parallel.any():
        idx = np.flatnonzero(parallel)
        raise TriangulationError(
            f"Expected rays that meet at a finite point, got {idx.size} correspondences with (nearly) "
            f"parallel rays (indices {idx[:10].tolist()}{' ...' if idx.size > 10 else ''}): "
            "their depth is undetermined; drop them",
            idx,
        )
    behind = ~((d1 > 0) & (d2 > 0))
    if behind.any():
        idx = np.flatnonzero(behind)
        i = int(idx[0])
        raise TriangulationError(
            f"Expected every point in front of both cameras, got {idx.size} behind a camera "
            f"(indices {idx[:10].tolist()}{' ...' if idx.size > 10 else ''}; index {i} has depths "
            f"{d1[i]:.4g} and {d2[i]:.4g}): such correspondences are mismatches or the rig is wrong",
            idx,
        )

    P1 = c1.projection_matrix(f0)
    P2 = c2.projection_matrix(f0)
    normals = _k.epipolar_normals(F, hat)
    V0 = _k.point_covariance(P1, P2, hat, X, normals, f0, W)       # eq. (47)
    s2 = np.square(sigma)
    cov = np.ascontiguousarray(la.from_sym6(V0 * s2))               # sigma^2 V0[r^]
    # eq. (37) in pixels: sigma^2 f0^2 V0[x^ (+) x^']
    pcov = _k.corrected_covariance(normals, W)
    pcov *= np.reshape(s2, (-1, 1, 1))

    r_hat = np.ascontiguousarray(X.T)
    metric = None
    if W is not None:
        metric = np.zeros((n, 4, 4))
        for c in range(2):
            xx, xy, yy = W[3 * c:3 * c + 3]
            metric[:, 2 * c, 2 * c], metric[:, 2 * c, 2 * c + 1] = xx, xy
            metric[:, 2 * c + 1, 2 * c], metric[:, 2 * c + 1, 2 * c + 1] = xy, yy
    if second_order:
        bias = triangulation_bias(rig, r_hat, sigma, metric=metric)
        points = r_hat - bias
    else:
        bias = np.zeros_like(r_hat)
        points = r_hat
    x1h = np.ascontiguousarray(hat[:2].T) * f0
    x2h = np.ascontiguousarray(hat[2:].T) * f0
    depths = np.ascontiguousarray(np.stack([d1, d2], axis=1))
    _readonly(points, cov, x1h, x2h, pcov, depths, sq, iterations, converged, sigma, bias, metric)
    return StereoPoints(points, cov, x1h, x2h, pcov, depths, sq, iterations, converged, sigma, bias, rig,
                        "two-view", metric, bool(second_order))

