"""The tests' helpers, one import: ``from helpers import ...`` (tests/conftest.py
puts tests/ on sys.path).

Nothing here calls the package's numerics: data, covariances, costs and
reference solutions are plain numpy / scipy (and gtsam's Rot3 for the
scenes' rotations), so that agreement with the estimators is evidence,
not a tautology.

- :mod:`.problems`: rotations, stereo-like point pairs (``make_problem``,
  ``ray_covariances``: standard deviations growing with the square of the
  distance along the ray), Gaussian ``sample``, the ML reference
  ``ml_reference``;
- :mod:`.hard_problems`: hard inputs (``make_hard_problem``: half turns,
  condition numbers to 1e8, noise-free sides, ...) and independent solves
  (``ml_points``, ``ml_points_pose``, ``ml_eliminated``), round-off floors;
- :mod:`.similarity`: similarity data (``make_similarity``, a geodetic
  network) and the similarity ML reference;
- :mod:`.scene`: the factor tests' stereo-like ``Scene`` and outliers;
- :mod:`.kitti`: the optional real KITTI snippets (``kitti_sequence``);
- :mod:`.robust_campaign`: KITTI-like frame pairs with the outliers
  front-ends make (``frame_pair``, ``OUTLIER_KINDS``) and the pose distance
  to a reference fit (``pose_distance2``). It uses the package's stereo
  triangulation for the points' covariances (an input of the fits under
  test, not a result compared with them).
"""

from .hard_problems import (
    EPS,
    cost_independent,
    cost_roundoff,
    cost_terms_independent,
    fisher_independent,
    full_covs,
    make_hard_problem,
    ml_eliminated,
    ml_points,
    ml_points_pose,
    random_spd,
    renormalization_fixed_point,
    rotation_from_kind,
    roundoff_floor,
    roundoff_floor_pose,
    stationarity_floor,
    summed_covariance,
)
from .kitti import KITTI_DIR_VARIABLE, KITTI_HOWTO, kitti_sequence
from .robust_campaign import OUTLIER_KINDS, frame_pair, pose_distance2
from .problems import angle_between, make_problem, ml_reference, random_rotation, ray_covariances, rotation_about, sample
from .scene import DEPTH_RATIO, Scene, stereo_covariances, with_outliers
from .similarity import geodetic_network, make_similarity, random_covariances, similarity_reference

__all__ = [
    "DEPTH_RATIO",
    "EPS",
    "OUTLIER_KINDS",
    "KITTI_DIR_VARIABLE",
    "KITTI_HOWTO",
    "Scene",
    "angle_between",
    "cost_independent",
    "cost_roundoff",
    "cost_terms_independent",
    "fisher_independent",
    "frame_pair",
    "full_covs",
    "geodetic_network",
    "kitti_sequence",
    "make_hard_problem",
    "make_problem",
    "make_similarity",
    "ml_eliminated",
    "ml_points",
    "ml_points_pose",
    "ml_reference",
    "pose_distance2",
    "random_covariances",
    "random_rotation",
    "random_spd",
    "ray_covariances",
    "renormalization_fixed_point",
    "rotation_about",
    "rotation_from_kind",
    "roundoff_floor",
    "roundoff_floor_pose",
    "sample",
    "similarity_reference",
    "stationarity_floor",
    "stereo_covariances",
    "summed_covariance",
    "with_outliers",
]
