"""Geodetic datum transformation (7-parameter Helmert) with full station covariances.

    python examples/geodetic_helmert.py [--stations 15] [--trials 1000] [--seed 0]

Twenty-odd stations spread over ~100 km near 47 N 8 E have Earth-centred
(ECEF, ~6.4e6 m) coordinates in two datums, related by r' = s R r + t with a
scale of 1 + 1.7 ppm, rotations of a few arc-seconds and a translation of
~100 m. Each station's coordinates carry a 3x3 covariance of a few mm on both
sides, correlated and different from station to station (as from GNSS
campaigns with different session lengths and geometry). The script
estimates the transformation by Umeyama's isotropic closed form and by the
exact ML (weighted total least squares with both sides' covariances), and
compares both with the truth and with the KCR lower bound, in one
realization and over Monte Carlo trials.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

import gtsam_rotfit as gr

ARCSEC = math.radians(1.0 / 3600.0)


def rotation(rotvec) -> np.ndarray:
    w = np.asarray(rotvec, float)
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / (th or 1.0)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def station_covariances(rng, n, lat, lon) -> np.ndarray:
    """Few-mm covariances in each station's local east-north-up frame (up
    2-3x worse than horizontal, a random horizontal correlation, a
    station-dependent overall precision), rotated to ECEF."""
    V = np.empty((n, 3, 3))
    for a in range(n):
        sl, cl, so, co = math.sin(lat[a]), math.cos(lat[a]), math.sin(lon[a]), math.cos(lon[a])
        enu = np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])  # rows e, n, u in ECEF
        q = rng.uniform(1.0, 3.0)  # station quality
        se, sn, su = q * 1.5e-3 * rng.uniform(0.8, 1.2), q * 1.5e-3 * rng.uniform(0.8, 1.2), q * 4e-3
        rho = rng.uniform(-0.6, 0.6)
        C = np.array([[se * se, rho * se * sn, 0.0], [rho * se * sn, sn * sn, 0.0], [0.0, 0.0, su * su]])
        V[a] = enu.T @ C @ enu
    return V


def network(rng, n):
    a, f = 6378137.0, 1 / 298.257223563  # GRS80/WGS84 ellipsoid
    e2 = f * (2 - f)
    lat = math.radians(47.0) + rng.uniform(-0.5, 0.5, n) * 100e3 / 6.37e6
    lon = math.radians(8.0) + rng.uniform(-0.5, 0.5, n) * 100e3 / (6.37e6 * math.cos(math.radians(47.0)))
    h = rng.uniform(300.0, 2500.0, n)
    N = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    X = np.stack([(N + h) * np.cos(lat) * np.cos(lon), (N + h) * np.cos(lat) * np.sin(lon),
                  (N * (1 - e2) + h) * np.sin(lat)], axis=1)
    return X, station_covariances(rng, n, lat, lon), station_covariances(rng, n, lat, lon)


def sample(rng, V):
    return np.einsum("nij,nj->ni", np.linalg.cholesky(V), rng.standard_normal(V.shape[:2]))


def errors(est, R, s, t):
    """(rotation error in arc-seconds (vector), scale error in ppm, translation error in mm (vector))."""
    w = est.R @ R.T
    dw = 0.5 * np.array([w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]])  # small-angle
    return dw / ARCSEC, (est.s / s - 1.0) * 1e6, (np.asarray(est.t) - t) * 1e3


def main(stations=15, trials=1000, seed=0):
    rng = np.random.default_rng(seed)
    X, V, Vp = network(rng, stations)
    R = rotation(np.array([1.2, -0.8, 2.1]) * ARCSEC)
    s = 1.0 + 1.7e-6
    t = np.array([85.2, -42.7, 110.9])
    Xp = s * X @ R.T + t
    bound = gr.similarity_kcr_bound(X, Xp, V, Vp, R, s, t)
    sd_rot = math.degrees(bound.rms_angle) * 3600
    sd_s = bound.rms_log_scale * 1e6
    print(f"{stations} stations over ~100 km, ECEF |r| ~ {np.linalg.norm(X, axis=1).mean():.4g} m, "
          f"station sigmas {1e3 * np.sqrt(np.linalg.eigvalsh(V).min()):.1f}-{1e3 * np.sqrt(np.linalg.eigvalsh(V).max()):.1f} mm")
    print(f"truth: s - 1 = {(s - 1) * 1e6:.3f} ppm, rotation (arc-sec) {np.array2string(np.array([1.2, -0.8, 2.1]), precision=3)}, "
          f"t = {np.array2string(t, precision=3)} m")
    print(f"KCR bound: RMS rotation {sd_rot:.4f} arc-sec, scale {sd_s:.4f} ppm")

    r, rp = X + sample(rng, V), Xp + sample(rng, Vp)
    ml = gr.similarity_ml(r, rp, V, Vp)
    um = gr.umeyama_similarity(r, rp, V, Vp)
    print("\none realization       rotation error (arc-sec)        scale err (ppm)   2J (3N-7 = %d)" % (3 * stations - 7))
    for name, est in (("Umeyama (isotropic)", um), ("exact ML", ml)):
        dw, ds, _ = errors(est, R, s, t)
        print(f"  {name:20s} {' '.join(f'{v:+.4f}' for v in dw):34s} {ds:+9.4f}        {2 * est.cost:8.2f}")
    C = ml.covariance
    print(f"  ML 1-sigma (predicted): rotation {np.array2string(np.degrees(np.sqrt(np.diag(C[:3, :3]))) * 3600, precision=4)} "
          f"arc-sec, scale {ml.s * math.sqrt(C[6, 6]) * 1e6:.4f} ppm, "
          f"t {np.array2string(1e3 * np.sqrt(np.diag(ml.translation_covariance)), precision=1)} mm")
    print("  (t is ECEF: a rotation about the geocentre moves the network like a translation, so t's")
    print("   sigma is ~|r| x the rotation sigma; the network's centroid is located to mm)")
    print(f"  ML: {ml.iterations} Newton iterations, converged {ml.converged}")

    E = {"Umeyama": ([], []), "exact ML": ([], [])}
    for _ in range(trials):
        r, rp = X + sample(rng, V), Xp + sample(rng, Vp)
        for name, est in (("Umeyama", gr.umeyama_similarity(r, rp)), ("exact ML", gr.similarity_ml(r, rp, V, Vp))):
            dw, ds, _ = errors(est, R, s, t)
            E[name][0].append(dw @ dw)
            E[name][1].append(ds * ds)
    print(f"\n{trials} Monte Carlo trials     RMS rotation (arc-sec)   x KCR    RMS scale (ppm)   x KCR")
    print(f"  {'KCR bound':20s}   {sd_rot:10.4f}                      {sd_s:10.4f}")
    for name, (ew, es) in E.items():
        rw, rs = math.sqrt(np.mean(ew)), math.sqrt(np.mean(es))
        print(f"  {name:20s}   {rw:10.4f}           {rw / sd_rot:6.3f}     {rs:10.4f}        {rs / sd_s:6.3f}")
    print(f"  (Monte Carlo standard error of each ratio ~{1 / math.sqrt(2 * trials):.3f} relative)")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stations", type=int, default=15)
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    main(a.stations, a.trials, a.seed)
