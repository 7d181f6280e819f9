"""The runner of the experiment: trials in blocks (optionally in worker
processes), the RMS error (eq. 49) and its standard error, the KCR bound (eq.
50) and the error-ellipsoid ratios."""

from __future__ import annotations

import math
import platform
import sys
import time
import warnings
from dataclasses import dataclass

import numpy as np

from .config import ExperimentConfig, estimator
from .results import ExperimentResults
from .source import StereoSource

__all__ = ["run_experiment", "versions"]


def _quat_error_sq(q_hat: np.ndarray, q_bar: np.ndarray) -> float:
    dq = q_hat - (q_bar @ q_hat) * q_bar  # eq. (48): P_q̄ q̂
    return float(dq @ dq)


@dataclass
class _Block:
    sigma_index: int
    start: int
    sq_error: np.ndarray      # (n, M)
    chi2: np.ndarray          # (n, M)  2J
    iterations: np.ndarray    # (n, M)
    converged: np.ndarray     # (n, M)
    ellipsoid_ss: np.ndarray  # (2N, 3) sums over trials of squared errors along the viewing axes
    times: dict


def _run_block(source, methods, sigma_index, sigma, start, n, seed) -> _Block:
    """Trials [start, start + n) of noise level ``sigma``."""
    from ..core.rotation import matrix_to_quat

    t0 = time.perf_counter()
    truth = source.truth()
    rng = np.random.default_rng(seed)
    d = source.draw(sigma, n, rng)
    times = {"data": time.perf_counter() - t0}
    q_bar = matrix_to_quat(truth.R)
    fns_ = [estimator(m) for m in methods]
    M = len(methods)
    sq = np.empty((n, M))
    chi2 = np.empty((n, M))
    iters = np.empty((n, M), dtype=int)
    conv = np.empty((n, M), dtype=bool)
    tm = np.zeros(M)
    with warnings.catch_warnings():
        # Non-convergence is recorded per trial in `converged`, not shouted per trial.
        from ..core.exceptions import ConvergenceWarning

        warnings.simplefilter("ignore", ConvergenceWarning)
        for t in range(n):
            args = (d.r[t], d.r_prime[t], d.cov[t], d.cov_prime[t])
            svd_R = None
            for k, f in enumerate(fns_):
                t1 = time.perf_counter()
                if methods[k] == "gtsam-lm":
                    # Started from the SVD estimate, not from FNS (fit_rotation's
                    # default): LM then minimizes J on its own, so that its
                    # agreement with FNS is a test, not a copy.
                    if svd_R is None:
                        svd_R = np.asarray(estimator("svd")(args[0], args[1]).R)
                    est = f(*args, initial=svd_R)
                else:
                    est = f(*args)
                    if methods[k] == "svd":
                        svd_R = np.asarray(est.R)
                tm[k] += time.perf_counter() - t1
                sq[t, k] = _quat_error_sq(np.asarray(est.q), q_bar)
                chi2[t, k] = 2.0 * est.cost
                iters[t, k] = est.iterations
                conv[t, k] = est.converged
    for k, m in enumerate(methods):
        times[m] = float(tm[k])
    t2 = time.perf_counter()
    ss = np.zeros((2 * truth.points.shape[0], 3))
    if truth.axes is not None:
        e = np.concatenate([d.r - truth.points, d.r_prime - truth.points_prime], axis=1)  # (n, 2N, 3)
        A = np.concatenate([truth.axes, truth.axes_prime], axis=0)                        # (2N, 3, 3)
        proj = np.einsum("tai,aki->tak", e, A)
        ss = (proj * proj).sum(axis=0)
    times["ellipsoid"] = time.perf_counter() - t2
    return _Block(sigma_index, start, sq, chi2, iters, conv, ss, times)



