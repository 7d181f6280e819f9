"""Vectorized numerics of the stereo noise model (structure of arrays).

Everything here works on length-N rows, one row per coordinate, in the
f0-scaled coordinates of the paper (eq. 35): an image point is
x = (x/f0, y/f0, 1). The public wrappers, validation and units live in
:mod:`gtsam_rotfit.stereo.triangulation`; the symbols are those of its module docstring.

Per point this costs a few hundred element-wise operations on contiguous
length-N arrays and no (N, 3, 3) ``matmul``/``inv``, which numpy runs an order
of magnitude slower on small stacked matrices (see :mod:`gtsam_rotfit.core.linalg`).
"""

from __future__ import annotations

import numpy as np

from ..core import linalg as la

def correct(F: np.ndarray, obs: np.ndarray, tol: float, max_iter: int, W: np.ndarray | None = None):
    """Optimal correction (Kanatani, Sugaya, Niitsuma, BMVC 2008), all points at once.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix in the paper's convention, x^T F x' = 0, for
        f0-scaled points (any scale).
    obs : ndarray, shape (4, N)
        Observed (x/f0, y/f0, x'/f0, y'/f0).
    W : ndarray, shape (6, N), or None
        Relative covariances of the two observed points, rows
        (xx, xy, yy) of image 1 then of image 2 (dimensionless: the noise
        covariance over sigma^2). None: the identity (the paper's model,
        V0[x] = P_k / f0^2), where the correction is the Euclidean one of
        ``cv2.correctMatches``.
    tol : float
        Stop a point when its correction changed by at most ``tol`` (f0-scaled
        units) in every coordinate in the last update. The last update is
        applied: the returned points are the ones after that update.
    max_iter : int
        Iteration limit per point.

    Returns
    -------
    hat : ndarray, shape (4, N)
        Corrected (x^, y^, x^', y^') (f0-scaled); NaN where the update was not
        finite (a point at an epipole, where the epipolar line is undefined).
    iterations : ndarray of int, shape (N,)
    converged : ndarray of bool, shape (N,)

    Notes
    -----
    With the correction x~ = x - x^ accumulated so far, each iteration takes
    the first-order (Sampson) step of the epipolar constraint linearized at x^:

        e  = x^T F x^' + x~^T F x^' + x^T F x~'   (the paper's (u, xi*))
        D  = |P_k F x^'|^2 + |P_k F^T x^|^2        (the paper's (u, V0[xi^] u))
        x~ = e P_k F x^' / D,  x~' = e P_k F^T x^ / D,  x^ = x - x~, x^' = x' - x~'

    (with W: D = (F x^')^T W1 (F x^') + (F^T x^)^T W2 (F^T x^) and
    x~ = e W1 P_k F x^' / D, x~' = e W2 P_k F^T x^ / D).

    It is a Gauss-Newton iteration on a bilinear constraint: an update of size
    d leaves an error of order d^2 / L (L the image scale), so a point is
    stopped right after the update that fell below ``tol``, and that update is
    kept. Returning the point from before it (testing the change before
    applying it) keeps the previous iterate's error; measured on the paper
    scene for sigma = 0.5-3 px: 3e-4 to 1e-2 px after one update (the Sampson
    correction), 1e-11 to 1e-8 px after two, round-off (2e-13 px) after three.
    """
    F = np.asarray(F, dtype=np.float64)
    f = F.ravel().tolist()
    f11, f12, f13, f21, f22, f23, f31, f32, f33 = f
    n = obs.shape[1]
    out = np.empty((4, n))
    iterations = np.full(n, max_iter, dtype=np.int64)
    converged = np.zeros(n, dtype=bool)

    idx = np.arange(n)
    x, y, xp, yp = (np.ascontiguousarray(r) for r in obs)
    if W is not None:
        w1xx, w1xy, w1yy, w2xx, w2xy, w2yy = (np.ascontiguousarray(r) for r in W)
    xh, yh, xph, yph = x, y, xp, yp          # corrected points x^, x^'
    xt = yt = xpt = ypt = np.zeros(n)        # corrections x~, x~'
    for it in range(1, max_iter + 1):
        a1 = f11 * xph + f12 * yph + f13      # P_k F x^'
        a2 = f21 * xph + f22 * yph + f23
        a3 = f31 * xph + f32 * yph + f33
        b1 = f11 * xh + f21 * yh + f31        # P_k F^T x^
        b2 = f12 * xh + f22 * yh + f32
        e = xh * a1 + yh * a2 + a3 + xt * a1 + yt * a2 + xpt * b1 + ypt * b2
        if W is None:
            s = e / (a1 * a1 + a2 * a2 + b1 * b1 + b2 * b2)
            nxt, nyt, nxpt, nypt = s * a1, s * a2, s * b1, s * b2
        else:
            # V0[x] P_k F x^' and V0[x'] P_k F^T x^ (Kanatani's general V0[xi])
            va1, va2 = w1xx * a1 + w1xy * a2, w1xy * a1 + w1yy * a2
            vb1, vb2 = w2xx * b1 + w2xy * b2, w2xy * b1 + w2yy * b2
            s = e / (a1 * va1 + a2 * va2 + b1 * vb1 + b2 * vb2)
            nxt, nyt, nxpt, nypt = s * va1, s * va2, s * vb1, s * vb2
        step = np.maximum(
            np.maximum(np.abs(nxt - xt), np.abs(nyt - yt)),
            np.maximum(np.abs(nxpt - xpt), np.abs(nypt - ypt)),
        )
        xt, yt, xpt, ypt = nxt, nyt, nxpt, nypt
        # apply the update, converged or not (the last update counts)
        xh, yh, xph, yph = x - xt, y - yt, xp - xpt, yp - ypt
        ok = step <= tol
        bad = ~np.isfinite(step)
        done = ok | bad
        if it == max_iter:
            done[:] = True
        if done.any():
            j = idx[done]
            out[0, j], out[1, j], out[2, j], out[3, j] = xh[done], yh[done], xph[done], yph[done]
            out[:, idx[bad]] = np.nan
            iterations[j] = it
            converged[idx[ok]] = True
            if done.all():
                break
            keep = ~done
            idx = idx[keep]
            x, y, xp, yp = x[keep], y[keep], xp[keep], yp[keep]
            xh, yh, xph, yph = xh[keep], yh[keep], xph[keep], yph[keep]
            xt, yt, xpt, ypt = xt[keep], yt[keep], xpt[keep], ypt[keep]
            if W is not None:
                w1xx, w1xy, w1yy = w1xx[keep], w1xy[keep], w1yy[keep]
                w2xx, w2xy, w2yy = w2xx[keep], w2xy[keep], w2yy[keep]
    return out, iterations, converged


