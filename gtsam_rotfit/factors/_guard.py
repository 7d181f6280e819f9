"""The guarded bridge between a numpy residual model and ``gtsam.CustomFactor``.

GTSAM calls a CustomFactor's ``error_func(this, values, H)`` from C++. Two
mistakes there crash the interpreter instead of raising: a Jacobian assigned
to ``H[i]`` with the wrong shape, and (through it) a wrong-sized residual.
Everything in this module exists so that such mistakes become Python
exceptions before GTSAM sees the arrays:

* keys (integers or ``gtsam.Symbol`` objects) are checked to be in [0, 2^64)
  at construction;
* the value at each key is fetched with a clear ``KeyError`` (missing) or
  ``TypeError`` (wrong type, e.g. a Pose3 where a Rot3 is expected), and
  checked finite;
* the residual and every Jacobian are checked for shape and finiteness
  before they are handed over.

The error function is a closure over the residual model only (not over the
factor object), so a factor held by a graph keeps no reference cycle through
C++ that Python's collector cannot see.

The input helpers every factor shares (:func:`pair_inputs`,
:func:`set_inputs`, :func:`check_weights`, :func:`flatten`) live here too.
"""

from __future__ import annotations

import numbers

import gtsam
import numpy as np

from ..core import linalg as la
from ..core.validation import PairData, validate_pairs
from . import pickling

_KEY_MAX = 2**64


# Symbol objects GTSAM users pass as keys; their integer key is ``.key()``.
_SYMBOL_TYPES = tuple(getattr(gtsam, n) for n in ("Symbol", "LabeledSymbol") if hasattr(gtsam, n))


def check_key(key, name: str = "key") -> int:
    """A gtsam key: an integer (e.g. ``gtsam.symbol('x', 0)``) or a
    ``gtsam.Symbol`` / ``gtsam.LabeledSymbol`` object; returns the int."""
    if isinstance(key, _SYMBOL_TYPES):
        key = key.key()
    if isinstance(key, bool) or not isinstance(key, numbers.Integral):
        raise TypeError(
            f"Expected `{name}` to be an integer gtsam key or a gtsam.Symbol (e.g. gtsam.symbol('x', 0)), "
            f"got {type(key).__name__}"
        )
    k = int(key)
    if not 0 <= k < _KEY_MAX:
        raise ValueError(f"Expected `{name}` in [0, 2**64), got {k}")
    return k


def key_name(key: int) -> str:
    return gtsam.DefaultKeyFormatter(key)


def _fetch(values, key: int, type_name: str, getter: str, owner: str):
    if not isinstance(values, gtsam.Values):
        raise TypeError(f"Expected a gtsam.Values, got {type(values).__name__}")
    if not values.exists(key):
        raise KeyError(f"Expected a {type_name} at key {key_name(key)} for {owner}, but the Values have no such key")
    try:
        return getattr(values, getter)(key)
    except RuntimeError as exc:
        raise TypeError(
            f"Expected the value at key {key_name(key)} to be a gtsam.{type_name} for {owner}; gtsam says: {exc}"
        ) from None


def rot3_at(values, key: int, owner: str) -> np.ndarray:
    """The rotation matrix at ``key`` (a gtsam.Rot3)."""
    R = _fetch(values, key, "Rot3", "atRot3", owner).matrix()
    if not np.isfinite(R).all():
        raise ValueError(f"Expected a finite Rot3 at key {key_name(key)} for {owner}, got {R.tolist()}")
    return R


def pose3_at(values, key: int, owner: str):
    """(R, t) of the gtsam.Pose3 at ``key``."""
    M = _fetch(values, key, "Pose3", "atPose3", owner).matrix()  # (one call: R and t as stored)
    R, t = M[:3, :3], M[:3, 3]
    if not np.isfinite(M).all():
        raise ValueError(f"Expected a finite Pose3 at key {key_name(key)} for {owner}, got R={R.tolist()}, t={t.tolist()}")
    return R, t


