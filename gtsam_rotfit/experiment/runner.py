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

from .batched import BATCHED, run_batched
from .config import ExperimentConfig, estimator
from .results import ExperimentResults

__all__ = ["run_experiment", "versions"]

# Trials per work unit (whole blocks of one noise level): the batched
# estimators' cost per trial falls with the stack's size (their per-call
# overhead), and 32 units of the default 8 x 1000 trials still keep two
# workers busy to the end.
_UNIT_TRIALS = 250


def _estimators(config: ExperimentConfig, extra) -> tuple:
    """The run's estimators: ``config.methods``, ``config.estimators`` and
    ``extra`` (run_experiment's ``estimators``), as NamedEstimators with
    distinct names."""
    from .peers import resolve

    out = [resolve(m) for m in config.methods] + [resolve(e) for e in config.estimators]
    if extra is not None:
        items = extra.items() if isinstance(extra, dict) else ((None, e) for e in extra)
        out += [resolve(e, name) for name, e in items]
    names = [e.name for e in out]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"Expected at least one estimator, with distinct names, got {names!r}")
    reserved = sorted(set(names) & {"setup", "data", "ellipsoid", "summary"})  # the timing's phases
    if reserved:
        raise ValueError(f"Expected estimator names other than the timing phases, got {reserved}")
    return tuple(out)


def _quat_error_sq(q_hat: np.ndarray, q_bar: np.ndarray) -> float:
    dq = q_hat - (q_bar @ q_hat) * q_bar  # eq. (48): P_q̄ q̂
    return float(dq @ dq)


@dataclass
class _Block:
    sigma_index: int
    start: int
    sq_error: np.ndarray      # (n, M), NaN where the estimator failed
    chi2: np.ndarray          # (n, M)  2J
    iterations: np.ndarray    # (n, M)
    converged: np.ndarray     # (n, M)
    failed: np.ndarray        # (n, M)
    messages: dict            # name -> first failure of this block
    kcr_sq_sum: float         # sum over the block's trials of tr M̄^- (per-trial geometry), else NaN
    ellipsoid_ss: np.ndarray  # (2N, 3) sums over trials of squared errors along the viewing axes
    times: dict


def _one_trial(est, args, svd_R):
    """Run one estimator on one trial: (q̂, 2J, iterations, converged, R̂).

    Built-in estimators return a RotationEstimate, whose q and cost are used
    as they are; any other output goes through :func:`peers.as_rotation`, and
    its 2J is the ML cost at that rotation (eq. 7) unless it reports a cost."""
    from ..core.results import RotationEstimate
    from ..core.rotation import matrix_to_quat
    from .peers import as_rotation

    if est.spec == "gtsam-lm":
        # Started from the SVD estimate, not from FNS (fit_rotation's default):
        # LM then minimizes J on its own, so that its agreement with FNS is a
        # test, not a copy.
        out = est.func(*args, initial=svd_R)
    else:
        out = est(*args)
    if isinstance(out, RotationEstimate):
        return np.asarray(out.q), 2.0 * out.cost, out.iterations, out.converged, out.R
    R = as_rotation(out, est.name)
    cost = getattr(out, "cost", None)
    if cost is None:
        from ..core.validation import validate_pairs
        from ..estimators.cost import cost as ml_cost

        cost = ml_cost(validate_pairs(*args, check_geometry=False), R)
    return (matrix_to_quat(R), 2.0 * float(cost), int(getattr(out, "iterations", 0)),
            bool(getattr(out, "converged", True)), R)


def _draw_blocks(source, sigma, blocks):
    """The draws of consecutive blocks [(start, n, seed), ...], each from its
    own generator, as one draw of all their trials (the arrays of each
    draw's fields concatenated along the trials)."""
    draws = [source.draw(sigma, n, np.random.default_rng(seed)) for _, n, seed in blocks]
    if len(draws) == 1:
        return draws[0]
    from types import SimpleNamespace

    fields = [k for k in ("r", "r_prime", "cov", "cov_prime", "points", "points_prime", "R", "kcr_sq")
              if getattr(draws[0], k, None) is not None]
    return SimpleNamespace(**{k: np.concatenate([getattr(x, k) for x in draws]) for k in fields})