def epipolar_normals(F: np.ndarray, hat: np.ndarray) -> np.ndarray:
    """n = (P_k F x^', P_k F^T x^) restricted to the image coordinates, shape (4, N).

    The normal of the epipolar constraint x^T F x' = 0 in the 4-D space of
    (x, y, x', y') at the corrected points (the vectors of eq. 37).
    """
    xh, yh, xph, yph = hat
    return np.stack(
        [
            F[0, 0] * xph + F[0, 1] * yph + F[0, 2],
            F[1, 0] * xph + F[1, 1] * yph + F[1, 2],
            F[0, 0] * xh + F[1, 0] * yh + F[2, 0],
            F[0, 1] * xh + F[1, 1] * yh + F[2, 1],
        ]
    )


def intersect_rays(M1, c1, M2, c2, hat: np.ndarray):
    """Intersect the rays c_k + lambda_k M_k x_k of the corrected points.

    Parameters
    ----------
    M1, M2 : ndarray, shape (3, 3)
        Maps from an f0-scaled homogeneous image point to its ray direction in
        the world, normalized so that lambda is the depth along the optical axis
        (M = R K^-1 diag(f0, f0, 1)).
    c1, c2 : ndarray, shape (3,)
        Lens centres in the world.
    hat : ndarray, shape (4, N)
        Corrected points (f0-scaled).

    Returns
    -------
    X : ndarray, shape (3, N)
        Midpoint of the closest points of the two rays: after optimal
        correction the rays meet, so this is their intersection (eq. 38).
    depth1, depth2 : ndarray, shape (N,)
        lambda_1, lambda_2: depths in front of each camera (negative: behind).
    sin2 : ndarray, shape (N,)
        Squared sine of the angle between the rays (0: parallel, X at infinity).
    """
    xh, yh, xph, yph = hat
    d = M1[:, 0:1] * xh + M1[:, 1:2] * yh + M1[:, 2:3]
    dp = M2[:, 0:1] * xph + M2[:, 1:2] * yph + M2[:, 2:3]
    b = (np.asarray(c2) - np.asarray(c1))[:, None]
    a11 = (d * d).sum(axis=0)
    a12 = (d * dp).sum(axis=0)
    a22 = (dp * dp).sum(axis=0)
    r1 = (d * b).sum(axis=0)
    r2 = (dp * b).sum(axis=0)
    # minimize |lambda d - mu d' - b|^2: normal equations by Cramer's rule
    det = a11 * a22 - a12 * a12
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (r1 * a22 - a12 * r2) / det
        mu = (a12 * r1 - a11 * r2) / det
    X = 0.5 * (c1[:, None] + lam * d + c2[:, None] + mu * dp)
    with np.errstate(divide="ignore", invalid="ignore"):
        sin2 = det / (a11 * a22)
    return X, lam, mu, sin2


