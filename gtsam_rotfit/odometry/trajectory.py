"""Trajectory files: KITTI poses and TUM.

KITTI (``poses/XX.txt`` of the odometry benchmark, read by ``evo_ape kitti``)
    One pose per line, 12 numbers: the first three rows of the 4x4
    camera-to-world matrix T_k of the left camera, row by row
    (r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz); frame k's camera
    coordinates x map to world points T_k x. The first pose is the identity
    (the world frame is the first left camera's). No timestamps: one line per
    frame of the sequence.
TUM (``evo_ape tum``)
    ``timestamp tx ty tz qx qy qz qw`` per line, the same camera-to-world pose
    with a unit quaternion, scalar last; ``#`` lines are comments.

Poses are arrays of shape (F, 4, 4). Errors raise :class:`TrajectoryError`
(a :class:`ValueError`) naming the file and line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.rotation import matrix_to_quat, quat_to_matrix

__all__ = [
    "TrajectoryError",
    "as_poses",
    "read_kitti_poses",
    "write_kitti_poses",
    "read_tum",
    "write_tum",
    "read_trajectory",
    "check_length",
]

# |R^T R - I| allowed in a pose read from a file: KITTI's ground truth is
# printed with 7 significant digits (round-off ~1e-6 per entry); 1e-3 still
# rejects anything that is not a rotation (a transposed or garbled line).
_ORTHO_TOL = 1e-3


class TrajectoryError(ValueError):
    """A trajectory file that cannot be read, or one of the wrong length.

    Attributes
    ----------
    path : str or None
    line : int or None
    """

    def __init__(self, path, message: str, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = "" if path is None else (f"{path}:{line}: " if line is not None else f"{path}: ")
        super().__init__(where + message)


def as_poses(poses, name: str = "poses") -> np.ndarray:
    """Validate a stack of 4x4 rigid transforms; returns a float (F, 4, 4) copy.

    Raises
    ------
    ValueError
        Wrong shape, non-finite entries, a last row other than (0, 0, 0, 1) or
        a rotation block that is not a rotation (to 1e-3).
    """
    try:
        T = np.array(poses, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` as an array of shape (F, 4, 4), got {type(poses).__name__}") from exc
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] == 0:
        raise ValueError(f"Expected `{name}` of shape (F, 4, 4) with F >= 1, got shape {T.shape}")
    if not np.isfinite(T).all():
        i = int(np.argmax(~np.isfinite(T).reshape(len(T), -1).all(axis=1)))
        raise ValueError(f"Expected finite poses in `{name}`, got non-finite entries at index {i}")
    if not np.allclose(T[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-12, rtol=0):
        i = int(np.argmax(np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1)))
        raise ValueError(f"Expected the last row (0, 0, 0, 1) in `{name}`, got {T[i, 3].tolist()} at index {i}")
    R = T[:, :3, :3]
    err = np.abs(np.einsum("fji,fjk->fik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (err > _ORTHO_TOL) | (det < 0)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"Expected rotation matrices in `{name}`, got |R^T R - I| = {err[i]:.3g}, det {det[i]:.6g} at index {i}"
        )
    return T


def _lines(path):
    p = Path(path)
    if not p.is_file():
        raise TrajectoryError(p, "expected a trajectory file, got " + ("a folder" if p.is_dir() else "no such file"))
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise TrajectoryError(p, f"cannot read it ({exc.strerror})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield lineno, s


def _parse(path, lineno, s, n, what):
    try:
        v = [float(t) for t in s.replace(",", " ").split()]
    except ValueError:
        raise TrajectoryError(path, f"expected {n} numbers ({what}), got {s[:60]!r}", lineno) from None
    if len(v) != n:
        raise TrajectoryError(path, f"expected {n} numbers ({what}), got {len(v)}", lineno)
    if not all(np.isfinite(v)):
        raise TrajectoryError(path, f"expected finite numbers, got {s[:60]!r}", lineno)
    return v


def _check_rotation(path, lineno, R):
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > _ORTHO_TOL or np.linalg.det(R) < 0:
        raise TrajectoryError(
            path, f"expected a rotation matrix (|R^T R - I| <= {_ORTHO_TOL:g}, det +1), got |R^T R - I| = {err:.3g}", lineno
        )


def read_kitti_poses(path) -> np.ndarray:
    """Poses of a KITTI pose file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    poses : ndarray, shape (F, 4, 4)
        Camera-to-world transforms of the left camera, as written (not
        re-based on the first pose, not re-orthonormalized).

    Raises
    ------
    TrajectoryError
        A line that is not 12 finite numbers, a rotation block that is not a
        rotation (to 1e-3), or no poses at all.
    """
    rows, linenos = [], []
    for lineno, s in _lines(path):
        rows.append(_parse(path, lineno, s, 12, "a 3x4 pose r11 r12 r13 tx ... r33 tz"))
        linenos.append(lineno)
    if not rows:
        raise TrajectoryError(path, "expected poses (12 numbers a line), got an empty file")
    T = np.zeros((len(rows), 4, 4))
    T[:, :3, :] = np.asarray(rows).reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    for k, lineno in enumerate(linenos):
        _check_rotation(path, lineno, T[k, :3, :3])
    return T


def write_kitti_poses(path, poses) -> Path:
    """Write poses (F, 4, 4) in the KITTI format (12 numbers a line, ``%.12e``); returns the path."""
    T = as_poses(poses)
    p = Path(path)
    np.savetxt(p, T[:, :3, :].reshape(len(T), 12), fmt="%.12e", delimiter=" ")
    return p


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and poses of a TUM trajectory file.

    Returns
    -------
    timestamps : ndarray, shape (F,)
        Seconds, as written.
    poses : ndarray, shape (F, 4, 4)
        From (tx, ty, tz) and the quaternion (qx, qy, qz, qw), normalized.

    Raises
    ------
    TrajectoryError
        A line that is not 8 finite numbers, a zero quaternion, or no poses.
    """
    stamps, poses = [], []
    for lineno, s in _lines(path):
        v = _parse(path, lineno, s, 8, "timestamp tx ty tz qx qy qz qw")
        q = np.array([v[7], v[4], v[5], v[6]])  # scalar first
        if not np.linalg.norm(q) > 0:
            raise TrajectoryError(path, "expected a non-zero quaternion qx qy qz qw, got zeros", lineno)
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(q)
        T[:3, 3] = v[1:4]
        stamps.append(v[0])
        poses.append(T)
    if not poses:
        raise TrajectoryError(path, "expected poses (timestamp tx ty tz qx qy qz qw a line), got an empty file")
    return np.asarray(stamps), np.asarray(poses)