def _run_block(source, estimators, sigma_index, sigma, blocks) -> _Block:
    """The trials of the consecutive blocks [(start, n, seed), ...] of noise
    level ``sigma`` (one work unit). An estimator that raises, or returns no
    rotation, is recorded as failed in that trial."""
    from ..core.exceptions import ConvergenceWarning
    from ..core.rotation import matrix_to_quat

    t0 = time.perf_counter()
    fixed = getattr(source, "fixed_geometry", True)
    truth = source.truth() if fixed else None
    d = _draw_blocks(source, sigma, blocks)
    start = blocks[0][0]
    n = d.r.shape[0]
    times = {"data": time.perf_counter() - t0}
    R_true = getattr(d, "R", None)
    q_bars = [matrix_to_quat(R) for R in R_true] if R_true is not None else [matrix_to_quat(truth.R)] * n
    M = len(estimators)
    sq = np.full((n, M), np.nan)
    chi2 = np.full((n, M), np.nan)
    iters = np.zeros((n, M), dtype=int)
    conv = np.zeros((n, M), dtype=bool)
    failed = np.zeros((n, M), dtype=bool)
    messages: dict = {}
    tm = np.zeros(M)
    batched = [k for k, est in enumerate(estimators) if est.spec in BATCHED]
    svd_Rs = None
    with warnings.catch_warnings():
        # Non-convergence is recorded per trial in `converged`, not shouted per trial.
        warnings.simplefilter("ignore", ConvergenceWarning)
        for k in batched:  # all trials of the block in one call (experiment.batched)
            t1 = time.perf_counter()
            out = run_batched(estimators[k].spec, d, start)
            ok = ~out.failed
            sq[ok, k] = [_quat_error_sq(out.q[t], q_bars[t]) for t in np.flatnonzero(ok)]
            chi2[ok, k], iters[ok, k], conv[ok, k] = out.chi2[ok], out.iterations[ok], out.converged[ok]
            failed[:, k] = out.failed
            if out.message is not None:
                messages.setdefault(estimators[k].name, out.message)
            if estimators[k].spec == "svd":
                svd_Rs = out.R
            tm[k] += time.perf_counter() - t1
        for t in range(n):
            args = (d.r[t], d.r_prime[t], d.cov[t], d.cov_prime[t])
            svd_R = None if svd_Rs is None or np.isnan(svd_Rs[t]).any() else svd_Rs[t]
            for k, est in enumerate(estimators):
                if k in batched:
                    continue
                t1 = time.perf_counter()
                try:
                    if est.spec == "gtsam-lm" and svd_R is None:
                        svd_R = np.asarray(estimator("svd")(args[0], args[1]).R)
                    q, c2, it, ok, R = _one_trial(est, args, svd_R)
                    if est.spec == "svd":
                        svd_R = np.asarray(R)
                    sq[t, k] = _quat_error_sq(q, q_bars[t])
                    chi2[t, k], iters[t, k], conv[t, k] = c2, it, ok
                except Exception as exc:  # noqa: BLE001 - a failing estimator is recorded, not fatal
                    failed[t, k] = True
                    messages.setdefault(est.name, f"trial {start + t}: {type(exc).__name__}: {exc}")
                tm[k] += time.perf_counter() - t1
    for k, est in enumerate(estimators):
        times[est.name] = float(tm[k])
    kcr_sq_sum = float(np.sum(d.kcr_sq)) if getattr(d, "kcr_sq", None) is not None else float("nan")
    t2 = time.perf_counter()
    ss = np.zeros((2 * d.r.shape[1], 3))
    if truth is not None and truth.axes is not None:
        e = np.concatenate([d.r - truth.points, d.r_prime - truth.points_prime], axis=1)  # (n, 2N, 3)
        A = np.concatenate([truth.axes, truth.axes_prime], axis=0)                        # (2N, 3, 3)
        proj = np.einsum("tai,aki->tak", e, A)
        ss = (proj * proj).sum(axis=0)
    times["ellipsoid"] = time.perf_counter() - t2
    return _Block(sigma_index, start, sq, chi2, iters, conv, failed, messages, kcr_sq_sum, ss, times)


