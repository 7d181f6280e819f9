"""Hard inputs and independent solves for the reliability tests.

Nothing here calls the library's numerics: covariances, costs and reference
solutions are computed with plain numpy / scipy (``np.linalg``,
``scipy.optimize.least_squares``), so that agreement with the estimators is
evidence, not a tautology.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .problems import sample

EPS = np.finfo(float).eps


# ---------------------------------------------------------------- rotations
def rotation_from_kind(rng: np.random.Generator, kind: str) -> np.ndarray:
    """'identity' (exactly 0 degrees), 'half_turn' (exactly 180 degrees about a
    random axis), 'half_turn_axis' (exactly 180 degrees about a coordinate axis:
    the matrix is exactly diagonal), 'near_half_turn' (180 - 10^-k degrees,
    k in [1, 8]), 'random' (uniform on SO(3))."""
    if kind == "identity":
        return np.eye(3)
    if kind == "half_turn_axis":
        return np.diag(np.roll([1.0, -1.0, -1.0], int(rng.integers(3))))
    if kind in ("half_turn", "near_half_turn"):
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        angle = np.pi
        if kind == "near_half_turn":
            angle -= np.deg2rad(10.0 ** -rng.uniform(1, 8))
        # R = 2 u u^T - I at exactly 180 degrees: no trig round-off
        if kind == "half_turn":
            return 2.0 * np.outer(axis, axis) - np.eye(3)
        return Rotation.from_rotvec(angle * axis).as_matrix()
    if kind == "random":
        return Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    raise ValueError(kind)


# ------------------------------------------------------------- covariances
def random_spd(rng: np.random.Generator, n: int, cond: float, spread: float = 1.0) -> np.ndarray:
    """n random SPD matrices, each with condition number exactly ``cond``
    (eigenvalues 1, 10^U(-log10 cond, 0), 1/cond), a random orientation and
    an overall size varying from point to point by 10^U(-spread, spread)
    (inhomogeneous noise)."""
    Q = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix().reshape(n, 3, 3)
    ev = np.empty((n, 3))
    ev[:, 0] = 1.0
    ev[:, 1] = 10.0 ** rng.uniform(-np.log10(cond), 0.0, n)
    ev[:, 2] = 1.0 / cond
    ev *= (10.0 ** rng.uniform(-spread, spread, n))[:, None]
    C = np.einsum("nij,nj,nkj->nik", Q, ev, Q)
    return 0.5 * (C + np.swapaxes(C, 1, 2))


# ----------------------------------------------------------------- problems
def make_hard_problem(
    rng: np.random.Generator,
    *,
    n: int,
    rotation: str = "random",
    scale: float = 1.0,
    rel_noise: float = 1e-3,
    cond: float = 1.0,
    cov_factor: float = 1.0,
    layout: str = "box",
    noise_free_side: str | None = None,
    shared: bool = False,
    spread: float = 1.0,
):
    """Point pairs r' = R r + noise with hard features.

    Parameters
    ----------
    n : number of pairs.
    rotation : see :func:`rotation_from_kind`.
    scale : coordinate unit: points span ~``scale`` (1e-3 = millimetres of a
        metre-sized object, 1e3 = kilometres).
    rel_noise : noise standard deviation relative to ``scale`` (the larger
        eigenvalue of each covariance is (rel_noise * scale)^2 up to the
        per-point spread).
    cond : condition number of every covariance (random orientations).
    cov_factor : the covariances handed to the estimators are the true ones
        times this factor (estimates must not change; J scales by 1/factor).
    layout : 'box' (uniform in a box around the origin), 'stereo' (a patch 3
        units in front of the origin, as seen by a camera), 'plane' (all
        points on a plane through the origin).
    noise_free_side : None, 'r' or 'r_prime': that side is exact (zero
        covariance).
    shared : one (3, 3) covariance per side shared by all points.
    spread : per-pair covariance sizes vary by 10^U(-2 spread, 0)
        (inhomogeneous noise, up to 10^(2 spread) between pairs; downwards,
        so that rel_noise stays the largest standard deviation: a pair with
        noise as large as the point cloud makes the ML problem multimodal,
        and "agreement with an independent solve" meaningless).
    """
    R = rotation_from_kind(rng, rotation)
    if layout == "box":
        X = rng.uniform(-1.0, 1.0, (n, 3))
    elif layout == "stereo":
        X = rng.uniform(-1.0, 1.0, (n, 3)) * [1.0, 0.7, 0.3] + [0.0, 0.0, 3.0]
    elif layout == "plane":
        B = np.linalg.qr(rng.standard_normal((3, 2)))[0]
        X = rng.uniform(-1.0, 1.0, (n, 2)) @ B.T
    else:
        raise ValueError(layout)
    X = scale * X
    Xp = X @ R.T
    var = (rel_noise * scale) ** 2
    m = 1 if shared else n
    sp = 0.0 if shared else spread
    V = var * 10.0**-sp * random_spd(rng, m, cond, spread=sp)
    Vp = var * 10.0**-sp * random_spd(rng, m, cond, spread=sp)
    if noise_free_side == "r":
        V = np.zeros_like(V)
    elif noise_free_side == "r_prime":
        Vp = np.zeros_like(Vp)
    Vn = np.broadcast_to(V, (n, 3, 3))
    Vpn = np.broadcast_to(Vp, (n, 3, 3))
    r = X + sample(rng, Vn)
    rp = Xp + sample(rng, Vpn)
    if shared:
        V, Vp = V[0], Vp[0]
    return dict(R=R, X=X, Xp=Xp, r=r, rp=rp, V=cov_factor * V, Vp=cov_factor * Vp, cov_factor=cov_factor)


def full_covs(p):
    n = len(p["r"])
    return np.broadcast_to(p["V"], (n, 3, 3)), np.broadcast_to(p["Vp"], (n, 3, 3))


# ------------------------------------------------------- independent numerics
def summed_covariance(V, Vp, R):
    """Sigma_a = V0[r'_a] + R V0[r_a] R^T, (N, 3, 3), by einsum."""
    S = Vp + np.einsum("ij,njk,lk->nil", R, V, R)
    return 0.5 * (S + np.swapaxes(S, 1, 2))


def cost_terms_independent(r, rp, V, Vp, R):
    """Per-pair J_a = (1/2) e_a^T Sigma_a^-1 e_a (eq. 7 with the true points
    eliminated), with np.linalg.solve; and the condition numbers of Sigma_a."""
    S = summed_covariance(V, Vp, R)
    e = rp - r @ R.T
    x = np.linalg.solve(S, e[..., None])[..., 0]
    return 0.5 * np.einsum("ni,ni->n", e, x), np.linalg.cond(S)


def cost_independent(r, rp, V, Vp, R) -> float:
    return float(cost_terms_independent(r, rp, V, Vp, R)[0].sum())


def _skew(v):
    """[v]x for a stack (N, 3) -> (N, 3, 3)."""
    z = np.zeros(len(v))
    x, y, w = v.T
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], 1)


