"""The paper-like stereo scene of section 7: a curved grid seen by a converging rig."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.results import frozen_array
from ._inputs import as_image_size
from .camera import DEFAULT_F0, StereoRig

__all__ = ["PaperScene", "paper_scene"]


@dataclass(frozen=True, eq=False)
class PaperScene:
    """The paper-like stereo experiment of section 7 (see :func:`paper_scene`).

    Attributes
    ----------
    points : ndarray, shape (N, 3)
        Grid points in the world frame, row by row; the centre point
        ``points[center_index]`` is the world origin.
    rig : StereoRig
    grid_shape : (int, int)
        (rows, columns) of the grid.
    center_index : int
        Index of the grid's centre point (the world origin).

    Use ``rig.viewing_axes(points)`` for the axes of the paper's
    vertical : horizontal : depth error ratios.
    """

    points: np.ndarray
    rig: StereoRig
    grid_shape: tuple
    center_index: int


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def paper_scene(
    *,
    grid_points: int = 11,
    grid_size: float = 10.0,
    curvature_radius: float = 20.0,
    distance: float = 20.0,
    convergence_deg: float = 10.0,
    focal_length: float = 600.0,
    image_size=(800, 500),
    f0: float = DEFAULT_F0,
) -> PaperScene:
    """A curved grid at the world origin seen by a converging stereo rig.

    The paper (section 7) gives only: a curved grid whose centre grid point is
    the world origin, two cameras seeing it at 10 degrees, 800 x 500 pixel
    images and a 600 pixel focal length. The rest is chosen here:

    - grid: ``grid_points`` x ``grid_points`` points spanning ``grid_size`` x
      ``grid_size`` world units in X and Y (default 11 x 11 points, spacing 1),
      on the sphere of radius ``curvature_radius`` (default 20) through the
      origin, bulging towards the cameras: Z = R_c - sqrt(R_c^2 - X^2 - Y^2),
      so the centre is nearest and the rim farther (Z = 1.29 at the default
      corners).
    - cameras: lens centres at ``distance`` (default 20) from the origin, at
      -/+ ``convergence_deg`` / 2 about the vertical (Y) axis, both optical axes
      through the origin, so the lines of sight to the centre meet at
      ``convergence_deg`` (default 10 degrees; baseline 2 d sin 5 deg = 3.49).
      The world frame is the paper's: image x, y axes parallel to X, Y, depth
      along Z. Principal point at the image centre, pixels from the top-left
      corner (image [0, 800] x [0, 500]).

    With the defaults every grid point stays inside both images after any
    10-degree rotation about an axis through the origin (the tests check it
    for random axes; the worst margin over 2000 random axes is 79 pixels at
    the top and bottom and 227 pixels at the sides).

    Returns
    -------
    PaperScene
    """
    n = int(grid_points)
    if n < 1 or n % 2 == 0:
        raise ValueError(f"Expected an odd `grid_points` (so that a grid point is at the origin), got {grid_points!r}")
    for name, v in (("grid_size", grid_size), ("curvature_radius", curvature_radius), ("distance", distance)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"Expected a positive `{name}`, got {v}")
    if not (0 < convergence_deg < 180):
        raise ValueError(f"Expected `convergence_deg` in (0, 180), got {convergence_deg}")
    half = 0.5 * grid_size
    u = np.linspace(-half, half, n)
    Xg, Yg = np.meshgrid(u, u)                 # rows: Y, columns: X
    rho2 = Xg**2 + Yg**2
    if not (rho2.max() < curvature_radius**2):
        raise ValueError(
            f"Expected `curvature_radius` > the grid's half diagonal {np.sqrt(rho2.max()):.4g}, got {curvature_radius}"
        )
    Zg = curvature_radius - np.sqrt(curvature_radius**2 - rho2)  # sphere, centre at (0, 0, R_c)
    points = np.stack([Xg.ravel(), Yg.ravel(), Zg.ravel()], axis=1)
    center = (n * n) // 2
    points[center] = 0.0
    h = np.deg2rad(convergence_deg) / 2
    R1, R2 = _rot_y(h), _rot_y(-h)             # optical axes (+/- sin h, 0, cos h)
    t1 = -distance * R1[:, 2]
    t2 = -distance * R2[:, 2]
    w, hgt = as_image_size(image_size)
    rig = StereoRig.from_paper(
        R1, t1, R2, t2, focal_length, f0=f0, principal_point=(w / 2, hgt / 2), image_size=(w, hgt)
    )
    points = frozen_array(points)
    return PaperScene(points, rig, (n, n), center)

