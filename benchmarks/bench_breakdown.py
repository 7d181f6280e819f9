"""Outlier breakdown of the robust options of ``fit_rotation``, and of
``fit_pose`` on realistic outliers.

Breakdown point: the smallest fraction of gross outliers at which an option
stops recovering the rotation within 2x the inlier-only error.

Scenario (the one of tests/factors/test_robust.py): N stereo-like pairs in a
box of half-widths (1, 0.7, 0.4), lateral sd 0.005 varying 2x from point to
point, depth sd 5x lateral, independent random orientations on both sides; a
40-degree rotation; a fraction f of r' replaced by points uniform in a box of
half-width 1.5 (gross outliers, hundreds of standard deviations off).

For every f and trial, the inlier-only error is that of FNS on the true
inliers (the best any method can do with those data); an option "recovers"
at f when the RMS of its rotation error over the trials is at most 2x the RMS
inlier-only error (the criterion of tests/factors/test_robust.py). The table also
gives the fraction of trials whose own error is within 2x of that trial's
inlier-only error, and the gross failures (error above 10x the trial's
inlier-only error), split into reported (``converged=False``, a
ConvergenceWarning) and silent (``converged=True``).

Realistic outliers (``--realistic``; tests/helpers/robust_campaign.py): KITTI-like
frame pairs of 150 points (f = 718.9 px, baseline 0.537 m, depths 4-60 m,
``stereo.triangulate`` covariances) with stereo mismatches along the row,
temporal mismatches 5-50 px away, a second rigid motion for a spatial
cluster, or the uniform box, at 10-60% (the second motion to 40%);
``fit_pose`` with each robust option. A fit succeeds when it lies within the
chi-square(6) 0.999 region of the ML fit on the true inliers (its Marginals
covariance); otherwise it is a gross failure, reported (``converged=False``)
or silent. ``converged=False`` on a success is counted apart ("flagged").

Reproduce (from the repository root, package installed):

    python benchmarks/bench_breakdown.py                      # N = 100 and 1000
    python benchmarks/bench_breakdown.py --sizes 100 --trials 5  # quick look
    python benchmarks/bench_breakdown.py --realistic --trials 10 # the realistic table

The figures quoted in docs/reliability.md and the README come from the
default run (seeds fixed): 20 trials per fraction, 5 for the Cauchy kernel
at N = 1000 (1000 Python factors, ~5 s a fit).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

import gtsam
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import gtsam_rotfit as gr  # noqa: E402
from helpers import OUTLIER_KINDS, Scene, angle_between as angle, frame_pair, pose_distance2, with_outliers  # noqa: E402

FRACTIONS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95)


def options():
    return {
        "ransac": lambda r, rp, V, Vp: gr.fit_rotation(r, rp, V, Vp, robust="ransac"),
        "gnc-tls": lambda r, rp, V, Vp: gr.fit_rotation(r, rp, V, Vp, robust="gnc-tls"),
        "cauchy(3)": lambda r, rp, V, Vp: gr.fit_rotation(
            r, rp, V, Vp, robust=gtsam.noiseModel.mEstimator.Cauchy.Create(3.0)),
        "none (fns)": lambda r, rp, V, Vp: gr.fns(r, rp, V, Vp),
    }


def run(n, trials, fractions, names, max_seconds):
    rows = []
    for f in fractions:
        e_in, errs, conv = [], {k: [] for k in names}, {k: [] for k in names}
        for t in range(trials):
            rng = np.random.default_rng(100_000 * n + 1000 * t + int(round(100 * f)))
            scene = Scene(rng, n, angle_deg=40.0)
            r, rp, V, Vp = scene.data(rng)
            rp_bad, inl = with_outliers(rng, rp, f)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", gr.ConvergenceWarning)
                ref = gr.fns(r[inl], rp_bad[inl], V[inl], Vp[inl], tol=1e-14)
                e_in.append(angle(ref.R, scene.R))
                for k in names:
                    est = options()[k](r, rp_bad, V, Vp)
                    errs[k].append(angle(est.R, scene.R))
                    conv[k].append(bool(est.converged))
        rms_in = float(np.sqrt(np.mean(np.square(e_in))))
        row = {"fraction": f, "n": n, "trials": trials, "rms_inlier_only": rms_in}
        for k in names:
            e = np.asarray(errs[k])
            ok = e <= 2 * np.asarray(e_in)
            row[k] = {
                "rms": float(np.sqrt(np.mean(e**2))),
                "ratio": float(np.sqrt(np.mean(e**2)) / rms_in),
                "trials_within_2x": float(np.mean(ok)),
                # gross failures (error > 10x the trial's inlier-only error):
                # reported (converged=False) or silent (converged=True)
                "gross_reported": int(np.sum((e > 10 * np.asarray(e_in)) & ~np.asarray(conv[k]))),
                "gross_silent": int(np.sum((e > 10 * np.asarray(e_in)) & np.asarray(conv[k]))),
            }
        rows.append(row)
        print(f"N={n:5d} f={f:4.2f} inlier-only RMS {rms_in:.2e} rad | " + " | ".join(
            f"{k}: {row[k]['ratio']:8.2f}x ({100 * row[k]['trials_within_2x']:3.0f}% within 2x; gross failures "
            f"{row[k]['gross_reported']} reported, {row[k]['gross_silent']} silent)" for k in names),
            flush=True)
    return rows


REALISTIC_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)


def realistic(trials, n=150, cauchy_trials=3):
    """Rows (kind, fraction) x option: successes, flagged successes, gross
    failures reported and silent, over ``trials`` frame pairs."""
    from scipy.stats import chi2

    bound = chi2.ppf(0.999, 6)
    opts = {"ransac": "ransac", "gnc-tls": "gnc-tls", "cauchy(3)": gtsam.noiseModel.mEstimator.Cauchy.Create(3.0)}
    rows = []
    for kind in OUTLIER_KINDS:
        for f in REALISTIC_FRACTIONS:
            if kind == "cluster" and f > 0.4:
                continue
            row = {"kind": kind, "fraction": f}
            for name, rob in opts.items():
                cnt = {"success": 0, "flagged": 0, "gross_reported": 0, "gross_silent": 0}
                for t in range(trials if name != "cauchy(3)" else min(trials, cauchy_trials)):
                    d = frame_pair(np.random.default_rng(7919 * t + int(round(100 * f))), n, kind, f)
                    inl = d["inliers"]
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", gr.ConvergenceWarning)
                        ref = gr.fit_pose(d["r"][inl], d["rp"][inl], d["V"][inl], d["Vp"][inl])
                        est = gr.fit_pose(d["r"], d["rp"], d["V"], d["Vp"], robust=rob)
                    ok = pose_distance2(est.R, est.t, ref) <= bound
                    key = ("success" if est.converged else "flagged") if ok else (
                        "gross_silent" if est.converged else "gross_reported")
                    cnt[key] += 1
                row[name] = cnt
            rows.append(row)
            print(f"{kind:8s} f={f:.1f} | " + " | ".join(
                f"{k}: {v['success']} ok, {v['flagged']} ok flagged, {v['gross_reported']} gross reported, "
                f"{v['gross_silent']} gross SILENT" for k, v in row.items() if isinstance(v, dict)), flush=True)
    return rows


def breakdown(rows, name):
    """Smallest fraction at which the RMS ratio exceeds 2 (None: never in the sweep)."""
    for row in rows:
        if row[name]["ratio"] > 2.0:
            return row["fraction"]
    return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    # the defaults are the run quoted in README.md and docs/reliability.md
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--cauchy-trials-1000", type=int, default=5,
                    help="trials for the Cauchy kernel at N >= 1000 (1000 Python factors, ~5 s a fit)")
    ap.add_argument("--json", help="also write the table to this file")
    ap.add_argument("--realistic", action="store_true",
                    help="only the realistic-outlier table of fit_pose (--trials frame pairs per cell)")
    args = ap.parse_args(argv)
    out = {}
    t0 = time.perf_counter()
    if args.realistic:
        out["realistic"] = realistic(args.trials)
        print(f"total {time.perf_counter() - t0:.0f} s")
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=1)
        return
    for n in args.sizes:
        rows = run(n, args.trials, FRACTIONS, ["ransac", "gnc-tls", "none (fns)"], None)
        if n >= 1000:
            rows_c = run(n, args.cauchy_trials_1000, FRACTIONS, ["cauchy(3)"], None)
        else:
            rows_c = run(n, args.trials, FRACTIONS, ["cauchy(3)"], None)
        for a, b in zip(rows, rows_c):
            a["cauchy(3)"] = b["cauchy(3)"]
            a["cauchy_trials"] = b["trials"]
        out[n] = rows
        for k in ("ransac", "gnc-tls", "cauchy(3)", "none (fns)"):
            print(f"N={n}: {k} breakdown at f = {breakdown(rows, k)}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