def _expmap(w):
    return Rotation.from_rotvec(w).as_matrix()


def ml_points(r, rp, V, Vp, R0, *, max_iter=60):
    """Independent ML solve of eq. (7) itself, with every true point kept as
    an unknown: minimize

        J = 1/2 sum_a (r_a - X_a)^T V_a^-1 (r_a - X_a)
            + 1/2 sum_a (r'_a - R X_a)^T V'_a^-1 (r'_a - R X_a)

    over R (left increment w, R <- Exp(w) R) and X_1..X_N by Gauss-Newton
    with the exact (analytic) Jacobian and the points eliminated from each
    step by the Schur complement (as in bundle adjustment), with step
    halving on J. After every step the points are set to their exact
    conditional optimum X*(R) (J is quadratic in X: one Newton correction,
    a 3x3 solve per pair),
    so that each step starts with grad_X J = 0 and its rotation part is the
    Gauss-Newton step of min_X J(R, X) -- the distance to the stationary
    point that the step control measures (see the comment in the loop for
    why the plain joint update X + dX is not enough). O(N) per iteration
    with np.linalg on (N, 3, 3) stacks, so it runs at N = 1e4; no code is
    shared with the library.

    A side whose covariances are all zero is exact: its points are not
    unknowns (X_a = r_a, or X_a = R^T r'_a), which leaves a Gauss-Newton on w
    alone, still with the analytic Jacobian.

    Stops once steps below 1e-3 standard deviations (in the Gauss-Newton
    covariance) have stopped shrinking for three steps in a row (see
    :class:`_StepControl`; the fixed point is the stationary point of J to
    round-off, :func:`roundoff_floor`), or after ``max_iter``. Returns (R, J, C, last) with C the Gauss-Newton covariance
    of w (3x3, left tangent) at the solution, an independent KCR estimate,
    and ``last`` the size of the last step (rad): at the round-off floor the
    steps stop shrinking, so it measures this solve's own precision.
    """
    r, rp = np.asarray(r, float), np.asarray(rp, float)
    n = len(r)
    V = np.broadcast_to(V, (n, 3, 3))
    Vp = np.broadcast_to(Vp, (n, 3, 3))
    exact_r = not np.any(V)
    exact_rp = not np.any(Vp)
    R = np.asarray(R0, float)

    if exact_r or exact_rp:
        Wi = np.linalg.inv(Vp if exact_r else V)

        def resid(R):
            # e = r' - R r (weights V'^-1), or e = r - R^T r' (weights V^-1)
            return rp - r @ R.T if exact_r else r - rp @ R

        def J_of(R):
            e = resid(R)
            return 0.5 * float(np.einsum("ni,nij,nj->", e, Wi, e))

        def J_slack(R):
            return _cost_slack([(resid(R), Wi, np.linalg.norm(r, axis=1) + np.linalg.norm(rp, axis=1))])

        J = J_of(R)
        ctl = _StepControl()
        for _ in range(max_iter):
            e = resid(R)
            # de/dw: -[R r]x ... d(R r) = w x (R r) = -[R r]x w, so de = [R r]x w;
            # for e = r - R^T r': d(R^T r') = R^T (-w x r') = R^T [r']x w, de = -R^T [r']x w
            D = _skew(r @ R.T) if exact_r else -np.einsum("ji,njk->nik", R, _skew(rp))
            H = np.einsum("nji,njk,nkl->il", D, Wi, D)
            g = np.einsum("nji,njk,nk->i", D, Wi, e)
            dw = -np.linalg.solve(H, g)
            C = np.linalg.inv(H)
            small, done = ctl.update(dw, H, dw)
            alpha, slack = 1.0, J_slack(R)
            while True:
                R_new = _expmap(alpha * dw) @ R
                J_new = J_of(R_new)
                if J_new <= J + slack or small or alpha < 1e-6:
                    break
                alpha *= 0.5
            R, J = R_new, J_new
            if done:
                break
        return R, J, C, ctl.last

    Vi, Vpi = np.linalg.inv(V), np.linalg.inv(Vp)

    def best_points(R):
        A = Vi + np.einsum("ji,njk,kl->nil", R, Vpi, R)
        b = np.einsum("nij,nj->ni", Vi, r) + np.einsum("ji,njk,nk->ni", R, Vpi, rp)
        return np.linalg.solve(A, b[..., None])[..., 0]

    def refine_points(R, X):
        # X*(R) from a nearby X: J is quadratic in X, so one Newton step
        # X - H_xx^-1 g_x is exact; done as a correction (iterative
        # refinement), its error is eps cond(H_xx) |correction| + the
        # residuals' round-off, where the direct solve best_points has
        # eps cond(H_xx) |X| (covariances of condition 5e7 and sizes
        # spanning 1e6: X off by 1e-8 against standard deviations of 1e-13)
        a, b = r - X, rp - X @ R.T
        Hxx = Vi + np.einsum("ji,njk,kl->nil", R, Vpi, R)
        gx = -np.einsum("nij,nj->ni", Vi, a) - np.einsum("ji,njk,nk->ni", R, Vpi, b)
        return X - np.linalg.solve(Hxx, gx[..., None])[..., 0]

    def J_of(R, X):
        a, b = r - X, rp - X @ R.T
        return 0.5 * float(np.einsum("ni,nij,nj->", a, Vi, a) + np.einsum("ni,nij,nj->", b, Vpi, b))

    def J_slack(R, X):
        nrm = np.linalg.norm
        nX = nrm(X, axis=1)
        return _cost_slack([(r - X, Vi, nrm(r, axis=1) + nX), (rp - X @ R.T, Vpi, nrm(rp, axis=1) + nX)])

    X = refine_points(R, best_points(R))
    J = J_of(R, X)
    ctl = _StepControl()
    for _ in range(max_iter):
        a, b = r - X, rp - X @ R.T
        K = _skew(X @ R.T)  # d(R X)/dw = -[R X]x, so d b/dw = +[R X]x
        # normal equations (Gauss-Newton Hessian and gradient of J)
        Hxx = Vi + np.einsum("ji,njk,kl->nil", R, Vpi, R)
        Hxw = -np.einsum("ji,njk,nkl->nil", R, Vpi, K)
        Hww = np.einsum("nji,njk,nkl->il", K, Vpi, K)
        gx = -np.einsum("nij,nj->ni", Vi, a) - np.einsum("ji,njk,nk->ni", R, Vpi, b)
        gw = np.einsum("nji,njk,nk->i", K, Vpi, b)
        Hxx_inv_Hxw = np.linalg.solve(Hxx, Hxw)
        Hxx_inv_gx = np.linalg.solve(Hxx, gx[..., None])[..., 0]
        S = Hww - np.einsum("nji,njk->ik", Hxw, Hxx_inv_Hxw)  # Schur complement
        rhs = gw - np.einsum("nji,nj->i", Hxw, Hxx_inv_gx)
        dw = -np.linalg.solve(S, rhs)
        dX = -(Hxx_inv_gx + np.einsum("nij,j->ni", Hxx_inv_Hxw, dw))
        C = np.linalg.inv(S)
        small, done = ctl.update(dw, S, dw)
        alpha, slack = 1.0, J_slack(R, X)
        while True:
            # The points go to their conditional optimum X*(R_new) (from the
            # joint Gauss-Newton update X + dX, refined), not just to X + dX
            # (the first version). Joint GN
            # drops the cross curvature b_a^T V'_a^-1 d2(R X_a)/dw dX_a (first
            # order in the residual b_a), so after a step X + dX misses
            # X*(R + dw) by O(residual x |dw|) and grad_X J != 0; the next joint
            # step then mostly restores X: its reduced gradient
            # g_w - H_wx H_xx^-1 g_x nearly cancels and its rotation part is
            # tiny while R is not converged. Measured (test_reliability_regressions,
            # N = 125 in +-1, noise 1e-2, covariances handed over as 10 I = 1e5 x true):
            # rotation steps alternated 9.6e-4, 2.8e-10, 1.5e-7, 4.3e-14 rad
            # (|g_w| 2.5e-6 but reduced gradient 1.2e-9 on the odd steps), and
            # the 4.3e-14 rad step (< 1e-13 sd) stopped the solve 2.5e-11 rad
            # from the optimum (a 40-digit Newton solve of the same data; FNS
            # was 2.5e-17 rad from it). With X = X*(R) every step starts at
            # grad_X J = 0, where g_w is the exact gradient of min_X J
            # (envelope theorem) and the Schur complement S its Gauss-Newton
            # Hessian: the rotation steps shrink by 1.6e-4 per step there.
            R_new = _expmap(alpha * dw) @ R
            X_new = refine_points(R_new, X + alpha * dX)
            J_new = J_of(R_new, X_new)
            if J_new <= J + slack or small or alpha < 1e-6:
                break
            alpha *= 0.5
        R, X, J = R_new, X_new, J_new
        if done:
            break
    return R, J, C, ctl.last


