"""gtsam_rotfit: optimal 3-D rotation (and pose) from point pairs with
inhomogeneous, anisotropic noise, as numpy estimators and GTSAM factors.

The package, by concept (dependencies run downwards only: a subpackage imports
nothing listed below it, and nothing imports this root):

=========================  ====================================================
:mod:`~.core`              numpy-only shared core: SoA 3x3 linear algebra,
                           rotations, input validation, the result types
                           (:class:`RotationEstimate`, :class:`PoseEstimate`,
                           :class:`KCRBound`), the exceptions
:mod:`~.estimators`        numpy estimators :func:`svd_rotation`,
                           :func:`renormalization`, :func:`fns` (exact ML), the
                           exact-ML pose :func:`pose_ml` and
                           the bound :func:`kcr_bound`; their shared iteration
                           machinery and the Newton safeguard
:mod:`~.stereo`            the stereo noise model: cameras and rig, optimal
                           correction and triangulation with per-point
                           covariances, the paper's scene
:mod:`~.factors`           the GTSAM side (imports gtsam): CustomFactors on
                           Rot3/Pose3/Similarity3, :func:`fit_rotation`,
                           :func:`fit_pose`, :func:`fit_similarity`, GNC-TLS
                           (:class:`GncTlsParams`)
:mod:`~.odometry`          stereo visual odometry on image sequences: readers,
                           the engine, trajectory files and metrics
:mod:`~.experiment`        the Monte Carlo experiment of section 7: config,
                           data source, runner, results files, plots
:mod:`~.io`                point-pair files (CSV, NPZ) for ``gtsam-rotfit fit``
:mod:`~.parallel`          many problems on any executor: :func:`fit_many`
                           over files or arrays, one results table
:mod:`~.cli`               the ``gtsam-rotfit`` command line
=========================  ====================================================

Which estimator when:

===========================================  ===================================
situation                                    use
===========================================  ===================================
identical isotropic noise on every point,    :func:`svd_rotation` (closed form)
or a start for the others
different anisotropic covariances per        :func:`fns` (exact ML, with its
point (stereo, range sensors); numpy only    covariance)
comparing with Ohta-Kanatani's method        :func:`renormalization` (near the
                                             bound, not exactly ML)
the best accuracy possible, or the           :func:`kcr_bound`
covariance of a given estimate
rotation and translation, numpy only (exact   :func:`pose_ml` (with its 6x6
ML, faster than GTSAM or Open3D's GICP)      covariance)
rotation and translation, or a covariance    :func:`fit_pose`, :func:`fit_rotation`
from ``gtsam.Marginals``                     (GTSAM Levenberg-Marquardt)
outliers among the pairs                     ``fit_rotation/fit_pose(...,
                                             robust="gnc-tls")``
a term in a larger factor graph (SLAM)       :class:`PointSetFactor`,
                                             :class:`PosePointSetFactor`,
                                             :class:`PointSetBetweenFactor`
pixels from a calibrated stereo rig          :func:`stereo.triangulate`, then
                                             one of the above
a similarity r' = s R r + t (Sim3, the       :func:`similarity_ml` (exact ML;
7-parameter Helmert: monocular SLAM loop     :func:`umeyama_similarity` is the
closures, geodetic datum transformations)    isotropic baseline), the bound
                                             :func:`similarity_kcr_bound`,
                                             :func:`fit_similarity`,
                                             :class:`SimilarityPointSetFactor`,
                                             :class:`SimilarityPointSetBetweenFactor`
===========================================  ===================================

The derivations behind the code (corrected equations of the paper, the
rotation form of the cost, the anchored solve, the covariances) are in
``docs/derivations.md`` in the repository.
"""

from importlib import metadata as _metadata

from . import stereo
from .core.exceptions import ConvergenceWarning, DegenerateGeometryError, RotfitError
from .core.results import KCRBound, PoseEstimate, RobustDiagnostics, RotationEstimate
from .estimators.consensus import RansacParams
from .estimators.fns import fns
from .estimators.kcr import kcr_bound
from .estimators.pose import pose_ml
from .estimators.renormalization import renormalization
from .estimators.svd import svd_rotation
from .core.results import SimilarityBound, SimilarityEstimate
from .estimators.similarity import similarity_kcr_bound, similarity_ml, umeyama_similarity

try:
    __version__ = _metadata.version("gtsam_rotfit")
except _metadata.PackageNotFoundError:  # pragma: no cover - running from a source tree that is not installed
    __version__ = "0+unknown"

# The GTSAM side (factors, fits, GNC) imports gtsam and scipy, ~0.3-0.8 s: it
# is loaded on first use (PEP 562), so that `import gtsam_rotfit` for the numpy
# estimators -- and `gtsam-rotfit --help` -- stay fast.
_LAZY = {
    "PointPairFactor": ".factors",
    "PointSetFactor": ".factors",
    "fit_pose": ".factors",
    "fit_rotation": ".factors",
    "PointPairBetweenFactor": ".factors",
    "PointSetBetweenFactor": ".factors",
    "PointTrackFactor": ".factors",
    "stereo_between_factor": ".factors",
    "PosePointPairFactor": ".factors",
    "PosePointSetFactor": ".factors",
    "GncTlsParams": ".factors",
    "SimilarityPointSetFactor": ".factors",
    "SimilarityPointPairFactor": ".factors",
    "SimilarityPointSetBetweenFactor": ".factors",
    "SimilarityPointPairBetweenFactor": ".factors",
    "fit_similarity": ".factors",
    "fit_many": ".parallel",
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


__all__ = [
    "svd_rotation",
    "renormalization",
    "fns",
    "pose_ml",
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
    "PointTrackFactor",
    "stereo_between_factor",
    "fit_rotation",
    "fit_pose",
    "PoseEstimate",
    "GncTlsParams",
    "RansacParams",
    "RobustDiagnostics",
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
    "fit_many",
]