def check_output(z: np.ndarray, dim: int, owner: str) -> np.ndarray:
    z = np.ascontiguousarray(z, dtype=np.float64)
    if z.shape != (dim,):
        raise RuntimeError(f"internal error in {owner}: residual of shape {z.shape}, expected ({dim},)")
    if not np.isfinite(z).all():
        raise ValueError(f"Expected a finite residual in {owner}, got non-finite entries (degenerate estimate?)")
    return z


def check_jacobian(J: np.ndarray, rows: int, cols: int, owner: str, which: int) -> np.ndarray:
    """Shape and finiteness check of a Jacobian before it reaches GTSAM (a
    mis-sized one assigned to H crashes the interpreter)."""
    J = np.asfortranarray(J, dtype=np.float64)
    if J.shape != (rows, cols):
        raise RuntimeError(
            f"internal error in {owner}: Jacobian {which} of shape {J.shape}, expected ({rows}, {cols}); "
            "refusing to pass it to GTSAM"
        )
    if not np.isfinite(J).all():
        raise ValueError(f"Expected a finite Jacobian in {owner}, got non-finite entries (degenerate estimate?)")
    return J


def unit_or_robust_noise(dim: int, loss, owner: str):
    """The noise model of a whitened residual: ``Unit(dim)``, optionally
    wrapped in a robust kernel.

    ``loss`` may be None, a ``gtsam.noiseModel.mEstimator.Base`` (wrapped as
    ``Robust(loss, Unit(dim))``) or a ``gtsam.noiseModel.Robust`` whose inner
    model is a unit model of dimension ``dim`` (the residual is already
    whitened; any other inner model would whiten twice).
    """
    if loss is None:
        return gtsam.noiseModel.Unit.Create(dim)
    if isinstance(loss, gtsam.noiseModel.mEstimator.Base):
        return gtsam.noiseModel.Robust.Create(loss, gtsam.noiseModel.Unit.Create(dim))
    if isinstance(loss, gtsam.noiseModel.Robust):
        if loss.dim() != dim or not loss.noise().isUnit():
            raise ValueError(
                f"Expected `loss` to be a gtsam.noiseModel.Robust around noiseModel.Unit.Create({dim}) for {owner} "
                f"(its residual is already whitened), got dimension {loss.dim()} around "
                f"{type(loss.noise()).__name__}"
            )
        # a copy: every factor has its own noise-model object (pickling finds the factor by it)
        return gtsam.noiseModel.Robust.Create(loss.robust(), loss.noise())
    raise TypeError(
        "Expected `loss` to be None, a gtsam.noiseModel.mEstimator kernel (e.g. "
        f"gtsam.noiseModel.mEstimator.Cauchy.Create(1.0)) or a gtsam.noiseModel.Robust, got {type(loss).__name__}"
    )


def pair_inputs(r, r_prime, cov, cov_prime, names=("r", "r_prime", "cov", "cov_prime")) -> PairData:
    """Validate one pair: points of shape (3,), covariances (3, 3)."""
    for x, name in zip((r, r_prime), names[:2]):
        if np.shape(x) != (3,):
            raise ValueError(f"Expected `{name}` to have shape (3,) (one point), got {np.shape(x)}")
    for c, name in zip((cov, cov_prime), names[2:]):
        if np.shape(c) != (3, 3):
            raise ValueError(f"Expected `{name}` to have shape (3, 3) (one covariance), got {np.shape(c)}")
    return validate_pairs(
        np.reshape(r, (1, 3)), np.reshape(r_prime, (1, 3)), np.reshape(cov, (1, 3, 3)),
        np.reshape(cov_prime, (1, 3, 3)), min_points=1, check_geometry=False,
    )


def set_inputs(r, r_prime, cov, cov_prime) -> PairData:
    """Validate N >= 1 pairs: (N, 3) points, (N, 3, 3) or (3, 3) covariances."""
    return validate_pairs(r, r_prime, cov, cov_prime, min_points=1, check_geometry=False)


