"""Trajectory picture: the estimate against the ground truth, seen from above.

matplotlib is imported when :func:`plot_trajectory` runs (the ``plot`` extra);
:func:`top_view` and :func:`view_limits`, what it draws, are numpy only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .metrics import absolute_trajectory_error
from .trajectory import as_poses

__all__ = ["plot_trajectory", "top_view", "view_limits"]

#: Margin around the data, as a fraction of the longer side of its box.
MARGIN = 0.05
#: The shorter side of the view is at least this fraction of the longer one
#: (a straight path is drawn as a strip, not as a line in a square).
MIN_ASPECT = 0.15


def top_view(estimates, reference=None, *, align: bool = True) -> tuple[dict, np.ndarray | None]:
    """The (x, z) curves of the top view, and the ATE of each estimate.

    The reference (ground truth) is re-based on its first pose
    (T_0^-1 T_k), so that it starts at the origin. With ``align`` (and a
    reference), each estimate is aligned to it by the SE(3) alignment of
    :func:`~gtsam_rotfit.odometry.metrics.absolute_trajectory_error`, as the
    printed ATE is; without, the estimates are drawn as given (they start at
    the identity).

    Returns
    -------
    curves : dict of str -> (ndarray, shape (F, 2), float or None)
        Per label, the (x, z) positions and the ATE (m RMS; None without a
        reference or alignment).
    reference : ndarray, shape (F, 2) or None
        The re-based reference positions (x, z).
    """
    if not isinstance(estimates, dict):
        estimates = {"estimate": estimates}
    Q = None
    if reference is not None:
        Q = as_poses(reference, "reference")
        Q = np.linalg.inv(Q[0])[None] @ Q
    curves = {}
    for label, value in estimates.items():
        P = as_poses(value, f"estimates[{label!r}]")
        ate = None
        if Q is not None and align:
            e = absolute_trajectory_error(P, Q, align=True)
            P, ate = e.aligned, float(e.rms)
        curves[label] = (P[:, [0, 2], 3], ate)
    return curves, None if Q is None else Q[:, [0, 2], 3]


def view_limits(xz: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """x and z limits of an equal-aspect view of the points ``xz`` (M, 2):
    their box with a margin of :data:`MARGIN` of its longer side, the shorter
    side widened (about its centre) to :data:`MIN_ASPECT` of the longer."""
    xz = np.asarray(xz, dtype=float).reshape(-1, 2)
    lo, hi = xz.min(axis=0), xz.max(axis=0)
    span = hi - lo
    longest = max(float(span.max()), 1.0)  # at least 1 m: a still camera is not drawn at 1e-9 m
    half = 0.5 * np.maximum(span, MIN_ASPECT * longest) + MARGIN * longest
    centre = 0.5 * (lo + hi)
    return (float(centre[0] - half[0]), float(centre[0] + half[0])), (float(centre[1] - half[1]),
                                                                      float(centre[1] + half[1]))


def plot_trajectory(path, estimates, reference=None, *, align: bool = True, title: str | None = None,
                    dpi: int = 120) -> Path:
    """Draw trajectories in the top view (x right, z forward of the first camera) to a PNG.

    Parameters
    ----------
    path : str or Path
        Output image (format from the suffix, e.g. ``.png``).
    estimates : dict of str -> array-like, shape (F, 4, 4), or one array
        Camera-to-world poses of the left camera per label (e.g.
        ``{"windowed": ..., "frame-to-frame": ...}``).
    reference : array-like, shape (F, 4, 4), or None
        Ground truth, re-based on its first pose (T_0^-1 T_k).
    align : bool, default True
        With a reference, draw each estimate aligned to it by SE(3), as the
        ATE is computed (the legend gives each ATE, the title says so); else
        as given (all start at the identity).
    title : str or None
        Title of the axes (the legend says whether the estimates are aligned).
    dpi : int
        Resolution of the image.

    Returns
    -------
    Path
        ``path``.

    Notes
    -----
    Equal aspect, limits from :func:`view_limits` (the data's box with a
    margin), and the figure shaped like the view, so that a straight path
    is a strip, not a line across a square of its length.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    curves, Q = top_view(estimates, reference, align=align)
    aligned = Q is not None and align
    pts = np.concatenate([xz for xz, _ in curves.values()] + ([Q] if Q is not None else []) + [np.zeros((1, 2))])
    (x0, x1), (z0, z1) = view_limits(pts)
    aspect = (z1 - z0) / (x1 - x0)  # height / width of the view
    side = 6.5
    fig, ax = plt.subplots(figsize=(side, side * aspect) if aspect <= 1 else (side / aspect, side))
    try:
        if Q is not None:
            ax.plot(Q[:, 0], Q[:, 1], "k-", lw=2.0, label="ground truth")
        for (label, (xz, ate)), style in zip(curves.items(), ("C0-", "C1--", "C2-.", "C3:")):
            text = label if ate is None else f"{label} (ATE {ate:.3g} m)"
            ax.plot(xz[:, 0], xz[:, 1], style, lw=1.5, label=text)
        ax.plot([0.0], [0.0], "ko", ms=5)
        ax.set_xlim(x0, x1)
        ax.set_ylim(z0, z1)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.grid(True, alpha=0.3)
        # beside the axes: a long straight path leaves no free corner inside
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize="small",
                  title="estimates SE(3)-aligned\nto the ground truth,\nas the ATE" if aligned else None,
                  title_fontsize="small")
        if title:
            ax.set_title(title, fontsize="medium")
        p = Path(path)
        fig.savefig(p, dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    return p
