"""Calibrated cameras and the stereo rig: projection, undistortion, the
fundamental matrix and the viewing axes of the error ellipsoid.

The frames, pixel and fundamental-matrix conventions are listed in
:mod:`gtsam_rotfit.stereo`; the symbols (f0, P, F, ...) in
:mod:`gtsam_rotfit.stereo.triangulation`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.rotation import project_to_rotation, skew
from ..core.validation import as_points, as_rotation_matrix
from ..core.results import frozen_array
from ._inputs import as_f0, as_image_size, as_intrinsics, as_matrix, as_pixels, as_vector3, normalized

__all__ = ["Camera", "StereoRig", "DEFAULT_F0"]

DEFAULT_F0 = 600.0
# A baseline shorter than this fraction of the lens centres' distance from the
# origin is zero to round-off.
_BASELINE_RTOL = 1e-12
# cv2.undistortPoints runs 5 fixed iterations by default; iterate to 1e-12 px.
_UNDISTORT_CRITERIA = (3, 200, 1e-12)  # cv2.TERM_CRITERIA_COUNT | EPS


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
        object.__setattr__(self, "K", frozen_array(as_intrinsics(self.K, "K")))
        R = project_to_rotation(as_rotation_matrix(self.R, "R"))
        object.__setattr__(self, "R", frozen_array(R))
        object.__setattr__(self, "t", frozen_array(as_vector3(self.t, "t")))
        if self.dist is not None:
            d = np.array(self.dist, dtype=np.float64).ravel()
            if d.size not in (4, 5, 8, 12, 14) or not np.isfinite(d).all():
                raise ValueError(
                    f"Expected `dist` to hold 4, 5, 8, 12 or 14 finite OpenCV distortion coefficients, got {d.tolist()}"
                )
            object.__setattr__(self, "dist", None if not d.any() else frozen_array(d))
        object.__setattr__(self, "image_size", as_image_size(self.image_size))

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
            P = np.diag([1.0 / as_f0(f0), 1.0 / as_f0(f0), 1.0]) @ P  # eq. (36)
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
        x = as_pixels(pixels, "pixels")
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
        x = as_pixels(pixels, "pixels")
        if self.image_size is None:
            return np.ones(len(x), dtype=bool)
        w, h = self.image_size
        return (x[:, 0] >= 0) & (x[:, 0] <= w) & (x[:, 1] >= 0) & (x[:, 1] <= h)


@dataclass(frozen=True, eq=False)
class StereoRig:
    """Two calibrated cameras and the scale constant f0.

    Build one with :meth:`from_paper` (the paper's parameters, eq. 35-36),
    :meth:`from_opencv` (``cv2.stereoCalibrate`` outputs) or
    :meth:`from_projection_matrices` (a rectified pair, e.g. KITTI's ``calib.txt``).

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
        object.__setattr__(self, "f0", as_f0(self.f0))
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
        T = as_vector3(T, "T")
        cam1 = Camera(K1, np.eye(3), np.zeros(3), dist1, image_size)
        cam2 = Camera(K2, R.T, -R.T @ T, dist2, image_size)
        return cls(cam1, cam2, f0)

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
            P = as_matrix(P, name, (3, 4))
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
            return normalized(Fpix.T)
        if convention == "paper":
            Sinv = np.diag([self.f0, self.f0, 1.0])
            return normalized(Sinv @ Fpix @ Sinv)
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