def check_weights(weights, n: int) -> np.ndarray | None:
    """Per-pair weights (N,), finite and >= 0; returns their square roots."""
    if weights is None:
        return None
    w = np.array(weights, dtype=np.float64, copy=True)
    if w.shape != (n,):
        raise ValueError(f"Expected `weights` to have shape ({n},), got {w.shape}")
    if not (np.isfinite(w).all() and (w >= 0).all()):
        i = int(np.argmax(~(np.isfinite(w) & (w >= 0))))
        raise ValueError(f"Expected finite non-negative `weights`, got {w[i]!r} at index {i}")
    return np.sqrt(w)


def flatten(z: np.ndarray, z_D_x: np.ndarray | None, sqrt_w: np.ndarray | None):
    """(3, N) residuals and (P, 3, N) Jacobians -> (3N,) and (3N, P), pair-major,
    each pair scaled by its sqrt weight (the Jacobian in Fortran order)."""
    if sqrt_w is not None:
        z = z * sqrt_w
        if z_D_x is not None:
            z_D_x = z_D_x * sqrt_w
    zv = z.T.ravel()
    if z_D_x is None:
        return zv, None
    # Fortran order (the transpose of a C-order (P, 3N) array): one copy, in
    # the layout GTSAM takes (check_jacobian's asfortranarray) without another
    P, _, n = z_D_x.shape
    return zv, np.ascontiguousarray(np.swapaxes(z_D_x, 1, 2)).reshape(P, 3 * n).T


# The compressed rows come from the Cholesky factor of the Gauss-Newton
# matrix H = J^T J while its eigenvalue ratio is above this (relative error
# ~eps / ratio < 2e-8 in its weakest direction: what GTSAM's own default
# Cholesky elimination of the full rows has too), else from a QR of [J z],
# which keeps the digits of J itself (points far from the origin).
_COMPRESS_CHOLESKY_RTOL = 1e-8


# Pairs per block of the compressed evaluation: the block's temporaries
# (~30 rows of it) stay in the CPU caches, and the process's heap does not
# grow and shrink by megabytes per call (glibc returns freed memory above its
# trim threshold to the system, and every call then page-faults it back;
# blocks of 4096 pairs stay below it). Smaller blocks pay the per-block
# overhead, larger ones the cache misses; benchmarks/bench_pose.py reports
# fit_pose / pose_ml, the ratio this size was chosen by.
COMPRESS_BLOCK = 4096


# Where J's rows are known to lie in a subspace (P - k of the P tangent
# directions: the complement of a gauge, such as the between factor's common
# translation), the rows come from the Cholesky factor of H on that subspace
# if that restriction holds H to this fraction of |H| (the gauge's round-off
# leaves ~eps |H|; a rotation orthonormal to the 1e-10 that the compiled sums
# admit, ~1e-10 |H|); else from the QR of [J z].
_SPAN_LEAK_RTOL = 1e-10