def _rms_and_se(sq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E = sqrt(mean e^2) (eq. 49) over axis -2 and its standard error by the
    delta method, SE(E) = SE(mean e^2) / (2E)."""
    T = sq.shape[-2]
    ms = sq.mean(axis=-2)
    E = np.sqrt(ms)
    se_ms = sq.std(axis=-2, ddof=1) / math.sqrt(T)
    with np.errstate(divide="ignore", invalid="ignore"):
        se = np.where(E > 0, se_ms / (2.0 * E), 0.0)
    return E, se


def _ellipsoid_ratios(std: np.ndarray) -> np.ndarray:
    """Mean semi-axes (vertical, horizontal, depth) over points, normalized to vertical = 1."""
    mean = std.mean(axis=0)
    return mean / mean[0]



def versions() -> dict:
    """Versions of the packages that shape the results (without importing them)."""
    from importlib import metadata

    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("gtsam_rotfit", "numpy", "scipy", "gtsam", "opencv-python-headless", "matplotlib"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out



def run_experiment(config: ExperimentConfig | None = None, *, rng: np.random.Generator | None = None,
                   jobs: int = 1, progress=None, source=None) -> ExperimentResults:
    """Run the Monte Carlo experiment of section 7.

    Parameters
    ----------
    config : ExperimentConfig, optional
        Defaults: the paper's setting (8 noise levels 0.25-2 px, 1000 trials,
        SVD, renormalization, FNS and the GTSAM factor).
    rng : numpy.random.Generator, optional
        Source of all randomness; default ``numpy.random.default_rng(config.seed)``.
        Each block of ``config.block`` trials gets a seed drawn from it, so the
        results do not depend on ``jobs``.
    jobs : int
        Worker processes (1: run in this process). They are started with
        ``spawn`` (not ``fork``, which is unsafe once GTSAM's thread pool runs),
        so a script calling this with ``jobs > 1`` needs the usual
        ``if __name__ == "__main__":`` guard.
    progress : callable(done, total), optional
        Called after each block of trials.
    source : object, optional
        Data source with ``truth()``, ``draw(sigma, n, rng)`` and ``describe()``
        (default :class:`StereoSource` from the config); must be picklable for
        ``jobs > 1``.

    Returns
    -------
    ExperimentResults
    """
    from ..estimators.kcr import kcr_bound

    config = ExperimentConfig() if config is None else config
    if not isinstance(config, ExperimentConfig):
        raise ValueError(f"Expected `config` to be an ExperimentConfig, got {type(config).__name__}")
    if int(jobs) != jobs or jobs < 1:
        raise ValueError(f"Expected `jobs` to be a positive integer, got {jobs!r}")
    jobs = int(jobs)
    if rng is None:
        rng = np.random.default_rng(config.seed)
    wall0 = time.perf_counter()
    source = StereoSource.from_config(config) if source is None else source
    t0 = time.perf_counter()
    truth = source.truth()
    describe = source.describe()
    setup_time = time.perf_counter() - t0

    S, T, M = len(config.sigmas), config.trials, len(config.methods)
    starts = list(range(0, T, config.block))
    seeds = rng.integers(0, 2**63 - 1, size=(S, len(starts)))
    units = [(i, s, st, min(config.block, T - st), int(seeds[i, j]))
             for i, s in enumerate(config.sigmas) for j, st in enumerate(starts)]
    sq = np.empty((S, T, M))
    chi2 = np.empty((S, T, M))
    iters = np.empty((S, T, M), dtype=int)
    conv = np.empty((S, T, M), dtype=bool)
    ss = np.zeros((S, 2 * truth.points.shape[0], 3))
    phases: dict = {"setup": setup_time}

    def take(b: _Block):
        sl = slice(b.start, b.start + b.sq_error.shape[0])
        sq[b.sigma_index, sl] = b.sq_error
        chi2[b.sigma_index, sl] = b.chi2
        iters[b.sigma_index, sl] = b.iterations
        conv[b.sigma_index, sl] = b.converged
        ss[b.sigma_index] += b.ellipsoid_ss
        for k, v in b.times.items():
            phases[k] = phases.get(k, 0.0) + v

    done = 0
    if progress is not None:
        progress(0, len(units))
    if jobs == 1:
        for u in units:
            take(_run_block(source, config.methods, *u))
            done += 1
            if progress is not None:
                progress(done, len(units))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn, not fork: GTSAM's thread pool must not be forked mid-flight.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as ex:
            futs = [ex.submit(_run_block, source, config.methods, *u) for u in units]
            for f in as_completed(futs):
                take(f.result())
                done += 1
                if progress is not None:
                    progress(done, len(units))

    t1 = time.perf_counter()
    sig = np.array(config.sigmas)
    kcr1 = kcr_bound(truth.points, truth.points_prime, truth.V0, truth.V0_prime, truth.R).rms
    kcr = sig * kcr1  # eq. (50): E_KCR scales with sigma (cov = sigma^2 V0)
    rms, rms_se = _rms_and_se(sq)
    N = truth.points.shape[0]
    if truth.axes is not None:
        A = np.concatenate([truth.axes, truth.axes_prime], axis=0)
        V = np.concatenate([truth.V0, truth.V0_prime], axis=0)
        pred_std = np.sqrt(np.einsum("aki,aij,akj->ak", A, V, A))  # semi-axes along (v, h, d), sigma = 1
        predicted = _ellipsoid_ratios(pred_std)
        meas_std = np.sqrt(ss / T) / sig[:, None, None]  # (S, 2N, 3)
        mean = meas_std.mean(axis=1)                      # (S, 3)
        # Each per-point sample std from T Gaussian errors has relative SE 1/sqrt(2T);
        # the points' noises are independent, so the mean's SE adds in quadrature.
        se_mean = np.sqrt((meas_std**2).sum(axis=1) / (2 * T)) / meas_std.shape[1]
        measured = mean / mean[:, :1]
        rel = se_mean / mean
        measured_se = measured * np.sqrt(rel**2 + rel[:, :1] ** 2)
        measured_se[:, 0] = 0.0
    else:
        predicted = np.full(3, np.nan)
        measured = measured_se = np.full((S, 3), np.nan)
    phases["summary"] = time.perf_counter() - t1
    scene = dict(describe)
    scene.update({"points": truth.points.tolist(), "points_prime": truth.points_prime.tolist(),
                  "R": truth.R.tolist(), "V0": truth.V0.tolist(), "V0_prime": truth.V0_prime.tolist()})
    timing = {"wall": time.perf_counter() - wall0, "jobs": jobs,
              "phases": {k: round(v, 4) for k, v in phases.items()},
              "per_trial_ms": {m: round(1e3 * phases[m] / (S * T), 4) for m in config.methods}}
    return ExperimentResults(
        config=config.to_dict(), versions=versions(), sigmas=sig, methods=tuple(config.methods), n_points=N,
        kcr=kcr, rms=rms, rms_se=rms_se, mean_chi2=chi2.mean(axis=1), converged=conv.mean(axis=1),
        ellipsoid_predicted=predicted, ellipsoid_measured=measured, ellipsoid_measured_se=measured_se,
        timing=timing, scene=scene, sq_error=sq, chi2=chi2, iterations=iters, trial_converged=conv,
    )

