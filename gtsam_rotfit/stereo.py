"""Stereo noise model: optimal correction, triangulation and 3-D covariances.

Points triangulated by a calibrated stereo rig are the paper's data source
(section 6): each 3-D point gets its own anisotropic covariance, with the
depth error several times the lateral error. :func:`triangulate` turns pixel
correspondences into points and covariances ready for
:func:`gtsam_rotfit.fns` and the factors.

Pipeline: (1) undistort the pixels if the cameras have distortion
coefficients (``cv2.undistortPoints``); (2) correct each correspondence
optimally onto the epipolar constraint (Kanatani, Sugaya, Niitsuma 2008), the
same minimizer of the squared pixel displacement as Hartley-Sturm's
``cv2.correctMatches``; (3) intersect the rays, which meet exactly after the
correction; (4) propagate the pixel noise to the corrected points (eq. 37)
and to the 3-D point (eq. 39-47).

Frames and conventions
----------------------
World frame
    :meth:`StereoRig.from_paper`: the paper's reference frame. A camera
    "rotated by R and translated by t from the reference position" has its lens
    centre at t and its axes (image x, image y, optical axis) as the columns of
    R; a world point r has camera coordinates R^T (r - t).
    :meth:`StereoRig.from_opencv`: the frame of camera 1 (OpenCV's: x right,
    y down, z forward). Triangulated points are always in the world frame.
Pixels
    Whatever the intrinsic matrix K maps to: for OpenCV calibrations the origin
    is the top-left pixel corner; the paper puts it at the principal point.
    Results do not depend on the origin or on f0 (beyond round-off).
Noise
    Independent Gaussian noise of standard deviation sigma pixels on each
    coordinate of the observed pixels (the paper's model). With lens
    distortion the undistorted pixels then have the covariance sigma^2 J J^T,
    J = d(undistorted)/d(observed) per point (the identity without
    distortion); the correction minimizes the Mahalanobis distance in that
    metric (Kanatani's correction with general V0[x]) and eq. (37) uses it, so
    the covariances stay first-order exact. Without distortion this is the
    Euclidean correction of ``cv2.correctMatches``.
Fundamental matrix
    ``"paper"``: x^T F x' = 0 with x = (x/f0, y/f0, 1) of camera 1 on the left.
    ``"opencv"``: x2^T F x1 = 0 in homogeneous pixels (as ``cv2.stereoCalibrate``
    and ``cv2.correctMatches``); at f0 = 1 it is the transpose of the paper's.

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

from . import _linalg as la
from . import _stereo_kernels as _k
from ._rotation import project_to_rotation, skew
from ._validation import _shape, as_points, as_rotation_matrix
from .result import _frozen
from .exceptions import ConvergenceWarning, DegenerateGeometryError

__all__ = [
    "Camera",
    "StereoRig",
    "StereoPoints",
    "Correction",
    "TriangulationError",
    "correct_matches",
    "triangulate",
    "paper_scene",
    "PaperScene",
]

DEFAULT_F0 = 600.0
# Stopping tolerance of the correction, pixels. An update of size d leaves an
# error of ~d^2 / L (Gauss-Newton on a bilinear constraint; L ~ the image size
# in pixels; measured on the paper scene: updates 1e-3 px -> 2e-10 px -> 2e-13
# px), so the point after an update below 1e-9 px is exact to round-off; 1e-9
# is still ~500x above the spacing of doubles at 1e4 px (1.8e-12), so
# round-off cannot keep a point from stopping. Usually 3 iterations.
DEFAULT_TOL = 1e-9
DEFAULT_MAX_ITER = 20
# A baseline shorter than this fraction of the lens centres' distance from the
# origin is zero to round-off.
_BASELINE_RTOL = 1e-12
# Rays closer to parallel than ~1e-8 rad (sin^2 < 1e-16) meet at "infinity":
# the depth would carry no significant digits.
_PARALLEL_SIN2 = 1e-16
# Both points of a pair within 1e-10 f0 (6e-8 px at f0 = 600) of their
# epipoles: the epipolar constraint has no usable normal there.
_EPIPOLE_DIST = 1e-10
# cv2.undistortPoints runs 5 fixed iterations by default; iterate to 1e-12 px.
_UNDISTORT_CRITERIA = (3, 200, 1e-12)  # cv2.TERM_CRITERIA_COUNT | EPS


def _as_matrix(a, name: str, shape: tuple) -> np.ndarray:
    try:
        m = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape {shape}, got {type(a).__name__}") from exc
    if m.shape != shape:
        raise ValueError(f"Expected `{name}` to have shape {shape}, got {_shape(m)}")
    if not np.isfinite(m).all():
        raise ValueError(f"Expected finite values in `{name}`, got {m.tolist()}")
    return m


def _as_vector3(a, name: str) -> np.ndarray:
    try:
        v = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape (3,), got {type(a).__name__}") from exc
    if v.shape in ((3, 1), (1, 3)):
        v = v.reshape(3)
    if v.shape != (3,):
        raise ValueError(f"Expected `{name}` to have shape (3,) or (3, 1), got {_shape(v)}")
    if not np.isfinite(v).all():
        raise ValueError(f"Expected finite values in `{name}`, got {v.tolist()}")
    return v


def _as_intrinsics(K, name: str) -> np.ndarray:
    K = _as_matrix(K, name, (3, 3))
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(
            f"Expected `{name}` to be an intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"Expected positive focal lengths in `{name}`, got fx = {K[0, 0]}, fy = {K[1, 1]}")
    return K


def _as_pixels(x, name: str, n: int | None = None) -> np.ndarray:
    try:
        a = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape (N, 2), got {type(x).__name__}") from exc
    if a.ndim == 3 and a.shape[0] == 1 and a.shape[2] == 2:  # OpenCV's (1, N, 2)
        a = a[0]
    elif a.ndim == 3 and a.shape[1] == 1 and a.shape[2] == 2:  # OpenCV's (N, 1, 2)
        a = a[:, 0]
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"Expected `{name}` to have shape (N, 2) of pixel coordinates, got {_shape(a)}")
    if n is not None and a.shape[0] != n:
        raise ValueError(
            f"Expected `{name}` to have shape ({n}, 2), one point per point of `x1`, got {_shape(a)}"
        )
    if a.shape[0] == 0:
        raise ValueError(f"Expected at least one correspondence in `{name}`, got shape {_shape(a)}")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"Expected finite values in `{name}`, got {a[i].tolist()} at index {i}")
    return a


def _as_f0(f0) -> float:
    try:
        v = float(f0)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `f0` to be a positive number, got {f0!r}") from exc
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"Expected `f0` to be a positive finite number (pixels), got {v}")
    return v


def _as_sigma(sigma, n: int):
    s = np.array(sigma, dtype=np.float64)  # a copy: the result freezes it
    if s.ndim == 0:
        pass
    elif s.shape != (n,):
        raise ValueError(f"Expected `sigma` to be a scalar or of shape ({n},), got {_shape(s)}")
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError(f"Expected `sigma` (pixels) to be positive and finite, got {s if s.ndim == 0 else s[~(s > 0) | ~np.isfinite(s)][:5]}")
    return float(s) if s.ndim == 0 else s


def _as_image_size(size):
    if size is None:
        return None
    try:
        w, h = (float(v) for v in size)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `image_size` as (width, height) in pixels, got {size!r}") from exc
    if not (w > 0 and h > 0 and np.isfinite(w) and np.isfinite(h)):
        raise ValueError(f"Expected a positive `image_size` (width, height), got {size!r}")
    return (w, h)


def _normalized(F: np.ndarray) -> np.ndarray:
    return F / np.linalg.norm(F)


class TriangulationError(DegenerateGeometryError, ValueError):
    """Correspondences that cannot be triangulated as given.

    Raised for points that triangulate behind a camera, on parallel rays
    (at infinity) or at an epipole. It is a :class:`ValueError` (the input is
    inconsistent with the rig) and a
    :class:`~gtsam_rotfit.exceptions.DegenerateGeometryError`.

    Attributes
    ----------
    indices : ndarray of int
        The offending correspondences; drop them and call again.
    """

    def __init__(self, message: str, indices):
        super().__init__(message, axis=None)
        self.indices = np.asarray(indices, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera, optionally with lens distortion.

    Parameters
    ----------
    K : array-like, shape (3, 3)
        Intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (pixels).
    R : array-like, shape (3, 3)
        Orientation: the columns are the camera's x, y and optical axes in the
        world (the paper's "rotated by R from the reference position"). It is
        projected onto SO(3) (SVD) after validation.
    t : array-like, shape (3,)
        Lens centre in the world.
    dist : array-like, shape (k,) or None
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, ...]]), or None
        for an ideal pinhole.
    image_size : (width, height) or None
        Image size in pixels; the image spans [0, width] x [0, height] in pixel
        coordinates (OpenCV's convention), used only by :meth:`in_image`.

    Notes
    -----
    A world point r has camera coordinates c = R^T (r - t) and projects to the
    ideal pixel K c / c_z.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    dist: np.ndarray | None = None
    image_size: tuple | None = None

    def __post_init__(self):
        object.__setattr__(self, "K", _frozen(_as_intrinsics(self.K, "K")))
        R = project_to_rotation(as_rotation_matrix(self.R, "R"))
        object.__setattr__(self, "R", _frozen(R))
        object.__setattr__(self, "t", _frozen(_as_vector3(self.t, "t")))
        if self.dist is not None:
            d = np.array(self.dist, dtype=np.float64).ravel()
            if d.size not in (4, 5, 8, 12, 14) or not np.isfinite(d).all():
                raise ValueError(
                    f"Expected `dist` to hold 4, 5, 8, 12 or 14 finite OpenCV distortion coefficients, got {d.tolist()}"
                )
            object.__setattr__(self, "dist", None if not d.any() else _frozen(d))
        object.__setattr__(self, "image_size", _as_image_size(self.image_size))

    def projection_matrix(self, f0: float | None = None) -> np.ndarray:
        """The 3x4 projection matrix.

        Parameters
        ----------
        f0 : float or None
            None: pixels, x_pix ~ K (R^T, -R^T t) X. A number: the paper's
            f0-scaled P = diag(1/f0, 1/f0, 1) K (R^T, -R^T t) (eq. 36, which is
            diag(f/f0, f/f0, 1) (R^T, -R^T t) for K = diag(f, f, 1)).

        Returns
        -------
        P : ndarray, shape (3, 4)
        """
        Rt = self.R.T
        P = self.K @ np.hstack([Rt, -(Rt @ self.t)[:, None]])
        if f0 is not None:
            P = np.diag([1.0 / _as_f0(f0), 1.0 / _as_f0(f0), 1.0]) @ P  # eq. (36)
        return P

    def to_camera(self, points) -> np.ndarray:
        """Camera coordinates R^T (r - t) of world points, shape (N, 3)."""
        r = as_points(points, "points")
        return (r - self.t) @ self.R

    def depth(self, points) -> np.ndarray:
        """Depth along the optical axis (negative behind the camera), shape (N,)."""
        return self.to_camera(points)[:, 2]

    def project(self, points) -> np.ndarray:
        """Pixels observed for world points, shape (N, 2) (distorted if the camera has ``dist``).

        Points behind the camera project like points in front (through the
        lens centre); check :meth:`depth`.
        """
        c = self.to_camera(points)
        if self.dist is None:
            p = c @ self.K.T
            return p[:, :2] / p[:, 2:3]
        import cv2

        out, _ = cv2.projectPoints(c.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        return out.reshape(-1, 2)

    def undistort(self, pixels, return_jacobian: bool = False):
        """Ideal (undistorted) pixels of observed ones, shape (N, 2), same K.

        Uses ``cv2.undistortPoints(..., P=K)`` iterated to 1e-12 px (its
        default is five fixed iterations); returns a copy when ``dist`` is None.

        Parameters
        ----------
        pixels : array-like, shape (N, 2)
        return_jacobian : bool, default False
            Also return d(undistorted pixel)/d(observed pixel), shape (N, 2, 2)
            (the identity without ``dist``): the inverse of the distortion's
            Jacobian from ``cv2.projectPoints``, times K's 2x2 block.

        Returns
        -------
        undistorted : ndarray, shape (N, 2)
        jacobian : ndarray, shape (N, 2, 2)
            Only with ``return_jacobian``.
        """
        x = _as_pixels(pixels, "pixels")
        if self.dist is None:
            if return_jacobian:
                return x.copy(), np.broadcast_to(np.eye(2), (len(x), 2, 2)).copy()
            return x.copy()
        import cv2

        out = cv2.undistortPoints(
            x.reshape(-1, 1, 2), self.K, self.dist, P=self.K, criteria=_UNDISTORT_CRITERIA
        ).reshape(-1, 2)
        if not return_jacobian:
            return out
        # normalized ideal rays (u, v, 1); d(distorted pixel)/d(u, v) is
        # d/d(tvec_x, tvec_y) of projectPoints at rvec = tvec = 0 (z = 1)
        uv = np.linalg.solve(self.K, np.c_[out, np.ones(len(out))].T).T
        _, jac = cv2.projectPoints(uv.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        Jd_uv = jac[:, 3:5].reshape(-1, 2, 2)                      # distorted px per (u, v)
        # d(undistorted px) = K2 d(u, v) = K2 Jd_uv^-1 d(distorted px)
        J = self.K[:2, :2] @ np.linalg.inv(Jd_uv)
        return out, J

    def in_image(self, pixels) -> np.ndarray:
        """Whether pixels lie in [0, width] x [0, height]; all True without ``image_size``."""
        x = _as_pixels(pixels, "pixels")
        if self.image_size is None:
            return np.ones(len(x), dtype=bool)
        w, h = self.image_size
        return (x[:, 0] >= 0) & (x[:, 0] <= w) & (x[:, 1] >= 0) & (x[:, 1] <= h)


@dataclass(frozen=True, eq=False)
class StereoRig:
    """Two calibrated cameras and the scale constant f0.

    Build one with :meth:`from_paper` (the paper's parameters, eq. 35-36) or
    :meth:`from_opencv` (``cv2.stereoCalibrate`` outputs).

    Parameters
    ----------
    camera1, camera2 : Camera
        The cameras, poses in the world frame (see the module docstring).
    f0 : float, default 600
        Scale constant (pixels) of the f0-scaled coordinates (eq. 35). It only
        conditions the arithmetic: results do not depend on it.

    Raises
    ------
    ValueError
        If the lens centres coincide (zero baseline: depth is unobservable).
    """

    camera1: Camera
    camera2: Camera
    f0: float = DEFAULT_F0

    def __post_init__(self):
        for name in ("camera1", "camera2"):
            if not isinstance(getattr(self, name), Camera):
                raise ValueError(f"Expected `{name}` to be a Camera, got {type(getattr(self, name)).__name__}")
        object.__setattr__(self, "f0", _as_f0(self.f0))
        t1, t2 = self.camera1.t, self.camera2.t
        scale = max(np.linalg.norm(t1), np.linalg.norm(t2))
        b = np.linalg.norm(t2 - t1)
        if not b > _BASELINE_RTOL * scale:
            raise ValueError(
                f"Expected distinct lens centres (a non-zero baseline), got centres {t1.tolist()} and "
                f"{t2.tolist()} (baseline {b:.3g}): a rig without a baseline cannot triangulate depth"
            )

    # ----------------------------------------------------------- constructors
    @classmethod
    def from_paper(
        cls,
        R1,
        t1,
        R2,
        t2,
        focal_length: float,
        focal_length2: float | None = None,
        *,
        f0: float = DEFAULT_F0,
        principal_point=(0.0, 0.0),
        image_size=None,
    ) -> "StereoRig":
        """Rig from the paper's parameters (eq. 35-36).

        Parameters
        ----------
        R1, t1, R2, t2 : array-like, shapes (3, 3), (3,), (3, 3), (3,)
            Each camera rotated by R_k and translated by t_k from the reference
            position (lens centre at the world origin, optical axis along Z,
            image x, y along X, Y).
        focal_length, focal_length2 : float
            Focal lengths f, f' in pixels (``focal_length2`` defaults to f).
        f0 : float, default 600
            Scale constant (pixels).
        principal_point : (float, float), default (0, 0)
            Pixel coordinates of the principal point; the paper puts the image
            origin there. Results do not depend on it.
        image_size : (width, height) or None
            Only for :meth:`Camera.in_image`: the image spans [0, w] x [0, h],
            so use ``principal_point=(w/2, h/2)`` for a centred principal point.

        Returns
        -------
        StereoRig
        """
        f1 = float(focal_length)
        f2 = f1 if focal_length2 is None else float(focal_length2)
        for name, f in (("focal_length", f1), ("focal_length2", f2)):
            if not (np.isfinite(f) and f > 0):
                raise ValueError(f"Expected `{name}` to be a positive focal length in pixels, got {f}")
        try:
            cx, cy = (float(v) for v in principal_point)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Expected `principal_point` as (cx, cy), got {principal_point!r}") from exc
        K1 = np.array([[f1, 0.0, cx], [0.0, f1, cy], [0.0, 0.0, 1.0]])
        K2 = np.array([[f2, 0.0, cx], [0.0, f2, cy], [0.0, 0.0, 1.0]])
        return cls(Camera(K1, R1, t1, None, image_size), Camera(K2, R2, t2, None, image_size), f0)

    @classmethod
    def from_opencv(
        cls, K1, K2, R, T, dist1=None, dist2=None, image_size=None, *, f0: float = DEFAULT_F0
    ) -> "StereoRig":
        """Rig from ``cv2.stereoCalibrate`` outputs; the world frame is camera 1's.

        Parameters
        ----------
        K1, K2 : array-like, shape (3, 3)
            Camera matrices (any principal point, fx != fy and skew allowed).
        R, T : array-like, shapes (3, 3) and (3,) or (3, 1)
            Pose of camera 2 relative to camera 1 as OpenCV returns it:
            x2 = R x1 + T for camera coordinates x1, x2. Camera 2 then has
            orientation R^T and lens centre -R^T T in the world (= camera 1) frame.
        dist1, dist2 : array-like or None
            Distortion coefficients; pixels are undistorted with
            ``cv2.undistortPoints`` before the correction.
        image_size : (width, height) or None
            As passed to ``cv2.stereoCalibrate``; only for :meth:`Camera.in_image`.
        f0 : float, default 600
            Scale constant (pixels).

        Returns
        -------
        StereoRig
        """
        R = project_to_rotation(as_rotation_matrix(R, "R"))
        T = _as_vector3(T, "T")
        cam1 = Camera(K1, np.eye(3), np.zeros(3), dist1, image_size)
        cam2 = Camera(K2, R.T, -R.T @ T, dist2, image_size)
        return cls(cam1, cam2, f0)

    # [issue 11] from_projection_matrices: moves to stereo/camera.py with the class.
    @classmethod
    def from_projection_matrices(cls, P1, P2, image_size=None, *, f0: float = DEFAULT_F0) -> "StereoRig":
        """Rig from the 3x4 projection matrices of a rectified left-right pair.

        For KITTI's ``calib.txt`` (``P0``, ``P1``: the rectified grey cameras)
        or the ``P1``, ``P2`` of ``cv2.stereoRectify``: P_k = K_k [I | t_k]
        in pixels, the cameras parallel, camera 2 to the right of camera 1
        (for KITTI P1 = K [I | -b e_x], b the baseline). The world frame is
        camera 1's (x right, y down, z forward), as in :meth:`from_opencv`.

        Parameters
        ----------
        P1, P2 : array-like, shape (3, 4)
            Projection matrices of the left and the right camera, any common
            positive or negative scale each.
        image_size : (width, height) or None
            Only for :meth:`Camera.in_image`.
        f0 : float, default 600
            Scale constant (pixels).

        Returns
        -------
        StereoRig
            Ideal pinhole cameras (no distortion: the images are rectified),
            both with R = I; camera 1 at the origin, camera 2 at t1 - t2
            (t_k = K_k^-1 P_k[:, 3]).

        Raises
        ------
        ValueError
            If a matrix is not of the rectified form K [I | t] (a rotated
            camera), the two cameras differ in fx, fy, skew or cy (rows not
            aligned; cx may differ, as ``stereoRectify`` allows), the baseline
            is not horizontal (off-axis components above 5 % of it) or the
            second camera is not to the right of the first.
        """
        mats = []
        for name, P in (("P1", P1), ("P2", P2)):
            P = _as_matrix(P, name, (3, 4))
            M = P[:, :3]
            scale = np.abs(M).max()
            # a rectified camera K [I | t] has a left block with last row (0, 0, 1), up to scale;
            # 1e-9 of its largest entry is round-off of a written file, not a rotation
            if not (abs(M[2, 2]) > 1e-9 * scale) or np.abs(M[[1, 2, 2], [0, 0, 1]]).max() > 1e-9 * scale:
                raise ValueError(
                    f"Expected `{name}` of a rectified camera, K [I | t] with K upper triangular, got "
                    f"the left 3x3 block {M.tolist()}: for cameras rotated relative to each other use "
                    "StereoRig.from_opencv with R and T"
                )
            P = P / M[2, 2]
            P[[1, 2, 2], [0, 0, 1]] = 0.0    # the round-off checked above
            mats.append(P)
        K1, K2 = mats[0][:, :3], mats[1][:, :3]
        # same fx, skew, fy, cy: the image rows are aligned; ~7 significant digits survive a text file
        same = (K1[0, 0], K1[0, 1], K1[1, 1], K1[1, 2]), (K2[0, 0], K2[0, 1], K2[1, 1], K2[1, 2])
        if not np.allclose(same[0], same[1], rtol=1e-6, atol=1e-6 * K1[0, 0]):
            raise ValueError(
                "Expected rectified cameras with the same fx, skew, fy and cy (aligned image rows), got "
                f"(fx, s, fy, cy) = {list(same[0])} in `P1` and {list(same[1])} in `P2`"
            )
        t1 = np.linalg.solve(K1, mats[0][:, 3])
        t2 = np.linalg.solve(K2, mats[1][:, 3])
        c2 = t1 - t2                         # camera 2's lens centre in camera 1's frame
        b = float(c2[0])
        if not np.linalg.norm(c2[1:]) <= 0.05 * abs(b) or b == 0:
            raise ValueError(
                f"Expected a horizontal baseline (camera 2 beside camera 1 along x), got camera 2's centre "
                f"at {c2.tolist()} in camera 1's frame"
            )
        if b < 0:
            raise ValueError(
                f"Expected `P2` to be the right camera (its centre at +x of the left one's), got its centre "
                f"at x = {b:.6g}: swap P1 and P2"
            )
        I = np.eye(3)
        return cls(
            Camera(K1, I, np.zeros(3), None, image_size),
            Camera(K2, I, c2, None, image_size),
            f0,
        )

    # --------------------------------------------------------------- geometry
    @property
    def baseline(self) -> float:
        """Distance between the lens centres (world units)."""
        return float(np.linalg.norm(self.camera2.t - self.camera1.t))

    def projection_matrices(self, f0: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(P, P'), each (3, 4); see :meth:`Camera.projection_matrix`."""
        return self.camera1.projection_matrix(f0), self.camera2.projection_matrix(f0)

    def fundamental_matrix(self, convention: str = "paper") -> np.ndarray:
        """The fundamental matrix of the (undistorted) images, unit Frobenius norm.

        Parameters
        ----------
        convention : {"paper", "opencv"}
            ``"paper"``: x^T F x' = 0 for the f0-scaled points
            x = (x/f0, y/f0, 1) of camera 1 and x' of camera 2 (the F of eq. 37).
            ``"opencv"``: x2^T F x1 = 0 for homogeneous pixels (x, y, 1), as
            returned by ``cv2.stereoCalibrate`` and expected by
            ``cv2.correctMatches``. At f0 = 1 it is the transpose of the paper's.

        Returns
        -------
        F : ndarray, shape (3, 3)

        Notes
        -----
        Rays d = R K^-1 x through the lens centres t, t' are coplanar with the
        baseline: d^T [t' - t]x d' = 0, so in pixels
        F_pix = K^-T R^T [t' - t]x R' K'^-1 (x_pix^T F_pix x_pix' = 0).
        """
        c1, c2 = self.camera1, self.camera2
        Fpix = np.linalg.inv(c1.K).T @ c1.R.T @ skew(c2.t - c1.t) @ c2.R @ np.linalg.inv(c2.K)
        if convention == "opencv":
            return _normalized(Fpix.T)
        if convention == "paper":
            Sinv = np.diag([self.f0, self.f0, 1.0])
            return _normalized(Sinv @ Fpix @ Sinv)
        raise ValueError(f"Expected `convention` to be 'paper' or 'opencv', got {convention!r}")

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (x1, x2) of world points in both images, each (N, 2)."""
        return self.camera1.project(points), self.camera2.project(points)

    def viewing_axes(self, points) -> np.ndarray:
        """Per-point axes (vertical, horizontal, depth) of the stereo error ellipsoid.

        depth: the unit line of sight from the middle of the baseline to the
        point; horizontal: the baseline's component orthogonal to it;
        vertical: depth x horizontal. These are the axes of the paper's
        "vertical : horizontal : depth" error ratios (section 7).

        Parameters
        ----------
        points : array-like, shape (N, 3)
            World points.

        Returns
        -------
        axes : ndarray, shape (N, 3, 3)
            ``axes[a]`` has rows (vertical, horizontal, depth), unit vectors.
        """
        r = as_points(points, "points")
        t1, t2 = self.camera1.t, self.camera2.t
        d = r - 0.5 * (t1 + t2)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        b = t2 - t1
        h = b[None, :] - (d @ b)[:, None] * d
        hn = np.linalg.norm(h, axis=1, keepdims=True)
        if not (hn > 0).all():
            i = int(np.argmin(hn[:, 0]))
            raise ValueError(f"Expected points off the baseline line, got {r[i].tolist()} at index {i}")
        h /= hn
        v = np.cross(d, h)
        return np.stack([v, h, d], axis=1)

    def visible(self, points) -> np.ndarray:
        """Whether each world point is in front of both cameras and inside both
        images (when their sizes are known), shape (N,) bool."""
        r = as_points(points, "points")
        ok = (self.camera1.depth(r) > 0) & (self.camera2.depth(r) > 0)
        x1, x2 = self.project(r)
        return ok & self.camera1.in_image(x1) & self.camera2.in_image(x2)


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
        r^ in the world frame (camera 1's for :meth:`StereoRig.from_opencv`).
    covariances : ndarray, shape (N, 3, 3)
        sigma^2 V0[r^] (eq. 47), world units squared: pass as ``cov`` to
        :func:`gtsam_rotfit.fns`.
    x1, x2 : ndarray, shape (N, 2)
        Corrected (undistorted) pixels; the rays through them meet at ``points``.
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

    def __len__(self) -> int:
        return self.points.shape[0]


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


def _run_correction(F_paper, x1, x2, f0, tol, max_iter, W=None):
    """Returns hat (4, N) f0-scaled, squared error (px^2), iterations, converged."""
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
    return hat, sq, iterations, converged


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
        :class:`~gtsam_rotfit.exceptions.ConvergenceWarning` is issued.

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
    F = _as_matrix(F, "F", (3, 3))
    if not np.linalg.norm(F) > 0:
        raise ValueError("Expected a non-zero fundamental matrix `F`, got zeros")
    x1 = _as_pixels(x1, "x1")
    x2 = _as_pixels(x2, "x2", len(x1))
    f0 = _as_f0(f0)
    tol, max_iter = _check_settings(tol, max_iter)
    Sinv = np.diag([f0, f0, 1.0])
    F_paper = _normalized(Sinv @ F.T @ Sinv)  # paper convention, f0-scaled
    hat, sq, it, conv = _run_correction(F_paper, x1, x2, f0, tol, max_iter)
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
    x1 = _as_pixels(x1, "x1")
    n = len(x1)
    x2 = _as_pixels(x2, "x2", n)
    sigma = _as_sigma(sigma, n)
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
    hat, sq, iterations, converged = _run_correction(F, x1, x2, f0, tol, max_iter, W)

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

    points = np.ascontiguousarray(X.T)
    x1h = np.ascontiguousarray(hat[:2].T) * f0
    x2h = np.ascontiguousarray(hat[2:].T) * f0
    depths = np.ascontiguousarray(np.stack([d1, d2], axis=1))
    _readonly(points, cov, x1h, x2h, pcov, depths, sq, iterations, converged, sigma)
    return StereoPoints(points, cov, x1h, x2h, pcov, depths, sq, iterations, converged, sigma)


# -------------------------------------------------------------- paper scene
@dataclass(frozen=True, eq=False)
class PaperScene:
    """The paper-like stereo experiment of section 7 (see :func:`paper_scene`).

    Attributes
    ----------
    points : ndarray, shape (N, 3)
        Grid points in the world frame, row by row; the centre point
        ``points[center_index]`` is the world origin.
    rig : StereoRig
    grid_shape : (int, int)
        (rows, columns) of the grid.
    center_index : int
        Index of the grid's centre point (the world origin).

    Use ``rig.viewing_axes(points)`` for the axes of the paper's
    vertical : horizontal : depth error ratios.
    """

    points: np.ndarray
    rig: StereoRig
    grid_shape: tuple
    center_index: int


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def paper_scene(
    *,
    grid_points: int = 11,
    grid_size: float = 10.0,
    curvature_radius: float = 20.0,
    distance: float = 20.0,
    convergence_deg: float = 10.0,
    focal_length: float = 600.0,
    image_size=(800, 500),
    f0: float = DEFAULT_F0,
) -> PaperScene:
    """A curved grid at the world origin seen by a converging stereo rig.

    The paper (section 7) gives only: a curved grid whose centre grid point is
    the world origin, two cameras seeing it at 10 degrees, 800 x 500 pixel
    images and a 600 pixel focal length. The rest is chosen here:

    - grid: ``grid_points`` x ``grid_points`` points spanning ``grid_size`` x
      ``grid_size`` world units in X and Y (default 11 x 11 points, spacing 1),
      on the sphere of radius ``curvature_radius`` (default 20) through the
      origin, bulging towards the cameras: Z = R_c - sqrt(R_c^2 - X^2 - Y^2),
      so the centre is nearest and the rim farther (Z = 1.29 at the default
      corners).
    - cameras: lens centres at ``distance`` (default 20) from the origin, at
      -/+ ``convergence_deg`` / 2 about the vertical (Y) axis, both optical axes
      through the origin, so the lines of sight to the centre meet at
      ``convergence_deg`` (default 10 degrees; baseline 2 d sin 5 deg = 3.49).
      The world frame is the paper's: image x, y axes parallel to X, Y, depth
      along Z. Principal point at the image centre, pixels from the top-left
      corner (image [0, 800] x [0, 500]).

    With the defaults every grid point stays inside both images after any
    10-degree rotation about an axis through the origin (the tests check it
    for random axes; the worst margin over 2000 random axes is 79 pixels at
    the top and bottom and 227 pixels at the sides).

    Returns
    -------
    PaperScene
    """
    n = int(grid_points)
    if n < 1 or n % 2 == 0:
        raise ValueError(f"Expected an odd `grid_points` (so that a grid point is at the origin), got {grid_points!r}")
    for name, v in (("grid_size", grid_size), ("curvature_radius", curvature_radius), ("distance", distance)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"Expected a positive `{name}`, got {v}")
    if not (0 < convergence_deg < 180):
        raise ValueError(f"Expected `convergence_deg` in (0, 180), got {convergence_deg}")
    half = 0.5 * grid_size
    u = np.linspace(-half, half, n)
    Xg, Yg = np.meshgrid(u, u)                 # rows: Y, columns: X
    rho2 = Xg**2 + Yg**2
    if not (rho2.max() < curvature_radius**2):
        raise ValueError(
            f"Expected `curvature_radius` > the grid's half diagonal {np.sqrt(rho2.max()):.4g}, got {curvature_radius}"
        )
    Zg = curvature_radius - np.sqrt(curvature_radius**2 - rho2)  # sphere, centre at (0, 0, R_c)
    points = np.stack([Xg.ravel(), Yg.ravel(), Zg.ravel()], axis=1)
    center = (n * n) // 2
    points[center] = 0.0
    h = np.deg2rad(convergence_deg) / 2
    R1, R2 = _rot_y(h), _rot_y(-h)             # optical axes (+/- sin h, 0, cos h)
    t1 = -distance * R1[:, 2]
    t2 = -distance * R2[:, 2]
    w, hgt = _as_image_size(image_size)
    rig = StereoRig.from_paper(
        R1, t1, R2, t2, focal_length, f0=f0, principal_point=(w / 2, hgt / 2), image_size=(w, hgt)
    )
    points = _frozen(points)
    return PaperScene(points, rig, (n, n), center)