def write_tum(path, poses, timestamps=None) -> Path:
    """Write poses (F, 4, 4) in the TUM format; returns the path.

    Parameters
    ----------
    path : str or Path
    poses : array-like, shape (F, 4, 4)
    timestamps : array-like, shape (F,) or None
        Seconds; default the frame indices 0, 1, 2, ...
    """
    T = as_poses(poses)
    t = np.arange(len(T), dtype=np.float64) if timestamps is None else np.asarray(timestamps, dtype=np.float64)
    if t.shape != (len(T),) or not np.isfinite(t).all():
        raise ValueError(f"Expected `timestamps` of shape ({len(T)},), finite, got shape {t.shape}")
    q = np.array([matrix_to_quat(R) for R in T[:, :3, :3]])  # (w, x, y, z), w >= 0
    rows = np.column_stack([t, T[:, :3, 3], q[:, 1:], q[:, :1]])
    p = Path(path)
    np.savetxt(p, rows, fmt="%.12e", delimiter=" ", header="timestamp tx ty tz qx qy qz qw")
    return p


def read_trajectory(path) -> np.ndarray:
    """Poses (F, 4, 4) of a KITTI (12 numbers a line) or TUM (8) file, by the first line's count."""
    for _, s in _lines(path):
        n = len(s.replace(",", " ").split())
        if n == 8:
            return read_tum(path)[1]
        break
    return read_kitti_poses(path)


def check_length(poses, n_frames: int, path=None, what: str = "ground truth") -> np.ndarray:
    """Raise a :class:`TrajectoryError` unless there is one pose per frame."""
    if len(poses) != n_frames:
        raise TrajectoryError(
            path, f"expected {n_frames} poses in the {what}, one per frame of the sequence, got {len(poses)}"
        )
    return poses
