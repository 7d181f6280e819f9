"""The between factor of stereo points, built the way the stereo model says.

:func:`stereo_between_factor` is a :class:`PointSetBetweenFactor` whose
points and covariances come from :class:`gtsam_rotfit.stereo.StereoPoints`:
with points triangulated to second order (the stereo layer's default) the
covariances are re-evaluated at the fused points of the link
(:func:`gtsam_rotfit.stereo.link_covariances`), so that the link's motion is
unbiased to O(sigma^2); with first-order points (``second_order=False``)
it is the paper's factor of those arrays.
"""

from __future__ import annotations

from ..stereo.links import link_covariances
from ..stereo.triangulation import StereoPoints
from .pose import PointSetBetweenFactor

__all__ = ["stereo_between_factor"]


def stereo_between_factor(key_i, key_j, a: StereoPoints, b: StereoPoints, *, fused_covariances: bool | None = None,
                          weights=None) -> PointSetBetweenFactor:
    """A :class:`PointSetBetweenFactor` (T_i r_i = T_j r_j) of matched stereo points.

    Parameters
    ----------
    key_i, key_j : int
        Keys of the two ``gtsam.Pose3`` (world-from-frame poses).
    a, b : StereoPoints
        The same N landmarks triangulated in frame i and in frame j, matched
        row by row (``a[ia]``, ``b[ib]``).
    fused_covariances : bool or None
        Evaluate the covariances at the fused points of the link (removes the
        bias of weights correlated with the noise). None (default): when both
        ``a`` and ``b`` are second order (``a.second_order``), i.e. by
        default; False: ``a.covariances``, ``b.covariances`` as given (the
        paper's first-order factor).
    weights : array-like, shape (N,), optional
        As in :class:`PointSetBetweenFactor`.

    Returns
    -------
    PointSetBetweenFactor
        Its cost is the exact ML cost of ``a.points``, ``b.points`` and the
        chosen covariances.
    """
    for name, s in (("a", a), ("b", b)):
        if not isinstance(s, StereoPoints):
            raise ValueError(f"Expected `{name}` to be StereoPoints, got {type(s).__name__}")
    fused = (a.second_order and b.second_order) if fused_covariances is None else bool(fused_covariances)
    if fused:
        lc = link_covariances(a, b)
        cov_i, cov_j = lc.cov_i, lc.cov_j
    else:
        cov_i, cov_j = a.covariances, b.covariances
    return PointSetBetweenFactor(key_i, key_j, a.points, b.points, cov_i, cov_j, weights=weights)