def _outer6(v) -> np.ndarray:
    """v v^T of a (3, N) stack in sym6 layout."""
    a, b, c = v
    return np.stack([a * a, b * b, c * c, a * b, a * c, b * c])


def sandwich(S: np.ndarray, M: np.ndarray) -> np.ndarray:
    """S M S for symmetric stacks S, M in sym6 layout -> (6, N)."""
    F = la.FULL_INDEX
    T = [[sum(S[F[i, k]] * M[F[k, j]] for k in range(3)) for j in range(3)] for i in range(3)]
    return np.stack([sum(T[i][k] * S[F[k, j]] for k in range(3)) for i, j in la.SYM_INDEX])


def _chol2(xx, xy, yy):
    """Lower Cholesky factor (l11, l21, l22) of [[xx, xy], [xy, yy]] per point."""
    l11 = np.sqrt(xx)
    l21 = xy / l11
    return l11, l21, np.sqrt(yy - l21 * l21)


def point_covariance(P1, P2, hat: np.ndarray, X: np.ndarray, normals: np.ndarray, f0: float, W=None):
    """V0[r^] of eq. (47), per point, in sym6 layout.

    Parameters
    ----------
    P1, P2 : ndarray, shape (3, 4)
        f0-scaled projection matrices P, P' (eq. 36): x ~ P X.
    hat : ndarray, shape (4, N)
        Corrected points (f0-scaled).
    X : ndarray, shape (3, N)
        Triangulated points r^.
    normals : ndarray, shape (4, N)
        ``epipolar_normals(F, hat)``.
    f0 : float
    W : ndarray, shape (6, N), or None
        Relative covariances of the observed points, as in :func:`correct`;
        None for the identity (eq. 37 as printed).

    Returns
    -------
    V0 : ndarray, shape (6, N)
        Normalized covariance of r^: its covariance is sigma^2 V0 for sigma in
        pixels.

    Notes
    -----
    A and B are formed as in eq. (41), A = sum (x^ x P~)^T (x^ x P~) and
    B = ((x^ x P~)^T ((P X^) x I), ...), which eq. (42)-(44) rewrite as
    |x^|^2 P~^T P_N[x^] P~ and P~^T ((x^, P X^) I - (P X^) x^T). The two are
    equal in exact arithmetic, but the rewritten forms subtract nearly equal
    terms when f0 is far from the image scale (measured: 1.5e-9 relative
    error in V0[r^] at f0 = 1e5 px for an 800 px image, 4e-14 with eq. 41).
    Likewise V0[x^ (+) x^'] = (1/f0^2) (I - m m^T) is a projector, so
    B V0 B^T = (1/f0^2) (B - (B m) m^T)(B - (B m) m^T)^T is formed from the
    projected B rather than as B B^T - (B m)(B m)^T, which would square the
    cancellation. With observed-point covariances V = blockdiag(W1, W2)
    (f0^2 V0[x] = W), eq. (37) becomes V - (V n)(V n)^T / (n^T V n)
    = L (I - m m^T) L^T with V = L L^T and m = L^T n / |L^T n|, and B is
    replaced by B L.
    """
    n = hat.shape[1]
    one = np.ones(n)
    A = np.zeros((6, n))
    bcols = []
    for P, xh in ((P1, np.stack([hat[0], hat[1], one])), (P2, np.stack([hat[2], hat[3], one]))):
        Pt = P[:, :3]                                    # P~
        x, y, z = xh
        # columns of x^ x P~ (eq. 40, left)
        C = [la.cross(xh, Pt[:, j : j + 1]) for j in range(3)]
        for k, (i, j) in enumerate(la.SYM_INDEX):
            A[k] += (C[i] * C[j]).sum(axis=0)            # A, eq. (41)-(42), (45)
        u, v, w = Pt @ X + P[:, 3:4]                     # P X^
        # ((P X^) x I) e_j for the image coordinates j = 0, 1 (the third
        # components of dx^ vanish, P_k in eq. 37)
        E = (np.stack([0.0 * u, w, -v]), np.stack([-w, 0.0 * u, u]))
        for Ej in E:
            bcols.append(np.stack([(C[i] * Ej).sum(axis=0) for i in range(3)]))  # B, eq. (41), (44)
    # V0[x^ (+) x^'] of eq. (37) = (1/f0^2)(I - m m^T), m = n / |n|,
    # n = (P_k F x^', P_k F^T x^), |n|^2 = ||P_k F x^'||^2 + ||P_k F^T x^||^2
    if W is not None:
        # B L and L^T n, L = blockdiag(chol(W1), chol(W2))
        normals = normals.copy()
        for blk in (0, 1):
            l11, l21, l22 = _chol2(*W[3 * blk: 3 * blk + 3])
            c0, c1 = bcols[2 * blk], bcols[2 * blk + 1]
            bcols[2 * blk], bcols[2 * blk + 1] = c0 * l11 + c1 * l21, c1 * l22
            n0, n1 = normals[2 * blk], normals[2 * blk + 1]
            normals[2 * blk], normals[2 * blk + 1] = l11 * n0 + l21 * n1, l22 * n1
    m = normals / np.sqrt((normals * normals).sum(axis=0))
    Bm = sum(col * m[k] for k, col in enumerate(bcols))
    BVB = sum(_outer6(col - Bm * m[k]) for k, col in enumerate(bcols)) / (f0 * f0)
    Ainv, _ = la.inv(A)
    return sandwich(Ainv, BVB)                           # eq. (47)


def corrected_covariance(normals: np.ndarray, W=None) -> np.ndarray:
    """Relative covariance of the corrected (x^, y^, x^', y^'), shape (N, 4, 4).

    Eq. (37) times f0^2 (pixels, per sigma^2): I - n n^T / |n|^2, or with
    observed-point covariances V = blockdiag(W1, W2):
    V - (V n)(V n)^T / (n^T V n).
    """
    if W is None:
        m = (normals / np.sqrt((normals * normals).sum(axis=0))).T
        return np.eye(4)[None] - m[:, :, None] * m[:, None, :]
    n = normals.shape[1]
    V = np.zeros((n, 4, 4))
    for blk in (0, 1):
        i = 2 * blk
        V[:, i, i], V[:, i, i + 1], V[:, i + 1, i + 1] = W[3 * blk], W[3 * blk + 1], W[3 * blk + 2]
        V[:, i + 1, i] = V[:, i, i + 1]
    Vn = np.einsum("nij,jn->ni", V, normals)
    return V - Vn[:, :, None] * Vn[:, None, :] / np.einsum("ni,in->n", Vn, normals)[:, None, None]
