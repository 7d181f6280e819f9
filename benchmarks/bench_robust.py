"""The consensus options on real and on synthetic frame pairs: accuracy, flags
and speed.

Real data (``--snippets DIR [DIR ...]``, or the environment variable
``GTSAM_ROTFIT_KITTI_DIR`` naming a folder that holds ``KITTI_sequence_1/``
and ``KITTI_sequence_2/``, as for the tests): stereo sequences with ``image_l/ image_r/ calib.txt poses.txt`` (e.g. the two
51-frame KITTI snippets of the public repository niconielsen32/VisualSLAM,
``KITTI_sequence_1`` and ``KITTI_sequence_2``; KITTI data, CC BY-NC-SA 3.0,
not part of this project). Every consecutive frame pair is matched by
benchmarks/kitti_orb_pairs.py (ORB, all matches kept), and fitted by

* ``ml-on-ransac``: the ML fit (``fit_pose``) on the inliers of
  :func:`gtsam_rotfit.odometry.motion.ransac_motion` (the reference);
* ``fit_pose(robust="ransac")`` and ``fit_pose(robust="gnc-tls")``.

"without the chi-square test" counts the fits whose only failed test is the
kept pairs' chi-square (what ``RansacParams(kept_chi2_alpha=None)`` reports
as converged).

Per option: the mean and RMS over frames of the rotation and translation RPE
against the ground truth (deg, cm), the frames reported as converged, and
those with a rotation error over 1 degree reported as converged. With
``--calibrated`` the covariances are also scaled by the median over the
snippet of 2J / (3n - 6) of the reference fits (the noise level the data
show) and the flags counted again.

Speed (``--speed``): ``fit_pose(robust="ransac")`` against
``odometry.motion.estimate_motion`` as it was at base commits (``--base``,
read from git in this run), both on the same KITTI-like frame pairs of 300
points (tests/helpers/robust_campaign.py, 40% temporal or stereo mismatches), best of
``--repeat``. The ratio is the measurement; the absolute times depend on the
machine and its load.

Reproduce (from the repository root):

    python benchmarks/bench_robust.py --snippets PATH/KITTI_sequence_1 PATH/KITTI_sequence_2 --calibrated
    python benchmarks/bench_robust.py --speed --base 203eff4 main
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
sys.path.insert(0, HERE)

import gtsam_rotfit as gr  # noqa: E402
from gtsam_rotfit.core.rotation import logmap  # noqa: E402
from gtsam_rotfit.odometry.motion import ransac_motion  # noqa: E402


def _errors(R, t, T):
    return float(np.degrees(np.linalg.norm(logmap(R @ T[:3, :3].T)))), float(100 * np.linalg.norm(t - T[:3, 3]))


def _fits(r, rp, V, Vp, scale=1.0):
    V, Vp = scale * V, scale * Vp
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        c2 = gr.RansacParams().c2
        R, t, mask = ransac_motion(r, rp, V, Vp, threshold=c2, iterations=2000, rng=np.random.default_rng(0))
        ref = gr.fit_pose(r[mask], rp[mask], V[mask], Vp[mask], initial=np.block([[R, t[:, None]], [0, 0, 0, 1]]))
        out["ml-on-ransac"] = (ref.R, ref.t, ref.converged, int(mask.sum()),
                               2 * ref.cost / max(3 * mask.sum() - 6, 1), ())
        for k in ("ransac", "gnc-tls"):
            e = gr.fit_pose(r, rp, V, Vp, robust=k)
            out[k] = (e.R, e.t, e.converged, int(e.inliers.sum()), float("nan"), e.diagnostics.failed)
    return out


def real(snippets, calibrated):
    from kitti_orb_pairs import OrbStereo

    for root in snippets:
        seq = OrbStereo(root)
        pairs = [seq.pair(k) for k in range(len(seq) - 1)]
        passes = [("as given (sigma 0.35 px)", [1.0] * len(pairs))]
        first = [_fits(r, rp, V, Vp) for r, rp, V, Vp, _ in pairs]
        runs = [first]
        if calibrated:
            k = float(np.median([f["ml-on-ransac"][4] for f in first]))
            passes.append((f"covariances x {k:.3g} (the median 2J/(3n-6) of the reference)", [k] * len(pairs)))
            runs.append([_fits(r, rp, V, Vp, k) for r, rp, V, Vp, _ in pairs])
        n_pairs = [len(p[0]) for p in pairs]
        print(f"\n{os.path.basename(os.path.normpath(root))}: {len(pairs)} frame pairs, "
              f"{min(n_pairs)}-{max(n_pairs)} matches (median {int(np.median(n_pairs))})")
        for (label, _), fits in zip(passes, runs):
            print(f"  {label}")
            for name in ("ml-on-ransac", "ransac", "gnc-tls"):
                e = np.array([_errors(f[name][0], f[name][1], p[4]) for f, p in zip(fits, pairs)])
                conv = np.array([f[name][2] for f in fits])
                bad = [i for i in range(len(fits)) if conv[i] and e[i, 0] > 1.0]
                # converged but for the kept pairs' chi-square test (RansacParams(kept_chi2_alpha=None))
                conv_nc = np.array([f[name][2] or set(f[name][5]) == {"chi2"} for f in fits])
                bad_nc = [i for i in range(len(fits)) if conv_nc[i] and e[i, 0] > 1.0]
                fails = {}
                for f in fits:
                    for key in f[name][5]:
                        fails[key] = fails.get(key, 0) + 1
                print(f"    {name:13s} rot {e[:, 0].mean():.3f} deg mean, {np.sqrt((e[:, 0] ** 2).mean()):.3f} rms; "
                      f"trans {e[:, 1].mean():.1f} cm mean, {np.sqrt((e[:, 1] ** 2).mean()):.1f} rms; max rot "
                      f"{e[:, 0].max():.2f} deg; converged {conv.sum()}/{len(fits)}; >1 deg and converged: {bad}; "
                      f"flags {fails}; without the chi-square test: converged {conv_nc.sum()}, >1 deg and "
                      f"converged {bad_nc}")


def _base_motion(base):
    """odometry/motion.py at commit ``base``, loaded as a module of this package
    (it calls this tree's fits)."""
    src = subprocess.run(["git", "-C", os.path.join(HERE, ".."), "show", f"{base}:gtsam_rotfit/odometry/motion.py"],
                         capture_output=True, text=True, check=True).stdout
    path = os.path.join(tempfile.mkdtemp(), "motion_base.py")
    with open(path, "w") as fh:
        fh.write(src)
    # a module of the package made in this run (its relative imports resolve there)
    spec = importlib.util.spec_from_file_location(f"{gr.odometry.__name__}.motion_at_{base}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def speed(bases, repeat, n=300):
    from helpers import frame_pair

    olds = {b: _base_motion(b) for b in bases}
    kinds = ("temporal", "stereo", "temporal", "stereo", "box")
    cases = [frame_pair(np.random.default_rng(s), n, kind, 0.4) for s, kind in enumerate(kinds)]
    t_new, t_old = [], {b: [] for b in bases}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gr.ConvergenceWarning)
        for d in cases:
            args = d["r"], d["rp"], d["V"], d["Vp"]
            gr.fit_pose(*args, robust="ransac")
            for old in olds.values():
                old.estimate_motion(*args)
            a, b = [], {k: [] for k in bases}
            for _ in range(repeat):  # interleaved, so that load changes hit all
                t0 = time.perf_counter()
                gr.fit_pose(*args, robust="ransac")
                a.append(time.perf_counter() - t0)
                for k, old in olds.items():
                    t0 = time.perf_counter()
                    old.estimate_motion(*args)
                    b[k].append(time.perf_counter() - t0)
            t_new.append(min(a))
            for k in bases:
                t_old[k].append(min(b[k]))
    cpu = subprocess.run(["sh", "-c", "lscpu | grep 'Model name'"], capture_output=True, text=True).stdout.strip()
    print(f"\nspeed, {n} pairs, 40% outliers, best of {repeat} ({cpu}; shared machine):")
    for i, kind in enumerate(kinds):
        print(f"  {kind:8s} fit_pose(robust='ransac') {1e3 * t_new[i]:7.1f} ms; " + "; ".join(
            f"estimate_motion at {k} {1e3 * t_old[k][i]:7.1f} ms, ratio {t_new[i] / t_old[k][i]:.2f}" for k in bases))
    for k in bases:
        print(f"  total ratio against {k}: {sum(t_new) / sum(t_old[k]):.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--snippets", nargs="*",
                    help="stereo sequence folders (default: KITTI_sequence_1 and _2 in $GTSAM_ROTFIT_KITTI_DIR)")
    ap.add_argument("--calibrated", action="store_true")
    ap.add_argument("--speed", action="store_true")
    ap.add_argument("--base", nargs="+", default=["203eff4"], help="the commits whose estimate_motion is timed")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    snippets = args.snippets
    if not snippets and os.environ.get("GTSAM_ROTFIT_KITTI_DIR"):
        root = os.environ["GTSAM_ROTFIT_KITTI_DIR"]
        snippets = [os.path.join(root, f"KITTI_sequence_{k}") for k in (1, 2)]
    if snippets:
        real(snippets, args.calibrated)
    if args.speed:
        speed(args.base, args.repeat)
    if not snippets and not args.speed:
        ap.error("nothing to do: give --snippets (or GTSAM_ROTFIT_KITTI_DIR) and/or --speed")


if __name__ == "__main__":
    main()
