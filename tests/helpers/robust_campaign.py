"""A realistic outlier campaign for the robust fits: KITTI-like stereo frame
pairs with outliers made the way a feature front-end makes them.

Rig: f = 718.9 px, principal point (607.2, 185.2), baseline 0.537 m, images
1241 x 376 (KITTI odometry, grey cameras). Landmarks: pixels uniform in the
image, depth log-uniform in 4-60 m; the camera moves ~1 m forward with a small
yaw, pitch and roll; both frames observe with 0.35 px pixel noise and are
triangulated with ``gtsam_rotfit.stereo.triangulate`` (its covariances).

Outlier models (a fraction ``f`` of the pairs):

``stereo``
    a stereo mismatch along the row in one of the two frames: the right pixel
    moved along its row to a wrong disparity (2-40 px off, kept in 2-149 px):
    a point at the wrong depth;
``temporal``
    a temporal mismatch: the frame k+1 point is another feature, 5-50 px away
    in the image, on a surface at a depth within a factor exp(N(0, 0.3)) of
    the true one;
``cluster``
    a second rigid motion: the ``f`` landmarks nearest (in the image and in
    log-depth) to a random centre move with the camera motion composed with
    another one (0.6-1.5 m and up to 3 degrees: a passing car);
``box``
    the uniform-box model: r' uniform in the bounding box of the r' points.

Every trial is drawn from ``np.random.default_rng(seed)``: deterministic.
"""

from __future__ import annotations

import numpy as np

import gtsam_rotfit as gr

F, CX, CY, BASELINE, WIDTH, HEIGHT, SIGMA = 718.9, 607.2, 185.2, 0.537, 1241, 376, 0.35
OUTLIER_KINDS = ("stereo", "temporal", "cluster", "box")


def rig():
    K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])
    P1 = np.hstack([K, np.zeros((3, 1))])
    P2 = P1.copy()
    P2[0, 3] = -F * BASELINE
    return gr.stereo.StereoRig.from_projection_matrices(P1, P2, (WIDTH, HEIGHT))


_RIG = None


def _rig():
    global _RIG
    if _RIG is None:
        _RIG = rig()
    return _RIG


def _exp(w):
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * (K @ K)


def _project(X):
    u = F * X[:, 0] / X[:, 2] + CX
    v = F * X[:, 1] / X[:, 2] + CY
    return np.stack([u, v], 1), F * BASELINE / X[:, 2]


def _back(uv, z):
    return np.stack([(uv[:, 0] - CX) / F * z, (uv[:, 1] - CY) / F * z, z], 1)


def _visible(uv, disp):
    return ((uv[:, 0] > 5) & (uv[:, 0] < WIDTH - 5) & (uv[:, 1] > 5) & (uv[:, 1] < HEIGHT - 5)
            & (disp > 1.0) & (disp < 150.0) & (uv[:, 0] - disp > 5))


def _triangulate(uv, disp, rng, noise=1.0):
    xl = uv + noise * SIGMA * rng.standard_normal(uv.shape)
    xr = np.stack([uv[:, 0] - disp, uv[:, 1]], 1) + noise * SIGMA * rng.standard_normal(uv.shape)
    # the first-order stereo model (the points as triangulated, not de-biased), as the odometry front-end's
    sp = gr.stereo.triangulate(_rig(), xl, xr, SIGMA, second_order=False)
    return np.asarray(sp.points), np.asarray(sp.covariances)


