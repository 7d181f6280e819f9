"""Settings of the Monte Carlo experiment: :class:`ExperimentConfig`, the
estimators it runs (:data:`METHODS`, the optional :data:`PEERS`) and the
default noise levels."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["ExperimentConfig", "METHODS", "PEERS", "SCENE_NAMES", "METHOD_LABELS", "default_sigmas", "estimator",
           "true_rotation"]

#: Estimators run by the experiment by default, by name (the keys of the results).
METHODS = ("svd", "renormalization", "fns", "gtsam-lm")
#: Peers that can be added by name (:mod:`gtsam_rotfit.experiment.peers`; open3d-gicp needs open3d).
PEERS = ("scipy-align", "fixed-weight", "open3d-gicp")
#: Standard scenes by name (:mod:`gtsam_rotfit.experiment.scenes`); kept literal so that the
#: config does not import the scenes.
SCENE_NAMES = ("paper", "wide-baseline", "lidar-precise-range", "lidar-noisy-range", "anisotropic",
               "anisotropic-per-point", "isotropic")
#: Legend labels, in the paper's words.
METHOD_LABELS = {
    "svd": "isotropic SVD (A.1)",
    "renormalization": "renormalization (A.2)",
    "fns": "FNS (ML)",
    "gtsam-lm": "GTSAM factor (LM)",
    "scipy-align": "scipy align_vectors",
    "fixed-weight": "fixed weights (at SVD)",
    "open3d-gicp": "Open3D GICP",
}


def estimator(name: str):
    """The function of the estimator called ``name`` (one of :data:`METHODS`),
    for r, r_prime, cov, cov_prime."""
    # imported here: the GTSAM side (gtsam, scipy) loads only when it runs
    if name == "svd":
        from ..estimators.svd import svd_rotation

        return svd_rotation
    if name == "renormalization":
        from ..estimators.renormalization import renormalization

        return renormalization
    if name == "fns":
        from ..estimators.fns import fns

        return fns
    if name == "gtsam-lm":
        from ..factors.fit import fit_rotation

        return fit_rotation
    raise ValueError(f"Expected a method from {', '.join(METHODS)}, got {name!r}")


def true_rotation(axis, angle_deg) -> np.ndarray:
    """Rotation by ``angle_deg`` about ``axis`` (normalized here), via the
    quaternion of eq. (3)-(5)."""
    from ..core.rotation import quat_to_matrix

    half = 0.5 * math.radians(angle_deg)
    l = np.asarray(axis, dtype=float)
    l = l / np.linalg.norm(l)
    return quat_to_matrix(np.concatenate([[math.cos(half)], math.sin(half) * l]))


def default_sigmas() -> tuple[float, ...]:
    """0.25, 0.5, ..., 2.0 pixels (the range of the paper's figure 4)."""
    return tuple(0.25 * k for k in range(1, 9))



@dataclass(frozen=True)
class ExperimentConfig:
    """Settings of the experiment.

    Parameters
    ----------
    sigmas : tuple of float
        Noise levels in the scene's unit: for the stereo scenes pixels
        (standard deviation per image coordinate).
    trials : int
        Trials per noise level (the paper: 1000).
    seed : int
        Seed of the run's ``numpy.random.Generator`` (recorded in the results).
    methods : tuple of str
        Built-in estimators to run, from :data:`METHODS` and :data:`PEERS`.
    estimators : tuple of str
        Your estimators, as ``"NAME=package.module:function"`` (importable, so
        that worker processes find them; see
        :func:`gtsam_rotfit.experiment.peers.resolve`), run after ``methods``.
        ``run_experiment(config, estimators=...)`` also takes callables.
    scene_name : str
        A standard scene from :mod:`gtsam_rotfit.experiment.scenes` (default
        ``"paper"``, the paper's stereo grid).
    axis : tuple of float, shape (3,)
        Rotation axis through the origin (normalized). The paper does not give
        it ("some axis through the origin"); the default is an oblique axis so
        that no rotation component is special.
    angle_deg : float
        Rotation angle, degrees (the paper: 10).
    scene : dict
        Parameters of the scene: for ``paper`` and ``wide-baseline`` the keyword
        arguments of :func:`gtsam_rotfit.stereo.paper_scene` (grid size,
        curvature, distance, convergence angle, focal length, image size); for
        the others those of their class (``RangeScene``, ``CubeScene``).
        ``axis`` and ``angle_deg`` apply to the fixed-geometry scenes; the cube
        scenes draw a random rotation per trial.
    block : int
        Trials per work unit. Each unit draws from its own generator seeded from
        the run's, so the results do not depend on ``jobs``.
    """

    sigmas: tuple = field(default_factory=default_sigmas)
    trials: int = 1000
    seed: int = 0
    methods: tuple = METHODS
    estimators: tuple = ()
    scene_name: str = "paper"
    axis: tuple = (1.0, 2.0, 2.0)
    angle_deg: float = 10.0
    scene: dict = field(default_factory=dict)
    block: int = 50

    def __post_init__(self):
        sig = tuple(float(s) for s in np.atleast_1d(np.asarray(self.sigmas, dtype=float)))
        if not sig or not all(math.isfinite(s) and s > 0 for s in sig):
            raise ValueError(f"Expected positive finite `sigmas`, got {list(self.sigmas)!r}")
        object.__setattr__(self, "sigmas", sig)
        if int(self.trials) != self.trials or self.trials < 2:
            raise ValueError(f"Expected `trials` to be an integer >= 2, got {self.trials!r}")
        object.__setattr__(self, "trials", int(self.trials))
        if int(self.block) != self.block or self.block < 1:
            raise ValueError(f"Expected `block` to be a positive integer, got {self.block!r}")
        object.__setattr__(self, "block", int(self.block))
        methods = tuple(self.methods)
        unknown = [m for m in methods if m not in METHODS + PEERS]
        if unknown or len(set(methods)) != len(methods):
            raise ValueError(f"Expected distinct `methods` from {', '.join(METHODS + PEERS)}, got {list(methods)!r}")
        object.__setattr__(self, "methods", methods)
        est = tuple(self.estimators)
        names = []
        for e in est:
            name, _, path = str(e).partition("=")
            if not (isinstance(e, str) and name.strip() and path.count(":") == 1):
                raise ValueError(f"Expected `estimators` as 'NAME=package.module:function', got {e!r}")
            names.append(name.strip())
        if not methods + est:
            raise ValueError("Expected at least one method or estimator, got none")
        if len(set(names) | set(methods)) != len(names) + len(methods):
            raise ValueError(f"Expected distinct method and estimator names, got {list(methods) + names!r}")
        object.__setattr__(self, "estimators", est)
        if self.scene_name not in SCENE_NAMES:
            raise ValueError(f"Expected `scene_name` from {', '.join(SCENE_NAMES)}, got {self.scene_name!r}")
        ax = np.asarray(self.axis, dtype=float)
        if ax.shape != (3,) or not np.isfinite(ax).all() or not np.linalg.norm(ax) > 0:
            raise ValueError(f"Expected `axis` to be a non-zero 3-vector, got {self.axis!r}")
        object.__setattr__(self, "axis", tuple(float(v) for v in ax / np.linalg.norm(ax)))
        if not (math.isfinite(self.angle_deg) and 0 < abs(self.angle_deg) < 180):
            raise ValueError(f"Expected `angle_deg` in (-180, 180) and non-zero, got {self.angle_deg!r}")
        object.__setattr__(self, "scene", dict(self.scene))

    def rotation(self) -> np.ndarray:
        """The true rotation matrix."""
        return true_rotation(self.axis, self.angle_deg)

    def to_dict(self) -> dict:
        return asdict(self)

