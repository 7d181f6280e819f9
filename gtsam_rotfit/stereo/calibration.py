"""Stereo calibration files: KITTI ``calib.txt`` and OpenCV ``cv2.FileStorage``.

Re-exported from :mod:`gtsam_rotfit.stereo`.

Readers returning a :class:`~gtsam_rotfit.stereo.StereoRig`:

:func:`read_kitti_calib`
    Text files of 3x4 projection matrices, 12 numbers a line, row by row:

    - KITTI odometry ``calib.txt``: labelled lines ``P0: ...``, ``P1: ...``
      (the rectified grey cameras; also ``P2``, ``P3``, ``Tr``);
    - KITTI raw ``calib_cam_to_cam.txt``: ``P_rect_00: ...``,
      ``P_rect_01: ...`` and the rectified image size ``S_rect_00: w h``;
    - unlabelled: the first two lines of 12 numbers are the left and the
      right camera (as in some KITTI snippets).
:func:`read_opencv_calib`
    YAML, XML or JSON written by ``cv2.FileStorage`` in a ``stereoCalibrate``
    / ``stereoRectify`` program: camera matrices ``M1``, ``M2`` (or ``K1``,
    ``K2``), distortion ``D1``, ``D2``, the relative pose ``R``, ``T``
    (x2 = R x1 + T), optionally the rectification ``R1``, ``R2``, ``P1``,
    ``P2``, ``Q`` and the image size (``image_size`` / ``imageSize`` as
    (width, height), or ``image_width`` and ``image_height``).
:func:`read_calibration`
    Either, by the file's content.

Errors raise :class:`CalibrationError` (a :class:`ValueError`), one line
naming the file, what was expected and what was found.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .camera import DEFAULT_F0, StereoRig

__all__ = ["CalibrationError", "read_kitti_calib", "read_opencv_calib", "read_calibration"]


class CalibrationError(ValueError):
    """A calibration file that cannot be read or does not describe a stereo rig.

    Attributes
    ----------
    path : str
    """

    def __init__(self, path, message: str):
        self.path = str(path)
        super().__init__(f"{self.path}: {message}")


def _text(path) -> str:
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(p, "expected a calibration file, got " + ("a folder" if p.is_dir() else "no such file"))
    try:
        return p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise CalibrationError(p, f"cannot read it ({exc.strerror})") from None


def _numbers(path, lineno: int, text: str, what: str) -> np.ndarray:
    try:
        v = np.array([float(t) for t in text.split()], dtype=np.float64)
    except ValueError:
        raise CalibrationError(path, f"line {lineno}: expected numbers for {what}, got {text.strip()[:60]!r}") from None
    if not np.isfinite(v).all():
        raise CalibrationError(path, f"line {lineno}: expected finite numbers for {what}, got {text.strip()[:60]!r}")
    return v


_LABEL = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)$")


def _rig(path, P1, P2, image_size, f0, names) -> StereoRig:
    try:
        return StereoRig.from_projection_matrices(P1, P2, image_size, f0=f0)
    except ValueError as exc:
        msg = str(exc).replace("`P1`", names[0]).replace("`P2`", names[1])
        raise CalibrationError(path, msg) from None


def read_kitti_calib(path, *, cameras: tuple[str, str] | None = None, image_size=None,
                     f0: float = DEFAULT_F0) -> StereoRig:
    """Rectified stereo rig from a KITTI calibration text file.

    Parameters
    ----------
    path : str or Path
        ``calib.txt`` (labelled ``P0:``/``P1:`` lines, or two unlabelled lines
        of 12 numbers) or ``calib_cam_to_cam.txt`` (``P_rect_00:`` ...).
    cameras : (str, str) or None
        Labels of the left and the right camera. Default: ``("P0", "P1")``
        (odometry, grey cameras), else ``("P_rect_00", "P_rect_01")`` (raw).
        For the colour cameras pass ``("P2", "P3")``. Ignored for unlabelled
        files (their first two lines).
    image_size : (width, height) or None
        Recorded in the cameras; default the file's ``S_rect_xx`` if any.
    f0 : float, default 600
        Scale constant of the rig (pixels).

    Returns
    -------
    StereoRig
        World frame = the left camera's; baseline in the file's units (metres).

    Raises
    ------
    CalibrationError
        Missing labels (the message lists the labels found), lines that are not
        12 numbers, or matrices that are not a rectified left-right pair.
    """
    text = _text(path)
    labelled: dict[str, tuple[int, str]] = {}
    unlabelled: list[tuple[int, str]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        m = _LABEL.match(line)
        if m:
            labelled[m.group(1)] = (lineno, m.group(2))
        else:
            unlabelled.append((lineno, line))
    if labelled:
        if cameras is None:
            cameras = ("P_rect_00", "P_rect_01") if "P0" not in labelled and "P_rect_00" in labelled else ("P0", "P1")
        missing = [c for c in cameras if c not in labelled]
        if missing:
            raise CalibrationError(
                path,
                f"expected the projection matrices {' and '.join(repr(c + ':') for c in cameras)} of the left and "
                f"the right camera, missing {', '.join(repr(c) for c in missing)}; found labels "
                f"{', '.join(labelled) or 'none'}",
            )
        mats = []
        for c in cameras:
            lineno, rest = labelled[c]
            v = _numbers(path, lineno, rest, f"'{c}'")
            if v.size != 12:
                raise CalibrationError(path, f"line {lineno}: expected 12 numbers (a 3x4 matrix) after '{c}:', got {v.size}")
            mats.append(v.reshape(3, 4))
        if image_size is None:
            size_label = "S_rect_" + cameras[0][-2:] if cameras[0].startswith("P_rect_") else None
            if size_label in labelled:
                lineno, rest = labelled[size_label]
                s = _numbers(path, lineno, rest, f"'{size_label}'")
                if s.size != 2:
                    raise CalibrationError(path, f"line {lineno}: expected 'width height' after '{size_label}:', got {s.size} numbers")
                image_size = (float(s[0]), float(s[1]))
        return _rig(path, mats[0], mats[1], image_size, f0, (f"'{cameras[0]}'", f"'{cameras[1]}'"))
    mats = []
    for lineno, line in unlabelled:
        v = _numbers(path, lineno, line, "a 3x4 projection matrix")
        if v.size != 12:
            raise CalibrationError(path, f"line {lineno}: expected 12 numbers (a 3x4 projection matrix), got {v.size}")
        mats.append(v.reshape(3, 4))
    if len(mats) < 2:
        raise CalibrationError(
            path,
            "expected the projection matrices of the left and the right camera (labelled 'P0:' and 'P1:' "
            f"lines, or two lines of 12 numbers), got {len(mats)} line(s) of 12 numbers",
        )
    return _rig(path, mats[0], mats[1], image_size, f0, ("line 1 (left)", "line 2 (right)"))


# ------------------------------------------------------------------ OpenCV
def _fs_keys(fs) -> list[str]:
    root = fs.root()
    try:
        return list(root.keys())
    except Exception:  # pragma: no cover - very old OpenCV without FileNode.keys
        return []


def _fs_matrix(path, fs, key: str):
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return None
    if node.isSeq():
        vals = [node.at(i).real() for i in range(node.size())]
        return np.array(vals, dtype=np.float64)
    if node.isReal() or node.isInt():
        return np.array([node.real()], dtype=np.float64)
    m = node.mat()
    if m is None:
        raise CalibrationError(path, f"expected '{key}' to be a matrix (!!opencv-matrix) or a list of numbers, got another node")
    m = np.asarray(m, dtype=np.float64)
    if not np.isfinite(m).all():
        raise CalibrationError(path, f"expected finite numbers in '{key}', got {m.ravel()[:12].tolist()}")
    return m


def _image_size(path, fs):
    for key in ("image_size", "imageSize", "image size", "size"):
        v = _fs_matrix(path, fs, key)
        if v is not None:
            v = v.ravel()
            if v.size != 2:
                raise CalibrationError(path, f"expected '{key}' as (width, height), got {v.tolist()}")
            return (float(v[0]), float(v[1]))
    for kw, kh in (("image_width", "image_height"), ("width", "height"), ("imageWidth", "imageHeight")):
        w, h = _fs_matrix(path, fs, kw), _fs_matrix(path, fs, kh)
        if w is not None and h is not None:
            return (float(w.ravel()[0]), float(h.ravel()[0]))
    return None


def read_opencv_calib(path, *, rectified: bool | None = None, f0: float = DEFAULT_F0) -> StereoRig:
    """Stereo rig from a ``cv2.FileStorage`` file (YAML, XML or JSON).

    Parameters
    ----------
    path : str or Path
        Written by a ``cv2.stereoCalibrate`` / ``cv2.stereoRectify`` program:
        ``M1``/``K1``, ``D1``, ``M2``/``K2``, ``D2``, ``R``, ``T``; optional
        ``R1``, ``R2``, ``P1``, ``P2``, ``Q`` and the image size.
    rectified : bool or None
        True: the rig of the rectified images, from ``P1`` and ``P2``
        (:meth:`StereoRig.from_projection_matrices`). False: the raw cameras
        with distortion, from K, D, R, T (:meth:`StereoRig.from_opencv`).
        None (default): rectified when the file has ``P1`` and ``P2``.
    f0 : float, default 600
        Scale constant of the rig (pixels).

    Returns
    -------
    StereoRig
        World frame = camera 1's (the raw or the rectified one).

    Raises
    ------
    CalibrationError
        A file FileStorage cannot parse, or a missing key: the message names
        the key and lists the keys found.
    """
    import cv2

    p = Path(path)
    _text(p)  # exists, is a file
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV 5 wraps its parse error in a SystemError
        cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ is not None else exc
        text = str(cause).strip()
        m = re.search(r"in function '[^(']*\((\d+)\): ([^']*)'", text)  # '<file>(<line>): <what>'
        first = f"line {m.group(1)}: {m.group(2)}" if m else (text.splitlines()[-1] if text else "parse error")
        raise CalibrationError(p, f"expected an OpenCV FileStorage file (YAML, XML or JSON), got a parse error: {first}") from None
    if not fs.isOpened():
        raise CalibrationError(p, "expected an OpenCV FileStorage file (YAML, XML or JSON), cannot open it")
    try:
        found = _fs_keys(fs)
        found_text = ", ".join(found) if found else "none"
        image_size = _image_size(p, fs)

        def need(*alternatives, what):
            for key in alternatives:
                v = _fs_matrix(p, fs, key)
                if v is not None:
                    return key, v
            raise CalibrationError(
                p, f"expected the key {' or '.join(repr(a) for a in alternatives)} ({what}), missing; found keys {found_text}"
            )

        has_rect = all(_fs_matrix(p, fs, k) is not None for k in ("P1", "P2"))
        use_rect = has_rect if rectified is None else bool(rectified)
        if use_rect:
            _, P1 = need("P1", what="projection matrix of rectified camera 1, from stereoRectify")
            _, P2 = need("P2", what="projection matrix of rectified camera 2, from stereoRectify")
            for name, P in (("P1", P1), ("P2", P2)):
                if P.shape != (3, 4):
                    raise CalibrationError(p, f"expected '{name}' of shape (3, 4), got {P.shape}")
            return _rig(p, P1, P2, image_size, f0, ("'P1'", "'P2'"))
        k1, K1 = need("M1", "K1", "cameraMatrix1", what="camera matrix of camera 1")
        k2, K2 = need("M2", "K2", "cameraMatrix2", what="camera matrix of camera 2")
        _, D1 = need("D1", "distCoeffs1", what="distortion coefficients of camera 1")
        _, D2 = need("D2", "distCoeffs2", what="distortion coefficients of camera 2")
        _, R = need("R", what="rotation of camera 2 relative to camera 1, x2 = R x1 + T")
        _, T = need("T", what="translation of camera 2 relative to camera 1, x2 = R x1 + T")
        if R.size == 3:  # a rotation vector (cv2.Rodrigues)
            R = cv2.Rodrigues(R.reshape(3, 1))[0]
        checks = ((k1, K1, (3, 3)), (k2, K2, (3, 3)), ("R", R, (3, 3)))
        for name, M, shape in checks:
            if M.shape != shape:
                raise CalibrationError(p, f"expected '{name}' of shape {shape}, got {M.shape}")
        if T.size != 3:
            raise CalibrationError(p, f"expected 'T' with 3 elements, got shape {T.shape}")
        try:
            return StereoRig.from_opencv(K1, K2, R, T.ravel(), D1.ravel(), D2.ravel(), image_size, f0=f0)
        except ValueError as exc:
            raise CalibrationError(p, str(exc)) from None
    finally:
        fs.release()


# ---------------------------------------------------------------- dispatch
def _looks_like_filestorage(path) -> bool:
    p = Path(path)
    if p.suffix.lower() in (".yml", ".yaml", ".xml", ".json"):
        return True
    try:
        with open(p, "rb") as fh:
            head = fh.read(256).lstrip()
    except OSError:
        return False
    return head.startswith((b"%YAML", b"<?xml", b"<opencv_storage", b"{"))


def read_calibration(path, **kwargs) -> StereoRig:
    """A stereo rig from a KITTI text or an OpenCV FileStorage calibration, by its content.

    A file that starts with ``%YAML``, ``<?xml``, ``<opencv_storage`` or
    ``{`` (or is named ``.yml``, ``.yaml``, ``.xml``, ``.json``) goes to
    :func:`read_opencv_calib`, anything else to :func:`read_kitti_calib`;
    ``kwargs`` are passed on.

    Raises
    ------
    CalibrationError
    """
    _text(path)
    if _looks_like_filestorage(path):
        return read_opencv_calib(path, **kwargs)
    return read_kitti_calib(path, **kwargs)