def frame_pair(rng, n: int, kind: str, f: float, *, noise: float = 1.0, offsets=(5.0, 50.0)):
    """One KITTI-like frame pair with a fraction f of outliers of ``kind``.

    ``noise``: the true pixel noise in units of the SIGMA the covariances are
    computed with (1: right covariances); ``offsets``: the image distance
    range of a temporal mismatch (px).

    Returns a dict: r, rp (N, 3), V, Vp (N, 3, 3), inliers (N,) bool, R, t
    (the true motion r' = R r + t)."""
    if kind not in OUTLIER_KINDS:
        raise ValueError(f"Expected kind in {OUTLIER_KINDS}, got {kind!r}")
    R = _exp(np.radians(rng.uniform(-1.0, 1.0, 3) * np.array([0.3, 2.0, 0.3])))
    t = np.array([rng.normal(0, 0.03), rng.normal(0, 0.02), -rng.uniform(0.6, 1.2)])
    # landmarks visible in both frames: draw 3x, keep n
    m = 4 * n
    uv = np.stack([rng.uniform(10, WIDTH - 10, m), rng.uniform(10, HEIGHT - 10, m)], 1)
    z = np.exp(rng.uniform(np.log(4.0), np.log(60.0), m))
    X = _back(uv, z)
    Xp = X @ R.T + t
    uv1, d1 = _project(X)
    uv2, d2 = _project(Xp)
    ok = _visible(uv1, d1) & (Xp[:, 2] > 1.0) & _visible(uv2, d2)
    idx = np.flatnonzero(ok)[:n]
    if len(idx) < n:
        raise RuntimeError(f"Expected {n} visible landmarks, got {len(idx)}")
    X, Xp, uv1, d1, uv2, d2 = X[idx], Xp[idx], uv1[idx], d1[idx], uv2[idx], d2[idx]
    k = int(round(f * n))
    bad = np.zeros(n, bool)
    if kind == "cluster" and k:
        feat = np.stack([uv1[:, 0] / WIDTH, uv1[:, 1] / HEIGHT, np.log(X[:, 2]) / np.log(15.0)], 1)
        centre = feat[rng.integers(n)]
        bad[np.argsort(np.linalg.norm(feat - centre, axis=1))[:k]] = True
    elif k:
        bad[rng.choice(n, k, replace=False)] = True
    if kind == "stereo":
        off = rng.uniform(2.0, 40.0, n) * rng.choice([-1.0, 1.0], n)
        which = rng.random(n) < 0.5  # the mismatch in frame k or in frame k+1
        d1 = np.where(bad & which, np.clip(d1 + off, 2.0, 149.0), d1)
        d2 = np.where(bad & ~which, np.clip(d2 + off, 2.0, 149.0), d2)
    elif kind == "temporal":
        ang = rng.uniform(0, 2 * np.pi, n)
        rad = rng.uniform(offsets[0], offsets[1], n)
        uvb = uv2 + np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
        uvb = np.clip(uvb, 8, [WIDTH - 8, HEIGHT - 8])
        zb = np.clip(Xp[:, 2] * np.exp(rng.normal(0, 0.3, n)), 2.0, 70.0)
        db = F * BASELINE / zb
        ok_b = uvb[:, 0] - db > 5
        db = np.where(ok_b, db, np.maximum(2.0, uvb[:, 0] - 6))
        uv2 = np.where(bad[:, None], uvb, uv2)
        d2 = np.where(bad, db, d2)
    elif kind == "cluster":
        R2 = _exp(np.radians(rng.uniform(-3.0, 3.0, 3)) * np.array([0.2, 1.0, 0.2]))
        dt = rng.normal(0, 1, 3) * np.array([1.0, 0.1, 1.0])
        dt = dt / np.linalg.norm(dt) * rng.uniform(0.6, 1.5)
        Xq = (X @ R.T + t) @ R2.T + dt
        uvq, dq = _project(Xq)
        keep = bad & _visible(uvq, dq) & (Xq[:, 2] > 1.0)
        bad = keep  # (cluster landmarks that leave the image are dropped as outliers)
        uv2 = np.where(keep[:, None], uvq, uv2)
        d2 = np.where(keep, dq, d2)
    r, V = _triangulate(uv1, d1, rng, noise)
    rp, Vp = _triangulate(uv2, d2, rng, noise)
    if kind == "box" and k:
        lo, hi = rp.min(0), rp.max(0)
        rp = np.where(bad[:, None], rng.uniform(lo, hi, (n, 3)), rp)
    return {"r": r, "rp": rp, "V": V, "Vp": Vp, "inliers": ~bad, "R": R, "t": t}


def pose_log(T):
    """Pose3 tangent (omega, v) of a 4x4 motion (GTSAM's Logmap)."""
    import gtsam

    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(T)))


def pose_distance2(est_R, est_t, ref):
    """xi^T C^-1 xi with xi = Log(T_ref^-1 T_est) in GTSAM's Pose3 tangent and
    C the covariance of the reference fit (a PoseEstimate)."""
    T_ref = np.eye(4)
    T_ref[:3, :3], T_ref[:3, 3] = ref.R, ref.t
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = est_R, est_t
    xi = pose_log(np.linalg.inv(T_ref) @ T)
    return float(xi @ np.linalg.solve(np.asarray(ref.covariance), xi))
