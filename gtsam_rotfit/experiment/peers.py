"""Peers and user estimators for the comparison: what users would otherwise pick.

Built-in peers (call them directly, or by name through :func:`resolve`):

==================  ==========================================================
name                what
==================  ==========================================================
``scipy-align``     :meth:`scipy.spatial.transform.Rotation.align_vectors`
                    (isotropic least squares, like the SVD method A.1)
``fixed-weight``    the weights W_a = (V0'_a + R V0_a R^T)^-1 frozen at the SVD
                    estimate, then J minimized over R with W fixed (the usual
                    "one reweighting" approximation of ML)
``open3d-gicp``     Open3D's generalized ICP with known correspondences and the
                    given covariances, iterated to convergence (optional:
                    ``pip install open3d libusb-package``)
==================  ==========================================================

Every estimator here is a callable ``f(r, r_prime, cov, cov_prime)``; what
it returns -- a 3x3 matrix, a :class:`~gtsam_rotfit.RotationEstimate`, a
``gtsam.Rot3``, a scipy ``Rotation`` or a scalar-first quaternion -- is
turned into a rotation matrix, and checked, by :func:`as_rotation` (the one
place that does so). :func:`resolve` turns a method name, an import path
``"package.module:function"`` or a callable into a named estimator; import
paths are what worker processes re-import, so user estimators run with
``jobs > 1``.
"""

from __future__ import annotations

import importlib
import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PEERS",
    "BUILTIN_METHODS",
    "NamedEstimator",
    "as_rotation",
    "resolve",
    "scipy_align",
    "fixed_weight",
    "open3d_gicp",
    "import_open3d",
]

from .config import METHODS as BUILTIN_METHODS  # this package's own estimators, by name
from .config import PEERS  # peer methods, by name

# A returned matrix may deviate from orthonormality by round-off (float32
# estimators: ~1e-7 per entry, so |R^T R - I| up to ~1e-6); beyond 1e-5 it is
# not a rotation but a mistake (a scaled, sheared or transposed-wrong matrix).
ORTHONORMAL_TOL = 1e-5


# ----------------------------------------------------------------- outputs
def as_rotation(out, name: str = "estimator") -> np.ndarray:
    """The rotation matrix of an estimator's output, validated.

    Parameters
    ----------
    out : ndarray (3, 3), RotationEstimate, gtsam.Rot3, scipy Rotation or quaternion (4,)
        A rotation matrix (orthonormal to ``ORTHONORMAL_TOL``, det +1; projected
        onto SO(3) to remove the round-off), anything with an ``R`` attribute
        (:class:`~gtsam_rotfit.RotationEstimate`), a ``gtsam.Rot3`` (``matrix()``),
        a ``scipy.spatial.transform.Rotation`` (``as_matrix()``), or a quaternion
        (w, x, y, z), scalar first, of any non-zero finite norm (normalized).
    name : str
        The estimator's name, for the message.

    Returns
    -------
    ndarray, shape (3, 3)

    Raises
    ------
    ValueError
        "Expected ..., got ..." for anything else (wrong shape, non-finite,
        not orthonormal, a reflection, a zero quaternion).
    """
    from ..core.rotation import project_to_rotation, quat_to_matrix

    obj = out
    if hasattr(obj, "R") and not isinstance(obj, np.ndarray):
        obj = obj.R
    elif callable(getattr(obj, "as_matrix", None)):
        obj = obj.as_matrix()
    elif callable(getattr(obj, "matrix", None)):
        obj = obj.matrix()
    try:
        a = np.array(obj, dtype=np.float64)
        if a.ndim == 0:
            raise TypeError
    except (TypeError, ValueError):
        raise ValueError(
            f"Expected `{name}` to return a rotation (3x3 matrix, RotationEstimate, gtsam.Rot3 or quaternion "
            f"(w, x, y, z)), got {type(out).__name__}"
        ) from None
    if a.shape == (4,):
        nq = float(np.linalg.norm(a))
        if not (np.isfinite(a).all() and nq > 0):
            raise ValueError(f"Expected `{name}` to return a finite non-zero quaternion (w, x, y, z), got {a.tolist()}")
        return quat_to_matrix(a / nq)
    if a.shape != (3, 3):
        raise ValueError(
            f"Expected `{name}` to return a 3x3 rotation matrix or a quaternion (w, x, y, z), got shape {a.shape}"
        )
    if not np.isfinite(a).all():
        raise ValueError(f"Expected `{name}` to return finite values, got {a.tolist()}")
    err = float(np.abs(a.T @ a - np.eye(3)).max())
    det = float(np.linalg.det(a))
    if err > ORTHONORMAL_TOL or det < 0:
        raise ValueError(
            f"Expected `{name}` to return a proper rotation matrix (R^T R = I, det R = +1), got "
            f"|R^T R - I| = {err:.3g}, det = {det:.6g}"
        )
    return project_to_rotation(a)


