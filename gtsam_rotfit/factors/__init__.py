"""The GTSAM side: CustomFactors on Rot3/Pose3, the fits and the robust options
(imports gtsam; :mod:`..core` and :mod:`..estimators` below it).

==========================  ==================================================
:mod:`.rotation`            :class:`PointPairFactor`, :class:`PointSetFactor`
                            on one Rot3
:mod:`.pose`                :class:`PosePointPairFactor`,
                            :class:`PosePointSetFactor` (one Pose3),
                            :class:`PointPairBetweenFactor`,
                            :class:`PointSetBetweenFactor` (two Pose3)
:mod:`.fit`                 :func:`fit_rotation`, :func:`fit_pose`: LM with
                            Marginals covariances
:mod:`.fit_similarity`      :func:`fit_similarity`, the same for Similarity3
:mod:`.problem`             the fits' solver and what it needs from a problem
                            (:class:`~.problem.FitProblem`)
:mod:`.lm`                  GTSAM's LM, polish, stationarity and marginals
:mod:`.robust`              GNC-TLS (:class:`GncTlsParams`)
:mod:`.robust_fit`          the consensus options (``robust="ransac"``,
                            :class:`RansacParams`; GNC-TLS from the
                            consensus) and the tests behind their
                            ``converged``
:mod:`.similarity`          :class:`SimilarityPointSetFactor`,
                            :class:`SimilarityPointSetBetweenFactor` (and
                            one-pair versions) on Similarity3 keys
:mod:`.track`               :class:`PointTrackFactor`: landmarks seen from
                            many Pose3 keys, eliminated (exact 3-D ML)
:mod:`.track_data`          its observations, validated and grouped
:mod:`.pickling`            pickling of the factors and of the graphs and
                            Values holding them
:mod:`.whitening`           whitened residuals and their exact Jacobians
``_guard``                  the guarded bridge to ``gtsam.CustomFactor``
==========================  ==================================================
"""

from .fit import fit_pose, fit_rotation
from .fit_similarity import fit_similarity
from .pose import PointPairBetweenFactor, PointSetBetweenFactor, PosePointPairFactor, PosePointSetFactor
from .robust import GncTlsParams
from .robust_fit import RansacParams
from .rotation import PointPairFactor, PointSetFactor
from .track import PointTrackFactor
from .stereo import stereo_between_factor
from .similarity import (
    SimilarityPointPairBetweenFactor,
    SimilarityPointPairFactor,
    SimilarityPointSetBetweenFactor,
    SimilarityPointSetFactor,
)

__all__ = [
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
    "GncTlsParams",
    "RansacParams",
    "SimilarityPointSetFactor",
    "SimilarityPointPairFactor",
    "SimilarityPointSetBetweenFactor",
    "SimilarityPointPairBetweenFactor",
    "fit_similarity",
]
