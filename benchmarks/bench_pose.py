"""Exact-ML pose in numpy vs fit_pose vs Open3D GICP, and fns vs its einsum baseline, in one run.

Reproduce (from the repository root, package installed; Open3D optional):

    pip install -e '.[bench]'                 # open3d + libusb-package (Open3D's wheels need libusb-1.0.so.0)
    python benchmarks/bench_pose.py           # N = 1e3, 1e4, 1e5
    python benchmarks/bench_pose.py --sizes 1000 10000 --repeats 11 --trials 40
    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 python benchmarks/bench_pose.py   # one thread each

Scene (the issue's): points uniform in a 2 m x 2 m box 6-10 m ahead of a
stereo-like sensor at the origin; each point's covariance has sd ``lateral``
across its ray and 6x that along it (stereo depth error), growing with the
squared distance; the same points seen again after a motion r' = R r + t by a
second sensor at the origin of the second frame (its own ray covariances);
both sides noisy.

Timed (median wall and CPU time over ``--repeats`` on one draw, validation
and the covariance of the estimate included, as a user calls them; GICP
without building its PointClouds):

- ``pose_ml``: the numpy exact-ML pose (gtsam_rotfit.estimators.pose);
- ``fit_pose``: GTSAM Levenberg-Marquardt on PosePointSetFactor + Marginals;
- Open3D GICP: ``TransformationEstimationForGeneralizedICP.compute_transformation``
  with the known correspondences and the same per-point covariances
  (``PointCloud.covariances``; ``PointCloud.transform`` rotates them), iterated
  from the identity until the increment is below 1e-10 (rad and m relative),
  as ``registration_generalized_icp`` does internally but without its
  nearest-neighbour search (which would re-estimate the correspondences);
- ``fns`` (rotation only) on the centred points against the straightforward
  (N, 3, 3) einsum transcription ``einsum_fns.py`` (no validation, no guards);
- fns's input validation (``validate_pairs``) on the same pairs, with the
  compiled pass (gtsam_rotfit/core/_fastcheck.c) where it is installed and
  with the numpy tests alone, as a share of ``fns``.

Accuracy: over ``--trials`` fresh noise draws (same true pose and points), the
RMS rotation error (angle, rad) and translation error (m) of each pose
estimator, divided by the KCR lower bound at the true values (the 6x6 Fisher
information, computed here independently with einsum). Values near 1 are
optimal; the ratio's sampling error is about 1 / sqrt(2 trials).

The machine may be shared: the ratios measured in one run are what counts;
the load is printed (os.getloadavg) at the start and the end.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

import gtsam_rotfit as gr
from gtsam_rotfit import pose_ml
from gtsam_rotfit.core import validation

sys.path.insert(0, os.path.dirname(__file__))
from einsum_fns import einsum_fns  # noqa: E402


def load_open3d():
    """Open3D, or (None, reason): through the package's one loader
    (:func:`gtsam_rotfit.experiment.peers.import_open3d`, which loads the
    libusb-1.0 of the ``libusb-package`` wheel where the system has none)."""
    from gtsam_rotfit.experiment.peers import import_open3d

    try:
        o3d = import_open3d()
    except (ImportError, OSError) as exc:
        return None, f"{type(exc).__name__}: {exc}"
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d, ""


def ray_covariances(points, lateral, depth_ratio, mean_dist):
    """sd ``lateral * (d / mean_dist)^2`` across the ray from the origin,
    ``depth_ratio`` times that along it."""
    d = np.linalg.norm(points, axis=1)
    u = points / d[:, None]
    sl = lateral * (d / mean_dist) ** 2
    return sl[:, None, None] ** 2 * (np.eye(3) + (depth_ratio**2 - 1.0) * np.einsum("ni,nj->nij", u, u))


def make_scene(rng, n, lateral, depth_ratio=6.0):
    X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(6, 10, n)])
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(np.deg2rad(10.0) * axis / np.linalg.norm(axis)).as_matrix()
    t = np.array([0.3, -0.1, -0.5])  # half a metre forward, a little sideways
    Xp = X @ R.T + t
    V = ray_covariances(X, lateral, depth_ratio, 8.0)
    Vp = ray_covariances(Xp, lateral, depth_ratio, 8.0)
    return dict(X=X, Xp=Xp, R=R, t=t, V=V, Vp=Vp, L=np.linalg.cholesky(V), Lp=np.linalg.cholesky(Vp))


def draw(rng, sc):
    n = len(sc["X"])
    r = sc["X"] + np.einsum("nij,nj->ni", sc["L"], rng.standard_normal((n, 3)))
    rp = sc["Xp"] + np.einsum("nij,nj->ni", sc["Lp"], rng.standard_normal((n, 3)))
    return r, rp


def kcr_pose(sc):
    """KCR bound of (rotation angle, translation) at the true values: the
    inverse of sum_a D_a^T W_a D_a, D_a = ([R X_a]x, -I) for the left
    increments (w, dt), W_a = (V0' + R V0 R^T)^-1 (independent einsum code)."""
    R, X = sc["R"], sc["X"]
    W = np.linalg.inv(sc["Vp"] + np.einsum("ij,njk,lk->nil", R, sc["V"], R))
    s = X @ R.T
    z = np.zeros(len(s))
    K = np.stack([np.stack([z, -s[:, 2], s[:, 1]], -1), np.stack([s[:, 2], z, -s[:, 0]], -1),
                  np.stack([-s[:, 1], s[:, 0], z], -1)], 1)
    D = np.concatenate([K, -np.broadcast_to(np.eye(3), K.shape)], axis=2)
    C = np.linalg.inv(np.einsum("nki,nkl,nlj->ij", D, W, D))
    return float(np.sqrt(np.trace(C[:3, :3]))), float(np.sqrt(np.trace(C[3:, 3:])))


class Gicp:
    """Open3D GICP with known correspondences, iterated to convergence."""

    def __init__(self, o3d, r, rp, V, Vp):
        self.o3d = o3d
        reg = o3d.pipelines.registration
        self.src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(r))
        self.src.covariances = o3d.utility.Matrix3dVector(V)
        self.tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rp))
        self.tgt.covariances = o3d.utility.Matrix3dVector(Vp)
        n = len(r)
        self.corres = o3d.utility.Vector2iVector(np.column_stack([np.arange(n), np.arange(n)]).astype(np.int32))
        self.est = reg.TransformationEstimationForGeneralizedICP()
        self.scale = float(np.abs(rp).max())

    def __call__(self, max_iter=100, tol=1e-10):
        s = self.o3d.geometry.PointCloud(self.src)  # a copy: transform() works in place
        T = np.eye(4)
        for it in range(1, max_iter + 1):
            D = self.est.compute_transformation(s, self.tgt, self.corres)
            s.transform(D)  # points and covariances
            T = D @ T
            dw = np.linalg.norm(Rotation.from_matrix(D[:3, :3]).as_rotvec())
            if dw < tol and np.linalg.norm(D[:3, 3]) < tol * self.scale:
                return T, it
        return T, max_iter


