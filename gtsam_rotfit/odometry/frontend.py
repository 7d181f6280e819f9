"""Stereo visual-odometry front-end: sub-pixel features, stereo and temporal
matching by KLT, triangulation with per-point covariances.

Every step is vectorized over the points (OpenCV calls take all points at
once; masks and bookkeeping are numpy).

Pipeline per frame
------------------
1. :func:`detect`: Shi-Tomasi corners (``cv2.goodFeaturesToTrack``) refined to
   sub-pixel accuracy by ``cv2.cornerSubPix``, away from the points already
   tracked (:func:`occupancy_mask`).
2. :func:`match_stereo`: pyramidal KLT (``cv2.calcOpticalFlowPyrLK``) from the
   left to the right image of a rectified rig, started on the same row, with a
   forward-backward check; kept when the match lies within ``max_dy`` pixels
   of the epipolar line (the same row) and has a positive disparity.
3. :func:`triangulate_matches`: :func:`gtsam_rotfit.stereo.triangulate` with
   the noise level estimated from the same matches
   (:func:`gtsam_rotfit.stereo.estimate_noise_level`); its
   chi-square flags drop gross stereo mismatches.
4. :func:`track`: KLT from the previous left image to the current one
   (optionally from predicted positions), with a forward-backward check.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..stereo import StereoPoints, StereoRig, triangulate, triangulation_bias
from ..stereo.noise_level import NoiseLevel, estimate_noise_level_rectified

__all__ = [
    "detect",
    "occupancy_mask",
    "match_stereo",
    "track",
    "triangulate_matches",
    "StereoMatches",
    "as_gray",
]

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001)
# KLT stops after 20 iterations or an update below 0.01 px (the noise is ~0.2 px)
_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01)


def as_gray(image, name: str = "image") -> np.ndarray:
    """A 2-D uint8 image (C-contiguous), or ValueError "Expected ..., got ..."."""
    a = np.asarray(image)
    if a.ndim != 2 or a.dtype != np.uint8:
        raise ValueError(f"Expected `{name}` to be a 2-D grayscale uint8 image, got shape {a.shape} dtype {a.dtype}")
    if min(a.shape) < 16:
        raise ValueError(f"Expected `{name}` of at least 16 x 16 pixels, got {a.shape}")
    return np.ascontiguousarray(a)


def _pts32(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(-1, 1, 2))


def occupancy_mask(shape, points, radius: float) -> np.ndarray:
    """uint8 mask (255 = free) of ``shape`` with cells of side ``radius``
    around ``points`` (N, 2) cleared, for :func:`detect` not to re-detect
    tracked points. Vectorized: cells on a coarse grid, then upsampled and
    dilated by one cell."""
    h, w = int(shape[0]), int(shape[1])
    mask = np.full((h, w), 255, np.uint8)
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return mask
    cell = max(int(np.ceil(radius)), 1)
    gh, gw = -(-h // cell), -(-w // cell)
    occ = np.zeros((gh, gw), np.uint8)
    ij = np.floor(pts[:, ::-1] / cell).astype(np.int64)
    good = (ij[:, 0] >= 0) & (ij[:, 0] < gh) & (ij[:, 1] >= 0) & (ij[:, 1] < gw)
    occ[ij[good, 0], ij[good, 1]] = 1
    occ = cv2.dilate(occ, np.ones((3, 3), np.uint8))
    big = np.repeat(np.repeat(occ, cell, axis=0), cell, axis=1)[:h, :w]
    mask[big > 0] = 0
    return mask


def detect(image, max_corners: int, *, min_distance: float = 8.0, quality: float = 0.01, block_size: int = 5,
           mask=None, subpix_window: int = 5, border: int = 8) -> np.ndarray:
    """Sub-pixel Shi-Tomasi corners.

    Parameters
    ----------
    image : ndarray (H, W) uint8
    max_corners : int
        At most this many corners (strongest first).
    min_distance : float, default 8
        Minimum distance between corners (pixels).
    quality : float, default 0.01
        Relative corner-strength threshold of ``cv2.goodFeaturesToTrack``.
    block_size : int, default 5
    mask : ndarray (H, W) uint8 or None
        Where to detect (non-zero).
    subpix_window : int, default 5
        Half size of the ``cv2.cornerSubPix`` window; 0 leaves the corners on
        integer pixels.
    border : int, default 8
        Corners closer than this to the image border are dropped (KLT windows
        need the margin).

    Returns
    -------
    ndarray, shape (N, 2), float64
        Pixel coordinates (x, y), origin at the top-left pixel centre (OpenCV).
    """
    img = as_gray(image)
    if int(max_corners) < 1:
        return np.empty((0, 2))
    pts = cv2.goodFeaturesToTrack(img, int(max_corners), float(quality), float(min_distance), mask=mask,
                                  blockSize=int(block_size))
    if pts is None:
        return np.empty((0, 2))
    if subpix_window > 0:
        pts = cv2.cornerSubPix(img, pts.astype(np.float32), (int(subpix_window),) * 2, (-1, -1), _SUBPIX_CRITERIA)
    x = pts.reshape(-1, 2).astype(np.float64)
    h, w = img.shape
    keep = (x[:, 0] >= border) & (x[:, 0] <= w - 1 - border) & (x[:, 1] >= border) & (x[:, 1] <= h - 1 - border)
    return x[keep]


def _lk(a, b, x, guess, window, levels):
    p0 = _pts32(x)
    flags = 0
    p1 = None
    if guess is not None:
        p1 = _pts32(guess)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, p1, winSize=(window, window), maxLevel=levels,
                                         criteria=_LK_CRITERIA, flags=flags)
    return p1.reshape(-1, 2).astype(np.float64), st.reshape(-1).astype(bool)


def _klt_fb(a, b, x, guess, window, levels, fb_tol):
    """KLT a -> b and back; ok where both succeed and the round trip returns
    within ``fb_tol`` pixels."""
    x = np.asarray(x, dtype=float).reshape(-1, 2)
    if len(x) == 0:
        return np.empty((0, 2)), np.zeros(0, bool)
    y, ok1 = _lk(a, b, x, guess, window, levels)
    xb, ok2 = _lk(b, a, y, x, window, levels)
    h, w = b.shape
    inside = (y[:, 0] >= 0) & (y[:, 0] <= w - 1) & (y[:, 1] >= 0) & (y[:, 1] <= h - 1)
    ok = ok1 & ok2 & inside & (np.linalg.norm(xb - x, axis=1) <= fb_tol)
    return y, ok


def match_stereo(left, right, x_left, *, max_dy: float = 2.0, min_disparity: float = 0.5,
                 max_disparity: float | None = None, window: int = 21, levels: int = 4,
                 fb_tol: float = 0.5):
    """Right-image matches of left-image points on a rectified rig.

    Parameters
    ----------
    left, right : ndarray (H, W) uint8
        Rectified images (epipolar lines are the rows).
    x_left : array-like, shape (N, 2)
    max_dy : float, default 2
        Matches further than this from the left point's row are rejected
        (a generous pre-filter; the chi-square test of the noise level then
        decides at the estimated sigma).
    min_disparity, max_disparity : float
        Accepted disparity x_left - x_right, pixels.
    window, levels : int
        KLT window side and pyramid levels (levels 4 reach ~16 window
        sides of disparity).
    fb_tol : float, default 0.5
        Forward-backward tolerance, pixels.

    Returns
    -------
    x_right : ndarray (N, 2)
    ok : ndarray (N,) bool
    """
    left, right = as_gray(left, "left"), as_gray(right, "right")
    x = np.asarray(x_left, dtype=float).reshape(-1, 2)
    x_r, ok = _klt_fb(left, right, x, None, window, levels, fb_tol)
    if len(x) == 0:
        return x_r, ok
    disp = x[:, 0] - x_r[:, 0]
    ok &= (np.abs(x_r[:, 1] - x[:, 1]) <= max_dy) & (disp >= min_disparity)
    if max_disparity is not None:
        ok &= disp <= max_disparity
    return x_r, ok


def track(prev, curr, x_prev, *, guess=None, window: int = 21, levels: int = 3, fb_tol: float = 0.5):
    """KLT tracks of ``x_prev`` (N, 2) from image ``prev`` into ``curr``.

    ``guess`` (N, 2): predicted positions (e.g. from a constant-velocity
    motion), used as KLT's initial flow. Returns (x_curr (N, 2), ok (N,) bool).
    """
    prev, curr = as_gray(prev, "prev"), as_gray(curr, "curr")
    return _klt_fb(prev, curr, x_prev, guess, window, levels, fb_tol)


@dataclass(frozen=True, eq=False)
class StereoMatches:
    """Triangulated stereo matches of one frame (left-camera frame).

    Attributes
    ----------
    x_left, x_right : ndarray (M, 2)
        Observed pixels of the kept matches.
    points : ndarray (M, 3)
        Triangulated points, left-camera coordinates (metres for KITTI).
    covariances : ndarray (M, 3, 3)
        Their covariances at the estimated sigma.
    index : ndarray (M,) int
        Index of each kept match into the input points.
    noise : NoiseLevel or None
        The noise level estimated from this frame's matches (None when it was
        given).
    sigma : float
        Pixel noise used for the covariances.
    stereo : StereoPoints or None
        The same matches as :class:`~gtsam_rotfit.stereo.StereoPoints` at
        ``sigma``, de-biased to second order whatever ``points`` are (its
        ``covariances_at`` evaluates the covariance at any point, for
        :func:`~gtsam_rotfit.stereo.link_covariances`); None without matches.
    """

    x_left: np.ndarray
    x_right: np.ndarray
    points: np.ndarray
    covariances: np.ndarray
    index: np.ndarray
    noise: NoiseLevel | None
    sigma: float
    stereo: StereoPoints | None = None

    def __len__(self):
        return len(self.index)


def _empty_matches(sigma):
    z2 = np.empty((0, 2))
    return StereoMatches(z2, z2, np.empty((0, 3)), np.empty((0, 3, 3)), np.empty(0, np.int64), None, sigma)


def triangulate_matches(rig: StereoRig, x_left, x_right, *, sigma: float | None = None, min_for_sigma: int = 30,
                        fallback_sigma: float = 1.0, flag_probability: float = 0.999,
                        max_depth: float | None = None, trend_degree: int = 2,
                        second_order: bool = True) -> StereoMatches:
    """Triangulate stereo matches with covariances, dropping gross mismatches.

    Parameters
    ----------
    rig : StereoRig
    x_left, x_right : array-like (N, 2)
    sigma : float or None
        Pixel noise; None estimates it from these matches
        (:func:`~gtsam_rotfit.stereo.estimate_noise_level_rectified`
        with a polynomial trend of ``trend_degree``; -1: none) when there are
        at least ``min_for_sigma`` of them, else uses ``fallback_sigma``.
    flag_probability : float, default 0.999
        Matches with squared_error / sigma^2 above this chi-square(1)
        quantile are dropped.
    max_depth : float or None
        Drop points farther than this along the optical axis.
    second_order : bool, default True
        Subtract each point's second-order bias at the noise level used
        (:func:`~gtsam_rotfit.stereo.triangulation_bias`) from ``points``;
        False: the ML points of the paper's first-order model (``stereo``
        holds the de-biased ones either way).

    Returns
    -------
    StereoMatches
    """
    from ..stereo import TriangulationError

    xl = np.asarray(x_left, dtype=float).reshape(-1, 2)
    xr = np.asarray(x_right, dtype=float).reshape(-1, 2)
    if len(xl) == 0:
        return _empty_matches(fallback_sigma if sigma is None else sigma)
    idx = np.arange(len(xl))
    sp = None
    for _ in range(3):  # drop what triangulate rejects (behind / parallel), at most twice
        try:
            sp = triangulate(rig, xl[idx], xr[idx], 1.0, second_order=False)  # sigma is known below
            break
        except TriangulationError as exc:
            idx = np.delete(idx, exc.indices)
            if len(idx) == 0:
                return _empty_matches(fallback_sigma if sigma is None else sigma)
    if sp is None:
        return _empty_matches(fallback_sigma if sigma is None else sigma)
    noise = None
    if sigma is None:
        if len(idx) >= min_for_sigma:
            noise = estimate_noise_level_rectified(xl[idx], xr[idx], degree=trend_degree,
                                                   flag_probability=flag_probability)
            s = noise.sigma
            keep = ~noise.outliers
        else:
            s = float(fallback_sigma)
            keep = sp.squared_error / s**2 <= _chi2_1(flag_probability)
    else:
        s = float(sigma)
        keep = sp.squared_error / s**2 <= _chi2_1(flag_probability)
    if max_depth is not None:
        keep &= sp.depths[:, 0] <= max_depth
    # nearly parallel rays (disparity ~ 0) give covariances that are not
    # numerically positive definite: drop them (vectorized eigenvalues)
    ev = np.linalg.eigvalsh(np.asarray(sp.covariances))
    keep &= np.isfinite(ev).all(axis=1) & (ev[:, 0] > 1e-12 * np.maximum(ev[:, 2], 1e-300))
    cov = np.asarray(sp.covariances)[keep] * s**2  # covariances scale with sigma^2 (eq. 47)
    points = np.asarray(sp.points)[keep]
    bias = triangulation_bias(rig, points, s)
    debiased = points - bias                       # unbiased to O(sigma^2)
    sub = sp[np.flatnonzero(keep)]
    views = [a.view() for a in (debiased, cov, bias, sub.pixel_covariances * s**2)]
    for a in views:
        a.setflags(write=False)
    stereo = replace(sub, points=views[0], covariances=views[1], bias=views[2], pixel_covariances=views[3],
                     sigma=s, second_order=True)
    return StereoMatches(xl[idx[keep]], xr[idx[keep]], debiased if second_order else points, cov, idx[keep],
                         noise, s, stereo)


def _chi2_1(p):
    from scipy.stats import chi2

    return float(chi2.ppf(p, 1))
