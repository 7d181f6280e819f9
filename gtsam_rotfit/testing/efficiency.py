"""efficiency() and assert_efficient(): see :mod:`gtsam_rotfit.testing`."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["Efficiency", "efficiency", "assert_efficient", "SCENES", "get_scene"]

from ..experiment.scenes import SCENES, get_scene  # noqa: E402  (the standard scenes, by name)

# Two estimators that agree to their convergence tolerances (|δq| ~ 1e-10)
# differ in |Δq|^2 by 2 |Δq| |δq|, a fraction 2 |δq| / |Δq| of it: up to ~1e-6
# for the smallest errors (|Δq| ~ 1e-4). A mean paired difference below this
# fraction of the reference's mean |Δq|^2 is convergence noise, not a loss.
_PAIRED_ROUNDOFF = 1e-6
# Fewer trials than this and the normal approximation behind "k standard
# errors" (the mean of ~chi-square(3) variables) is poor.
MIN_TRIALS = 30


@dataclass(frozen=True, eq=False)
class Efficiency:
    """An estimator's RMS error over the KCR bound on one scene and noise level.

    Attributes
    ----------
    estimator, scene : str
        Names.
    sigma : float
        Noise level, in the scene's unit (``sigma_unit``).
    trials, seed : int
        Trials drawn and the seed of their generator.
    ratio : float
        E / E_KCR over the successful trials, with E = sqrt(mean |Δq|^2)
        (eq. 48-49) and E_KCR = sqrt(mean tr M̄^-) over the same trials (eq. 50).
    se : float
        Its Monte Carlo standard error (delta method on the ratio of means,
        SE(ratio^2) = std(e^2 - ratio^2 b^2) / (sqrt(T) mean b^2),
        SE(ratio) = SE(ratio^2) / (2 ratio), with e^2 = |Δq|^2, b^2 = tr M̄^-;
        for a fixed geometry, b^2 is constant and this is SE(E) / E_KCR).
    rms, kcr : float
        E and E_KCR.
    failures : int
        Trials in which the estimator raised or returned something that is
        not a rotation (excluded from ``ratio``).
    not_converged : int
        Trials whose result said ``converged=False`` (included).
    sq_error, kcr_sq : ndarray, shape (trials,)
        |Δq|^2 per trial (NaN where it failed) and tr M̄^- per trial.
    message : str
        The first failure, if any.
    """

    estimator: str
    scene: str
    sigma: float
    trials: int
    seed: int
    ratio: float
    se: float
    rms: float
    kcr: float
    failures: int
    not_converged: int
    sq_error: np.ndarray
    kcr_sq: np.ndarray
    message: str = ""

    def __post_init__(self):
        for name in ("sq_error", "kcr_sq"):
            a = np.array(getattr(self, name), dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def within(self, k: float = 4.0) -> bool:
        """|ratio - 1| <= k se, and no failures."""
        return self.failures == 0 and abs(self.ratio - 1.0) <= k * self.se

    def paired_difference(self, other: "Efficiency") -> tuple[float, float]:
        """Mean over trials of |Δq_self|^2 - |Δq_other|^2 in units of tr M̄^-,
        and its standard error; negative: ``self`` is more accurate.

        Raises
        ------
        ValueError
            If the two were not run on the same draws (scene, sigma, trials, seed).
        """
        same = (self.scene, self.sigma, self.trials, self.seed) == (other.scene, other.sigma, other.trials, other.seed)
        if not same or not np.array_equal(self.kcr_sq, other.kcr_sq):
            raise ValueError(
                "Expected two results on the same draws (scene, sigma, trials, seed), got "
                f"{(self.scene, self.sigma, self.trials, self.seed)} and {(other.scene, other.sigma, other.trials, other.seed)}"
            )
        ok = np.isfinite(self.sq_error) & np.isfinite(other.sq_error)
        d = (self.sq_error[ok] - other.sq_error[ok]) / self.kcr_sq[ok].mean()
        if d.size < 2:
            return float("nan"), float("nan")
        return float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size))

    def __str__(self) -> str:
        fail = f", {self.failures} failed" if self.failures else ""
        return (f"{self.estimator} on {self.scene} (sigma {self.sigma:g}, {self.trials} trials{fail}): "
                f"E / E_KCR = {self.ratio:.4f} +- {self.se:.4f}")


def _ratio_and_se(e2: np.ndarray, b2: np.ndarray) -> tuple[float, float]:
    T = e2.size
    if T < 2:
        return float("nan"), float("nan")
    rho2 = e2.mean() / b2.mean()
    se_rho2 = (e2 - rho2 * b2).std(ddof=1) / (math.sqrt(T) * b2.mean())  # delta method, ratio of means
    rho = math.sqrt(rho2)
    return rho, (se_rho2 / (2.0 * rho) if rho > 0 else 0.0)


def _quat_error_sq(R_hat: np.ndarray, R_bar: np.ndarray) -> float:
    from ..core.rotation import matrix_to_quat

    q, qb = matrix_to_quat(R_hat), matrix_to_quat(R_bar)
    dq = q - (qb @ q) * qb  # eq. (48): P_q̄ q̂
    return float(dq @ dq)


def efficiency(estimator, scene="paper", *, sigma: float | None = None, trials: int = 300, seed: int = 0,
               name: str | None = None, **scene_params) -> Efficiency:
    """E / E_KCR of an estimator on a standard scene, with its Monte Carlo standard error.

    Parameters
    ----------
    estimator : callable, str or NamedEstimator
        ``f(r, r_prime, cov, cov_prime)`` returning a rotation (see the module
        docstring), a built-in method or peer name, or ``"package.module:function"``.
    scene : str or scene object
        A name from :data:`SCENES` (default ``"paper"``) or a scene object.
    sigma : float, optional
        Noise level in the scene's unit (pixels for the stereo scenes);
        default: the scene's ``small_sigma``, where the first-order theory holds.
    trials : int
        Monte Carlo trials (default 300: SE of the ratio ~2.5 percent).
    seed : int
        Seed of the ``numpy.random.Generator`` of the draws.
    name : str, optional
        Name to report (default: the method name or the function's name).
    **scene_params
        Parameters of the named scene (e.g. ``range_ratio=3.0``).

    Returns
    -------
    Efficiency

    Raises
    ------
    ValueError
        Bad arguments (an unknown scene or method, trials < 2, sigma <= 0).
    ImportError
        A peer whose optional package is missing.
    """
    from ..experiment.peers import as_rotation, resolve

    est = resolve(estimator, name)
    sc = get_scene(scene, **scene_params)
    if int(trials) != trials or trials < 2:
        raise ValueError(f"Expected `trials` to be an integer >= 2, got {trials!r}")
    if int(seed) != seed:
        raise ValueError(f"Expected an integer `seed`, got {seed!r}")
    sigma = float(sc.small_sigma if sigma is None else sigma)
    d = sc.draw(sigma, int(trials), np.random.default_rng(int(seed)))
    T = d.trials
    e2 = np.full(T, np.nan)
    failures = not_converged = 0
    message = ""
    from ..core.exceptions import ConvergenceWarning

    with warnings.catch_warnings():
        # non-convergence is counted in `not_converged`, not announced per trial
        warnings.simplefilter("ignore", ConvergenceWarning)
        for t in range(T):
            try:
                out = est(d.r[t], d.r_prime[t], d.cov[t], d.cov_prime[t])
                R = as_rotation(out, est.name)
            except Exception as exc:  # noqa: BLE001 - a failing estimator is recorded, not fatal
                failures += 1
                if not message:
                    message = f"trial {t}: {type(exc).__name__}: {exc}"
                continue
            if getattr(out, "converged", True) is False:
                not_converged += 1
            e2[t] = _quat_error_sq(R, d.R[t])
    ok = np.isfinite(e2)
    ratio, se = _ratio_and_se(e2[ok], d.kcr_sq[ok])
    rms = float(np.sqrt(e2[ok].mean())) if ok.any() else float("nan")
    kcr = float(np.sqrt(d.kcr_sq[ok].mean())) if ok.any() else float("nan")
    return Efficiency(est.name, getattr(sc, "name", type(sc).__name__), sigma, T, int(seed), ratio, se, rms, kcr,
                      failures, not_converged, e2, d.kcr_sq, message)


def assert_efficient(estimator, scene="paper", *, sigma: float | None = None, trials: int = 300, seed: int = 0,
                     k: float = 4.0, against: str | object = "bound", max_failures: int = 0,
                     **scene_params) -> Efficiency:
    """Assert that an estimator attains the KCR bound (or does as well as FNS).

    ``against="bound"``: |E / E_KCR - 1| <= k SE (two-sided: an unbiased
    estimator cannot be below the bound to first order, so a result
    significantly below it is as suspect as one above). Use it at small noise
    (the default sigma), where ML attains the bound.

    ``against="fns"`` (or any other estimator): on the same draws, the mean
    of |Δq|^2 - |Δq_ref|^2 is not significantly positive: <= k SE of the
    paired difference (plus 1e-6 of the reference's mean |Δq|^2: the estimators'
    convergence tolerances).
    Pairing removes most of the Monte Carlo spread, so this detects much
    smaller losses than the bound check, and it holds at any noise level.

    With k = 4 a correct estimator fails with probability ~6e-5 (two-sided)
    or ~3e-5 (one-sided); the seed is fixed, so the outcome is deterministic.

    Parameters
    ----------
    estimator, scene, sigma, trials, seed, **scene_params
        As for :func:`efficiency` (trials >= 30).
    k : float
        Standard errors allowed (default 4).
    against : "bound", or an estimator
        What to compare with (default the bound).
    max_failures : int
        Trials allowed to fail (default 0).

    Returns
    -------
    Efficiency
        The estimator's result, when the assertion holds.

    Raises
    ------
    AssertionError
        With the numbers, when it does not.
    """
    if int(trials) != trials or trials < MIN_TRIALS:
        raise ValueError(f"Expected `trials` >= {MIN_TRIALS} for a k-standard-error test, got {trials!r}")
    if not (isinstance(k, (int, float)) and math.isfinite(k) and k > 0):
        raise ValueError(f"Expected a positive `k`, got {k!r}")
    res = efficiency(estimator, scene, sigma=sigma, trials=trials, seed=seed, **scene_params)
    if res.failures > max_failures:
        raise AssertionError(f"{res}: {res.failures} of {res.trials} trials failed (allowed {max_failures}); "
                             f"first: {res.message}")
    if isinstance(against, str) and against == "bound":
        if not abs(res.ratio - 1.0) <= k * res.se:
            raise AssertionError(
                f"{res}: expected E / E_KCR within {k:g} standard errors of 1 "
                f"([{1 - k * res.se:.4f}, {1 + k * res.se:.4f}]), got {res.ratio:.4f}"
            )
        return res
    ref = efficiency(against, scene, sigma=res.sigma, trials=trials, seed=seed, **scene_params)
    if ref.failures:
        raise AssertionError(f"reference {ref}: {ref.failures} trials failed; first: {ref.message}")
    d, se = res.paired_difference(ref)
    floor = _PAIRED_ROUNDOFF * float(np.nanmean(ref.sq_error)) / float(ref.kcr_sq.mean())
    if not d <= k * se + floor:
        raise AssertionError(
            f"{res}: expected no significant loss against {ref.estimator} on the same draws, got a mean "
            f"|Δq|^2 excess of {d:.4g} +- {se:.4g} bound units ({d / se if se > 0 else float('inf'):.1f} SE > {k:g}); "
            f"{ref.estimator}: E / E_KCR = {ref.ratio:.4f} +- {ref.se:.4f}"
        )
    return res
