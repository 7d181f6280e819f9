"""The pixel noise level sigma of a stereo camera, estimated from the data.

Its names are re-exported from :mod:`gtsam_rotfit.stereo`.

Model
-----
Each observed pixel coordinate is the true one plus independent Gaussian
noise of standard deviation sigma (the model of :mod:`gtsam_rotfit.stereo`).
The optimal correction (:func:`gtsam_rotfit.stereo.correct_matches`,
:func:`gtsam_rotfit.stereo.triangulate`) moves a correspondence (x, x') by the
least squared displacement onto the epipolar constraint; to first order its
``squared_error`` e_a satisfies

    e_a / sigma^2 ~ chi-square(1)                                        (1)

(the four coordinates carry four noise components; the constraint is one
equation, so one component is observed). For a rectified rig e_a is
(y - y')^2 / 2.

Estimator (trimmed second moment)
---------------------------------
A median- or MAD-based scale is zero for integer keypoints: on a rectified
rig y - y' is an integer, mostly 0. The second moment is not: it is the
estimator used here, trimmed to resist outliers. With c the ``trim``
quantile of chi-square(1) (default 0.99, c = 6.63) and X ~ chi-square(1),

    E[X | X <= c] = P(chi2_3 <= c) / P(chi2_1 <= c) =: kappa(c)          (2)

(integrate x f_1(x) = f_3(x), the chi-square densities). The estimate is the
fixed point of

    s^2 <- mean{ e_a : e_a <= c s^2 } / kappa(c)                         (3)

started from s^2 = mean of the smaller half of e_a divided by the matching
kappa (a start robust to up to ~50% outliers). Without outliers (3) is
consistent; outliers beyond c s^2 have no influence. The price is
efficiency: the relative standard deviation of s is about sqrt(0.8 / n)
(Monte Carlo, 300 x n = 2000: 0.020), against sqrt(0.5 / n) for the plain
second moment of Gaussian data.

Quantized keypoints
-------------------
Detectors such as ORB or FAST return integer pixels. Rounding adds an error
uniform on [-1/2, 1/2] per coordinate, independent of the Gaussian noise when
the true sub-pixel positions are spread over the pixel, with variance 1/12
(Sheppard's correction). The observed coordinates then have the noise
variance

    sigma_eff^2 = sigma^2 + 1/12                                          (4)

and (1) holds approximately with sigma_eff (the sum of a Gaussian and a
uniform is close to Gaussian once sigma >~ 0.3 px; the trimming in (3)
assumes the Gaussian tail, which leaves a bias of +2% at sigma = 0.3 px and
+1.3% at 0.6 px (Monte Carlo); below ~0.2 px the rounding dominates and the
floor below applies). Chosen here: the
returned ``sigma`` is sigma_eff, the noise of the pixels as given -- the one
to pass to :func:`~gtsam_rotfit.stereo.triangulate` for those pixels -- and
``sigma_continuous`` = sqrt(max(sigma_eff^2 - 1/12, 0)) is the noise before
rounding. With ``quantized`` the estimate is floored at sqrt(1/12) = 0.289 px
(rounding alone gives that much; a smaller estimate is sampling noise).
``quantized="auto"`` detects integer pixels (all four coordinates integral).

Rectified rigs: a systematic vertical misalignment
--------------------------------------------------
On a rectified rig the signed residual is d_a = (y_a - y'_a) / sqrt(2)
(d_a^2 = e_a). Real rectifications are not perfect: on the KITTI snippets a
smooth function of the image position (and of the frame) holds most of the
vertical disparity -- a quadratic surface in (x, y) removes about 70% of
its variance. That part is a calibration error, not pixel noise, and a
trimmed second moment of the raw residuals would count it as noise.
:func:`estimate_noise_level_rectified` fits a polynomial trend p(x, y) of
``degree`` (default 2, 6 coefficients) to d_a by least squares on the
trimmed set (iterated with the estimate), and estimates sigma from
d_a - p(x_a, y_a) with the degrees-of-freedom correction n / (n - k) for the
k fitted coefficients.

Gross mismatches
----------------
A correspondence is flagged when e_a / sigma^2 exceeds the ``flag_probability``
quantile of chi-square(1) (default 0.999, 10.83): a wrong stereo match lies
off the epipolar line by far more than the noise.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from ..core.exceptions import ConvergenceWarning

__all__ = ["NoiseLevel", "estimate_noise_level", "estimate_noise_level_rectified", "QUANTIZATION_VARIANCE"]

# Variance of the rounding error, uniform on [-1/2, 1/2] (pixels^2).
QUANTIZATION_VARIANCE = 1.0 / 12.0
_MAX_ITER = 100
# fixed point (3) converges linearly; stop when s^2 moves by less than this
# relative amount (far below its sampling error sqrt(2/n) for any n < 1e18)
_REL_TOL = 1e-9


def _chi2():
    # scipy is imported on first use: gtsam_rotfit.stereo (which re-exports this
    # module) is imported by the package root, which stays light
    from scipy.stats import chi2

    return chi2


def _kappa(c: float) -> float:
    """E[X | X <= c] for X ~ chi-square(1), eq. (2)."""
    chi2 = _chi2()
    return float(chi2.cdf(c, 3) / chi2.cdf(c, 1))


@dataclass(frozen=True, eq=False)
class NoiseLevel:
    """The estimated pixel noise of stereo correspondences.

    Attributes
    ----------
    sigma : float
        Standard deviation (pixels) of the noise of each coordinate of the
        pixels as given (including rounding when ``quantized``): pass it to
        :func:`gtsam_rotfit.stereo.triangulate`.
    sigma_continuous : float
        The noise before rounding, sqrt(max(sigma^2 - 1/12, 0)) when
        ``quantized``, else ``sigma``.
    quantized : bool
        Whether the pixels were treated as integer-rounded.
    chi2 : ndarray, shape (N,)
        squared_error / sigma^2, chi-square(1) for correct matches.
    outliers : ndarray of bool, shape (N,)
        Gross mismatches: ``chi2`` above the ``flag_probability`` quantile.
    n_used : int
        Correspondences inside the trimming bound at the estimate.
    iterations : int
        Fixed-point iterations of eq. (3).
    converged : bool
    message : str
    trend_rms : float
        RMS (pixels) of the systematic trend removed from the signed
        residuals (:func:`estimate_noise_level_rectified`; 0 otherwise).
    """

    sigma: float
    sigma_continuous: float
    quantized: bool
    chi2: np.ndarray
    outliers: np.ndarray
    n_used: int
    iterations: int
    converged: bool
    message: str
    trend_rms: float = 0.0


def _as_squared_error(e) -> np.ndarray:
    try:
        a = np.array(e, dtype=np.float64).reshape(-1) if np.ndim(e) <= 1 else None
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"Expected `squared_error` to be a numeric array of shape (N,), got {type(e).__name__}") from exc
    if a is None:
        raise ValueError(f"Expected `squared_error` of shape (N,), got shape {np.shape(e)}")
    if a.size < 2:
        raise ValueError(f"Expected at least 2 squared errors to estimate a noise level, got {a.size}")
    if not (np.isfinite(a).all() and (a >= 0).all()):
        i = int(np.argmax(~np.isfinite(a) | (a < 0)))
        raise ValueError(f"Expected finite non-negative squared errors (pixels^2), got {a[i]} at index {i}")
    return a


def _is_integral(pixels) -> bool:
    return all(np.array_equal(np.asarray(p), np.round(np.asarray(p))) for p in pixels)


def estimate_noise_level(
    squared_error,
    *,
    quantized: bool | str = False,
    pixels=None,
    trim: float = 0.99,
    flag_probability: float = 0.999,
) -> NoiseLevel:
    """Robust estimate of the pixel noise sigma from optimal-correction residuals.

    Parameters
    ----------
    squared_error : array-like, shape (N,)
        Minimized squared displacements (pixels^2) of the correspondences,
        ``correct_matches(...).squared_error`` or ``triangulate(...).squared_error``
        (undistorted pixels; chi-square(1) times sigma^2 for correct matches).
    quantized : bool or "auto", default False
        Whether the keypoints were rounded to integer pixels (eq. 4 of the
        module docstring). ``"auto"`` needs ``pixels`` and decides from them.
    pixels : sequence of array-like, optional
        The observed pixels, e.g. ``(x1, x2)``; only for ``quantized="auto"``.
    trim : float, default 0.99
        Residuals beyond this quantile of chi-square(1) at the current estimate
        are left out of eq. (3).
    flag_probability : float, default 0.999
        Quantile of chi-square(1) above which a correspondence is flagged.

    Returns
    -------
    NoiseLevel

    Raises
    ------
    ValueError
        On bad input, or if every residual is zero while ``quantized`` is False
        (no noise information: exact or integer data; pass ``quantized=True``).

    Notes
    -----
    The trimmed second moment of the module docstring, eq. (2)-(3); the
    quantization model, eq. (4). Breakdown: the start uses the smaller half of
    the residuals, so fewer than ~50% gross outliers cannot carry the estimate
    away; in practice mismatches with e_a < c s^2 (near the epipolar line)
    are not detectable by this 1-dof test at all and are left to the motion
    estimation.
    """
    e = _as_squared_error(squared_error)
    if not (0.5 < float(trim) < 1.0):
        raise ValueError(f"Expected `trim` in (0.5, 1), got {trim!r}")
    if not (0.0 < float(flag_probability) < 1.0):
        raise ValueError(f"Expected `flag_probability` in (0, 1), got {flag_probability!r}")
    if quantized == "auto":
        if pixels is None:
            raise ValueError("Expected `pixels` (e.g. (x1, x2)) with quantized='auto', got None")
        quantized = _is_integral(pixels)
    elif not isinstance(quantized, (bool, np.bool_)):
        raise ValueError(f"Expected `quantized` to be True, False or 'auto', got {quantized!r}")
    quantized = bool(quantized)

    chi2 = _chi2()
    n = e.size
    # start: the smaller half; X ~ chi2(1) below its median m: E = kappa(m)
    m = float(chi2.ppf(0.5, 1))
    half = np.sort(e)[: max(n // 2, 1)]
    s2 = float(half.mean()) / _kappa(m)
    if not s2 > 0:
        # more than half exactly zero: integer data (or exact). Start from
        # the mean over all (the fixed point then trims outliers).
        s2 = float(e.mean())
    if not s2 > 0:
        if not quantized:
            raise ValueError(
                f"Expected residuals with some noise, got all {n} squared errors exactly 0 "
                "(integer keypoints? pass quantized=True)"
            )
        s2 = QUANTIZATION_VARIANCE
    c = float(chi2.ppf(trim, 1))
    kap = _kappa(c)
    converged = False
    it = 0
    for it in range(1, _MAX_ITER + 1):
        keep = e <= c * s2
        new = float(e[keep].mean()) / kap if keep.any() else s2  # eq. (3)
        if quantized:
            new = max(new, QUANTIZATION_VARIANCE)              # floor, eq. (4)
        done = abs(new - s2) <= _REL_TOL * s2
        s2 = new
        if done:
            converged = True
            break
    keep = e <= c * s2
    sigma = float(np.sqrt(s2))
    sig_c = float(np.sqrt(max(s2 - QUANTIZATION_VARIANCE, 0.0))) if quantized else sigma
    x = e / s2
    x.setflags(write=False)
    flags = x > chi2.ppf(flag_probability, 1)
    flags.setflags(write=False)
    msg = (f"sigma = {sigma:.4g} px from {int(keep.sum())} of {n} residuals (trimmed at chi2_1 {trim:g}); "
           f"{int(flags.sum())} flagged beyond chi2_1 {flag_probability:g}")
    if quantized:
        msg += f"; integer pixels: sigma before rounding {sig_c:.4g} px (sigma^2 - 1/12)"
    if not converged:
        msg += f"; fixed point not reached in {_MAX_ITER} iterations"
        warnings.warn(msg, ConvergenceWarning, stacklevel=2)
    return NoiseLevel(sigma, sig_c, quantized, x, flags, int(keep.sum()), it, converged, msg)


def _design(xy, degree, scale):
    u = xy / scale - 1.0           # about [-1, 1] over the image
    cols = [np.ones(len(u))]
    for d in range(1, degree + 1):
        for i in range(d + 1):
            cols.append(u[:, 0] ** (d - i) * u[:, 1] ** i)
    return np.stack(cols, axis=1)


def estimate_noise_level_rectified(
    x1,
    x2,
    *,
    degree: int = 2,
    quantized: bool | str = False,
    trim: float = 0.99,
    flag_probability: float = 0.999,
    rounds: int = 3,
) -> NoiseLevel:
    """Noise level of a rectified rig from the vertical disparities, with the
    smooth systematic misalignment removed (see the module docstring).

    Parameters
    ----------
    x1, x2 : array-like, shape (N, 2)
        Observed left and right pixels of the correspondences (rectified:
        epipolar lines are the rows).
    degree : int, default 2
        Degree of the polynomial trend in the left pixel position; -1 for no
        trend (then this is :func:`estimate_noise_level` of (y - y')^2 / 2).
    quantized : bool or "auto"
        As in :func:`estimate_noise_level` (``"auto"`` tests x1 and x2).
    trim, flag_probability
        As in :func:`estimate_noise_level`.
    rounds : int, default 3
        Trend fits alternated with the trimmed estimate.

    Returns
    -------
    NoiseLevel
        ``chi2`` and ``outliers`` of the detrended residuals; ``trend_rms``
        the RMS of the removed trend over the kept correspondences.
    """
    a = np.asarray(x1, dtype=float)
    b = np.asarray(x2, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2 or b.shape != a.shape:
        raise ValueError(f"Expected `x1` and `x2` of one shape (N, 2), got {a.shape} and {b.shape}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("Expected finite pixel coordinates in `x1` and `x2`, got NaN or inf")
    if int(degree) != degree or degree < -1:
        raise ValueError(f"Expected `degree` to be an integer >= -1, got {degree!r}")
    if quantized == "auto":
        quantized = _is_integral((a, b))
    d = (a[:, 1] - b[:, 1]) / np.sqrt(2.0)      # signed residual, d^2 = squared_error
    n = len(d)
    k = 0 if degree < 0 else (degree + 1) * (degree + 2) // 2
    if n < max(2 * k, 2) + 2:
        raise ValueError(f"Expected at least {max(2 * k, 2) + 2} correspondences for a degree-{degree} trend, got {n}")
    trend = np.zeros(n)
    est = estimate_noise_level(d**2, quantized=quantized, trim=trim, flag_probability=flag_probability)
    if k:
        chi2 = _chi2()
        scale = np.maximum(np.abs(a).max(axis=0), 1.0) / 2.0
        A = _design(a, degree, scale)
        c = float(chi2.ppf(trim, 1))
        keep = np.ones(n, bool)
        for _ in range(int(rounds)):
            coef, *_ = np.linalg.lstsq(A[keep], d[keep], rcond=None)
            trend = A @ coef
            res2 = (d - trend) ** 2 * (n / (n - k))       # dof correction
            est = estimate_noise_level(res2, quantized=quantized, trim=trim, flag_probability=flag_probability)
            keep = res2 <= c * est.sigma**2
            if keep.sum() <= 2 * k:
                break
        rms = float(np.sqrt(np.mean(trend[keep] ** 2))) if keep.any() else 0.0
        est = NoiseLevel(est.sigma, est.sigma_continuous, est.quantized, est.chi2, est.outliers, est.n_used,
                         est.iterations, est.converged,
                         est.message + f"; degree-{degree} trend of the vertical disparity removed "
                         f"(RMS {rms:.3g} px)", rms)
    return est