# ----------------------------------------------------------------- naming
@dataclass(frozen=True)
class NamedEstimator:
    """An estimator with its name, and how to find it again in another process.

    Attributes
    ----------
    name : str
        Its name in tables, files and figures.
    func : callable
        ``func(r, r_prime, cov, cov_prime)`` -> a rotation (see :func:`as_rotation`).
    spec : str or None
        A built-in method name or ``"package.module:function"`` that
        :func:`resolve` turns back into ``func`` (worker processes use it);
        None for a callable that cannot be imported by name (lambdas, closures).
    """

    name: str
    func: object
    spec: str | None

    def __call__(self, r, r_prime, cov, cov_prime):
        return self.func(r, r_prime, cov, cov_prime)

    def __reduce__(self):
        # to another process by name: the worker imports it again (spawn)
        if self.spec is not None:
            return (resolve, (self.spec, self.name))
        return (NamedEstimator, (self.name, self.func, self.spec))


def _builtin(name: str):
    if name in BUILTIN_METHODS:
        from .config import estimator

        return estimator(name)
    return {"scipy-align": scipy_align, "fixed-weight": fixed_weight, "open3d-gicp": open3d_gicp}[name]


def load_callable(spec: str):
    """Import ``"package.module:function"`` (dotted attributes allowed after the colon).

    Raises
    ------
    ValueError
        If ``spec`` is not of that form, the module cannot be imported, or the
        attribute is missing or not callable.
    """
    if not isinstance(spec, str) or spec.count(":") != 1:
        raise ValueError(f"Expected an estimator as 'package.module:function', got {spec!r}")
    mod_name, attr = spec.split(":")
    if not mod_name or not attr:
        raise ValueError(f"Expected an estimator as 'package.module:function', got {spec!r}")
    try:
        obj = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(f"Expected an importable module in {spec!r}, got {type(exc).__name__}: {exc}") from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ValueError(f"Expected {mod_name!r} to define {attr!r} (from {spec!r}), got no such attribute") from None
    if not callable(obj):
        raise ValueError(f"Expected {spec!r} to be callable, got {type(obj).__name__}")
    return obj


def _spec_of(func) -> str | None:
    """'module:qualname' if ``func`` can be re-imported by that name, else None."""
    mod, qual = getattr(func, "__module__", None), getattr(func, "__qualname__", None)
    if not mod or not qual or "<" in qual or mod == "__main__":
        return None
    try:
        return f"{mod}:{qual}" if load_callable(f"{mod}:{qual}") is func else None
    except ValueError:
        return None


def resolve(estimator, name: str | None = None) -> NamedEstimator:
    """A named estimator from a method name, an import path or a callable.

    Parameters
    ----------
    estimator : str or callable or NamedEstimator
        A built-in method (:data:`BUILTIN_METHODS`) or peer (:data:`PEERS`)
        name, ``"package.module:function"``, ``"NAME=package.module:function"``,
        or a callable ``f(r, r_prime, cov, cov_prime)``.
    name : str, optional
        The name to show (default: the method name, NAME, or the function's name).

    Returns
    -------
    NamedEstimator

    Raises
    ------
    ValueError
        Unknown name, bad import path, or not callable.
    ImportError
        A peer whose optional package is missing (the message says what to install).
    """
    if isinstance(estimator, NamedEstimator):
        return estimator if name is None else NamedEstimator(name, estimator.func, estimator.spec)
    if isinstance(estimator, str):
        text = estimator
        label = None
        if "=" in text:
            label, text = (s.strip() for s in text.split("=", 1))
            if not label:
                raise ValueError(f"Expected 'NAME=package.module:function', got {estimator!r}")
        if ":" in text:
            func = load_callable(text)
            return NamedEstimator(name or label or text.split(":")[1], func, text)
        if text in BUILTIN_METHODS or text in PEERS:
            if text == "open3d-gicp":
                import_open3d()  # fail here, with the install hint, not in every trial
            return NamedEstimator(name or label or text, _builtin(text), text)
        raise ValueError(
            f"Expected a method from {', '.join(BUILTIN_METHODS + PEERS)} or 'package.module:function', got {estimator!r}"
        )
    if not callable(estimator):
        raise ValueError(f"Expected an estimator (a callable, a method name or 'package.module:function'), got "
                         f"{type(estimator).__name__}")
    spec = _spec_of(estimator)
    return NamedEstimator(name or getattr(estimator, "__name__", None) or type(estimator).__name__, estimator, spec)


