"""The Monte Carlo experiment of section 7 (figures 2-4) as a library.

:func:`run_experiment` runs the trials and returns an :class:`ExperimentResults`
that can be saved (JSON + CSV), loaded again, tabulated and plotted
(:mod:`gtsam_rotfit.experiment.plotting`). The command line ``gtsam-rotfit experiment`` is
a thin layer over it.

The data come from a *source* (:class:`StereoSource` by default), which draws
the trials of one noise level at once; any object with the same three methods
(``truth``, ``draw``, ``describe``) can be passed instead, which is how the
tests check the runner against a simulator with known properties.

Modules: :mod:`.config` (settings, :data:`METHODS`, :data:`PEERS`), :mod:`.source` (data
sources), :mod:`.scenes` (the standard scenes), :mod:`.peers` (peer methods, your
estimators by name), :mod:`.runner` (:func:`run_experiment`), :mod:`.results`
(:class:`ExperimentResults`, its files and tables), :mod:`.plotting` (figures,
needs matplotlib). Every name of ``__all__`` is re-exported here.

Symbols
-------
=========  =================================================================
r, r'      points before and after the rotation, (N, 3) per trial
V0[r]      normalized covariance: cov = sigma^2 V0[r] (sigma in pixels, eq. 47)
q̄, q̂       true and estimated unit quaternions
Δq         P_q̄ q̂ = q̂ - (q̄, q̂) q̄, the error orthogonal to q̄            (eq. 48)
E          sqrt(mean over trials |Δq|^2), the RMS error                  (eq. 49)
E_KCR      sqrt(tr M̄^-), the KCR lower bound on E                        (eq. 50)
J          the minimized cost (eq. 18); 2J ~ chi-square, 3N - 3 dof
=========  =================================================================

References
----------
H. Hara, H. Niitsuma, K. Kanatani, "Optimal computation of 3-D rotation from
space data with inhomogeneous noise distributions", IPSJ (Okayama Univ.),
section 7.
"""

from .config import METHOD_LABELS, METHODS, PEERS, ExperimentConfig, default_sigmas
from .results import ExperimentResults
from .runner import run_experiment
from .source import Draw, StereoSource, Truth

__all__ = [
    "ExperimentConfig",
    "ExperimentResults",
    "StereoSource",
    "Truth",
    "Draw",
    "run_experiment",
    "METHODS",
    "PEERS",
    "METHOD_LABELS",
    "default_sigmas",
]
