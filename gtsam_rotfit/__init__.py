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
"""

from . import stereo
from .estimators.fns import fns
from .estimators.kcr import KCRBound, kcr_bound
from .estimators.renormalization import renormalization
from .estimators.svd import svd_rotation
from .core.exceptions import ConvergenceWarning, DegenerateGeometryError, RotfitError
from .core.results import PoseEstimate
from .core.results import RotationEstimate

# The GTSAM side (factors, fits, GNC) imports gtsam and scipy, ~0.3-0.8 s: it
# is loaded on first use (PEP 562), so that `import gtsam_rotfit` for the numpy
# estimators -- and `gtsam-rotfit --help` -- stay fast.
_LAZY = {
    "PointPairFactor": ".factors.rotation",
    "PointSetFactor": ".factors.rotation",
    "fit_pose": ".factors.fit",
    "fit_rotation": ".factors.fit",
    "PointPairBetweenFactor": ".factors.pose",
    "PointSetBetweenFactor": ".factors.pose",
    "PosePointPairFactor": ".factors.pose",
    "PosePointSetFactor": ".factors.pose",
    "GncTlsParams": ".factors.robust",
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
]
