"""The Monte Carlo experiment of section 7 (figures 2-4) as a library.

:func:`run_experiment` runs the trials and returns an :class:`ExperimentResults`
that can be saved (JSON + CSV), loaded again, tabulated and plotted
(:mod:`gtsam_rotfit.plotting`). The command line ``gtsam-rotfit experiment`` is
a thin layer over it.

The data come from a *source* (:class:`StereoSource` by default), which draws
the trials of one noise level at once; any object with the same three methods
(``truth``, ``draw``, ``describe``) can be passed instead, which is how the
tests check the runner against a simulator with known properties.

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

from __future__ import annotations

import csv
import json
import math
import platform
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

__all__ = [
    "ExperimentConfig",
    "ExperimentResults",
    "StereoSource",
    "Truth",
    "Draw",
    "run_experiment",
    "METHODS",
    "METHOD_LABELS",
    "default_sigmas",
]

#: Estimators run by the experiment, by name (the keys of the results).
METHODS = ("svd", "renormalization", "fns", "gtsam-lm")
#: Legend labels, in the paper's words.
METHOD_LABELS = {
    "svd": "isotropic SVD (A.1)",
    "renormalization": "renormalization (A.2)",
    "fns": "FNS (ML)",
    "gtsam-lm": "GTSAM factor (LM)",
}
RESULTS_VERSION = 1


def _true_rotation(axis, angle_deg) -> np.ndarray:
    """Rotation by ``angle_deg`` about ``axis`` (normalized here), via the
    quaternion of eq. (3)-(5)."""
    from ..core.rotation import quat_to_matrix

    half = 0.5 * math.radians(angle_deg)
    l = np.asarray(axis, dtype=float)
    l = l / np.linalg.norm(l)
    return quat_to_matrix(np.concatenate([[math.cos(half)], math.sin(half) * l]))


def default_sigmas() -> tuple[float, ...]:
    """0.25, 0.5, ..., 2.0 pixels (the range of the paper's figure 4)."""
    return tuple(0.25 * k for k in range(1, 9))


# ----------------------------------------------------------------- config
@dataclass(frozen=True)
class ExperimentConfig:
    """Settings of the experiment.

    Parameters
    ----------
    sigmas : tuple of float
        Pixel noise levels (standard deviation per image coordinate).
    trials : int
        Trials per noise level (the paper: 1000).
    seed : int
        Seed of the run's ``numpy.random.Generator`` (recorded in the results).
    methods : tuple of str
        Estimators to run, from :data:`METHODS`.
    axis : tuple of float, shape (3,)
        Rotation axis through the origin (normalized). The paper does not give
        it ("some axis through the origin"); the default is an oblique axis so
        that no rotation component is special.
    angle_deg : float
        Rotation angle, degrees (the paper: 10).
    scene : dict
        Keyword arguments of :func:`gtsam_rotfit.stereo.paper_scene` (grid size,
        curvature, distance, convergence angle, focal length, image size).
    block : int
        Trials per work unit. Each unit draws from its own generator seeded from
        the run's, so the results do not depend on ``jobs``.
    """

    sigmas: tuple = field(default_factory=default_sigmas)
    trials: int = 1000
    seed: int = 0
    methods: tuple = METHODS
    axis: tuple = (1.0, 2.0, 2.0)
    angle_deg: float = 10.0
    scene: dict = field(default_factory=dict)
    block: int = 50

    def __post_init__(self):
        sig = tuple(float(s) for s in np.atleast_1d(np.asarray(self.sigmas, dtype=float)))
        if not sig or not all(math.isfinite(s) and s > 0 for s in sig):
            raise ValueError(f"Expected positive finite `sigmas`, got {list(self.sigmas)!r}")
        object.__setattr__(self, "sigmas", sig)
        if int(self.trials) != self.trials or self.trials < 2:
            raise ValueError(f"Expected `trials` to be an integer >= 2, got {self.trials!r}")
        object.__setattr__(self, "trials", int(self.trials))
        if int(self.block) != self.block or self.block < 1:
            raise ValueError(f"Expected `block` to be a positive integer, got {self.block!r}")
        object.__setattr__(self, "block", int(self.block))
        methods = tuple(self.methods)
        unknown = [m for m in methods if m not in METHODS]
        if unknown or not methods or len(set(methods)) != len(methods):
            raise ValueError(f"Expected distinct `methods` from {', '.join(METHODS)}, got {list(methods)!r}")
        object.__setattr__(self, "methods", methods)
        ax = np.asarray(self.axis, dtype=float)
        if ax.shape != (3,) or not np.isfinite(ax).all() or not np.linalg.norm(ax) > 0:
            raise ValueError(f"Expected `axis` to be a non-zero 3-vector, got {self.axis!r}")
        object.__setattr__(self, "axis", tuple(float(v) for v in ax / np.linalg.norm(ax)))
        if not (math.isfinite(self.angle_deg) and 0 < abs(self.angle_deg) < 180):
            raise ValueError(f"Expected `angle_deg` in (-180, 180) and non-zero, got {self.angle_deg!r}")
        object.__setattr__(self, "scene", dict(self.scene))

    def rotation(self) -> np.ndarray:
        """The true rotation matrix."""
        return _true_rotation(self.axis, self.angle_deg)

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------- sources
@dataclass(frozen=True, eq=False)
class Truth:
    """Noise-free values of one experiment (independent of sigma).

    Attributes
    ----------
    points, points_prime : ndarray, shape (N, 3)
        r̄ and r̄' = R r̄.
    R : ndarray, shape (3, 3)
    V0, V0_prime : ndarray, shape (N, 3, 3)
        Normalized covariances at the true points: cov = sigma^2 V0.
    axes, axes_prime : ndarray, shape (N, 3, 3) or None
        Per point, rows (vertical, horizontal, depth): the axes of the error
        ellipsoid ratios. None if the source has no such notion.
    """

    points: np.ndarray
    points_prime: np.ndarray
    R: np.ndarray
    V0: np.ndarray
    V0_prime: np.ndarray
    axes: np.ndarray | None = None
    axes_prime: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Draw:
    """The data of ``n`` trials at one noise level: r, r' (n, N, 3), covariances (n, N, 3, 3)."""

    r: np.ndarray
    r_prime: np.ndarray
    cov: np.ndarray
    cov_prime: np.ndarray


@dataclass(frozen=True, eq=False)
class StereoSource:
    """The paper's data: a curved grid seen by a stereo rig before and after R.

    Each grid point r̄ and r̄' = R r̄ is projected into both images, Gaussian
    noise of sigma pixels is added to every x and y, and each correspondence is
    corrected, triangulated and given its predicted covariance sigma^2 V0[r̂]
    (eq. 47) by :func:`gtsam_rotfit.stereo.triangulate`. All trials of a draw
    go through one vectorized call per side.

    Parameters
    ----------
    axis : (3,) unit vector
    angle_deg : float
    scene : dict
        Keyword arguments of :func:`gtsam_rotfit.stereo.paper_scene`.
    """

    axis: tuple = (1.0, 2.0, 2.0)
    angle_deg: float = 10.0
    scene: dict = field(default_factory=dict)

    @classmethod
    def from_config(cls, config: ExperimentConfig) -> "StereoSource":
        return cls(config.axis, config.angle_deg, dict(config.scene))

    @cached_property
    def _setup(self):
        from .. import stereo

        scene = stereo.paper_scene(**self.scene)
        R = _true_rotation(self.axis, self.angle_deg)
        P = np.asarray(scene.points, dtype=float)
        Pp = P @ R.T
        rig = scene.rig
        vis = rig.visible(Pp)
        if not vis.all():
            i = int(np.argmin(vis))
            raise ValueError(
                f"Expected every rotated grid point inside both images, got point {i} at {Pp[i].tolist()} outside: "
                "choose a smaller grid, a smaller angle or a larger distance"
            )
        x = rig.project(P)
        xp = rig.project(Pp)
        # V0 at the true points: the covariance predicted for noise-free pixels at sigma = 1 (eq. 47).
        V0 = np.array(stereo.triangulate(rig, x[0], x[1], 1.0).covariances)
        V0p = np.array(stereo.triangulate(rig, xp[0], xp[1], 1.0).covariances)
        truth = Truth(P, Pp, R, V0, V0p, np.asarray(rig.viewing_axes(P)), np.asarray(rig.viewing_axes(Pp)))
        return scene, x, xp, truth

    def truth(self) -> Truth:
        return self._setup[3]

    def draw(self, sigma: float, n: int, rng: np.random.Generator) -> Draw:
        """``n`` trials at pixel noise ``sigma``; randomness only from ``rng``."""
        from .. import stereo

        scene, (x1, x2), (x1p, x2p), truth = self._setup
        N = truth.points.shape[0]
        noise = sigma * rng.standard_normal((4, n, N, 2))
        out = []
        for a, b, na, nb in ((x1, x2, noise[0], noise[1]), (x1p, x2p, noise[2], noise[3])):
            sp = stereo.triangulate(scene.rig, (a + na).reshape(-1, 2), (b + nb).reshape(-1, 2), sigma)
            out.append((np.asarray(sp.points).reshape(n, N, 3), np.asarray(sp.covariances).reshape(n, N, 3, 3)))
        return Draw(out[0][0], out[1][0], out[0][1], out[1][1])

    def describe(self) -> dict:
        """Geometry for the figure-2 picture (JSON-serializable)."""
        scene, (x1, x2), (x1p, x2p), truth = self._setup
        rig = scene.rig
        cams = []
        for cam in (rig.camera1, rig.camera2):
            cams.append(
                {
                    "center": np.asarray(cam.t).tolist(),
                    "R": np.asarray(cam.R).tolist(),
                    "K": np.asarray(cam.K).tolist(),
                    "image_size": list(cam.image_size) if cam.image_size is not None else None,
                }
            )
        return {
            "kind": "stereo",
            "grid_shape": list(scene.grid_shape),
            "cameras": cams,
            "pixels": {"x1": x1.tolist(), "x2": x2.tolist(), "x1_prime": x1p.tolist(), "x2_prime": x2p.tolist()},
        }


# ----------------------------------------------------------------- methods
def _estimator(name: str):
    import gtsam_rotfit as gr

    if name == "svd":
        return gr.svd_rotation
    if name == "renormalization":
        return gr.renormalization
    if name == "fns":
        return gr.fns
    if name == "gtsam-lm":
        return gr.fit_rotation
    raise ValueError(f"Expected a method from {', '.join(METHODS)}, got {name!r}")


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
    fns_ = [_estimator(m) for m in methods]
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
                        svd_R = np.asarray(_estimator("svd")(args[0], args[1]).R)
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


# ----------------------------------------------------------------- results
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


@dataclass(frozen=True, eq=False)
class ExperimentResults:
    """Results of :func:`run_experiment` (or of :meth:`load`).

    Per-trial arrays have shape (S, T, M): noise level, trial, method. They are
    None for results loaded without their trials CSV.

    Attributes
    ----------
    config : dict
        The :class:`ExperimentConfig` as a dict.
    versions : dict
        Package and platform versions of the run.
    sigmas : ndarray, shape (S,)
    methods : tuple of str
    n_points : int
        N, the number of point pairs per trial.
    kcr : ndarray, shape (S,)
        E_KCR of eq. (50) at each sigma.
    rms, rms_se : ndarray, shape (S, M)
        E of eq. (49) and its Monte Carlo standard error.
    mean_chi2 : ndarray, shape (S, M)
        Mean of 2J over the trials (expected 3N - 3 for the ML estimate).
    converged : ndarray, shape (S, M)
        Fraction of trials that converged.
    ellipsoid_predicted : ndarray, shape (3,)
        Mean predicted error-ellipsoid semi-axes vertical : horizontal : depth
        (from V0 at the true points), normalized to vertical = 1.
    ellipsoid_measured, ellipsoid_measured_se : ndarray, shape (S, 3)
        The same from the Monte Carlo errors of the triangulated points at
        each sigma, and the standard errors of those ratios.
    timing : dict
        Wall time and the time spent in each phase (seconds, summed over workers).
    scene : dict
        Geometry for the figure-2 picture (see :meth:`StereoSource.describe`),
        plus the true points and V0.
    sq_error, chi2, iterations, trial_converged : ndarray, shape (S, T, M) or None
        Per trial: |Δq|^2 (eq. 48), 2J, iterations, convergence.
    """

    config: dict
    versions: dict
    sigmas: np.ndarray
    methods: tuple
    n_points: int
    kcr: np.ndarray
    rms: np.ndarray
    rms_se: np.ndarray
    mean_chi2: np.ndarray
    converged: np.ndarray
    ellipsoid_predicted: np.ndarray
    ellipsoid_measured: np.ndarray
    ellipsoid_measured_se: np.ndarray
    timing: dict
    scene: dict
    sq_error: np.ndarray | None = None
    chi2: np.ndarray | None = None
    iterations: np.ndarray | None = None
    trial_converged: np.ndarray | None = None

    # ---------------------------------------------------------- queries
    @property
    def dof(self) -> int:
        """3N - 3, the degrees of freedom of 2J for a rotation."""
        return 3 * self.n_points - 3

    def method_index(self, method: str) -> int:
        try:
            return self.methods.index(method)
        except ValueError:
            raise ValueError(f"Expected a method from {', '.join(self.methods)}, got {method!r}") from None

    def paired_difference(self, a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
        """Mean over trials of |Δq_a|^2 - |Δq_b|^2 per sigma, and its standard error.

        The two methods ran on the same draws, so the difference has a much
        smaller spread than either error. Negative means ``a`` is more accurate.
        """
        if self.sq_error is None:
            raise ValueError("Expected per-trial results, got results loaded without their trials CSV")
        d = self.sq_error[:, :, self.method_index(a)] - self.sq_error[:, :, self.method_index(b)]
        T = d.shape[1]
        return d.mean(axis=1), d.std(axis=1, ddof=1) / math.sqrt(T)

    def markdown_table(self) -> str:
        """RMS error E (eq. 49) per method and sigma with the KCR bound, as Markdown.

        Each cell is E x 10^3 +- its Monte Carlo standard error; the last
        columns are FNS's E / E_KCR and the mean of 2J against 3N - 3."""
        labels = [METHOD_LABELS.get(m, m) for m in self.methods]
        head = "| sigma (px) | KCR bound | " + " | ".join(labels) + " |"
        extra = []
        if "fns" in self.methods:
            head += " FNS / KCR | mean 2J (FNS) |"
            extra = ["---:", "---:"]
        sep = "|" + "|".join(["---:"] * (2 + len(labels)) + extra) + "|"
        lines = [f"RMS quaternion error E x 10^3 (eq. 49) over {self.config['trials']} trials; "
                 f"N = {self.n_points} points, 3N - 3 = {self.dof}.", "", head, sep]
        for i, s in enumerate(self.sigmas):
            cells = [f"{s:g}", f"{1e3 * self.kcr[i]:.4f}"]
            cells += [f"{1e3 * self.rms[i, k]:.4f} ± {1e3 * self.rms_se[i, k]:.4f}" for k in range(len(self.methods))]
            if "fns" in self.methods:
                k = self.method_index("fns")
                cells += [f"{self.rms[i, k] / self.kcr[i]:.3f}", f"{self.mean_chi2[i, k]:.1f}"]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)

    def ellipsoid_table(self) -> str:
        """Predicted vs measured error-ellipsoid ratios, vertical : horizontal : depth."""
        p = self.ellipsoid_predicted
        lines = [
            "Mean error ellipsoid, vertical : horizontal : depth (semi-axes, normalized to vertical):",
            f"  predicted (eq. 47)      {p[0]:.3f} : {p[1]:.3f} : {p[2]:.3f}",
        ]
        for i, s in enumerate(self.sigmas):
            m, e = self.ellipsoid_measured[i], self.ellipsoid_measured_se[i]
            lines.append(
                f"  measured, sigma = {s:<5g} {m[0]:.3f} : {m[1]:.3f} ± {e[1]:.3f} : {m[2]:.3f} ± {e[2]:.3f}"
            )
        return "\n".join(lines)

    def timing_summary(self) -> str:
        t = self.timing
        parts = [f"{k} {v:.1f} s" for k, v in t.get("phases", {}).items()]
        return (
            f"wall time {t.get('wall', float('nan')):.1f} s with {t.get('jobs', 1)} job(s); "
            f"worker time: {', '.join(parts)}"
        )

    # ---------------------------------------------------------- files
    def save(self, folder) -> dict:
        """Write ``results.json`` (configuration, versions, summary, scene),
        ``summary.csv`` (per sigma and method) and ``trials.csv`` (per trial)
        into ``folder``; returns their paths by name."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        paths = {"json": folder / "results.json", "summary": folder / "summary.csv"}
        doc = {
            "format": "gtsam_rotfit.experiment",
            "format_version": RESULTS_VERSION,
            "config": self.config,
            "versions": self.versions,
            "sigmas": self.sigmas.tolist(),
            "methods": list(self.methods),
            "n_points": self.n_points,
            "dof": self.dof,
            "kcr": self.kcr.tolist(),
            "rms": self.rms.tolist(),
            "rms_se": self.rms_se.tolist(),
            "mean_chi2": self.mean_chi2.tolist(),
            "converged": self.converged.tolist(),
            "ellipsoid_predicted": self.ellipsoid_predicted.tolist(),
            "ellipsoid_measured": self.ellipsoid_measured.tolist(),
            "ellipsoid_measured_se": self.ellipsoid_measured_se.tolist(),
            "timing": self.timing,
            "scene": self.scene,
        }
        if self.sq_error is not None:
            paths["trials"] = folder / "trials.csv"
            doc["trials_file"] = "trials.csv"
        paths["json"].write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        with open(paths["summary"], "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["sigma_px", "method", "rms", "rms_se", "kcr", "rms_over_kcr", "mean_2J", "dof", "converged_fraction"])
            for i, s in enumerate(self.sigmas):
                for k, m in enumerate(self.methods):
                    w.writerow([repr(float(s)), m, repr(float(self.rms[i, k])), repr(float(self.rms_se[i, k])),
                                repr(float(self.kcr[i])), repr(float(self.rms[i, k] / self.kcr[i])),
                                repr(float(self.mean_chi2[i, k])), self.dof, repr(float(self.converged[i, k]))])
        if self.sq_error is not None:
            with open(paths["trials"], "w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh)
                w.writerow(["sigma_px", "trial", "method", "dq_squared", "two_J", "iterations", "converged"])
                S, T, M = self.sq_error.shape
                for i in range(S):
                    for t in range(T):
                        for k in range(M):
                            w.writerow([repr(float(self.sigmas[i])), t, self.methods[k], repr(float(self.sq_error[i, t, k])),
                                        repr(float(self.chi2[i, t, k])), int(self.iterations[i, t, k]),
                                        int(self.trial_converged[i, t, k])])
        return paths

    @classmethod
    def load(cls, path) -> "ExperimentResults":
        """Read results written by :meth:`save`: the folder or its ``results.json``.

        Raises
        ------
        ValueError
            If the file is not a results file of this format.
        """
        path = Path(path)
        if path.is_dir():
            path = path / "results.json"
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ValueError(f"{path}: no such results file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: expected a results JSON written by `gtsam-rotfit experiment`, got {exc}") from None
        if not isinstance(doc, dict) or doc.get("format") != "gtsam_rotfit.experiment":
            raise ValueError(f"{path}: expected a results JSON written by `gtsam-rotfit experiment`, got another file")
        if doc.get("format_version") != RESULTS_VERSION:
            raise ValueError(f"{path}: expected results format version {RESULTS_VERSION}, got {doc.get('format_version')!r}")
        try:
            sigmas = np.array(doc["sigmas"], dtype=float)
            methods = tuple(doc["methods"])
            arrays = {}
            tf = doc.get("trials_file")
            if tf and (path.parent / tf).exists():
                arrays = _read_trials(path.parent / tf, sigmas, methods, doc["config"]["trials"])
            return cls(
                config=doc["config"], versions=doc["versions"], sigmas=sigmas, methods=methods,
                n_points=int(doc["n_points"]), kcr=np.array(doc["kcr"], float), rms=np.array(doc["rms"], float),
                rms_se=np.array(doc["rms_se"], float), mean_chi2=np.array(doc["mean_chi2"], float),
                converged=np.array(doc["converged"], float),
                ellipsoid_predicted=np.array(doc["ellipsoid_predicted"], float),
                ellipsoid_measured=np.array(doc["ellipsoid_measured"], float),
                ellipsoid_measured_se=np.array(doc["ellipsoid_measured_se"], float),
                timing=doc["timing"], scene=doc["scene"], **arrays,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: malformed results file ({type(exc).__name__}: {exc})") from None


def _read_trials(path: Path, sigmas, methods, T) -> dict:
    S, M = len(sigmas), len(methods)
    shape = (S, T, M)
    out = {"sq_error": np.full(shape, np.nan), "chi2": np.full(shape, np.nan),
           "iterations": np.zeros(shape, int), "trial_converged": np.zeros(shape, bool)}
    sidx = {float(s): i for i, s in enumerate(sigmas)}
    midx = {m: k for k, m in enumerate(methods)}
    with open(path, newline="", encoding="utf-8") as fh:
        r = csv.reader(fh)
        next(r)
        for row in r:
            i, t, k = sidx[float(row[0])], int(row[1]), midx[row[2]]
            out["sq_error"][i, t, k] = float(row[3])
            out["chi2"][i, t, k] = float(row[4])
            out["iterations"][i, t, k] = int(row[5])
            out["trial_converged"][i, t, k] = bool(int(row[6]))
    if np.isnan(out["sq_error"]).any():
        raise ValueError(f"{path}: expected {S * T * M} trial rows, got fewer")
    return out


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


# ----------------------------------------------------------------- runner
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
    from .. import kcr_bound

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
