"""The fits' problems provide what factors.problem.solve needs (the
FitProblem protocol), with the states their unknowns are."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam_rotfit.core.validation import validate_pairs
from gtsam_rotfit.factors.fit import RigidProblem
from gtsam_rotfit.factors.fit_similarity import SimilarityProblem
from gtsam_rotfit.factors.lm import KEY
from gtsam_rotfit.factors.problem import FitProblem

MEMBERS = [m for m in dir(FitProblem) if not m.startswith("_")] + list(FitProblem.__annotations__)


def _data():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(8, 3))
    return validate_pairs(r, r + 0.01 * rng.normal(size=r.shape), 1e-4 * np.eye(3), 1e-4 * np.eye(3))


@pytest.mark.parametrize("make, state, dim, translation", [
    (lambda d: RigidProblem(d, pose=False), gtsam.Rot3(), 3, False),
    (lambda d: RigidProblem(d, pose=True), gtsam.Pose3(), 6, True),
    (SimilarityProblem, gtsam.Similarity3(), 7, True),
])
def test_problems_follow_the_protocol(make, state, dim, translation):
    problem = make(_data())
    for name in MEMBERS:
        assert hasattr(problem, name), name
    assert problem.dim == dim and problem.translation is translation
    v = gtsam.Values()
    v.insert(KEY, state)
    x = problem.get(v)
    np.testing.assert_array_equal(problem.rotation(x), np.eye(3))
    assert problem.distances(x).shape == (8,)
    assert len(problem.pair_factors(None)) == 8
