"""One exception hierarchy for failures of the algorithms (not of the input).

Bad input (wrong shapes, NaN, non-PSD covariances) raises :class:`ValueError`
with an "Expected ..., got ..." message; these classes are for data that are
well formed but on which the problem itself cannot be solved as asked.
"""

from __future__ import annotations

__all__ = [
    "RotfitError",
    "DegenerateGeometryError",
    "ConvergenceWarning",
]


class RotfitError(RuntimeError):
    """Base class of the algorithmic failures of gtsam_rotfit."""


class DegenerateGeometryError(RotfitError):
    """The data do not determine the rotation (for example, all points lie on
    one line through the origin, so the rotation about that line is
    unobservable).

    Attributes
    ----------
    axis : ndarray, shape (3,) or None
        Unit vector of the unobservable rotation axis, when there is one.
    """

    def __init__(self, message: str, axis=None):
        super().__init__(message)
        self.axis = axis


class ConvergenceWarning(UserWarning):
    """An iterative estimator stopped before meeting its tolerance.

    The result is still returned, with ``converged=False``.
    """
