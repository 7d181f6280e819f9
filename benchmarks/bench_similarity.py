"""Speed of the exact-ML similarity (Sim3 / Helmert) against Umeyama and
against stock GTSAM exact ML with nuisance points.

Timed on the same data (stereo-like covariances on both sides, depth error
5x lateral, random per-point orientation and size; r' = s R r + t with a 30
degree rotation and s = 2.5):

* ``umeyama_similarity``: the isotropic closed form (baseline of the ratios;
  not the same estimate);
* ``similarity_ml``: this package's exact ML in numpy (t eliminated, Newton
  on (R, log s), from the Umeyama start), including validation and the 7x7
  covariance;
* ``fit_similarity``: GTSAM LM on one ``SimilarityPointSetFactor`` from the
  ``similarity_ml`` start, with the polish and ``Marginals``;
* stock exact ML: the same ML problem as a GTSAM graph with every true point
  as a variable -- N ``Point3`` variables with a ``PriorFactorPoint3``
  (covariance V0[r_a]) each and one CustomFactor per point for
  r'_a = S x_a (covariance V0[r'_a], analytic Jacobians), LM from the
  Umeyama start with the points at their data, then ``Marginals`` of S. By
  default only at N <= 1e3 (``--stock-max``): one Python CustomFactor per
  point costs ~50 us per linearization, ~10 s per LM at N = 1e5.

Times are the best of ``--repeat`` runs. Ratios are against Umeyama and,
where it ran, against stock GTSAM, in the same run. The estimates of the
three ML methods are compared (they must agree to ~1e-9).

Reproduce (one BLAS thread: on a loaded 2-core machine OpenBLAS threads
contend on every length-N dot product, measured 5-10x slower)::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_similarity.py     # N = 1e3, 1e5; ~1 min
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_similarity.py --sizes 1000 --repeat 5
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import gtsam
import numpy as np

import gtsam_rotfit as gr

KS = gtsam.symbol("S", 0)


def scene(rng, n, sigma=0.005):
    pts = rng.uniform(-1, 1, size=(n, 3)) * [1.0, 0.7, 0.4] + [0.0, 0.0, 2.0]
    axis = rng.normal(size=3)
    R = gtsam.Rot3.Expmap(np.deg2rad(30) * axis / np.linalg.norm(axis)).matrix()
    s, t = 2.5, np.array([0.3, -0.2, 1.0])

    def covs(scale):
        q = rng.normal(size=(n, 4))
        Q = np.array([gtsam.Rot3.Quaternion(*(x / np.linalg.norm(x))).matrix() for x in q])
        sd = scale * sigma * np.exp(rng.uniform(-np.log(2), np.log(2), size=n))
        D = np.zeros((n, 3, 3))
        D[:, 0, 0] = D[:, 1, 1] = sd**2
        D[:, 2, 2] = (5 * sd) ** 2
        return Q @ D @ Q.transpose(0, 2, 1)

    V, Vp = covs(1.0), covs(s)
    r = pts + np.einsum("nij,nj->ni", np.linalg.cholesky(V), rng.standard_normal((n, 3)))
    rp = s * pts @ R.T + t + np.einsum("nij,nj->ni", np.linalg.cholesky(Vp), rng.standard_normal((n, 3)))
    return r, rp, V, Vp


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def lm_params():
    """LM settings as the package's fits use them (relative tolerance 1e-10, no absolute one)."""
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(0.0)
    p.setMaxIterations(100)
    return p


def stock_ml(r, rp, V, Vp, start):
    """Exact ML with every true point a variable (stock GTSAM priors + one
    CustomFactor per point r'_a = S x_a). Returns (R, s, t, covariance)."""
    n = len(r)
    X = gtsam.symbol_shorthand.P
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    v.insert(KS, start)

    def transform_factor(rp_a, noise, key):
        def error(this, values, H):
            S = values.atSimilarity3(KS)
            x = values.atPoint3(key)
            R, s = S.rotation().matrix(), S.scale()
            y = S.transformFrom(x)
            if H is not None:
                sR = s * R
                H[0] = np.hstack([-sR @ _skew(x), sR, (sR @ x)[:, None]])  # d(S x)/d(omega, u, lambda)
                H[1] = sR
            return y - rp_a

        return gtsam.CustomFactor(noise, [KS, key], error)

    for a in range(n):
        g.add(gtsam.PriorFactorPoint3(X(a), r[a], gtsam.noiseModel.Gaussian.Covariance(V[a])))
        g.add(transform_factor(rp[a], gtsam.noiseModel.Gaussian.Covariance(Vp[a]), X(a)))
        v.insert(X(a), r[a])
    p = lm_params()
    out = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
    S = out.atSimilarity3(KS)
    C = gtsam.Marginals(g, out).marginalCovariance(KS)
    return S.rotation().matrix(), S.scale(), S.scale() * np.asarray(S.translation()), C


def best(f, repeat):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
    return min(times), out


def angle(Ra, Rb):
    return float(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(Ra.T @ Rb))))


def main(sizes=(1000, 100000), repeat=3, stock_max=1000, seed=0):
    print(f"# bench_similarity  python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    print(f"# best of {repeat}; ratios in this run\n")
    print("| N | method | time (s) | vs Umeyama | stock GTSAM / this | |ds/s| vs similarity_ml | angle vs similarity_ml (rad) |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    rng = np.random.default_rng(seed)
    w = scene(np.random.default_rng(seed + 1), 20)  # warm-up: lazy imports (gtsam side, scipy.stats) not timed
    gr.fit_similarity(*w)
    stock_ml(*w, gtsam.Similarity3())
    for n in sizes:
        r, rp, V, Vp = scene(rng, n)
        t_um, um = best(lambda: gr.umeyama_similarity(r, rp), repeat)
        with warnings.catch_warnings():
            warnings.simplefilter("error", gr.ConvergenceWarning)
            t_ml, ml = best(lambda: gr.similarity_ml(r, rp, V, Vp), repeat)
            t_fit, fit = best(lambda: gr.fit_similarity(r, rp, V, Vp), max(1, repeat - 1))
        rows = [("umeyama_similarity", t_um, um.R, um.s), ("similarity_ml", t_ml, ml.R, ml.s),
                ("fit_similarity (LM + Marginals)", t_fit, fit.R, fit.s)]
        t_stock = None
        if n <= stock_max:
            t_stock, (Rs, ss, _, _) = best(lambda: stock_ml(r, rp, V, Vp, um.similarity3), max(1, repeat - 2))
            rows.append(("stock GTSAM, N Point3 + N CustomFactor", t_stock, Rs, ss))
        for name, t, R, s in rows:
            stock = f"{t_stock / t:.1f}x" if t_stock is not None else "-"
            print(f"| {n} | {name} | {t:.4f} | {t / t_um:.1f} | {stock} | {abs(s / ml.s - 1):.1e} | "
                  f"{angle(np.asarray(R), np.asarray(ml.R)):.1e} |")
    print("\n(Umeyama is a different, isotropic estimate: its differences are statistical, not round-off.)")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 100000])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--stock-max", type=int, default=1000, help="largest N for the stock GTSAM graph")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    main(tuple(a.sizes), a.repeat, a.stock_max, a.seed)
