"""Frame-to-frame point pairs from a rectified stereo sequence by ORB
matching (all matches kept, outliers included), for the robust-fit benchmark.

Recipe: OpenCV ORB, 3000 features per image; stereo matches by the ratio test
(0.8) on the Hamming distance, on the same row within 1.5 px, disparity 1-150
px; temporal matches between the left images of frames k and k+1 (ratio 0.8)
among the stereo-matched features; points within 60 m (depth); both frames
triangulated with :func:`gtsam_rotfit.stereo.triangulate` at sigma = 0.35 px
(first order: ``second_order=False``).
The sequence folder has the layout ``image_l/ image_r/ calib.txt poses.txt``
(the public snippets of niconielsen32/VisualSLAM, from KITTI odometry) or
``image_0/ image_1/``.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

import gtsam_rotfit as gr

N_FEATURES = 3000
RATIO = 0.8
MAX_DY = 1.5
DISPARITY = (1.0, 150.0)
MAX_DEPTH = 60.0
SIGMA = 0.35


def _folders(root):
    for a, b in (("image_l", "image_r"), ("image_0", "image_1")):
        if os.path.isdir(os.path.join(root, a)):
            return os.path.join(root, a), os.path.join(root, b)
    raise FileNotFoundError(f"Expected image_l/image_r or image_0/image_1 under {root!r}")


def _ratio_matches(matcher, d1, d2):
    out = []
    for m in matcher.knnMatch(d1, d2, k=2):
        if len(m) == 2 and m[0].distance < RATIO * m[1].distance:
            out.append((m[0].queryIdx, m[0].trainIdx))
    return np.array(out, dtype=int).reshape(-1, 2)


class OrbStereo:
    """ORB stereo features of a sequence, computed on demand and cached."""

    def __init__(self, root):
        self.left, self.right = _folders(root)
        self.names = sorted(os.listdir(self.left))
        self.rig = gr.stereo.read_kitti_calib(os.path.join(root, "calib.txt"))
        self.orb = cv2.ORB_create(N_FEATURES)
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._cache = {}
        poses = os.path.join(root, "poses.txt")
        self.poses = None
        if os.path.isfile(poses):
            P = np.loadtxt(poses).reshape(-1, 3, 4)
            self.poses = np.tile(np.eye(4), (len(P), 1, 1))
            self.poses[:, :3] = P

    def __len__(self):
        return len(self.names)

    def frame(self, k):
        """(left pixels (M, 2), left descriptors, points (M, 3), covariances (M, 3, 3))."""
        if k in self._cache:
            return self._cache[k]
        L = cv2.imread(os.path.join(self.left, self.names[k]), cv2.IMREAD_GRAYSCALE)
        R = cv2.imread(os.path.join(self.right, self.names[k]), cv2.IMREAD_GRAYSCALE)
        kl, dl = self.orb.detectAndCompute(L, None)
        kr, dr = self.orb.detectAndCompute(R, None)
        xl = np.array([p.pt for p in kl])
        xr = np.array([p.pt for p in kr])
        m = _ratio_matches(self.bf, dl, dr)
        a, b = xl[m[:, 0]], xr[m[:, 1]]
        disp = a[:, 0] - b[:, 0]
        ok = (np.abs(a[:, 1] - b[:, 1]) <= MAX_DY) & (disp >= DISPARITY[0]) & (disp <= DISPARITY[1])
        m = m[ok]
        # the first-order stereo model (the recipe of the measurements; the odometry front-end's too)
        sp = gr.stereo.triangulate(self.rig, xl[m[:, 0]], xr[m[:, 1]], SIGMA, second_order=False)
        pts, cov = np.asarray(sp.points), np.asarray(sp.covariances)
        near = pts[:, 2] <= MAX_DEPTH
        out = (xl[m[near, 0]], dl[m[near, 0]], pts[near], cov[near])
        self._cache[k] = out
        return out

    def pair(self, k):
        """All temporal matches between frames k and k+1: (r, r', cov, cov', T_true or None),
        r' = R r + t with r in frame k and r' in frame k+1."""
        _, d0, p0, c0 = self.frame(k)
        _, d1, p1, c1 = self.frame(k + 1)
        m = _ratio_matches(self.bf, d0, d1)
        T = None
        if self.poses is not None:
            T = np.linalg.inv(self.poses[k + 1]) @ self.poses[k]
        return p0[m[:, 0]], p1[m[:, 1]], c0[m[:, 0]], c1[m[:, 1]], T
