"""Rectified stereo image sequences on disk.

Layouts found by :func:`open_sequence` in a sequence folder:

- KITTI odometry: ``image_0/`` (left), ``image_1/`` (right), ``calib.txt``
  (``P0:``/``P1:``), optionally ``times.txt`` and ground truth ``poses.txt``;
- the variant ``image_l/``, ``image_r/``, ``calib.txt`` (unlabelled or
  labelled), ``poses.txt``;
- or explicit ``left``, ``right`` folders and a ``calib`` file (any of
  :func:`gtsam_rotfit.stereo.read_calibration`), each of which
  also overrides the folder's.

Frames are the image files (``.png .jpg .jpeg .pgm .ppm .bmp .tif .tiff``)
in natural order (``2.png`` before ``10.png``), paired by position. They are
loaded lazily, in grayscale (``cv2.IMREAD_GRAYSCALE``: 8 bit, colour
converted), when a frame is asked for.

Each problem raises one :class:`SequenceError` (a :class:`ValueError`) with
one line: a missing folder, no images, unequal numbers of left and right
images, an unreadable image or one of another size; a calibration file with a
missing key raises :class:`~gtsam_rotfit.stereo.CalibrationError`
(a :class:`ValueError` too).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..stereo import StereoRig, read_calibration
from .trajectory import check_length, read_trajectory

__all__ = ["SequenceError", "StereoSequence", "open_sequence", "IMAGE_EXTENSIONS", "LAYOUTS"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")
# (left, right) folder names, in the order they are looked for
LAYOUTS = (("image_0", "image_1"), ("image_l", "image_r"))
# A rectified rig: both cameras with R = I to round-off of a written file, horizontal baseline.
_RECTIFIED_TOL = 1e-9


class SequenceError(ValueError):
    """A stereo sequence that cannot be used as given (one-line message)."""


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def _images(folder: Path, side: str) -> tuple[Path, ...]:
    if not folder.exists():
        raise SequenceError(f"{folder}: expected the folder of the {side} images, got no such folder")
    if not folder.is_dir():
        raise SequenceError(f"{folder}: expected the folder of the {side} images, got a file")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()),
                   key=_natural_key)
    if not files:
        raise SequenceError(
            f"{folder}: expected {side} images ({', '.join(IMAGE_EXTENSIONS)}), got none"
        )
    return tuple(files)


def check_rectified(rig: StereoRig, where="the calibration") -> None:
    """Raise a :class:`SequenceError` unless ``rig`` is a rectified left-right rig.

    Rectified: no distortion, both cameras with R = I (the world frame is the
    left camera's), the right camera at (b, 0, 0) with b > 0 (to 1e-9 b), the
    same fx, skew, fy and cy.
    """
    c1, c2 = rig.camera1, rig.camera2
    problems = []
    if c1.dist is not None or c2.dist is not None:
        problems.append("distortion coefficients (raw images)")
    if np.abs(c1.R - np.eye(3)).max() > _RECTIFIED_TOL or np.abs(c2.R - np.eye(3)).max() > _RECTIFIED_TOL:
        problems.append("rotated cameras")
    if np.abs(c1.t).max() > _RECTIFIED_TOL * max(1.0, rig.baseline):
        problems.append("the left camera away from the origin")
    d = c2.t - c1.t
    # the odometry matches along image rows: the baseline exactly along x (to round-off)
    if not (d[0] > 0 and np.linalg.norm(d[1:]) <= _RECTIFIED_TOL * d[0]):
        problems.append(f"the right camera at {d.tolist()} (expected (b, 0, 0), b > 0)")
    if not np.allclose(c1.K[[0, 0, 1, 1], [0, 1, 1, 2]], c2.K[[0, 0, 1, 1], [0, 1, 1, 2]], rtol=1e-6):
        problems.append("different fx, skew, fy or cy (rows not aligned)")
    if problems:
        raise SequenceError(
            f"{where}: expected a rectified left-right stereo rig (rectified images; for an OpenCV file the P1/P2 "
            f"of stereoRectify), got {', '.join(problems)}"
        )


@dataclass(frozen=True, eq=False)
class StereoSequence:
    """A rectified stereo image sequence, loaded lazily.

    Build one with :func:`open_sequence`.

    Attributes
    ----------
    left, right : tuple of Path
        Image files, paired by position, ``len(left) == len(right)``.
    rig : StereoRig
        The rectified rig (world frame = the left camera's).
    calib_path : Path or None
    root : Path or None
        The sequence folder, if one was given.
    ground_truth_path : Path or None
        ``poses.txt`` in the sequence folder, if there is one.
    times_path : Path or None
        ``times.txt`` in the sequence folder (KITTI: seconds per frame), if any.

    Indexing gives frames ``(left, right)``: 2-D uint8 arrays (H, W), loaded
    on access; iteration yields them in order (for
    :func:`~gtsam_rotfit.odometry.run_odometry`).
    """

    left: tuple
    right: tuple
    rig: StereoRig
    calib_path: Path | None = None
    root: Path | None = None
    ground_truth_path: Path | None = None
    times_path: Path | None = None

    def __len__(self) -> int:
        return len(self.left)

    def _read(self, path: Path) -> np.ndarray:
        import cv2

        log = cv2.utils.logging
        level = log.getLogLevel()
        log.setLogLevel(log.LOG_LEVEL_SILENT)  # the error below says it in one line
        try:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        finally:
            log.setLogLevel(level)
        if img is None or img.size == 0:
            raise SequenceError(f"{path}: expected an image OpenCV can read, got an unreadable or corrupt file")
        return img

    def check_files(self) -> None:
        """Check every image file's signature without decoding it (fast); raise a
        :class:`SequenceError` for the first that OpenCV has no reader for.

        A file with a valid header but corrupt data is only found when the
        frame is loaded.
        """
        import cv2

        for p in self.left + self.right:
            if not (p.is_file() and p.stat().st_size > 0 and cv2.haveImageReader(str(p))):
                raise SequenceError(f"{p}: expected an image OpenCV can read, got an unreadable file")

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"Expected an integer frame index, got {type(i).__name__}")
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        i = int(i) % n
        left, right = self._read(self.left[i]), self._read(self.right[i])
        if left.shape != right.shape:
            raise SequenceError(
                f"{self.right[i]}: expected {left.shape[1]} x {left.shape[0]} pixels like {self.left[i].name}, "
                f"got {right.shape[1]} x {right.shape[0]}"
            )
        size = self.rig.camera1.image_size
        if size is not None and (left.shape[1], left.shape[0]) != (int(size[0]), int(size[1])):
            raise SequenceError(
                f"{self.left[i]}: expected {int(size[0])} x {int(size[1])} pixels (the calibration's image size), "
                f"got {left.shape[1]} x {left.shape[0]}"
            )
        return left, right

    def __iter__(self):
        shape = None
        for i in range(len(self)):
            left, right = self[i]
            if shape is None:
                shape = left.shape
            elif left.shape != shape:
                raise SequenceError(
                    f"{self.left[i]}: expected {shape[1]} x {shape[0]} pixels like the first frame, "
                    f"got {left.shape[1]} x {left.shape[0]}"
                )
            yield left, right

    def head(self, n: int) -> "StereoSequence":
        """The same sequence cut to its first ``n`` frames (all of them if it has fewer)."""
        from dataclasses import replace

        if int(n) != n or n < 1:
            raise ValueError(f"Expected a positive number of frames, got {n!r}")
        return replace(self, left=self.left[: int(n)], right=self.right[: int(n)])

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the first left image (reads it)."""
        h, w = self[0][0].shape
        return (w, h)

    def timestamps(self) -> np.ndarray:
        """Seconds per frame from ``times.txt`` if there is one, else the frame indices 0, 1, 2, ...

        Raises
        ------
        SequenceError
            ``times.txt`` with another number of lines than frames, or not numbers.
        """
        if self.times_path is None:
            return np.arange(len(self), dtype=np.float64)
        try:
            t = np.loadtxt(self.times_path, dtype=np.float64, ndmin=1)
        except ValueError as exc:
            raise SequenceError(f"{self.times_path}: expected one number (seconds) a line, got {exc}") from None
        if t.shape != (len(self),):
            raise SequenceError(
                f"{self.times_path}: expected {len(self)} timestamps, one per frame, got {t.size}"
            )
        return t

    def ground_truth(self, path=None) -> np.ndarray | None:
        """Ground-truth poses (F, 4, 4), one per frame, from ``path`` or ``poses.txt``; None if neither.

        KITTI or TUM format (:func:`~gtsam_rotfit.odometry.trajectory.read_trajectory`).

        Raises
        ------
        TrajectoryError
            An unreadable file, or one with another number of poses than frames.
        """
        p = self.ground_truth_path if path is None else Path(path)
        if p is None:
            return None
        return check_length(read_trajectory(p), len(self), p)


def open_sequence(path=None, *, left=None, right=None, calib=None, rectified: bool = True) -> StereoSequence:
    """Open a stereo sequence folder, or explicit image folders and calibration.

    Parameters
    ----------
    path : str or Path or None
        Sequence folder (KITTI layout ``image_0/ image_1/ calib.txt`` or
        ``image_l/ image_r/ calib.txt``). May be None when ``left``,
        ``right`` and ``calib`` are all given.
    left, right : str or Path or None
        Folders of the left and the right images (override the folder's).
    calib : str or Path or None
        Calibration file (overrides the folder's ``calib.txt``): KITTI text or
        OpenCV FileStorage.
    rectified : bool, default True
        Require a rectified left-right rig (what the odometry needs).

    Returns
    -------
    StereoSequence

    Raises
    ------
    SequenceError
        Missing folder or file, no images, unequal numbers of left and right
        images, or a calibration that is not rectified.
    CalibrationError
        A calibration file that cannot be read or misses a key.
    """
    root = None if path is None else Path(path)
    if root is not None and not root.is_dir():
        raise SequenceError(
            f"{root}: expected a sequence folder (image_0/ image_1/ calib.txt, or image_l/ image_r/ calib.txt), got "
            + ("a file" if root.exists() else "no such folder")
        )
    if root is None and (left is None or right is None or calib is None):
        given = [n for n, v in (("left", left), ("right", right), ("calib", calib)) if v is not None]
        raise SequenceError(
            "expected a sequence folder, or the left and right image folders and the calibration file, got "
            + (("only " + ", ".join(given)) if given else "none of them")
        )
    if left is None or right is None:
        found = next(((root / a, root / b) for a, b in LAYOUTS if (root / a).is_dir() or (root / b).is_dir()), None)
        if found is None:
            names = " or ".join(f"{a}/ and {b}/" for a, b in LAYOUTS)
            raise SequenceError(f"{root}: expected the image folders {names}, got neither")
        left = found[0] if left is None else left
        right = found[1] if right is None else right
    left, right = Path(left), Path(right)
    lf, rf = _images(left, "left"), _images(right, "right")
    if len(lf) != len(rf):
        raise SequenceError(
            f"expected as many right images as left images, got {len(lf)} in {left} and {len(rf)} in {right}"
        )
    if calib is None:
        calib = root / "calib.txt"
        if not calib.is_file():
            raise SequenceError(f"{calib}: expected the calibration file, got no such file")
    calib = Path(calib)
    rig = read_calibration(calib)
    if rectified:
        check_rectified(rig, str(calib))
    gt = times = None
    if root is not None:
        gt = root / "poses.txt" if (root / "poses.txt").is_file() else None
        times = root / "times.txt" if (root / "times.txt").is_file() else None
    return StereoSequence(lf, rf, rig, calib, root, gt, times)