def compress(whitened, n: int, sqrt_w: np.ndarray | None, dim: int, jacobian: bool, sums=None, span=None):
    """The whitened residuals of N pairs, in blocks, -> the same Gauss-Newton
    model in P + 1 rows: (P + 1,) and (P + 1, P) (P = ``dim``).

    ``whitened(sl, jacobian, offset)`` returns the (3, B) whitened residuals
    z of the pairs ``sl`` and their (P, 3, B) Jacobians. With J the (3N, P)
    Jacobian of all 3N residuals (as :func:`flatten` gives them), the rows
    [[A], [0]] and [d; rho], A upper triangular, satisfy A^T A = J^T J,
    A^T d = J^T z and |d|^2 + rho^2 = |z|^2; so |[d; rho] + [A; 0] delta|^2 =
    |z + J delta|^2 for every step delta: the error, gradient, Gauss-Newton
    and LM steps and the marginal covariance are those of the full rows,
    while GTSAM copies and eliminates P + 1 rows instead of 3N, and the
    blocks' temporaries stay in cache. Without a Jacobian, the residual is
    (0, ..., 0, |z|) (the same error). ``sums``: (|z|^2, J^T J, J^T z)
    computed already (whitening.compiled_normal_sums), or None. ``span``:
    an orthonormal (P, m) basis T of a subspace holding J's rows up to
    round-off (J annihilates its complement, e.g. a gauge), or None: the
    Cholesky rows are then those of T^T H T, m of the P rows (H has rank m
    at most, and the full-rank test would send it to the QR rows)."""
    P = dim
    if sums is not None:
        zz, H, g = sums
    else:
        zz = 0.0
        H = np.zeros((P, P))
        g = np.zeros(P)
        for sl in _blocks(n):
            z, z_D_x = _weighted(whitened(sl, jacobian, sl.start), None if sqrt_w is None else sqrt_w[sl])
            zz += la.dot(z, z)
            if jacobian:
                Jr = z_D_x.reshape(P, -1)  # row p: dz / dx_p over (component, pair)
                H += la.gram(Jr, Jr)
                g += la.gram(Jr, z.reshape(1, -1))[:, 0]
    r = np.zeros(P + 1)
    if not jacobian:
        r[P] = np.sqrt(zz)
        return r, None
    A = np.zeros((P + 1, P))
    Hr, gr, T = H, g, span
    if T is not None and np.isfinite(H).all():
        Hr, gr = T.T @ H @ T, T.T @ g
        Hr = 0.5 * (Hr + Hr.T)
        if not np.abs(T @ Hr @ T.T - H).max() <= _SPAN_LEAK_RTOL * np.abs(H).max():
            Hr = np.full_like(Hr, np.nan)  # (to the QR rows)
    w = np.linalg.eigvalsh(Hr) if np.isfinite(Hr).all() else np.array([0.0, 1.0])
    if w[0] > _COMPRESS_CHOLESKY_RTOL * w[-1]:
        L = np.linalg.cholesky(Hr)
        d = np.linalg.solve(L, gr)  # (L lower triangular: L d = J^T z)
        m = len(d)
        A[:m] = L.T if T is None else L.T @ T.T
        r[:m] = d
        r[P] = np.sqrt(max(zz - float(d @ d), 0.0))
        return r, A
    # ill-conditioned: QR of [J z], block by block (the R factors of the
    # blocks stacked and factored again: the same R as one QR of all rows)
    Rs = []
    for sl in _blocks(n):
        z, z_D_x = _weighted(whitened(sl, True, sl.start), None if sqrt_w is None else sqrt_w[sl])
        Rs.append(np.linalg.qr(np.vstack([z_D_x.reshape(P, -1), z.reshape(1, -1)]).T, mode="r"))
    Rq = np.linalg.qr(np.vstack(Rs), mode="r") if len(Rs) > 1 else Rs[0]
    A[: Rq.shape[0]] = Rq[:, :P]
    r[: Rq.shape[0]] = Rq[:, P]
    return r, A


def set_rows(model, whitened, dim: int, jacobian: bool, sums=None):
    """The residual rows and Jacobian of a set model over N pairs: compressed
    (:func:`compress`, the blocks' arrays from the model's arena) when
    ``model.compressed``, else the 3N whitened rows (:func:`flatten`).
    ``whitened(jacobian, sl, offset, arena)`` gives the model's (3, B)
    residuals and (dim, 3, B) Jacobians of the pairs ``sl``; ``sums()``, where
    given, the compressed rows' sums by the compiled pass (or None)."""
    if model.compressed:
        pre = sums() if sums is not None else None
        with model._arena.lease() as arena:
            return compress(lambda sl, jac, o: whitened(jac, sl, o, arena), model.data.n, model.sqrt_w, dim,
                            jacobian, pre)
    z, z_D_x = whitened(jacobian, slice(None), 0, la.FRESH)
    return flatten(z, z_D_x, model.sqrt_w)


