"""Check your rotation estimator against the KCR bound.

:func:`efficiency` runs an estimator on the Monte Carlo trials of a standard
scene (:mod:`gtsam_rotfit.experiment.scenes`: ``paper``, ``wide-baseline``,
``lidar-precise-range``, ``lidar-noisy-range``, ``anisotropic``,
``anisotropic-per-point``, ``isotropic``) and returns its RMS error E over the
KCR lower bound E_KCR (eq. 49-50) with the Monte Carlo standard error of that
ratio. :func:`assert_efficient` is the pytest-ready assertion: the estimator is
within ``k`` standard errors of the bound, or not significantly worse than
FNS on the same draws (paired). An ML estimator has E / E_KCR -> 1 as the
noise goes to zero; the scenes' ``small_sigma`` is a level where that holds.

Estimators are callables ``f(r, r_prime, cov, cov_prime)`` with r, r_prime of
shape (N, 3) and absolute covariances of shape (N, 3, 3), returning a 3x3
rotation matrix (r' = R r), a :class:`~gtsam_rotfit.RotationEstimate`, a
``gtsam.Rot3``, a scipy ``Rotation`` or a scalar-first quaternion; or the
name of a built-in method or peer (``"fns"``, ``"svd"``, ``"fixed-weight"``,
``"scipy-align"``, ``"open3d-gicp"``...), or ``"package.module:function"``.

Example
-------
>>> from gtsam_rotfit.testing import assert_efficient, efficiency
>>> def my_estimator(r, r_prime, cov, cov_prime):
...     ...                                # -> 3x3 rotation matrix
>>> efficiency(my_estimator, scene="anisotropic", trials=500)   # doctest: +SKIP
>>> assert_efficient(my_estimator, scene="paper", k=4)          # doctest: +SKIP

Same scene, sigma, trials and seed give the same draws, so two results are
paired trial by trial (:meth:`Efficiency.paired_difference`).
"""

from .efficiency import SCENES, Efficiency, assert_efficient, efficiency, get_scene

__all__ = ["Efficiency", "efficiency", "assert_efficient", "SCENES", "get_scene"]
