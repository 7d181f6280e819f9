"""Input checks and small helpers shared by the stereo modules.

Every public function of :mod:`gtsam_rotfit.stereo` validates its arguments
here, with "Expected ..., got ..." messages.
"""

from __future__ import annotations

import numpy as np

from ..core.validation import shape_of


def as_matrix(a, name: str, shape: tuple) -> np.ndarray:
    try:
        m = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape {shape}, got {type(a).__name__}") from exc
    if m.shape != shape:
        raise ValueError(f"Expected `{name}` to have shape {shape}, got {shape_of(m)}")
    if not np.isfinite(m).all():
        raise ValueError(f"Expected finite values in `{name}`, got {m.tolist()}")
    return m


def as_vector3(a, name: str) -> np.ndarray:
    try:
        v = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape (3,), got {type(a).__name__}") from exc
    if v.shape in ((3, 1), (1, 3)):
        v = v.reshape(3)
    if v.shape != (3,):
        raise ValueError(f"Expected `{name}` to have shape (3,) or (3, 1), got {shape_of(v)}")
    if not np.isfinite(v).all():
        raise ValueError(f"Expected finite values in `{name}`, got {v.tolist()}")
    return v


def as_intrinsics(K, name: str) -> np.ndarray:
    K = as_matrix(K, name, (3, 3))
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(
            f"Expected `{name}` to be an intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"Expected positive focal lengths in `{name}`, got fx = {K[0, 0]}, fy = {K[1, 1]}")
    return K


def as_pixels(x, name: str, n: int | None = None) -> np.ndarray:
    try:
        a = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `{name}` to be a numeric array of shape (N, 2), got {type(x).__name__}") from exc
    if a.ndim == 3 and a.shape[0] == 1 and a.shape[2] == 2:  # OpenCV's (1, N, 2)
        a = a[0]
    elif a.ndim == 3 and a.shape[1] == 1 and a.shape[2] == 2:  # OpenCV's (N, 1, 2)
        a = a[:, 0]
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"Expected `{name}` to have shape (N, 2) of pixel coordinates, got {shape_of(a)}")
    if n is not None and a.shape[0] != n:
        raise ValueError(
            f"Expected `{name}` to have shape ({n}, 2), one point per point of `x1`, got {shape_of(a)}"
        )
    if a.shape[0] == 0:
        raise ValueError(f"Expected at least one correspondence in `{name}`, got shape {shape_of(a)}")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"Expected finite values in `{name}`, got {a[i].tolist()} at index {i}")
    return a


def as_f0(f0) -> float:
    try:
        v = float(f0)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `f0` to be a positive number, got {f0!r}") from exc
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"Expected `f0` to be a positive finite number (pixels), got {v}")
    return v


def as_sigma(sigma, n: int):
    s = np.array(sigma, dtype=np.float64)  # a copy: the result freezes it
    if s.ndim == 0:
        pass
    elif s.shape != (n,):
        raise ValueError(f"Expected `sigma` to be a scalar or of shape ({n},), got {shape_of(s)}")
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError(f"Expected `sigma` (pixels) to be positive and finite, got {s if s.ndim == 0 else s[~(s > 0) | ~np.isfinite(s)][:5]}")
    return float(s) if s.ndim == 0 else s


def as_image_size(size):
    if size is None:
        return None
    try:
        w, h = (float(v) for v in size)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected `image_size` as (width, height) in pixels, got {size!r}") from exc
    if not (w > 0 and h > 0 and np.isfinite(w) and np.isfinite(h)):
        raise ValueError(f"Expected a positive `image_size` (width, height), got {size!r}")
    return (w, h)


def normalized(F: np.ndarray) -> np.ndarray:
    return F / np.linalg.norm(F)