# ----------------------------------------------------------------- peers
def _estimate(R, data, method, iterations=0, converged=True, message=""):
    from ..core.results import RotationEstimate
    from ..core.rotation import matrix_to_quat
    from ..estimators.cost import cost

    return RotationEstimate(R=R, q=matrix_to_quat(R), cost=cost(data, R), iterations=iterations,
                            converged=converged, method=method, message=message)


def scipy_align(r, r_prime, cov=None, cov_prime=None):
    r"""Rotation by :meth:`scipy.spatial.transform.Rotation.align_vectors`.

    Minimizes :math:`\sum_a \|r'_a - R r_a\|^2` (no weights, no centring: the
    model r' = R r has no translation), the same loss as the SVD method A.1
    by another implementation (Markley's method via the attitude profile
    matrix).

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3), optional
        Not used by the estimate; with them the cost J (eq. 7) is reported.

    Returns
    -------
    RotationEstimate or ndarray (3, 3)
        A RotationEstimate (method "scipy-align") when covariances are given,
        else the rotation matrix.
    """
    from scipy.spatial.transform import Rotation

    from ..core.validation import as_points, validate_pairs

    if cov is not None and cov_prime is not None:
        data = validate_pairs(r, r_prime, cov, cov_prime)
        a, b = data.rp.T, data.r.T
    else:
        b = as_points(r, "r")
        a = as_points(r_prime, "r_prime", b.shape[0])
        data = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "optimal rotation is not uniquely or poorly defined"
        rot, _ = Rotation.align_vectors(a, b)  # a ~ rot.apply(b)
    R = rot.as_matrix()
    return R if data is None else _estimate(R, data, "scipy-align")


def fixed_weight(r, r_prime, cov, cov_prime, *, steps: int | None = None, tol: float = 1e-12, max_iter: int = 100):
    r"""The fixed-weight approximation of ML: weights frozen at the SVD estimate.

    With R0 the SVD estimate (A.1) and :math:`W_a = (V_0[r'_a] + R_0 V_0[r_a] R_0^T)^{-1}`
    (eq. 17 at R0), minimizes

    .. math:: J_W(R) = \frac12 \sum_a (r'_a - R r_a)^T W_a (r'_a - R r_a)

    over R by Gauss-Newton on SO(3) with W fixed (exact for J_W, which is a
    weighted least-squares cost). The ML cost J differs in that its weights
    follow R; to first order both give the same estimate, the difference is
    of second order in the noise.

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
    steps : int, optional
        Stop after this many Gauss-Newton steps (1: the "one weighted solve"
        variant); default: iterate until the step is below ``tol``.
    tol : float
        Convergence: step norm below ``tol`` radians (default 1e-12).
    max_iter : int
        Iteration limit when ``steps`` is None (default 100).

    Returns
    -------
    RotationEstimate
        method "fixed-weight"; ``cost`` is the ML cost J at the estimate (so
        that it compares with FNS's), ``converged`` whether J_W's step met ``tol``
        (True after ``steps`` steps when they are asked for).
    """
    from ..core import linalg as la
    from ..core.exceptions import ConvergenceWarning
    from ..core.rotation import expmap
    from ..core.validation import validate_pairs
    from ..estimators.cost import cost_terms
    from ..estimators.svd import svd_rotation_matrix

    if steps is not None and (int(steps) != steps or steps < 1):
        raise ValueError(f"Expected `steps` to be a positive integer or None, got {steps!r}")
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"Expected `tol` > 0, got {tol!r}")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"Expected `max_iter` to be a positive integer, got {max_iter!r}")
    data = validate_pairs(r, r_prime, cov, cov_prime)
    R = svd_rotation_matrix(data.r, data.rp)                      # eq. (51)-(53)
    W = cost_terms(data, R).W                        # eq. (17) at the SVD estimate, then frozen
    limit = int(steps) if steps is not None else int(max_iter)
    converged = steps is not None
    it = 0
    for it in range(1, limit + 1):
        s = R @ data.r
        e = data.rp - s
        g = la.cross_sum(la.matvec(W, e), s)         # dJ_W/dw for R -> Exp(w) R
        H = la.skew_congruence_sum(s, W)             # sum [s]x^T W [s]x (exact: e is linear in w)
        w = -np.linalg.solve(H, g)
        R = expmap(w) @ R
        if steps is None and float(np.linalg.norm(w)) < tol:
            converged = True
            break
    message = f"fixed-weight: {it} Gauss-Newton steps with the weights of the SVD estimate"
    if not converged:
        warnings.warn(f"{message} did not converge", ConvergenceWarning, stacklevel=2)
    return _estimate(R, data, "fixed-weight", it, converged, message)


# ----------------------------------------------------------------- open3d
_OPEN3D_HINT = (
    "the 'open3d-gicp' peer needs open3d: pip install open3d libusb-package "
    "(its Linux wheels link libusb-1.0.so.0, which libusb-package ships)"
)


