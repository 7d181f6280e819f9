"""Data sources of the experiment: the true values (:class:`Truth`), the data of
a batch of trials (:class:`Draw`) and the paper's stereo source
(:class:`StereoSource`). Any object with the same three methods (``truth``,
``draw``, ``describe``) can replace it."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .config import ExperimentConfig, true_rotation

__all__ = ["Truth", "Draw", "StereoSource"]


@dataclass(frozen=True, eq=False)
class Truth:
    """Noise-free values of one experiment (independent of sigma).

    Attributes
    ----------
    points, points_prime : ndarray, shape (N, 3)
        r̄ and r̄' = R r̄.
    R : ndarray, shape (3, 3)
    V0, V0_prime : ndarray, shape (N, 3, 3)
        Normalized covariances at the true points: cov = sigma^2 V0.
    axes, axes_prime : ndarray, shape (N, 3, 3) or None
        Per point, rows (vertical, horizontal, depth): the axes of the error
        ellipsoid ratios. None if the source has no such notion.
    """

    points: np.ndarray
    points_prime: np.ndarray
    R: np.ndarray
    V0: np.ndarray
    V0_prime: np.ndarray
    axes: np.ndarray | None = None
    axes_prime: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Draw:
    """The data of ``n`` trials at one noise level: r, r' (n, N, 3), covariances (n, N, 3, 3)."""

    r: np.ndarray
    r_prime: np.ndarray
    cov: np.ndarray
    cov_prime: np.ndarray


@dataclass(frozen=True, eq=False)
class StereoSource:
    """The paper's data: a curved grid seen by a stereo rig before and after R.

    Each grid point r̄ and r̄' = R r̄ is projected into both images, Gaussian
    noise of sigma pixels is added to every x and y, and each correspondence is
    corrected, triangulated and given its predicted covariance sigma^2 V0[r̂]
    (eq. 47) by :func:`gtsam_rotfit.stereo.triangulate`. All trials of a draw
    go through one vectorized call per side.

    Parameters
    ----------
    axis : (3,) unit vector
    angle_deg : float
    scene : dict
        Keyword arguments of :func:`gtsam_rotfit.stereo.paper_scene`.
    second_order : bool, default False
        False: the paper's first-order stereo model (``triangulate(...,
        second_order=False)``: the ML points r̂), as in its section 7 and the
        reproduced figure 4. True: the points de-biased to second order (the
        stereo layer's default).
    """

    axis: tuple = (1.0, 2.0, 2.0)
    angle_deg: float = 10.0
    scene: dict = field(default_factory=dict)
    second_order: bool = False

    @classmethod
    def from_config(cls, config: ExperimentConfig) -> "StereoSource":
        return cls(config.axis, config.angle_deg, dict(config.scene))

    @cached_property
    def _setup(self):
        from .. import stereo

        scene = stereo.paper_scene(**self.scene)
        R = true_rotation(self.axis, self.angle_deg)
        P = np.asarray(scene.points, dtype=float)
        Pp = P @ R.T
        rig = scene.rig
        vis = rig.visible(Pp)
        if not vis.all():
            i = int(np.argmin(vis))
            raise ValueError(
                f"Expected every rotated grid point inside both images, got point {i} at {Pp[i].tolist()} outside: "
                "choose a smaller grid, a smaller angle or a larger distance"
            )
        x = rig.project(P)
        xp = rig.project(Pp)
        # V0 at the true points: the covariance predicted for noise-free pixels at sigma = 1 (eq. 47).
        V0 = np.array(stereo.triangulate(rig, x[0], x[1], 1.0, second_order=False).covariances)
        V0p = np.array(stereo.triangulate(rig, xp[0], xp[1], 1.0, second_order=False).covariances)
        truth = Truth(P, Pp, R, V0, V0p, np.asarray(rig.viewing_axes(P)), np.asarray(rig.viewing_axes(Pp)))
        return scene, x, xp, truth

    def truth(self) -> Truth:
        return self._setup[3]

    def draw(self, sigma: float, n: int, rng: np.random.Generator) -> Draw:
        """``n`` trials at pixel noise ``sigma``; randomness only from ``rng``."""
        from .. import stereo

        scene, (x1, x2), (x1p, x2p), truth = self._setup
        N = truth.points.shape[0]
        noise = sigma * rng.standard_normal((4, n, N, 2))
        out = []
        for a, b, na, nb in ((x1, x2, noise[0], noise[1]), (x1p, x2p, noise[2], noise[3])):
            sp = stereo.triangulate(scene.rig, (a + na).reshape(-1, 2), (b + nb).reshape(-1, 2), sigma,
                                    second_order=self.second_order)
            out.append((np.asarray(sp.points).reshape(n, N, 3), np.asarray(sp.covariances).reshape(n, N, 3, 3)))
        return Draw(out[0][0], out[1][0], out[0][1], out[1][1])

    def describe(self) -> dict:
        """Geometry for the figure-2 picture (JSON-serializable)."""
        scene, (x1, x2), (x1p, x2p), truth = self._setup
        rig = scene.rig
        cams = []
        for cam in (rig.camera1, rig.camera2):
            cams.append(
                {
                    "center": np.asarray(cam.t).tolist(),
                    "R": np.asarray(cam.R).tolist(),
                    "K": np.asarray(cam.K).tolist(),
                    "image_size": list(cam.image_size) if cam.image_size is not None else None,
                }
            )
        return {
            "kind": "stereo",
            "grid_shape": list(scene.grid_shape),
            "cameras": cams,
            "pixels": {"x1": x1.tolist(), "x2": x2.tolist(), "x1_prime": x1p.tolist(), "x2_prime": x2p.tolist()},
        }

