"""Standard scenes for comparing rotation estimators against the KCR bound.

Each scene draws Monte Carlo trials of the rotation problem r' = R r with
per-point covariances on both sides, vectorized over trials and points, with
all randomness from an ``rng: numpy.random.Generator``, and gives with them the
true points, the true rotation and the KCR bound of each trial (eq. 50).

======================  =====================================================
name                    what
======================  =====================================================
``paper``               the paper's section 7: a curved 11 x 11 grid seen by a
                        stereo rig converging at 10 degrees; sigma in pixels
``wide-baseline``       the same grid seen by a rig converging at 40 degrees
                        (baseline 13.7 instead of 3.5): depth error ~3x the
                        lateral one instead of ~12x; sigma in pixels
``lidar-precise-range`` a range sensor 25 m from an object rotating about
                        its centre; range noise 0.1x the lateral (angular)
                        noise; sigma = angular noise in mrad
``lidar-noisy-range``   the same with range noise 10x the lateral noise
``anisotropic``         the anisotropic-registration protocol: N = 50 points
                        in a 100-unit cube, a random rotation, and on each
                        side one covariance with eigenvalues 0.5, 0.5, 2.0
                        in a random orientation, new in every trial;
                        sigma scales the covariance (sigma = 1: as stated)
``anisotropic-per-point`` the same with a random orientation per point
``isotropic``           the cube with covariance sigma^2 I on both sides:
                        the isotropic SVD is the ML estimator there
======================  =====================================================

:func:`get_scene` makes a scene by name (with keyword overrides of its
parameters), :func:`source_for` the scene of an ExperimentConfig; a scene has
``draw(sigma, n, rng)`` -> :class:`SceneDraw`, ``describe()`` (its parameters,
JSON-serializable), ``small_sigma`` (where the first-order theory holds, so
that ML attains the bound within Monte Carlo error) and ``sigma_unit``; the
fixed-geometry ones (``fixed_geometry``: all but the cube scenes) ``truth()``.
E_KCR^2 = tr M̄^- (eq. 50) is computed per trial as tr(F^-1) / 4 with
F = sum_a [R r̄_a]x^T W̄_a [R r̄_a]x, W̄_a = (V0'_a + R V0_a R^T)^-1 (eq. 17),
the information of the rotation at the true values (see kcr_bound's notes).

References
----------
H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D rotation from
space data with inhomogeneous noise distributions", section 7.
S. D. Billings, E. M. Boctor, R. H. Taylor, "Iterative most-likely point
registration (IMLP)", PLoS ONE 10(3), 2015: the "random-global" and
"random-per-point" orientations of anisotropic noise covariances.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

__all__ = ["SCENES", "SceneDraw", "StereoScene", "RangeScene", "CubeScene", "get_scene", "source_for", "kcr_squared"]


# ----------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class SceneDraw:
    """``n`` trials of a scene at one noise level (read-only arrays).

    Attributes
    ----------
    r, r_prime : ndarray, shape (n, N, 3)
        The noisy points handed to an estimator.
    cov, cov_prime : ndarray, shape (n, N, 3, 3)
        Their covariances (absolute, at this sigma), as handed to an estimator.
    points, points_prime : ndarray, shape (n, N, 3)
        The true points r̄ and r̄' = R r̄ of each trial.
    R : ndarray, shape (n, 3, 3)
        The true rotation of each trial.
    kcr_sq : ndarray, shape (n,)
        tr M̄^- of each trial at this sigma, the KCR bound on E[|Δq|^2]
        (eq. 48-50); the bound on the RMS error E over the trials is
        ``sqrt(kcr_sq.mean())``.
    """

    r: np.ndarray
    r_prime: np.ndarray
    cov: np.ndarray
    cov_prime: np.ndarray
    points: np.ndarray
    points_prime: np.ndarray
    R: np.ndarray
    kcr_sq: np.ndarray

    def __post_init__(self):
        for name in ("r", "r_prime", "cov", "cov_prime", "points", "points_prime", "R", "kcr_sq"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.flags.writeable and a.flags.owndata:
                a.setflags(write=False)
            object.__setattr__(self, name, a)

    trials = property(lambda self: self.r.shape[0], doc="n, the number of trials")
    n_points = property(lambda self: self.r.shape[1], doc="N, the number of point pairs")

    @property
    def kcr(self) -> float:
        """E_KCR over these trials: sqrt(mean tr M̄^-)."""
        return float(np.sqrt(self.kcr_sq.mean()))


# ----------------------------------------------------------------- helpers
def kcr_squared(points, R, V0, V0_prime) -> np.ndarray:
    """tr M̄^- (eq. 50) per trial, at the true values, vectorized.

    Parameters
    ----------
    points : ndarray, shape (..., N, 3)
        True points r̄ (before the rotation).
    R : ndarray, shape (..., 3, 3)
        True rotations.
    V0, V0_prime : ndarray, shape (..., N, 3, 3)
        Covariances of r and r' (absolute: the result scales with them).

    Returns
    -------
    ndarray, shape (...)
        tr M̄^- = tr(F^-1) / 4 with F = sum_a [R r̄_a]x^T W̄_a [R r̄_a]x
        (the information of the left rotation increment; kcr_bound's notes).
        ``gtsam_rotfit.kcr_bound(...).rms ** 2`` of each trial.
    """
    s = np.einsum("...ij,...aj->...ai", R, points)                          # R r̄_a
    U = np.einsum("...ij,...ajk,...lk->...ail", R, V0, R)                  # R V0_a R^T
    W = np.linalg.inv(V0_prime + U)                                         # W̄_a, eq. (17)
    S = np.zeros(s.shape + (3,))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -s[..., 2], s[..., 1], -s[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = s[..., 2], -s[..., 1], s[..., 0]
    F = np.einsum("...aji,...ajk,...akl->...il", S, W, S)                   # sum [s]x^T W [s]x
    return np.trace(np.linalg.inv(F), axis1=-2, axis2=-1) / 4.0            # tr M̄^- = tr F^-1 / 4


def _random_rotations(rng: np.random.Generator, shape) -> np.ndarray:
    """Uniformly distributed rotation matrices, shape ``shape + (3, 3)``
    (normalized Gaussian quaternions are uniform on S^3)."""
    q = rng.standard_normal(tuple(shape) + (4,))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],  # eq. (6)
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def _gaussian(rng, V, n) -> np.ndarray:
    """Zero-mean Gaussian errors, shape (n, N, 3), with covariances V of
    shape (N, 3, 3) (the same in every trial) or (n, N, 3, 3)."""
    L = np.linalg.cholesky(V)
    z = rng.standard_normal((n,) + V.shape[-3:-1])
    return np.einsum("...aij,...aj->...ai", L, z)


def _check_draw(sigma, n, rng):
    if not (isinstance(sigma, (int, float, np.floating, np.integer)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"Expected a positive finite `sigma`, got {sigma!r}")
    if int(n) != n or n < 1:
        raise ValueError(f"Expected `n` to be a positive integer, got {n!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"Expected `rng` to be a numpy.random.Generator, got {type(rng).__name__}")
    return float(sigma), int(n), rng


# ----------------------------------------------------------------- fixed geometry
class _FixedGeometry:
    """Scenes with one geometry (points, R, V0) and only the noise random:
    cov = sigma^2 V0 at the true points, errors exactly Gaussian."""

    fixed_geometry = True

    def truth(self):
        from .source import Truth

        P, Pp, R, V0, V0p, axes, axes_p = self._geometry
        return Truth(P, Pp, R, V0, V0p, axes, axes_p)

    @cached_property
    def _kcr1_sq(self) -> float:
        P, _, R, V0, V0p, _, _ = self._geometry
        return float(kcr_squared(P, R, V0, V0p))

    def _broadcast(self, n, sigma, r, rp, cov, covp) -> SceneDraw:
        P, Pp, R, *_ = self._geometry
        N = P.shape[0]
        return SceneDraw(
            r, rp, cov, covp,
            np.broadcast_to(P, (n, N, 3)), np.broadcast_to(Pp, (n, N, 3)), np.broadcast_to(R, (n, 3, 3)),
            np.full(n, sigma**2 * self._kcr1_sq),  # eq. (50): tr M̄^- scales with sigma^2
        )

    def draw(self, sigma: float, n: int, rng: np.random.Generator) -> SceneDraw:
        """``n`` trials at noise ``sigma``: Gaussian errors of covariance sigma^2 V0."""
        sigma, n, rng = _check_draw(sigma, n, rng)
        P, Pp, _, V0, V0p, _, _ = self._geometry
        r = P + sigma * _gaussian(rng, V0, n)
        rp = Pp + sigma * _gaussian(rng, V0p, n)
        N = P.shape[0]
        cov = np.broadcast_to(sigma**2 * V0, (n, N, 3, 3))
        covp = np.broadcast_to(sigma**2 * V0p, (n, N, 3, 3))
        return self._broadcast(n, sigma, r, rp, cov, covp)


@dataclass(frozen=True, eq=False)
class StereoScene(_FixedGeometry):
    """The paper's stereo data (:class:`gtsam_rotfit.experiment.StereoSource`).

    A curved grid at the origin, rotated by ``angle_deg`` about ``axis``, seen
    before and after by a stereo rig; pixel noise sigma (px) on every image
    coordinate; each match optimally corrected and triangulated, with its
    predicted covariance sigma^2 V0[r̂] (eq. 47) at the triangulated point.
    So the covariances handed to an estimator are computed from the data, as
    in practice, not the true ones; the bound uses V0 at the true points.

    Parameters
    ----------
    name : str
    axis : tuple of float, shape (3,)
        Rotation axis through the origin (normalized; default (1, 2, 2)).
    angle_deg : float
        Rotation angle, degrees (default 10, the paper's).
    paper_scene : dict
        Keyword arguments of :func:`gtsam_rotfit.stereo.paper_scene` (e.g.
        ``convergence_deg``, ``distance``, ``grid_points``).
    small_sigma : float
        Pixel noise at which the first-order theory holds (default 0.25 px,
        the paper's smallest level).
    """

    name: str = "paper"
    axis: tuple = (1.0, 2.0, 2.0)
    angle_deg: float = 10.0
    paper_scene: dict = field(default_factory=dict)
    small_sigma: float = 0.25
    sigma_unit = "px"

    @cached_property
    def source(self):
        from .source import StereoSource

        return StereoSource(tuple(self.axis), float(self.angle_deg), dict(self.paper_scene))

    @cached_property
    def _geometry(self):
        t = self.source.truth()
        return t.points, t.points_prime, t.R, t.V0, t.V0_prime, t.axes, t.axes_prime

    def truth(self):
        return self.source.truth()

    def draw(self, sigma: float, n: int, rng: np.random.Generator) -> SceneDraw:
        """``n`` trials at pixel noise ``sigma`` (triangulated points and their predicted covariances)."""
        sigma, n, rng = _check_draw(sigma, n, rng)
        d = self.source.draw(sigma, n, rng)
        return self._broadcast(n, sigma, d.r, d.r_prime, d.cov, d.cov_prime)

    def describe(self) -> dict:
        out = dict(self.source.describe())
        out.update({"scene": self.name, "sigma_unit": self.sigma_unit, "axis": list(self.axis),
                    "angle_deg": self.angle_deg, "paper_scene": dict(self.paper_scene)})
        return out


@dataclass(frozen=True, eq=False)
class RangeScene(_FixedGeometry):
    """A range sensor (LiDAR-like) looking at an object that rotates about its centre.

    ``n_points`` points uniform in a box of half-extents ``extent`` (m) centred
    at the origin (drawn once from ``geometry_seed``: a fixed standard scene),
    rotated by ``angle_deg`` about ``axis`` through the origin, and scanned
    before and after by one sensor at ``sensor`` (m). Each point is measured
    in range and two angles with independent Gaussian errors: angular
    standard deviation sigma mrad, range standard deviation ``range_ratio``
    times sigma mrad x the mean range, so, with u the unit ray from the sensor
    and rho the range,

        V0 = s_r^2 u u^T + (rho * 1e-3)^2 (I - u u^T),  s_r = range_ratio * 1e-3 * mean(rho)

    at sigma = 1 (cov = sigma^2 V0, at the true points). ``range_ratio`` << 1:
    precise range, flat error discs across the rays (a survey scanner);
    >> 1: needles along the rays (time of flight at short range).

    Parameters
    ----------
    name : str
    range_ratio : float
        Range standard deviation over the lateral one at the mean range.
    n_points : int
        N (default 60).
    extent : tuple of float, shape (3,)
        Half-extents of the object's box, m (default 10, 10, 4).
    sensor : tuple of float, shape (3,)
        Sensor position, m (default (0, 2, -25): ranges ~13-37 m).
    axis, angle_deg : rotation axis through the origin and angle in degrees
        (default (1, 2, 2), 10).
    geometry_seed : int
        Seed of the points (default 0).
    small_sigma : float
        Angular noise, mrad, at which the first-order theory holds (default 1).
    """

    name: str = "lidar"
    range_ratio: float = 0.1
    n_points: int = 60
    extent: tuple = (10.0, 10.0, 4.0)
    sensor: tuple = (0.0, 2.0, -25.0)
    axis: tuple = (1.0, 2.0, 2.0)
    angle_deg: float = 10.0
    geometry_seed: int = 0
    small_sigma: float = 1.0
    sigma_unit = "mrad"

    def __post_init__(self):
        if not (math.isfinite(self.range_ratio) and self.range_ratio > 0):
            raise ValueError(f"Expected a positive `range_ratio`, got {self.range_ratio!r}")
        if int(self.n_points) != self.n_points or self.n_points < 3:
            raise ValueError(f"Expected `n_points` to be an integer >= 3, got {self.n_points!r}")
        ext = np.asarray(self.extent, dtype=float)
        if ext.shape != (3,) or not (ext > 0).all():
            raise ValueError(f"Expected `extent` to be 3 positive half-extents, got {self.extent!r}")
        c = np.asarray(self.sensor, dtype=float)
        if c.shape != (3,) or not (np.abs(c) > ext).any():
            raise ValueError(f"Expected `sensor` to be a 3-vector outside the object's box, got {self.sensor!r}")

    @staticmethod
    def _covariances(P, c, s_r):
        d = P - c
        rho = np.linalg.norm(d, axis=1)
        u = d / rho[:, None]
        uu = np.einsum("ai,aj->aij", u, u)
        lat = (1e-3 * rho) ** 2  # 1 mrad across the ray
        return s_r**2 * uu + lat[:, None, None] * (np.eye(3) - uu)

    @cached_property
    def _geometry(self):
        from .config import true_rotation

        rng = np.random.default_rng(self.geometry_seed)
        P = rng.uniform(-1.0, 1.0, (int(self.n_points), 3)) * np.asarray(self.extent, dtype=float)
        R = true_rotation(self.axis, self.angle_deg)
        Pp = P @ R.T
        c = np.asarray(self.sensor, dtype=float)
        s_r = self.range_ratio * 1e-3 * np.linalg.norm(P - c, axis=1).mean()
        V0, V0p = self._covariances(P, c, s_r), self._covariances(Pp, c, s_r)
        return P, Pp, R, V0, V0p, None, None

    def describe(self) -> dict:
        P = self._geometry[0]
        rho = np.linalg.norm(P - np.asarray(self.sensor), axis=1)
        return {"kind": "range", "scene": self.name, "sigma_unit": self.sigma_unit,
                "range_ratio": self.range_ratio, "n_points": int(self.n_points), "extent": list(self.extent),
                "sensor": list(self.sensor), "axis": list(self.axis), "angle_deg": self.angle_deg,
                "geometry_seed": self.geometry_seed, "range_min": float(rho.min()), "range_max": float(rho.max())}


# ----------------------------------------------------------------- random geometry
@dataclass(frozen=True, eq=False)
class CubeScene:
    """Points in a cube, a random rotation and random covariances in every trial.

    Per trial: ``n_points`` points uniform in the cube [-side/2, side/2]^3, a
    uniformly random rotation R, and covariances sigma^2 Q diag(eigenvalues) Q^T
    with Q uniformly random, drawn independently for r and r' -- one Q per side
    (``orientation="global"``) or one per point and side (``"per-point"``). The
    errors are exactly Gaussian with those covariances, which are handed to the
    estimator as they are. The bound is computed per trial; E_KCR over the
    trials is sqrt(mean tr M̄^-).

    Parameters
    ----------
    name : str
    n_points : int
        N (default 50).
    side : float
        Edge of the cube, units (default 100).
    eigenvalues : tuple of float, shape (3,)
        Variances along the principal axes at sigma = 1, units^2 (default
        0.5, 0.5, 2.0; (1, 1, 1) gives the isotropic scene).
    orientation : {"global", "per-point"}
        One random orientation per side and trial, or per point, side and trial.
    small_sigma : float
        Default 1 (the published noise: 1.4 units on a 100-unit cube is far
        inside the first-order regime).
    """

    name: str = "anisotropic"
    n_points: int = 50
    side: float = 100.0
    eigenvalues: tuple = (0.5, 0.5, 2.0)
    orientation: str = "global"
    small_sigma: float = 1.0
    sigma_unit = "units"
    fixed_geometry = False

    def __post_init__(self):
        if int(self.n_points) != self.n_points or self.n_points < 3:
            raise ValueError(f"Expected `n_points` to be an integer >= 3, got {self.n_points!r}")
        if not (math.isfinite(self.side) and self.side > 0):
            raise ValueError(f"Expected a positive `side`, got {self.side!r}")
        ev = np.asarray(self.eigenvalues, dtype=float)
        if ev.shape != (3,) or not (np.isfinite(ev).all() and (ev > 0).all()):
            raise ValueError(f"Expected 3 positive `eigenvalues`, got {self.eigenvalues!r}")
        if self.orientation not in ("global", "per-point"):
            raise ValueError(f"Expected `orientation` 'global' or 'per-point', got {self.orientation!r}")

    def truth(self):
        raise ValueError(f"Expected a scene with one fixed geometry, got {self.name!r}, which draws one per trial")

    def draw(self, sigma: float, n: int, rng: np.random.Generator) -> SceneDraw:
        """``n`` trials at noise ``sigma``, each with its own points, rotation and covariances."""
        sigma, n, rng = _check_draw(sigma, n, rng)
        N = int(self.n_points)
        P = rng.uniform(-0.5, 0.5, (n, N, 3)) * self.side
        R = _random_rotations(rng, (n,))
        Pp = np.einsum("tij,taj->tai", R, P)
        per = (n, 2, N) if self.orientation == "per-point" else (n, 2, 1)
        Q = _random_rotations(rng, per)                                     # (n, 2, N or 1, 3, 3)
        V0 = np.einsum("...ij,j,...kj->...ik", Q, np.asarray(self.eigenvalues, dtype=float), Q)
        V0 = np.broadcast_to(V0, (n, 2, N, 3, 3))
        cov, covp = sigma**2 * V0[:, 0], sigma**2 * V0[:, 1]
        r = P + _gaussian(rng, cov, n)
        rp = Pp + _gaussian(rng, covp, n)
        return SceneDraw(r, rp, cov, covp, P, Pp, R, kcr_squared(P, R, cov, covp))

    def describe(self) -> dict:
        return {"kind": "cube", "scene": self.name, "sigma_unit": self.sigma_unit, "n_points": int(self.n_points),
                "side": self.side, "eigenvalues": list(self.eigenvalues), "orientation": self.orientation}


# ----------------------------------------------------------------- registry
_FACTORIES = {
    "paper": lambda **kw: StereoScene(name="paper", **kw),
    "wide-baseline": lambda paper_scene=None, **kw: StereoScene(
        name="wide-baseline", paper_scene={"convergence_deg": 40.0, **(paper_scene or {})}, **kw),
    "lidar-precise-range": lambda **kw: RangeScene(name="lidar-precise-range", **{"range_ratio": 0.1, **kw}),
    "lidar-noisy-range": lambda **kw: RangeScene(name="lidar-noisy-range", **{"range_ratio": 10.0, **kw}),
    "anisotropic": lambda **kw: CubeScene(name="anisotropic", **kw),
    "anisotropic-per-point": lambda **kw: CubeScene(name="anisotropic-per-point", **{"orientation": "per-point", **kw}),
    "isotropic": lambda **kw: CubeScene(name="isotropic", **{"eigenvalues": (1.0, 1.0, 1.0), **kw}),
}
#: Names of the standard scenes, for :func:`get_scene`.
SCENES = tuple(_FACTORIES)


def get_scene(scene="paper", **params):
    """A standard scene by name, with its parameters overridden by ``params``.

    Parameters
    ----------
    scene : str or scene object
        A name from :data:`SCENES`, or a scene (returned as it is; then no
        ``params``).
    **params
        Keyword arguments of the scene's class (:class:`StereoScene`,
        :class:`RangeScene`, :class:`CubeScene`).

    Raises
    ------
    ValueError
        For an unknown name or parameter.
    """
    if not isinstance(scene, str):
        if params:
            raise ValueError(f"Expected parameters only with a scene name, got a {type(scene).__name__} and {sorted(params)}")
        if not callable(getattr(scene, "draw", None)):
            raise ValueError(f"Expected a scene name from {', '.join(SCENES)} or a scene object, got {type(scene).__name__}")
        return scene
    try:
        factory = _FACTORIES[scene]
    except KeyError:
        raise ValueError(f"Expected a scene from {', '.join(SCENES)}, got {scene!r}") from None
    if "name" in params:
        raise ValueError("Expected scene parameters without `name`, got `name`")
    try:
        return factory(**params)
    except TypeError as exc:
        raise ValueError(f"Expected parameters of the {scene!r} scene, got {sorted(params)} ({exc})") from None


def source_for(config):
    """The data source of an :class:`~gtsam_rotfit.experiment.ExperimentConfig`:
    its ``scene_name`` with ``config.scene`` as the scene's parameters (for
    the stereo scenes, those of ``paper_scene``) and, for the fixed-geometry
    scenes, its ``axis`` and ``angle_deg``. The paper's scene is the
    :class:`StereoSource` of the config, as before there were other scenes."""
    from .source import StereoSource

    name = config.scene_name
    if name == "paper":
        return StereoSource.from_config(config)
    if name == "wide-baseline":
        return get_scene(name, axis=config.axis, angle_deg=config.angle_deg, paper_scene=dict(config.scene)).source
    params = dict(config.scene)
    if name.startswith("lidar"):
        params = {"axis": config.axis, "angle_deg": config.angle_deg, **params}
    return get_scene(name, **params)
