"""Landmark tracks of a rectified stereo rig: GTSAM's stereo VO files and
a KITTI-like synthetic sequence with ground truth.

A :class:`StereoTracks` holds what a stereo back-end sees: the rig's
calibration, one camera-to-world pose per frame (an initial estimate, or the
truth), and M observations, observation m being landmark ``landmark[m]``
seen from frame ``frame[m]`` at the rectified pixels (uL, uR, v) of
``pixels[m]`` -- GTSAM's ``StereoPoint2`` convention: left and right column,
one common row. The pixel noise model is GTSAM's: independent Gaussian noise
of ``sigma`` on each of uL, uR and v.

Frames are those of the left camera: x right, y down, z forward (OpenCV's
and KITTI's); the right camera sits at x = +baseline. A point (X, Y, Z) in
frame k projects to uL = fx X / Z + cx, uR = fx (X - b) / Z + cx,
v = fy Y / Z + cy.

- :func:`read_gtsam_vo`: GTSAM's stereo VO files (``VO_calibration*.txt``,
  ``VO_camera_poses*.txt``, ``VO_stereo_factors*.txt``, as read by its
  ``StereoVOExample_large``); by default the KITTI-00 observations shipped
  in the gtsam wheel (``gtsam/Data``).
- :func:`kitti_like_tracks`: a synthetic sequence of KITTI's rig (f = 718.9
  px, b = 0.537 m, 1241 x 376 px) driving forward with gentle yaw, landmarks
  at 4-60 m each tracked over a run of frames, with the true poses and
  landmarks.
- :func:`stereo_ba_graph`: GTSAM's own stereo bundle adjustment of the
  tracks (``GenericStereoFactor3D``, the landmarks as ``Point3`` variables),
  the reference back-end.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.results import frozen_array as _frozen
from .synthetic import forward_trajectory

__all__ = ["StereoTracks", "read_gtsam_vo", "kitti_like_tracks", "stereo_ba_graph", "gtsam_data_dir"]

#: KITTI-00's rectified grey cameras, as in GTSAM's ``VO_calibration00.txt``
KITTI_FX, KITTI_CX, KITTI_CY, KITTI_BASELINE = 718.856, 607.1928, 185.2157, 0.53716571890
KITTI_IMAGE_SIZE = (1241, 376)


@dataclass(frozen=True, eq=False)
class StereoTracks:
    """Observations of landmarks by a rectified stereo rig over K frames.

    Attributes
    ----------
    fx, fy, cx, cy : float
        Intrinsics of both rectified cameras (pixels).
    baseline : float
        Distance of the right camera from the left one along x (metres).
    poses : ndarray, shape (K, 4, 4)
        Camera-to-world pose of each frame's left camera: the truth for a
        synthetic sequence, the initial estimate for files.
    frame, landmark : ndarray of int64, shape (M,)
        Frame index (0..K-1) and landmark index (0..L-1) of each observation.
    pixels : ndarray, shape (M, 3)
        Observed (uL, uR, v) in pixels.
    sigma : float or None
        Pixel noise (standard deviation of each of uL, uR, v) if known.
    true_poses : ndarray, shape (K, 4, 4), or None
        Ground truth (synthetic sequences).
    true_landmarks : ndarray, shape (L, 3), or None
        Ground-truth landmarks in the world (synthetic sequences).
    frame_ids, landmark_ids : ndarray of int64
        The files' own pose and landmark ids of indices 0..K-1 and 0..L-1.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    poses: np.ndarray
    frame: np.ndarray
    landmark: np.ndarray
    pixels: np.ndarray
    sigma: float | None = None
    true_poses: np.ndarray | None = None
    true_landmarks: np.ndarray | None = None
    frame_ids: np.ndarray = field(default=None)
    landmark_ids: np.ndarray = field(default=None)

    def __post_init__(self):
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"Expected `poses` of shape (K, 4, 4), got {poses.shape}")
        frame = np.asarray(self.frame, dtype=np.int64)
        landmark = np.asarray(self.landmark, dtype=np.int64)
        pixels = np.asarray(self.pixels, dtype=np.float64)
        m = frame.shape[0]
        if frame.shape != (m,) or landmark.shape != (m,) or pixels.shape != (m, 3):
            raise ValueError(
                f"Expected `frame` (M,), `landmark` (M,) and `pixels` (M, 3), got {frame.shape}, "
                f"{landmark.shape} and {pixels.shape}"
            )
        if m and (frame.min() < 0 or frame.max() >= poses.shape[0] or landmark.min() < 0):
            raise ValueError(f"Expected frame indices in 0..{poses.shape[0] - 1} and landmark indices >= 0")
        if not np.isfinite(pixels).all():
            raise ValueError("Expected finite pixels, got NaN or infinity")
        for name, value in (("poses", poses), ("frame", frame), ("landmark", landmark), ("pixels", pixels)):
            object.__setattr__(self, name, _frozen(value, value.dtype))
        n_landmarks = int(landmark.max()) + 1 if m else 0
        ids = {"frame_ids": poses.shape[0], "landmark_ids": n_landmarks}
        for name, n in ids.items():
            value = getattr(self, name)
            object.__setattr__(self, name, _frozen(np.arange(n) if value is None else value, np.int64))
        for name in ("true_poses", "true_landmarks"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _frozen(np.asarray(value, dtype=np.float64)))

    @property
    def n_frames(self) -> int:
        return self.poses.shape[0]

    @property
    def n_landmarks(self) -> int:
        return int(self.landmark.max()) + 1 if self.landmark.size else 0

    def __len__(self) -> int:
        return self.frame.shape[0]

    def rig(self):
        """The rectified rig as a :class:`gtsam_rotfit.stereo.StereoRig` (world = left camera)."""
        from ..stereo import StereoRig

        K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        P1 = np.hstack([K, np.zeros((3, 1))])
        P2 = np.hstack([K, (K @ np.array([-self.baseline, 0.0, 0.0]))[:, None]])
        return StereoRig.from_projection_matrices(P1, P2)

    def in_frame(self, k: int) -> np.ndarray:
        """Indices of the observations made from frame ``k`` (ordered by landmark)."""
        idx = np.flatnonzero(self.frame == k)
        return idx[np.argsort(self.landmark[idx], kind="stable")]

    def points_in_camera(self, index=None) -> np.ndarray:
        """Closed-form rectified triangulation of observations ``index`` (all by default).

        X = b (uL - cx) / d, Y = b fx (v - cy) / (fy d), Z = fx b / d with the
        disparity d = uL - uR; shape (n, 3), in the observing left camera's frame.
        """
        px = self.pixels if index is None else self.pixels[index]
        d = px[:, 0] - px[:, 1]
        b = self.baseline
        return np.stack([b * (px[:, 0] - self.cx) / d, b * self.fx * (px[:, 2] - self.cy) / (self.fy * d),
                         self.fx * b / d], axis=1)

    def select(self, mask) -> "StereoTracks":
        """The tracks with only the observations where ``mask`` (shape (M,)) is true; indices unchanged."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != self.frame.shape:
            raise ValueError(f"Expected a mask of shape {self.frame.shape}, got {mask.shape}")
        return StereoTracks(self.fx, self.fy, self.cx, self.cy, self.baseline, self.poses, self.frame[mask],
                            self.landmark[mask], self.pixels[mask], self.sigma, self.true_poses,
                            self.true_landmarks, self.frame_ids, self.landmark_ids)


def gtsam_data_dir() -> Path:
    """The ``Data`` folder of the installed gtsam wheel (GTSAM's example datasets)."""
    import gtsam

    return Path(os.path.dirname(gtsam.__file__)) / "Data"


def _read_rows(path: Path, width: int, what: str) -> np.ndarray:
    try:
        rows = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        raise ValueError(f"Expected {what} in {path}, got an unreadable file: {exc}") from None
    if rows.shape[1] != width:
        raise ValueError(f"Expected {width} numbers per line in {path} ({what}), got {rows.shape[1]}")
    return rows


def read_gtsam_vo(folder=None, name: str = "00") -> StereoTracks:
    """GTSAM's stereo VO dataset files as :class:`StereoTracks`.

    Parameters
    ----------
    folder : path-like or None
        Folder of ``VO_calibration<name>.txt``, ``VO_camera_poses<name>.txt``
        and ``VO_stereo_factors<name>.txt``; default: the gtsam wheel's
        ``Data`` folder, whose ``00`` files are 135 poses and 88,781 stereo
        observations of KITTI odometry sequence 00 (GTSAM's
        ``StereoVOExample_large``).
    name : str, default "00"

    Returns
    -------
    StereoTracks
        ``poses`` are the files' camera poses (GTSAM's VO estimate, the
        initial values of its example); ``sigma`` is None (the example uses
        1 px). The files' pose and landmark ids are kept in ``frame_ids``
        and ``landmark_ids``.

    Notes
    -----
    Formats: calibration ``fx fy skew cx cy baseline`` (then a 4x4
    body-to-sensor matrix, identity in the shipped files, which is checked);
    poses ``id`` and a row-major 4x4 camera-to-world matrix; observations
    ``pose_id landmark_id uL uR v X Y Z``, (X, Y, Z) the VO's triangulation
    in the camera frame (not used here).
    """
    folder = gtsam_data_dir() if folder is None else Path(folder)
    cal = np.loadtxt(folder / f"VO_calibration{name}.txt").ravel()
    if cal.size not in (6, 22):
        raise ValueError(f"Expected 6 or 22 numbers in VO_calibration{name}.txt, got {cal.size}")
    fx, fy, skew, cx, cy, b = (float(v) for v in cal[:6])
    if skew != 0.0:
        raise ValueError(f"Expected zero skew in VO_calibration{name}.txt, got {skew}")
    if cal.size == 22 and not np.allclose(cal[6:].reshape(4, 4), np.eye(4), atol=1e-12):
        raise ValueError(f"Expected an identity body-to-sensor pose in VO_calibration{name}.txt")
    poses = _read_rows(folder / f"VO_camera_poses{name}.txt", 17, "pose id and 4x4 matrix")
    obs = _read_rows(folder / f"VO_stereo_factors{name}.txt", 8, "pose_id landmark_id uL uR v X Y Z")
    frame_ids = poses[:, 0].astype(np.int64)
    order = np.argsort(frame_ids, kind="stable")
    frame_ids = frame_ids[order]
    if np.any(np.diff(frame_ids) == 0):
        raise ValueError(f"Expected distinct pose ids in VO_camera_poses{name}.txt")
    pose_of = obs[:, 0].astype(np.int64)
    frame = np.searchsorted(frame_ids, pose_of)
    known = (frame < frame_ids.size) & (frame_ids[np.minimum(frame, frame_ids.size - 1)] == pose_of)
    if not known.all():
        raise ValueError(f"Expected every observation's pose id in VO_camera_poses{name}.txt; "
                         f"{int((~known).sum())} are not (e.g. {int(pose_of[~known][0])})")
    landmark_ids, landmark = np.unique(obs[:, 1].astype(np.int64), return_inverse=True)
    return StereoTracks(fx, fy, cx, cy, b, poses[order, 1:].reshape(-1, 4, 4), frame, landmark, obs[:, 2:5],
                        frame_ids=frame_ids, landmark_ids=landmark_ids)


def kitti_like_tracks(rng: np.random.Generator, *, n_frames: int = 30, step: float = 1.0, yaw_deg: float = 0.5,
                      sigma: float = 0.5, n_landmarks: int = 3200, track_length: int | None = None,
                      depth_range=(4.0, 60.0)) -> StereoTracks:
    """A synthetic KITTI-like stereo sequence with ground truth.

    KITTI-00's rectified rig (f = 718.856 px, b = 0.537 m, 1241 x 376 px)
    drives ``n_frames`` frames ``step`` metres apart along its optical axis
    with a gently swinging yaw (:func:`forward_trajectory`, peak ``yaw_deg``
    per frame, no jitter). Landmarks are drawn uniformly in a box around the
    path (+-30 m sideways, 3 m above to 1.6 m below the camera); each is
    kept if it is seen -- in both images, at a depth in ``depth_range`` --
    from at least ``track_length`` consecutive frames (default n_frames // 2),
    and is then observed over a random run of ``track_length`` of them.
    Observations are the projections plus independent Gaussian noise of
    ``sigma`` pixels on uL, uR and v.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_frames, step, yaw_deg, sigma, n_landmarks, track_length, depth_range
        As above; ``n_landmarks`` is the number kept (drawn until reached).

    Returns
    -------
    StereoTracks
        ``poses`` and ``true_poses`` the true camera-to-world poses,
        ``true_landmarks`` the true world points, ``sigma`` the noise.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"Expected `rng` to be a numpy.random.Generator, got {type(rng).__name__}")
    n_frames = int(n_frames)
    length = n_frames // 2 if track_length is None else int(track_length)
    if n_frames < 2 or not 2 <= length <= n_frames:
        raise ValueError(f"Expected n_frames >= 2 and 2 <= track_length <= n_frames, got {n_frames}, {length}")
    if not sigma >= 0:
        raise ValueError(f"Expected sigma >= 0, got {sigma}")
    zmin, zmax = (float(v) for v in depth_range)
    fx, cx, cy, b = KITTI_FX, KITTI_CX, KITTI_CY, KITTI_BASELINE
    w, h = KITTI_IMAGE_SIZE
    T = forward_trajectory(n_frames, step=step, yaw_deg=yaw_deg)
    Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    centres = T[:, :3, 3]
    lo = centres.min(axis=0) + (-30.0, -3.0, zmin)
    hi = centres.max(axis=0) + (30.0, 1.6, zmax)
    kept, starts = [], []
    while sum(len(k) for k in kept) < n_landmarks:
        X = rng.uniform(lo, hi, size=(4 * n_landmarks, 3))
        c = np.einsum("kij,nkj->nki", Rt, X[:, None, :] - centres[None])  # (n, K, 3) camera coordinates
        z = c[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uL, uR, v = fx * c[..., 0] / z + cx, fx * (c[..., 0] - b) / z + cx, fx * c[..., 1] / z + cy
        seen = (z >= zmin) & (z <= zmax) & (uL >= 0) & (uL <= w) & (uR >= 0) & (uR <= w) & (v >= 0) & (v <= h)
        # longest run of consecutive frames that see each landmark, and where it ends
        run = np.zeros(seen.shape, dtype=np.int64)
        run[:, 0] = seen[:, 0]
        for k in range(1, n_frames):
            run[:, k] = np.where(seen[:, k], run[:, k - 1] + 1, 0)
        ok = run.max(axis=1) >= length
        X, run = X[ok], run[ok]
        # a random run of `length` frames inside a qualifying run
        end_ok = run >= length
        n_ends = end_ok.sum(axis=1)
        nth = np.minimum((rng.random(n_ends.shape) * n_ends).astype(np.int64), n_ends - 1)
        pick = np.argmax(np.cumsum(end_ok, axis=1) > nth[:, None], axis=1)
        kept.append(X)
        starts.append(pick - length + 1)
    X = np.concatenate(kept)[:n_landmarks]
    start = np.concatenate(starts)[:n_landmarks]
    landmark = np.repeat(np.arange(X.shape[0]), length)
    frame = (start[:, None] + np.arange(length)[None, :]).ravel()
    c = np.einsum("mij,mj->mi", Rt[frame], X[landmark] - centres[frame])
    pixels = np.stack([fx * c[:, 0] / c[:, 2] + cx, fx * (c[:, 0] - b) / c[:, 2] + cx,
                       fx * c[:, 1] / c[:, 2] + cy], axis=1)
    pixels = pixels + sigma * rng.standard_normal(pixels.shape)
    order = np.lexsort((landmark, frame))
    return StereoTracks(fx, fx, cx, cy, b, T, frame[order], landmark[order], pixels[order], float(sigma),
                        true_poses=T, true_landmarks=X)


def stereo_ba_graph(tracks: StereoTracks, *, sigma: float | None = None, initial_poses=None,
                    initial_landmarks=None, fix_first: bool = True):
    """GTSAM's stereo bundle adjustment of ``tracks``: the graph and initial values.

    One ``gtsam.GenericStereoFactor3D`` per observation (isotropic pixel noise
    ``sigma``, default ``tracks.sigma`` or 1 px), poses ``X(k)`` and
    landmarks ``L(j)`` (``gtsam.symbol_shorthand``); the first pose held by a
    ``NonlinearEqualityPose3`` (as GTSAM's ``StereoVOExample_large``) when
    ``fix_first``. Landmarks start, unless given, where their first
    observation triangulates from its frame's initial pose.

    Parameters
    ----------
    tracks : StereoTracks
    sigma : float or None
    initial_poses : array-like, shape (K, 4, 4), or None
        Camera-to-world start (default ``tracks.poses``).
    initial_landmarks : array-like, shape (L, 3), or None

    Returns
    -------
    graph : gtsam.NonlinearFactorGraph
    values : gtsam.Values
    """
    import gtsam

    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
    s = tracks.sigma if sigma is None else sigma
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0 if s is None else float(s))
    K = gtsam.Cal3_S2Stereo(tracks.fx, tracks.fy, 0.0, tracks.cx, tracks.cy, tracks.baseline)
    poses = tracks.poses if initial_poses is None else np.asarray(initial_poses, dtype=np.float64)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(tracks.n_frames):
        values.insert(X(k), gtsam.Pose3(poses[k]))
    for (uL, uR, v), k, j in zip(tracks.pixels, tracks.frame, tracks.landmark):
        graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(uL, uR, v), noise, X(int(k)), L(int(j)), K))
    if initial_landmarks is None:
        first = np.unique(tracks.landmark, return_index=True)[1]
        p = tracks.points_in_camera(first)
        Tk = poses[tracks.frame[first]]
        world = np.einsum("mij,mj->mi", Tk[:, :3, :3], p) + Tk[:, :3, 3]
        landmarks = np.zeros((tracks.n_landmarks, 3))
        landmarks[tracks.landmark[first]] = world
    else:
        landmarks = np.asarray(initial_landmarks, dtype=np.float64)
    for j in np.unique(tracks.landmark):
        values.insert(L(int(j)), gtsam.Point3(landmarks[j]))
    if fix_first:
        graph.add(gtsam.NonlinearEqualityPose3(X(0), values.atPose3(X(0))))
    return graph, values
