"""Stereo noise model: optimal correction, triangulation and 3-D covariances.

Points triangulated by a calibrated stereo rig are the paper's data source
(section 6): each 3-D point gets its own anisotropic covariance, with the
depth error several times the lateral error. :func:`triangulate` turns pixel
correspondences into points and covariances ready for
:func:`gtsam_rotfit.fns` and the factors.

Pipeline: (1) undistort the pixels if the cameras have distortion
coefficients (``cv2.undistortPoints``); (2) correct each correspondence
optimally onto the epipolar constraint (Kanatani, Sugaya, Niitsuma 2008), the
same minimizer of the squared pixel displacement as Hartley-Sturm's
``cv2.correctMatches``; (3) intersect the rays, which meet exactly after the
correction; (4) propagate the pixel noise to the corrected points (eq. 37)
and to the 3-D point (eq. 39-47).

Frames and conventions
----------------------
World frame
    :meth:`StereoRig.from_paper`: the paper's reference frame. A camera
    "rotated by R and translated by t from the reference position" has its lens
    centre at t and its axes (image x, image y, optical axis) as the columns of
    R; a world point r has camera coordinates R^T (r - t).
    :meth:`StereoRig.from_opencv`: the frame of camera 1 (OpenCV's: x right,
    y down, z forward). Triangulated points are always in the world frame.
Pixels
    Whatever the intrinsic matrix K maps to: for OpenCV calibrations the origin
    is the top-left pixel corner; the paper puts it at the principal point.
    Results do not depend on the origin or on f0 (beyond round-off).
Noise
    Independent Gaussian noise of standard deviation sigma pixels on each
    coordinate of the observed pixels (the paper's model). With lens
    distortion the undistorted pixels then have the covariance sigma^2 J J^T,
    J = d(undistorted)/d(observed) per point (the identity without
    distortion); the correction minimizes the Mahalanobis distance in that
    metric (Kanatani's correction with general V0[x]) and eq. (37) uses it, so
    the covariances stay first-order exact. Without distortion this is the
    Euclidean correction of ``cv2.correctMatches``.
Fundamental matrix
    ``"paper"``: x^T F x' = 0 with x = (x/f0, y/f0, 1) of camera 1 on the left.
    ``"opencv"``: x2^T F x1 = 0 in homogeneous pixels (as ``cv2.stereoCalibrate``
    and ``cv2.correctMatches``); at f0 = 1 it is the transpose of the paper's.


The subpackage, by concept (every name below is re-exported here, so
``gtsam_rotfit.stereo.triangulate`` and the others keep their paths):

==========================  =====================================================
:mod:`.camera`              :class:`Camera`, :class:`StereoRig` (projection,
                            undistortion, fundamental matrix, viewing axes)
:mod:`.triangulation`       :func:`correct_matches`, :func:`triangulate`,
                            :class:`Correction`, :class:`StereoPoints`,
                            :class:`TriangulationError`; the paper's symbols
:mod:`.scene`               :func:`paper_scene`, :class:`PaperScene`
:mod:`.calibration`         :func:`read_calibration`, :func:`read_kitti_calib`,
                            :func:`read_opencv_calib`, :class:`CalibrationError`
                            (KITTI ``calib.txt``, OpenCV ``FileStorage``)
:mod:`.rectified`           :func:`triangulate_rectified`: observations (uL, uR, v)
                            of a rectified rig (GTSAM's ``StereoPoint2``)
:mod:`.second_order`        :func:`triangulation_bias` (the O(sigma^2) bias of
                            the point), :func:`covariances_at` (the covariance
                            as a function of the point)
:mod:`.links`               :func:`link_covariances`, :class:`LinkCovariances`:
                            two frames' covariances at their fused points
``_kernels``, ``_inputs``   vectorized numerics; input checks
==========================  =====================================================

References
----------
H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D rotation from
space data with inhomogeneous noise distributions", IPSJ (Okayama Univ.),
section 6.
K. Kanatani, Y. Sugaya, H. Niitsuma, "Triangulation from two views revisited:
Hartley-Sturm vs. optimal correction", BMVC 2008.
R. Hartley, P. Sturm, "Triangulation", CVIU 68(2), 1997.
"""

from .calibration import CalibrationError, read_calibration, read_kitti_calib, read_opencv_calib
from .camera import Camera, StereoRig
from .noise_level import (
    QUANTIZATION_VARIANCE,
    NoiseLevel,
    estimate_noise_level,
    estimate_noise_level_rectified,
)
from .scene import PaperScene, paper_scene
from .triangulation import Correction, StereoPoints, TriangulationError, correct_matches, triangulate
from .rectified import triangulate_rectified
from .second_order import covariances_at, triangulation_bias
from .links import LinkCovariances, link_covariances

__all__ = [
    "Camera",
    "StereoRig",
    "StereoPoints",
    "Correction",
    "TriangulationError",
    "correct_matches",
    "triangulate",
    "paper_scene",
    "PaperScene",
    "triangulate_rectified",
    "triangulation_bias",
    "covariances_at",
    "link_covariances",
    "LinkCovariances",
    # calibration files
    "CalibrationError",
    "read_calibration",
    "read_kitti_calib",
    "read_opencv_calib",
    # noise level
    "NoiseLevel",
    "estimate_noise_level",
    "estimate_noise_level_rectified",
    "QUANTIZATION_VARIANCE",
]