class _StepControl:
    """Step control of :func:`ml_points` and :func:`ml_points_pose`.

    A step's size is measured in standard deviations of the Gauss-Newton
    covariance, sqrt(step^T H step) (H the reduced Hessian; rotation and,
    for a pose, translation together). Below 1e-3 standard deviations the
    quadratic model is exact to ~1e-3 relative, so such ("small") steps are
    taken in full without asking J to decrease: J cannot resolve them once
    its decrease 1/2 step^T H step falls below the round-off of J itself,
    which is not ~eps J but ~eps |W e| |r| summed over the pairs
    (:func:`_cost_slack`; coordinates far larger than the noise make it
    large). Larger steps are halved until J does not rise beyond that
    round-off.

    Done when the small steps have stopped shrinking -- no new smallest step
    (by a factor 2) in three consecutive small steps: Gauss-Newton has
    reached the round-off floor -- or are below 1e-13 standard deviations.
    Three, not one: Gauss-Newton converges only linearly where the
    residuals are large against the curvature, and near the floor a step
    can happen not to halve (found under another BLAS kernel: pair
    covariances spanning 1e12 gave small steps 2e-6, 6e-6, 9e-8, 1e-9,
    1.4e-9, 2e-11, ... rad, and stopping at the first non-halving step left
    the reference 1.5e-7 rad from the optimum; that erratic sequence was the
    joint update of the points, fixed since in ml_points: the steps are
    now 4.8e-6, 6.7e-8, 9.4e-10, 1.4e-11 rad, then ~5e-13 at the floor).
    ``last`` is the rotation part (radians) of the last step taken: at the
    floor the steps stop shrinking, so it measures the solve's own precision.
    """

    def __init__(self):
        self.best = np.inf
        self.stalled = 0
        self.last = np.inf

    def update(self, step, H, rotation_step):
        size = float(np.sqrt(max(step @ H @ step, 0.0)))
        self.last = float(np.linalg.norm(rotation_step))
        small = size < 1e-3
        if not small:
            return False, False
        if size < 0.5 * self.best:
            self.best, self.stalled = size, 0
        else:
            self.stalled += 1
        return True, self.stalled >= 3 or size < 1e-13