def _rms_and_se(sq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E = sqrt(mean e^2) (eq. 49) over axis -2 and its standard error by the
    delta method, SE(E) = SE(mean e^2) / (2E); failed trials (NaN) are left out."""
    if np.isnan(sq).any():
        T = (~np.isnan(sq)).sum(axis=-2)
        with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-failed cells: NaN
            ms = np.nanmean(sq, axis=-2)
            se_ms = np.nanstd(sq, axis=-2, ddof=1) / np.sqrt(T)
        E = np.sqrt(ms)
        with np.errstate(divide="ignore", invalid="ignore"):
            return E, np.where(E > 0, se_ms / (2.0 * E), np.where(np.isnan(E), np.nan, 0.0))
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



def run_experiment(config: ExperimentConfig | None = None, *, estimators=None, rng: np.random.Generator | None = None,
                   jobs: int = 1, progress=None, source=None, executor=None) -> ExperimentResults:
    """Run the Monte Carlo experiment of section 7 (or on another standard scene).

    Parameters
    ----------
    config : ExperimentConfig, optional
        Defaults: the paper's setting (8 noise levels 0.25-2 px, 1000 trials,
        SVD, renormalization, FNS and the GTSAM factor, the paper's scene).
    estimators : sequence or dict, optional
        Your estimators, run after ``config.methods`` and ``config.estimators``:
        callables ``f(r, r_prime, cov, cov_prime)`` returning a rotation (3x3
        matrix, RotationEstimate, gtsam.Rot3, scipy Rotation or scalar-first
        quaternion), method names, or ``"NAME=package.module:function"``; a
        dict gives the names. A callable is named by its ``__name__``. With
        ``jobs > 1`` each must be importable by name (a module-level function),
        as the workers import it again. A trial in which one raises or returns
        no rotation is recorded as failed (``trial_failed``), not fatal.
    rng : numpy.random.Generator, optional
        Source of all randomness; default ``numpy.random.default_rng(config.seed)``.
        Each block of ``config.block`` trials gets a seed drawn from it, so the
        results depend neither on ``jobs`` nor on which estimators run.
    jobs : int
        Worker processes (1: run in this process). They are started with
        ``spawn`` (not ``fork``, which is unsafe once GTSAM's thread pool runs),
        so a script calling this with ``jobs > 1`` needs the usual
        ``if __name__ == "__main__":`` guard.
    progress : callable(done, total), optional
        Called after each work unit (up to 250 trials of one noise level,
        whole blocks), as the units come back.
    source : object, optional
        Data source with ``truth()``, ``draw(sigma, n, rng)`` and ``describe()``
        (default: the config's scene, :func:`gtsam_rotfit.experiment.scenes.source_for`);
        must be picklable for ``jobs > 1``. A source with ``fixed_geometry =
        False`` draws its truth per trial (``R`` and ``kcr_sq`` in the draw).
    executor : concurrent.futures.Executor, optional
        Runs the work units instead of ``jobs`` local processes: any
        Executor (a process or thread pool, a Dask cluster's
        ``distributed.Client(address).get_executor()``). A unit is a plain
        picklable call (the source, the estimators by name, the noise
        level, the blocks' trial ranges and seeds); the results do not
        depend on where it runs. A unit that raises is reported (its
        trials failed for every estimator, with the error in
        ``failure_messages``) and the others are kept.

    Returns
    -------
    ExperimentResults
    """
    from ..estimators.kcr import kcr_bound
    from .scenes import source_for

    config = ExperimentConfig() if config is None else config
    if not isinstance(config, ExperimentConfig):
        raise ValueError(f"Expected `config` to be an ExperimentConfig, got {type(config).__name__}")
    if int(jobs) != jobs or jobs < 1:
        raise ValueError(f"Expected `jobs` to be a positive integer, got {jobs!r}")
    jobs = int(jobs)
    ests = _estimators(config, estimators)
    if jobs > 1 or executor is not None:
        lost = [e.name for e in ests if e.spec is None]
        if lost:
            raise ValueError(
                f"Expected estimators importable by name for jobs > 1 or an executor (module-level functions), "
                f"got {lost}: define them at module level, or run with jobs=1"
            )
    if rng is None:
        rng = np.random.default_rng(config.seed)
    wall0 = time.perf_counter()
    source = source_for(config) if source is None else source
    t0 = time.perf_counter()
    fixed = getattr(source, "fixed_geometry", True)
    truth = source.truth() if fixed else None
    describe = source.describe()
    setup_time = time.perf_counter() - t0

    S, T, M = len(config.sigmas), config.trials, len(ests)
    names = tuple(e.name for e in ests)
    starts = list(range(0, T, config.block))
    seeds = rng.integers(0, 2**63 - 1, size=(S, len(starts)))
    blocks = [(st, min(config.block, T - st), int(seeds[i, j])) for i in range(S) for j, st in enumerate(starts)]
    # a work unit: up to _UNIT_TRIALS consecutive trials (whole blocks) of one noise level, whose
    # batched estimators take them in one call; each block keeps its own seed
    per = max(1, _UNIT_TRIALS // config.block)
    units = [(i, s, blocks[i * len(starts):(i + 1) * len(starts)][k:k + per])
             for i, s in enumerate(config.sigmas) for k in range(0, len(starts), per)]
    sq = np.empty((S, T, M))
    chi2 = np.empty((S, T, M))
    iters = np.empty((S, T, M), dtype=int)
    conv = np.empty((S, T, M), dtype=bool)
    failed = np.zeros((S, T, M), dtype=bool)
    messages: dict = {}
    kcr_sq = np.zeros(S)
    N = truth.points.shape[0] if truth is not None else None
    ss = None
    phases: dict = {"setup": setup_time}

    def take(b: _Block):
        nonlocal ss, N
        sl = slice(b.start, b.start + b.sq_error.shape[0])
        sq[b.sigma_index, sl] = b.sq_error
        chi2[b.sigma_index, sl] = b.chi2
        iters[b.sigma_index, sl] = b.iterations
        conv[b.sigma_index, sl] = b.converged
        failed[b.sigma_index, sl] = b.failed
        for k, v in b.messages.items():
            messages.setdefault(k, v)
        kcr_sq[b.sigma_index] += b.kcr_sq_sum
        if ss is None:
            ss = np.zeros((S,) + b.ellipsoid_ss.shape)
            N = b.ellipsoid_ss.shape[0] // 2
        ss[b.sigma_index] += b.ellipsoid_ss
        for k, v in b.times.items():
            phases[k] = phases.get(k, 0.0) + v

    ran_on = jobs if executor is None else type(executor).__name__  # for the timing record

    def lost(u, exc):
        """A unit that raised: its trials failed for every estimator, the rest kept."""
        i, _, bl = u
        sl = slice(bl[0][0], bl[-1][0] + bl[-1][1])
        sq[i, sl] = chi2[i, sl] = np.nan
        iters[i, sl], conv[i, sl], failed[i, sl] = 0, False, True
        for name in names:
            messages.setdefault(name, f"trials {sl.start}-{sl.stop - 1} of sigma {config.sigmas[i]:g}: "
                                      f"the work unit failed: {type(exc).__name__}: {exc}")

    done = 0
    if progress is not None:
        progress(0, len(units))
    if executor is None and jobs == 1:
        for u in units:
            take(_run_block(source, ests, *u))
            done += 1
            if progress is not None:
                progress(done, len(units))
    else:
        from concurrent.futures import as_completed

        pool = None
        if executor is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # spawn, not fork: GTSAM's thread pool must not be forked mid-flight.
            # The estimators travel by name (NamedEstimator pickles as its spec).
            pool = executor = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
        try:
            futs = {executor.submit(_run_block, source, ests, *u): u for u in units}
            for f in as_completed(futs):
                try:
                    take(f.result())
                except Exception as exc:  # noqa: BLE001 - a failed unit is reported, the others kept
                    lost(futs[f], exc)
                done += 1
                if progress is not None:
                    progress(done, len(units))
        finally:
            if pool is not None:
                pool.shutdown()

    t1 = time.perf_counter()
    sig = np.array(config.sigmas)
    if truth is not None:
        kcr1 = kcr_bound(truth.points, truth.points_prime, truth.V0, truth.V0_prime, truth.R).rms
        kcr = sig * kcr1  # eq. (50): E_KCR scales with sigma (cov = sigma^2 V0)
    else:
        kcr = np.sqrt(kcr_sq / T)  # eq. (50) per trial, averaged: E_KCR = sqrt(mean tr M̄^-)
    rms, rms_se = _rms_and_se(sq)
    if truth is not None and truth.axes is not None:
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
    if truth is not None:
        scene.update({"points": truth.points.tolist(), "points_prime": truth.points_prime.tolist(),
                      "R": truth.R.tolist(), "V0": truth.V0.tolist(), "V0_prime": truth.V0_prime.tolist()})
    scene.setdefault("scene", config.scene_name)
    cfg = config.to_dict()
    cfg["estimators"] = [f"{e.name}={e.spec}" if e.spec else f"{e.name}=<not importable>"
                         for e in ests[len(config.methods):]]
    timing = {"wall": time.perf_counter() - wall0, "jobs": ran_on,
              "phases": {k: round(v, 4) for k, v in phases.items()},
              "per_trial_ms": {m: round(1e3 * phases[m] / (S * T), 4) for m in names}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-failed cells: NaN
        mean_chi2 = np.nanmean(chi2, axis=1) if failed.any() else chi2.mean(axis=1)
    return ExperimentResults(
        config=cfg, versions=versions(), sigmas=sig, methods=names, n_points=int(N),
        kcr=kcr, rms=rms, rms_se=rms_se, mean_chi2=mean_chi2, converged=conv.mean(axis=1),
        ellipsoid_predicted=predicted, ellipsoid_measured=measured, ellipsoid_measured_se=measured_se,
        timing=timing, scene=scene, sq_error=sq, chi2=chi2, iterations=iters, trial_converged=conv,
        failures=failed.sum(axis=1), trial_failed=failed, failure_messages=messages,
    )
