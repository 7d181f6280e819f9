"""Trajectory picture: the estimate against the ground truth, seen from above.

matplotlib is imported when :func:`plot_trajectory` runs (the ``plot`` extra).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .trajectory import as_poses

__all__ = ["plot_trajectory"]


def plot_trajectory(path, estimates, reference=None, *, title: str | None = None, dpi: int = 120) -> Path:
    """Draw trajectories in the top view (x right, z forward of the first camera) to a PNG.

    Parameters
    ----------
    path : str or Path
        Output image (format from the suffix, e.g. ``.png``).
    estimates : dict of str -> array-like (F, 4, 4), or one array
        Camera-to-world poses of the left camera per label (e.g.
        ``{"windowed": ..., "frame-to-frame": ...}``), drawn as given
        (all start at the identity: no alignment).
    reference : array-like, shape (F, 4, 4), or None
        Ground truth, re-based on its first pose (T_0^-1 T_k) so that it
        starts where the estimates do.
    title : str or None
    dpi : int

    Returns
    -------
    Path
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if not isinstance(estimates, dict):
        estimates = {"estimate": estimates}
    curves = {k: as_poses(v, f"estimates[{k!r}]") for k, v in estimates.items()}
    fig, ax = plt.subplots(figsize=(6.0, 6.0))
    try:
        if reference is not None:
            Q = as_poses(reference, "reference")
            Q0inv = np.linalg.inv(Q[0])
            Q = Q0inv[None] @ Q
            ax.plot(Q[:, 0, 3], Q[:, 2, 3], "k-", lw=2.0, label="ground truth")
        for (label, P), style in zip(curves.items(), ("C0-", "C1--", "C2-.", "C3:")):
            ax.plot(P[:, 0, 3], P[:, 2, 3], style, lw=1.5, label=label)
        ax.plot([0.0], [0.0], "ko", ms=5)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
        if title:
            ax.set_title(title)
        p = Path(path)
        fig.savefig(p, dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    return p