def import_open3d():
    """Import open3d, loading the libusb-1.0 of the ``libusb-package`` wheel
    first when the system has none (Open3D's Linux wheels link against it).

    Raises
    ------
    ImportError
        If open3d (or, where needed, libusb-package) is not installed.
    """
    try:
        import open3d
    except ImportError as exc:
        if "libusb" not in str(exc):
            raise ImportError(f"Expected open3d, got {type(exc).__name__}: {exc}; {_OPEN3D_HINT}") from None
        try:
            import ctypes

            import libusb_package

            ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
            import open3d
        except (ImportError, OSError, TypeError) as exc2:
            raise ImportError(f"Expected open3d with libusb-1.0, got {type(exc2).__name__}: {exc2}; {_OPEN3D_HINT}") from None
    return open3d


def open3d_gicp(r, r_prime, cov, cov_prime, *, initial="svd", tol: float = 1e-10, max_iter: int = 100):
    r"""Open3D's generalized ICP with known correspondences (r_a <-> r'_a) and the given covariances.

    Each iteration is one call of
    ``TransformationEstimationForGeneralizedICP.compute_transformation``: a
    Gauss-Newton step of the pose (R, t) for
    :math:`\sum_a d_a^T (C'_a + R C_a R^T)^{-1} d_a`, d_a = R r_a + t - r'_a, with
    the source covariances rotated by the current R -- the paper's weight,
    frozen within a step -- iterated until the step is below ``tol``.

    Open3D estimates a full rigid motion: the translation is a free parameter
    here although the data have none, so its rotation error is compared with a
    bound (the rotation-only KCR bound) that it cannot reach when translation
    and rotation are correlated (measured on the paper's scene: E / E_KCR
    1.53, where the bound on the rotation with a free translation is 1.46 x
    the rotation-only one).

    Parameters
    ----------
    r, r_prime : array-like, shape (N, 3)
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
    initial : "svd" or "identity"
        Start: the SVD rotation with zero translation (default; a random
        rotation up to 180 degrees is outside Gauss-Newton's basin from the
        identity), or the identity (Open3D's default).
    tol : float
        Stop when the rotation step (rad) and the translation step relative to
        the points' RMS size are below ``tol`` (default 1e-10).
    max_iter : int
        Iteration limit (default 100).

    Returns
    -------
    RotationEstimate
        method "open3d-gicp"; ``cost`` is the rotation-only ML cost J at its R.

    Raises
    ------
    ImportError
        Without open3d (the message says what to install).
    """
    from ..core import linalg as la
    from ..core.exceptions import ConvergenceWarning
    from ..core.rotation import logmap, project_to_rotation
    from ..core.validation import validate_pairs
    from ..estimators.svd import svd_rotation_matrix

    o3d = import_open3d()
    if initial not in ("svd", "identity"):
        raise ValueError(f"Expected `initial` 'svd' or 'identity', got {initial!r}")
    data = validate_pairs(r, r_prime, cov, cov_prime)
    src_pts = data.r.T
    src_cov = la.from_sym6(data.V)
    tgt = o3d.geometry.PointCloud()
    tgt.points = o3d.utility.Vector3dVector(np.ascontiguousarray(data.rp.T))
    tgt.covariances = o3d.utility.Matrix3dVector(np.ascontiguousarray(la.from_sym6(data.Vp)))
    n = data.n
    corres = o3d.utility.Vector2iVector(np.repeat(np.arange(n, dtype=np.int32)[:, None], 2, axis=1))
    est = o3d.pipelines.registration.TransformationEstimationForGeneralizedICP()
    R = svd_rotation_matrix(data.r, data.rp) if initial == "svd" else np.eye(3)
    t = np.zeros(3)
    scale = float(np.sqrt((src_pts**2).sum(axis=1).mean())) or 1.0
    src = o3d.geometry.PointCloud()
    converged = False
    it = 0
    for it in range(1, int(max_iter) + 1):
        src.points = o3d.utility.Vector3dVector(np.ascontiguousarray(src_pts @ R.T + t))
        src.covariances = o3d.utility.Matrix3dVector(np.ascontiguousarray(R @ src_cov @ R.T))
        D = np.asarray(est.compute_transformation(src, tgt, corres))
        dR, dt = D[:3, :3], D[:3, 3]
        R, t = dR @ R, dR @ t + dt
        if float(np.linalg.norm(logmap(dR))) < tol and float(np.linalg.norm(dt)) < tol * scale:
            converged = True
            break
    R = project_to_rotation(R)
    message = f"open3d-gicp: {it} iterations, translation {np.array2string(t, precision=3)} estimated"
    if not converged:
        warnings.warn(f"{message}; did not converge", ConvergenceWarning, stacklevel=2)
    return _estimate(R, data, "open3d-gicp", it, converged, message)