def _cost_slack(terms) -> float:
    """First-order round-off bound of J = 1/2 sum_a e_a^T W_a e_a from the
    terms (e, W, magnitude): e_a carries an absolute error ~eps x the size
    of the numbers it is a difference of (``magnitude``, per pair), moving
    J by |W_a e_a| eps magnitude_a; the inverse W_a is accurate to eps
    cond(W_a) relative, moving J_a by as much. x10 for unit constants."""
    total = 0.0
    for e, W, mag in terms:
        We = np.einsum("nij,nj->ni", W, e)
        Ja = 0.5 * np.einsum("ni,ni->n", e, We)
        total += float(np.sum(np.linalg.norm(We, axis=1) * mag + np.linalg.cond(W) * np.abs(Ja)))
    return 10.0 * EPS * total


def roundoff_floor(r, rp, V, Vp, R):
    """How closely float64 determines the ML rotation of these data (radians,
    RMS): the spread of the stationary point of J under the round-off of
    evaluating its gradient.

    Any solver's stopping test evaluates the gradient of J,
    g = sum_a p_a x (s_a + U_a p_a) with p_a = Sigma_a^-1 e_a, s_a = R r_a,
    e_a = r'_a - R r_a (derived in the library's estimators.cost.gradient_left). Its
    dominant first-order round-off, by the standard model:

    - e_a carries an absolute error ~eps (|r_a| + |r'_a|) per component (it is
      a difference of two numbers of that size; the data themselves are
      only defined to that precision);
    - a backward-stable solve gives p_a exactly for Sigma_a + dSigma_a with
      |dSigma_a| ~ eps lambda_max(Sigma_a), the same as an error
      eps lambda_max(Sigma_a) |p_a| in e_a.

    So e_a has an effective error of size c_a = eps (|r_a| + |r'_a| +
    lambda_max(Sigma_a) |p_a|), which moves g by [s_a]x Sigma_a^-1 de_a and
    the stationary point by F^-1 of that (F = sum_a [s_a]x^T Sigma_a^-1 [s_a]x,
    the Gauss-Newton Hessian). Taking the de_a independent with covariance
    c_a^2 I / 3 (errors of different points are uncorrelated):

        Cov = F^-1 (sum_a c_a^2 / 3 [s_a]x Sigma_a^-2 [s_a]x^T) F^-1,

    returned as sqrt(tr Cov). It is to be compared with the KCR RMS angle
    sqrt(tr F^-1), which has the same form with the noise covariance Sigma_a
    in place of c_a^2 I / 3: the ratio is the size of the round-off relative
    to the noise, after whitening.
    """
    S = summed_covariance(V, Vp, R)
    Si = np.linalg.inv(S)
    w = np.linalg.eigvalsh(S)
    e = rp - r @ R.T
    p = np.einsum("nij,nj->ni", Si, e)
    s = r @ R.T
    K = _skew(s)
    nrm = np.linalg.norm
    c = EPS * (nrm(r, axis=1) + nrm(rp, axis=1) + w[:, -1] * nrm(p, axis=1))
    F = np.einsum("nji,njk,nkl->il", K, Si, K)
    KSi = np.einsum("nij,njk->nik", K, Si)
    G = np.einsum("n,nij,nkj->ik", c**2 / 3.0, KSi, KSi)
    Fi = np.linalg.inv(F)
    return float(np.sqrt(max(np.trace(Fi @ G @ Fi), 0.0)))