def median_time(f, repeats):
    """(median wall time, median CPU time of the process) in seconds. The
    CPU time (all threads) is the work done; on a shared machine the wall
    time also includes waiting for a core."""
    f()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        f()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def angle(Ra, Rb):
    return float(np.linalg.norm(Rotation.from_matrix(Ra.T @ Rb).as_rotvec()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--repeats", type=int, default=7, help="timing repeats (median), default 7")
    ap.add_argument("--trials", type=int, default=20, help="noise draws for the accuracy (1e5: a quarter), default 20")
    ap.add_argument("--lateral", type=float, default=0.005, help="lateral sd at 8 m (m), default 0.005")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-open3d", action="store_true", help="skip Open3D even if installed")
    args = ap.parse_args(argv)
    o3d, why = (None, "--no-open3d") if args.no_open3d else load_open3d()
    if o3d is None:
        print(f"Open3D GICP skipped ({why}); install it with  pip install -e '.[bench]'")
    print(f"load average at start: {os.getloadavg()[0]:.2f} (2-core machine: above ~2 the timings include waiting)")
    print(f"threads: OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'default')}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'default')}")
    rng = np.random.default_rng(args.seed)
    timing, accuracy = [], []
    for n in args.sizes:
        sc = make_scene(rng, n, args.lateral)
        r, rp = draw(rng, sc)
        V, Vp = sc["V"], sc["Vp"]
        a = (r, rp, V, Vp)
        row = {"N": n}
        est = pose_ml(*a)
        row["pose_ml"] = median_time(lambda: pose_ml(*a), args.repeats)
        row["pose_ml_it"] = est.iterations
        fp = gr.fit_pose(*a)
        row["fit_pose"] = median_time(lambda: gr.fit_pose(*a), max(3, args.repeats // 2))
        row["fit_pose_it"] = fp.iterations
        row["dR fit_pose"] = angle(est.R, fp.R)
        if o3d is not None:
            g = Gicp(o3d, *a)
            Tg, it_g = g()
            row["gicp"] = median_time(g, args.repeats)
            row["gicp_it"] = it_g
            row["dR gicp"] = angle(est.R, Tg[:3, :3])
        rc, rpc = r - r.mean(axis=0), rp - rp.mean(axis=0)
        c = (rc, rpc, V, Vp)
        row["fns"] = median_time(lambda: gr.fns(*c), args.repeats)
        row["fns_it"] = gr.fns(*c).iterations
        row["einsum"] = median_time(lambda: einsum_fns(*c), max(3, args.repeats // 2))
        row["dR einsum"] = angle(gr.fns(*c).R, einsum_fns(*c)[0])
        # fns's input validation (validate_pairs, as fns calls it): the
        # compiled pass where installed, and the numpy tests alone
        row["validate"] = median_time(lambda: validation.validate_pairs(*c), args.repeats)
        fused = validation.FUSED
        try:
            validation.FUSED = False
            row["validate numpy"] = median_time(lambda: validation.validate_pairs(*c), args.repeats)
        finally:
            validation.FUSED = fused
        timing.append(row)

        kr, kt = kcr_pose(sc)
        trials = args.trials if n < 100000 else max(2, args.trials // 4)
        err = {"pose_ml": [], "fit_pose": [], "gicp": []}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", gr.ConvergenceWarning)
            for _ in range(trials):
                r, rp = draw(rng, sc)
                e = pose_ml(r, rp, V, Vp)
                err["pose_ml"].append((angle(e.R, sc["R"]), np.linalg.norm(e.t - sc["t"])))
                f = gr.fit_pose(r, rp, V, Vp)
                err["fit_pose"].append((angle(f.R, sc["R"]), np.linalg.norm(f.t - sc["t"])))
                if o3d is not None:
                    T, _ = Gicp(o3d, r, rp, V, Vp)()
                    err["gicp"].append((angle(T[:3, :3], sc["R"]), np.linalg.norm(T[:3, 3] - sc["t"])))
        for name, es in err.items():
            if es:
                es = np.array(es)
                rms = np.sqrt((es**2).mean(axis=0))
                accuracy.append((n, name, trials, rms[0], kr, rms[1], kt))

    for kind, k in (("wall", 0), ("CPU (all threads)", 1)):
        print(f"\nTimes, {kind} (median ms; ratios to pose_ml, and einsum to fns, in the same run)")
        print(f"{'N':>7} {'pose_ml':>9} {'fit_pose':>9} {'x':>5} {'GICP':>9} {'x':>5} {'fns':>8} {'einsum':>8} {'x':>5}")
        for row in timing:
            pm = row["pose_ml"][k]
            gi = f"{1e3 * row['gicp'][k]:9.2f} {row['gicp'][k] / pm:5.2f}" if "gicp" in row else f"{'-':>9} {'-':>5}"
            print(f"{row['N']:>7} {1e3 * pm:9.2f} {1e3 * row['fit_pose'][k]:9.2f} {row['fit_pose'][k] / pm:5.2f} {gi} "
                  f"{1e3 * row['fns'][k]:8.2f} {1e3 * row['einsum'][k]:8.2f} {row['einsum'][k] / row['fns'][k]:5.1f}")
    compiled = "installed" if validation.FUSED else "NOT installed (no C compiler at install?): numpy both times"
    print(f"\nValidation inside fns, wall (median ms; compiled pass {compiled})")
    print(f"{'N':>7} {'validate':>9} {'% fns':>6} {'numpy':>9} {'% fns':>6} {'x':>5}")
    for row in timing:
        f, vc, vn = row["fns"][0], row["validate"][0], row["validate numpy"][0]
        print(f"{row['N']:>7} {1e3 * vc:9.3f} {100 * vc / f:6.1f} {1e3 * vn:9.3f} {100 * vn / f:6.1f} {vn / vc:5.1f}")
    print("\nIterations and agreement with pose_ml (rad)")
    for row in timing:
        gi = f", GICP {row['gicp_it']} (|dR| {row['dR gicp']:.1e})" if "gicp" in row else ""
        print(f"{row['N']:>7}: pose_ml {row['pose_ml_it']}, fit_pose LM {row['fit_pose_it']} (|dR| {row['dR fit_pose']:.1e})"
              f"{gi}; fns {row['fns_it']} (|dR einsum| {row['dR einsum']:.1e})")
    print("\nAccuracy over noise draws: RMS error / KCR bound (rotation angle; translation)")
    print(f"{'N':>7} {'method':>9} {'trials':>6} {'rms rot rad':>12} {'KCR':>9} {'ratio':>6} {'rms t m':>10} {'KCR':>9} {'ratio':>6}")
    for n, name, trials, er, kr, et, kt in accuracy:
        print(f"{n:>7} {name:>9} {trials:>6} {er:12.3e} {kr:9.3e} {er / kr:6.2f} {et:10.3e} {kt:9.3e} {et / kt:6.2f}")
    print(f"\nload average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
