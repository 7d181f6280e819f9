"""gtsam_rotfit: optimal 3-D rotation (and pose) from point pairs with
inhomogeneous, anisotropic noise, as numpy estimators and GTSAM factors.

Estimators (numpy only): :func:`svd_rotation`, :func:`renormalization`,
:func:`fns`; the accuracy bound :func:`kcr_bound`. The stereo noise model
(optimal correction, triangulation, per-point covariances) is in
:mod:`gtsam_rotfit.stereo`.

GTSAM factors: :class:`PointPairFactor`, :class:`PointSetFactor` (Rot3),
:class:`PosePointPairFactor`, :class:`PosePointSetFactor` (Pose3),
:class:`PointPairBetweenFactor`, :class:`PointSetBetweenFactor` (two Pose3);
:func:`fit_rotation`, :func:`fit_pose` (GTSAM Levenberg-Marquardt with
marginal covariances, optionally robust: :class:`GncTlsParams`).

Similarity r' = s R r + t (Sim3 / 7-parameter Helmert, e.g. monocular SLAM
loop closures, geodetic datum transformations): :func:`umeyama_similarity`
(isotropic), :func:`similarity_ml` (exact ML with per-point covariances on
both sides), :func:`similarity_kcr_bound`; on ``gtsam.Similarity3`` keys
:class:`SimilarityPointSetFactor`, :class:`SimilarityPointSetBetweenFactor`
(and their one-pair versions) and :func:`fit_similarity`.
"""

from . import stereo
from ._fns import fns
from ._kcr import KCRBound, kcr_bound
from ._renormalization import renormalization
from ._svd import svd_rotation
from .exceptions import ConvergenceWarning, DegenerateGeometryError, RotfitError
from .pose_estimate import PoseEstimate
from .result import RotationEstimate
# --- similarity (issue 13) ---
from ._similarity import SimilarityBound, similarity_kcr_bound, similarity_ml, umeyama_similarity
from .similarity_estimate import SimilarityEstimate
# --- end similarity ---

# The GTSAM side (factors, fits, GNC) imports gtsam and scipy, ~0.3-0.8 s: it
# is loaded on first use (PEP 562), so that `import gtsam_rotfit` for the numpy
# estimators -- and `gtsam-rotfit --help` -- stay fast.
_LAZY = {
    "PointPairFactor": ".factors",
    "PointSetFactor": ".factors",
    "fit_pose": ".fit",
    "fit_rotation": ".fit",
    "PointPairBetweenFactor": ".pose_factors",
    "PointSetBetweenFactor": ".pose_factors",
    "PosePointPairFactor": ".pose_factors",
    "PosePointSetFactor": ".pose_factors",
    "GncTlsParams": ".robust",
    # --- similarity (issue 13) ---
    "SimilarityPointSetFactor": ".similarity_factors",
    "SimilarityPointPairFactor": ".similarity_factors",
    "SimilarityPointSetBetweenFactor": ".similarity_factors",
    "SimilarityPointPairBetweenFactor": ".similarity_factors",
    "fit_similarity": ".similarity_factors",
    # --- end similarity ---
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__version__ = "0.1.0"

__all__ = [
    "svd_rotation",
    "renormalization",
    "fns",
    "kcr_bound",
    "KCRBound",
    "RotationEstimate",
    "RotfitError",
    "DegenerateGeometryError",
    "ConvergenceWarning",
    "stereo",
    "PointPairFactor",
    "PointSetFactor",
    "PosePointPairFactor",
    "PosePointSetFactor",
    "PointPairBetweenFactor",
    "PointSetBetweenFactor",
    "fit_rotation",
    "fit_pose",
    "PoseEstimate",
    "GncTlsParams",
    # --- similarity (issue 13) ---
    "umeyama_similarity",
    "similarity_ml",
    "similarity_kcr_bound",
    "SimilarityBound",
    "SimilarityEstimate",
    "SimilarityPointSetFactor",
    "SimilarityPointPairFactor",
    "SimilarityPointSetBetweenFactor",
    "SimilarityPointPairBetweenFactor",
    "fit_similarity",
    # --- end similarity ---
]