def roundoff_floor_pose(r, rp, V, Vp, R, t):
    """:func:`roundoff_floor` for a pose r' = R r + t: the RMS motion of the
    stationary point (w, t) under the first-order round-off of the gradient,
    with e_a = r'_a - R r_a - t (error c_a = eps (|r_a| + |r'_a| + |t| +
    lambda_max(Sigma_a) |p_a|), the translation adding |t| to the sizes the
    difference is made of) and de_a/d(w, t) = ([s_a]x, -I):

        Cov = F^-1 (sum_a c_a^2 / 3 D_a^T Sigma_a^-2 D_a) F^-1,  F = sum_a D_a^T Sigma_a^-1 D_a.

    The translation is a weighted mean of r'_a - R r_a, so its floor grows
    with the size of the coordinates over the noise and with the spread of
    the weights (covariance condition numbers), not with N. Returns
    (sqrt(tr Cov_ww) in radians, sqrt(tr Cov_tt) in the units of t)."""
    n = len(r)
    V, Vp = np.broadcast_to(V, (n, 3, 3)), np.broadcast_to(Vp, (n, 3, 3))
    S = summed_covariance(V, Vp, R)
    Si = np.linalg.inv(S)
    w = np.linalg.eigvalsh(S)
    s = r @ R.T
    e = rp - s - t
    p = np.einsum("nij,nj->ni", Si, e)
    nrm = np.linalg.norm
    c = EPS * (nrm(r, axis=1) + nrm(rp, axis=1) + nrm(t) + w[:, -1] * nrm(p, axis=1))
    D = np.concatenate([_skew(s), np.broadcast_to(-np.eye(3), (n, 3, 3))], axis=2)
    SiD = np.einsum("nij,njk->nik", Si, D)
    F = np.einsum("nji,njk->ik", D, SiD)
    G = np.einsum("n,nji,njk->ik", c**2 / 3.0, SiD, SiD)
    Fi = np.linalg.inv(F)
    Cov = Fi @ G @ Fi
    return float(np.sqrt(max(np.trace(Cov[:3, :3]), 0.0))), float(np.sqrt(max(np.trace(Cov[3:, 3:]), 0.0)))