def _blocks(n: int):
    return la.blocks(n, COMPRESS_BLOCK)


def _weighted(zs, sqrt_w):
    z, z_D_x = zs
    if sqrt_w is None:
        return z, z_D_x
    return z * sqrt_w, (None if z_D_x is None else z_D_x * sqrt_w)


def _states_key(states) -> bytes:
    """The exact value of the fetched states (rotation matrices, (R, t)
    pairs) as bytes: equal keys, equal inputs to the model."""
    parts = []
    for st in states:
        for a in (st if isinstance(st, tuple) else (st,)):
            parts.append(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return b"".join(parts)


class GuardedFactor(gtsam.CustomFactor):
    """A CustomFactor whose residual comes from a numpy model.

    Subclasses call ``super().__init__(keys, dims, fetchers, model, noise)``
    where ``model.evaluate(states, jacobians: bool)`` returns the whitened
    residual (m,) and, if asked, a list of Jacobians (m, dim_i).
    """

    def __init__(self, keys, dims, fetchers, model, noise_model, owner: str):
        keys = [int(k) for k in keys]
        m = int(model.dim)
        dims = tuple(int(d) for d in dims)
        # The last evaluation, (states' bytes, residual, Jacobians or None):
        # the model is a pure function of the states, and GTSAM asks for the
        # same point twice in a row (LM's first linearization at the start
        # that fit's solver check has just linearized, an error after a
        # linearization there). A residual computed with the Jacobians serves
        # an error-only call only where the model's residual is the same
        # either way (not the compressed rows: [d; rho] against (0, |z|)).
        same_residual = not getattr(model, "compressed", False)
        memo = [None]

        def error_func(this, values, H):
            states = [fetch(values, k, owner) for fetch, k in zip(fetchers, keys)]
            key = _states_key(states)
            last = memo[0]  # (one read: a concurrent evaluation replaces the whole entry)
            if last is not None and last[0] == key and (
                    (H is None and (same_residual or last[2] is None)) or (H is not None and last[2] is not None)):
                z, checked = last[1], last[2]
            else:
                z, Js = model.evaluate(states, H is not None)
                z = check_output(z, m, owner)
                checked = None
                if H is not None:
                    if len(Js) != len(keys) or len(H) != len(keys):
                        raise RuntimeError(f"internal error in {owner}: {len(Js)} Jacobians for {len(keys)} keys")
                    checked = [check_jacobian(J, m, d, owner, i) for i, (J, d) in enumerate(zip(Js, dims))]
                memo[0] = (key, z, checked)
            if H is not None:
                for i, J in enumerate(checked):
                    H[i] = J
            return z

        super().__init__(noise_model, keys, error_func)
        self._model = model
        self._owner = owner
        # what pickling needs to build the factor again (pickling.py; the
        # graph's reducer finds it through the noise model)
        pickling.register(self, error_func, (keys, dims, tuple(fetchers), model, noise_model, owner))

    _guarded_init = __init__  # for pickling.rebuild_factor (the subclasses' __init__ take other arguments)

    def __reduce__(self):
        return pickling.rebuild_factor, pickling.recipe_of(self)


class SetFactorMixin:
    """Shared API of the factors over N pairs: ``n``, ``weights``,
    ``with_weights``. Subclasses define ``_init(*keys, data, sqrt_w)`` and
    store ``self._keys``."""

    @property
    def n(self) -> int:
        """Number of point pairs."""
        return self._model.data.n

    @property
    def weights(self):
        """The per-pair weights w_a (ones unless given)."""
        s = self._model.sqrt_w
        return np.ones(self.n) if s is None else s**2

    def with_weights(self, weights):
        """A copy with other per-pair weights (no re-validation of the data)."""
        new = type(self).__new__(type(self))
        extra = {"compressed": True} if getattr(self._model, "compressed", False) else {}
        new._init(*self._keys, self._model.data, check_weights(weights, self.n), **extra)
        return new
