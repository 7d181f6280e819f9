"""The results of the experiment: tables, and their files (JSON + CSV) written
by :meth:`ExperimentResults.save` and read back by :meth:`ExperimentResults.load`."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import METHOD_LABELS

__all__ = ["ExperimentResults", "RESULTS_VERSION"]

RESULTS_VERSION = 1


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
    failures : ndarray of int, shape (S, M), or None
        Trials in which the method raised or returned no rotation (left out of
        ``rms``, ``rms_se`` and ``mean_chi2``; NaN in the per-trial arrays).
        None: no failures recorded (results of an older version).
    trial_failed : ndarray of bool, shape (S, T, M) or None
    failure_messages : dict
        Method -> its first failure ("trial t: Error: message").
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
    failures: np.ndarray | None = None
    trial_failed: np.ndarray | None = None
    failure_messages: dict = field(default_factory=dict)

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
        if np.isnan(d).any():  # trials where either failed are left out
            n = (~np.isnan(d)).sum(axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.nanmean(d, axis=1), np.nanstd(d, axis=1, ddof=1) / np.sqrt(n)
        T = d.shape[1]
        return d.mean(axis=1), d.std(axis=1, ddof=1) / math.sqrt(T)

    def failed(self, method: str) -> np.ndarray:
        """Failed trials of ``method`` per sigma, shape (S,) (zeros if none were recorded)."""
        k = self.method_index(method)
        return np.zeros(len(self.sigmas), int) if self.failures is None else np.asarray(self.failures)[:, k]

    def markdown_table(self) -> str:
        """RMS error E (eq. 49) per method and sigma with the KCR bound, as Markdown.

        Each cell is E x 10^3 +- its Monte Carlo standard error; the last
        columns are FNS's E / E_KCR and the mean of 2J against 3N - 3."""
        labels = [METHOD_LABELS.get(m, m) for m in self.methods]
        unit = self.scene.get("sigma_unit", "px")
        head = f"| sigma ({unit}) | KCR bound | " + " | ".join(labels) + " |"
        extra = []
        if "fns" in self.methods:
            head += " FNS / KCR | mean 2J (FNS) |"
            extra = ["---:", "---:"]
        sep = "|" + "|".join(["---:"] * (2 + len(labels)) + extra) + "|"
        scene = self.config.get("scene_name", "paper")
        lines = [f"RMS quaternion error E x 10^3 (eq. 49) over {self.config['trials']} trials, scene {scene}; "
                 f"N = {self.n_points} points, 3N - 3 = {self.dof}.", "", head, sep]
        fail = np.zeros(self.rms.shape, int) if self.failures is None else np.asarray(self.failures)
        for i, s in enumerate(self.sigmas):
            cells = [f"{s:g}", f"{1e3 * self.kcr[i]:.4f}"]
            cells += [f"{1e3 * self.rms[i, k]:.4f} ± {1e3 * self.rms_se[i, k]:.4f}"
                      + (f" ({fail[i, k]} failed)" if fail[i, k] else "") for k in range(len(self.methods))]
            if "fns" in self.methods:
                k = self.method_index("fns")
                cells += [f"{self.rms[i, k] / self.kcr[i]:.3f}", f"{self.mean_chi2[i, k]:.1f}"]
            lines.append("| " + " | ".join(cells) + " |")
        for m, msg in self.failure_messages.items():
            lines.append(f"\n{m}: {int(fail[:, self.method_index(m)].sum())} failed trials; first: {msg}")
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
        jobs = t.get("jobs", 1)
        on = f"{jobs} job(s)" if isinstance(jobs, int) else f"a {jobs}"  # an executor's type
        return (
            f"wall time {t.get('wall', float('nan')):.1f} s with {on}; "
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
            "failures": None if self.failures is None else np.asarray(self.failures).tolist(),
            "failure_messages": self.failure_messages,
        }
        if self.sq_error is not None:
            paths["trials"] = folder / "trials.csv"
            doc["trials_file"] = "trials.csv"
        paths["json"].write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        with open(paths["summary"], "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["sigma_px", "method", "rms", "rms_se", "kcr", "rms_over_kcr", "mean_2J", "dof", "converged_fraction",
                        "failed"])
            for i, s in enumerate(self.sigmas):
                for k, m in enumerate(self.methods):
                    w.writerow([repr(float(s)), m, repr(float(self.rms[i, k])), repr(float(self.rms_se[i, k])),
                                repr(float(self.kcr[i])), repr(float(self.rms[i, k] / self.kcr[i])),
                                repr(float(self.mean_chi2[i, k])), self.dof, repr(float(self.converged[i, k])),
                                int(self.failed(m)[i])])
        if self.sq_error is not None:
            with open(paths["trials"], "w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh)
                w.writerow(["sigma_px", "trial", "method", "dq_squared", "two_J", "iterations", "converged", "failed"])
                S, T, M = self.sq_error.shape
                tf = np.zeros((S, T, M), bool) if self.trial_failed is None else self.trial_failed
                for i in range(S):
                    for t in range(T):
                        for k in range(M):
                            w.writerow([repr(float(self.sigmas[i])), t, self.methods[k], repr(float(self.sq_error[i, t, k])),
                                        repr(float(self.chi2[i, t, k])), int(self.iterations[i, t, k]),
                                        int(self.trial_converged[i, t, k]), int(tf[i, t, k])])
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
            if doc.get("failures") is not None:
                arrays["failures"] = np.array(doc["failures"], int)
            tf = doc.get("trials_file")
            if tf and (path.parent / tf).exists():
                arrays.update(_read_trials(path.parent / tf, sigmas, methods, doc["config"]["trials"]))
            return cls(
                config=doc["config"], versions=doc["versions"], sigmas=sigmas, methods=methods,
                n_points=int(doc["n_points"]), kcr=np.array(doc["kcr"], float), rms=np.array(doc["rms"], float),
                rms_se=np.array(doc["rms_se"], float), mean_chi2=np.array(doc["mean_chi2"], float),
                converged=np.array(doc["converged"], float),
                ellipsoid_predicted=np.array(doc["ellipsoid_predicted"], float),
                ellipsoid_measured=np.array(doc["ellipsoid_measured"], float),
                ellipsoid_measured_se=np.array(doc["ellipsoid_measured_se"], float),
                timing=doc["timing"], scene=doc["scene"], failure_messages=dict(doc.get("failure_messages") or {}),
                **arrays,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: malformed results file ({type(exc).__name__}: {exc})") from None


def _read_trials(path: Path, sigmas, methods, T) -> dict:
    S, M = len(sigmas), len(methods)
    shape = (S, T, M)
    out = {"sq_error": np.full(shape, np.nan), "chi2": np.full(shape, np.nan),
           "iterations": np.zeros(shape, int), "trial_converged": np.zeros(shape, bool),
           "trial_failed": np.zeros(shape, bool)}
    seen = np.zeros(shape, bool)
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
            out["trial_failed"][i, t, k] = len(row) > 7 and bool(int(row[7]))
            seen[i, t, k] = True
    if not seen.all():
        raise ValueError(f"{path}: expected {S * T * M} trial rows, got fewer")
    return out