def stationarity_floor(r, rp, V, Vp, R, t=None):
    """RMS round-off of the fits' stationarity measure sqrt(delta^T H delta)
    (the remaining Gauss-Newton step in standard deviations) at (R, t):
    the same first-order model as :func:`roundoff_floor` (``t`` None: a
    rotation; else a pose, de_a/d(w, t) = ([s_a]x, -I)), measured in the
    metric of F instead of radians, sqrt(tr(F^-1 G)). Where F is very
    ill-conditioned the two differ a lot: the stiff directions have tiny
    standard deviations, so their round-off is small in radians but large
    in standard deviations."""
    n = len(r)
    V, Vp = np.broadcast_to(V, (n, 3, 3)), np.broadcast_to(Vp, (n, 3, 3))
    S = summed_covariance(V, Vp, R)
    Si = np.linalg.inv(S)
    w = np.linalg.eigvalsh(S)
    s = r @ R.T
    e = rp - s if t is None else rp - s - t
    p = np.einsum("nij,nj->ni", Si, e)
    nrm = np.linalg.norm
    c = EPS * (nrm(r, axis=1) + nrm(rp, axis=1) + (0.0 if t is None else nrm(t)) + w[:, -1] * nrm(p, axis=1))
    D = _skew(s) if t is None else np.concatenate([_skew(s), np.broadcast_to(-np.eye(3), (n, 3, 3))], axis=2)
    SiD = np.einsum("nij,njk->nik", Si, D)
    F = np.einsum("nji,njk->ik", D, SiD)
    G = np.einsum("n,nji,njk->ik", c**2 / 3.0, SiD, SiD)
    return float(np.sqrt(max(np.trace(np.linalg.solve(F, G)), 0.0)))


def ml_eliminated(r, rp, V, Vp, R0):
    """A second independent minimizer of the eliminated cost J(R) (eq. 7/18):
    MINPACK Levenberg-Marquardt over a rotation vector w (R = Exp(w) R0) on
    the whitened residuals f_a = L_a^-1 e_a, Sigma_a = L_a L_a^T (so that
    |f|^2 / 2 = J exactly), Jacobian by 3-point differences. Being driven by
    decreases of J, it stops where J no longer resolves the steps:
    ~sqrt(eps J) times the KCR RMS angle (1e-7 of it at J ~ 100), unlike
    :func:`ml_points` which reaches the gradient round-off floor.
    Returns (R, J)."""
    R0 = np.asarray(R0, float)

    def res(w):
        R = _expmap(w) @ R0
        L = np.linalg.cholesky(summed_covariance(V, Vp, R))
        e = rp - r @ R.T
        return np.linalg.solve(L, e[..., None])[..., 0].ravel()

    sol = least_squares(res, np.zeros(3), jac="3-point", method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return _expmap(sol.x) @ R0, 0.5 * float(sol.fun @ sol.fun)


def fisher_independent(r, rp, V, Vp, R) -> np.ndarray:
    """Gauss-Newton information of the left rotation increment,
    sum_a [s_a]x^T Sigma_a^-1 [s_a]x with s_a = R r_a (plain numpy). Its largest
    eigenvalue is what the cost comparisons need (well conditioned, unlike
    the smallest eigenvalue of an inverse)."""
    Si = np.linalg.inv(summed_covariance(V, Vp, R))
    K = _skew(r @ R.T)
    return np.einsum("nji,njk,nkl->il", K, Si, K)


def cost_roundoff(r, rp, V, Vp, R) -> float:
    """First-order round-off bound of evaluating J at R (same model as
    :func:`roundoff_floor`, summed linearly as a bound): per pair,
    |p_a| eps (|r_a| + |r'_a|) from e_a, and eps cond(Sigma_a) J_a from the
    backward error of the solve."""
    S = summed_covariance(V, Vp, R)
    e = rp - r @ R.T
    p = np.linalg.solve(S, e[..., None])[..., 0]
    Ja = 0.5 * np.einsum("ni,ni->n", e, p)
    nrm = np.linalg.norm
    return EPS * float(np.sum(nrm(p, axis=1) * (nrm(r, axis=1) + nrm(rp, axis=1)) + np.linalg.cond(S) * Ja))


_LEVI = np.zeros((3, 3, 3))
for _i, _j, _k in [(0, 1, 2), (1, 2, 0), (2, 0, 1)]:
    _LEVI[_i, _j, _k], _LEVI[_i, _k, _j] = 1.0, -1.0


def renormalization_fixed_point(r, rp, V, Vp, R, R0):
    """Independent check that R is a fixed point of Ohta-Kanatani
    renormalization computed in the frame of the anchor R0 (the library
    anchors at the SVD estimate; s_a = R0 r_a, V0[s_a] = R0 V0[r_a] R0^T).

    Everything is rebuilt from the definitions, not from the library's
    formulas: with q the quaternion of R R0^T (q0 >= 0) and the noise
    a = dr' (covariance V0'), b = ds (covariance V0[s]),

    - X_a = (d_a, [c_a]x), d = r' - s, c = r' + s (eq. 16); the noise of
      X_a q is (q0 I - [q_l]x) a - (q0 I + [q_l]x) b, so
      V_a(q) = A V0' A^T + B V0[s] B^T, A = q0 I - [q_l]x, B = q0 I + [q_l]x
      (the covariance that eq. 14 writes out), and W_a = V_a^-1;
    - M = sum X_a^T W_a X_a (eq. 19);
    - N = sum E[dX_a^T W_a dX_a] (the noise expectation that eq. 55 writes
      out), by einsum with the Levi-Civita symbol.

    At a fixed point q is the eigenvector of M - c N for the eigenvalue 0,
    with c = q^T M q / q^T N q. So one more renormalization step (eq. 56-57)
    from q returns the eigenvector u of M - c N for the eigenvalue nearest 0
    (and leaves c unchanged); at a fixed point u = q. Returns
    (2 |u - q|, the rotation that step would make in radians; its round-off
    floor; max cond V_a). The floor: W_a, hence M - c N, carry a relative
    error ~eps cond(V_a) (backward-stable inverse), which turns the null
    vector by up to eps cond |lambda|_max / |lambda|_2 (first-order eigenvector
    perturbation; |lambda|_2 is the gap to the null eigenvalue)."""
    R0 = np.asarray(R0, float)
    n = len(r)
    V = np.broadcast_to(V, (n, 3, 3))
    Vp = np.broadcast_to(Vp, (n, 3, 3))
    s = r @ R0.T
    Vs = np.einsum("ij,njk,lk->nil", R0, V, R0)
    d, c = rp - s, rp + s
    x, y, z, w = Rotation.from_matrix(np.asarray(R) @ R0.T).as_quat()
    q = np.array([w, x, y, z]) * (1.0 if w >= 0 else -1.0)
    K = _skew(q[None, 1:])[0]
    A, B = q[0] * np.eye(3) - K, q[0] * np.eye(3) + K
    Va = A @ Vp @ A.T + B @ Vs @ B.T
    W = np.linalg.inv(Va)
    X = np.concatenate([d[:, :, None], _skew(c)], axis=2)  # (N, 3, 4)
    M = np.einsum("nji,njk,nkl->il", X, W, X)
    Vplus, Vminus = Vp + Vs, Vp - Vs
    N = np.empty((4, 4))
    N[0, 0] = np.einsum("nij,nji->", W, Vplus)
    # E[dd^T W [dc]x]_l = W_jk eps_kml E[dd_j dc_m], E[dd dc^T] = V0' - V0[s]
    N[0, 1:] = N[1:, 0] = np.einsum("njk,kml,njm->l", W, _LEVI, Vminus)
    # [c]x_{jl} = eps_jml c_m, so E[[c]x^T W [c]x]_lp = eps_jml eps_kop W_jk E[c_m c_o]
    N[1:, 1:] = np.einsum("jml,njk,kop,nmo->lp", _LEVI, W, _LEVI, Vplus)
    c_star = (q @ M @ q) / (q @ N @ q)
    lam, U = np.linalg.eigh(M - c_star * N)
    k = int(np.argmin(np.abs(lam)))
    u = U[:, k] * np.sign(U[:, k] @ q)
    lam_abs = np.sort(np.abs(lam))
    cond = float(np.linalg.cond(Va).max())
    floor = 2.0 * EPS * cond * lam_abs[-1] / lam_abs[1]
    return 2.0 * float(np.linalg.norm(u - q)), floor, cond


def ml_points_pose(r, rp, V, Vp, R0, t0, *, max_iter=60):
    """Independent ML solve of the pose problem r'_a = R X_a + t (eq. 7 with a
    translation): Gauss-Newton over (w, t) (R <- Exp(w) R, t <- t + dt) and
    every true point X_a, the points eliminated by the Schur complement and
    after each step set to their conditional optimum X*(R, t) (as in
    :func:`ml_points`), with the analytic Jacobian; step control as
    :func:`ml_points` (the step size
    in standard deviations includes the translation). A side whose
    covariances are all zero is exact (X_a = r_a, or X_a = R^T (r'_a - t)).
    Returns (R, t, J, C, last), C the 6x6 Gauss-Newton covariance of (w, t)."""
    r, rp = np.asarray(r, float), np.asarray(rp, float)
    n = len(r)
    V = np.broadcast_to(V, (n, 3, 3))
    Vp = np.broadcast_to(Vp, (n, 3, 3))
    exact_r, exact_rp = not np.any(V), not np.any(Vp)
    R, t = np.asarray(R0, float), np.asarray(t0, float)
    I3 = np.broadcast_to(np.eye(3), (n, 3, 3))
    ctl = _StepControl()
    nrm = np.linalg.norm
    if exact_r or exact_rp:
        Wi = np.linalg.inv(Vp if exact_r else V)

        def resid(R, t):
            return rp - r @ R.T - t if exact_r else r - (rp - t) @ R

        def J_of(R, t):
            e = resid(R, t)
            return 0.5 * float(np.einsum("ni,nij,nj->", e, Wi, e))

        def J_slack(R, t):
            return _cost_slack([(resid(R, t), Wi, nrm(r, axis=1) + nrm(rp, axis=1) + nrm(t))])

        J = J_of(R, t)
        for _ in range(max_iter):
            e = resid(R, t)
            if exact_r:  # e = r' - R r - t: de/dw = [R r]x, de/dt = -I
                D = np.concatenate([_skew(r @ R.T), -I3], axis=2)
            else:  # e = r - R^T (r' - t): de/dw = -R^T [r' - t]x, de/dt = R^T
                D = np.concatenate([-np.einsum("ji,njk->nik", R, _skew(rp - t)),
                                    np.broadcast_to(R.T, (n, 3, 3))], axis=2)
            H = np.einsum("nji,njk,nkl->il", D, Wi, D)
            g = np.einsum("nji,njk,nk->i", D, Wi, e)
            step = -np.linalg.solve(H, g)
            C = np.linalg.inv(H)
            small, done = ctl.update(step, H, step[:3])
            alpha, slack = 1.0, J_slack(R, t)
            while True:
                R_new, t_new = _expmap(alpha * step[:3]) @ R, t + alpha * step[3:]
                J_new = J_of(R_new, t_new)
                if J_new <= J + slack or small or alpha < 1e-6:
                    break
                alpha *= 0.5
            R, t, J = R_new, t_new, J_new
            if done:
                break
        return R, t, J, C, ctl.last

    Vi, Vpi = np.linalg.inv(V), np.linalg.inv(Vp)

    def best_points(R, t):
        A = Vi + np.einsum("ji,njk,kl->nil", R, Vpi, R)
        b = np.einsum("nij,nj->ni", Vi, r) + np.einsum("ji,njk,nk->ni", R, Vpi, rp - t)
        return np.linalg.solve(A, b[..., None])[..., 0]

    def refine_points(R, t, X):
        # X*(R, t) from a nearby X by one exact Newton correction (as in ml_points)
        a, b = r - X, rp - X @ R.T - t
        Hxx = Vi + np.einsum("ji,njk,kl->nil", R, Vpi, R)
        gx = -np.einsum("nij,nj->ni", Vi, a) - np.einsum("ji,njk,nk->ni", R, Vpi, b)
        return X - np.linalg.solve(Hxx, gx[..., None])[..., 0]

    def J_of(R, t, X):
        a, b = r - X, rp - X @ R.T - t
        return 0.5 * float(np.einsum("ni,nij,nj->", a, Vi, a) + np.einsum("ni,nij,nj->", b, Vpi, b))

    def J_slack(R, t, X):
        nX = nrm(X, axis=1)
        return _cost_slack([(r - X, Vi, nrm(r, axis=1) + nX), (rp - X @ R.T - t, Vpi, nrm(rp, axis=1) + nX + nrm(t))])

    X = refine_points(R, t, best_points(R, t))
    J = J_of(R, t, X)
    for _ in range(max_iter):
        a, b = r - X, rp - X @ R.T - t
        # db/dtheta for theta = (w, t): [[R X]x, -I]; db/dX = -R
        Dth = np.concatenate([_skew(X @ R.T), -I3], axis=2)  # (n, 3, 6)
        Hxx = Vi + np.einsum("ji,njk,kl->nil", R, Vpi, R)
        Hxt = -np.einsum("ji,njk,nkl->nil", R, Vpi, Dth)  # (n, 3, 6)
        Htt = np.einsum("nji,njk,nkl->il", Dth, Vpi, Dth)
        gx = -np.einsum("nij,nj->ni", Vi, a) - np.einsum("ji,njk,nk->ni", R, Vpi, b)
        gt = np.einsum("nji,njk,nk->i", Dth, Vpi, b)
        Hxx_inv_Hxt = np.linalg.solve(Hxx, Hxt)
        Hxx_inv_gx = np.linalg.solve(Hxx, gx[..., None])[..., 0]
        S = Htt - np.einsum("nji,njk->ik", Hxt, Hxx_inv_Hxt)
        rhs = gt - np.einsum("nji,nj->i", Hxt, Hxx_inv_gx)
        step = -np.linalg.solve(S, rhs)
        dX = -(Hxx_inv_gx + np.einsum("nij,j->ni", Hxx_inv_Hxt, step))
        C = np.linalg.inv(S)
        small, done = ctl.update(step, S, step[:3])
        alpha, slack = 1.0, J_slack(R, t, X)
        while True:
            # points at their conditional optimum, as in ml_points (see there)
            R_new, t_new = _expmap(alpha * step[:3]) @ R, t + alpha * step[3:]
            X_new = refine_points(R_new, t_new, X + alpha * dX)
            J_new = J_of(R_new, t_new, X_new)
            if J_new <= J + slack or small or alpha < 1e-6:
                break
            alpha *= 0.5
        R, t, X, J = R_new, t_new, X_new, J_new
        if done:
            break
    return R, t, J, C, ctl.last
