"""Figures of the experiment: figure 4 (RMS error vs sigma) and figure 2 (the scene).

Needs matplotlib (the ``plot`` extra: ``pip install 'gtsam_rotfit[plot]'``),
imported only when a function here is called; figures are drawn with the
object-oriented API on an Agg canvas, so no GUI backend or global pyplot state
is touched.
"""

from __future__ import annotations

import numpy as np

__all__ = ["plot_rms", "plot_scene"]

_STYLE = {
    "svd": dict(color="tab:red", marker="s"),
    "renormalization": dict(color="tab:orange", marker="^"),
    "fns": dict(color="tab:blue", marker="o"),
    "gtsam-lm": dict(color="tab:green", marker="x", linestyle="--"),
    "scipy-align": dict(color="tab:pink", marker="+", linestyle=":"),
    "fixed-weight": dict(color="tab:purple", marker="v", linestyle="-."),
    "open3d-gicp": dict(color="tab:brown", marker="D"),
}
# user estimators, in order
_USER_COLORS = ("tab:cyan", "tab:olive", "tab:gray", "gold", "navy", "darkred")
_USER_MARKERS = ("P", "*", "h", "X", "d", "<")
# E / E_KCR above this at every sigma is off the ratio panel's scale (SVD on the paper's scene: ~4)
_RATIO_OFF_SCALE = 2.0


def _figure(**kw):
    try:
        from matplotlib.figure import Figure
    except ImportError:  # pragma: no cover - depends on the installation
        raise ImportError(
            "Expected matplotlib for plotting, got none: install the plot extra, pip install 'gtsam_rotfit[plot]'"
        ) from None
    return Figure(**kw)


def plot_rms(results, path=None, *, ax=None):
    """Figure 4: RMS quaternion error E (eq. 49) against sigma, KCR bound dotted;
    below it, E / E_KCR for the methods near the bound.

    Parameters
    ----------
    results : ExperimentResults
    path : str or path-like, optional
        Where to save the figure (format from the extension).
    ax : matplotlib Axes, optional
        Draw only the main panel, into these axes, instead of a new figure.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from ..experiment import METHOD_LABELS

    ratio_ax = None
    if ax is None:
        fig = _figure(figsize=(6.0, 5.6), layout="constrained")
        ax, ratio_ax = fig.subplots(2, 1, sharex=True, height_ratios=[2.2, 1.0])
    else:
        fig = ax.figure
    s = np.asarray(results.sigmas)
    kcr = np.asarray(results.kcr)
    ax.plot(s, 1e3 * kcr, linestyle=":", color="black", linewidth=2, label="KCR lower bound")
    off = []
    user = 0
    for k, m in enumerate(results.methods):
        st = dict(_STYLE.get(m, {}))
        if not st:
            st = dict(color=_USER_COLORS[user % len(_USER_COLORS)], marker=_USER_MARKERS[user % len(_USER_MARKERS)])
            user += 1
        ls = st.pop("linestyle", "-")
        failed = int(results.failed(m).sum())
        label = METHOD_LABELS.get(m, m) + (f" ({failed} failed)" if failed else "")
        ax.errorbar(s, 1e3 * results.rms[:, k], yerr=1e3 * results.rms_se[:, k], linestyle=ls, capsize=2,
                    markersize=5, linewidth=1.2, label=label, **st)
        ratio = results.rms[:, k] / kcr
        if not np.nanmin(ratio, initial=np.inf) < _RATIO_OFF_SCALE:
            off.append(METHOD_LABELS.get(m, m).split(" (")[0])
        elif ratio_ax is not None:
            ratio_ax.errorbar(s, ratio, yerr=results.rms_se[:, k] / kcr, linestyle=ls,
                              capsize=2, markersize=4, linewidth=1.0, **st)
    ax.set_ylabel(r"RMS error $E \times 10^3$ (eq. 49)")
    ax.set_xlim(0, s.max() * 1.05)
    ax.set_ylim(bottom=0)
    scene = results.config.get("scene_name", "paper")
    what = "stereo data" if scene == "paper" else f"the {scene} scene"
    ax.set_title(f"3-D rotation from {what}, {results.config['trials']} trials per sigma")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=9)
    bottom = ax
    if ratio_ax is not None:
        ratio_ax.axhline(1.0, linestyle=":", color="black", linewidth=2)
        ratio_ax.set_ylabel(r"$E / E_{KCR}$")
        if off:
            ratio_ax.text(0.01, 0.96, "off scale: " + ", ".join(off), transform=ratio_ax.transAxes, va="top",
                          fontsize=8)
        ratio_ax.grid(alpha=0.3)
        bottom = ratio_ax
    unit = results.scene.get("sigma_unit", "px")
    bottom.set_xlabel("pixel noise sigma (px)" if unit == "px" else f"noise sigma ({unit})")
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def _ellipsoid(center, C, scale, n=14):
    w, U = np.linalg.eigh(C)
    u = np.linspace(0, 2 * np.pi, n)
    v = np.linspace(0, np.pi, n // 2 + 1)
    xyz = np.stack([np.outer(np.cos(u), np.sin(v)), np.outer(np.sin(u), np.sin(v)), np.outer(np.ones_like(u), np.cos(v))])
    pts = np.einsum("ij,jkl->ikl", U * (scale * np.sqrt(np.maximum(w, 0))), xyz)
    return pts + np.asarray(center)[:, None, None]


def plot_scene(results, path=None, *, ellipsoid_scale=None, sigma: float = 1.0):
    """Figure 2: the grid before and after the rotation with error ellipsoids, and
    the simulated stereo images.

    Parameters
    ----------
    results : ExperimentResults
        From the stereo source (``results.scene["kind"] == "stereo"``).
    path : str or path-like, optional
        Where to save the figure.
    ellipsoid_scale : float, optional
        Magnification of the ellipsoids (1-sigma at ``sigma`` pixels). Default:
        the largest semi-axis drawn is 0.4 of the grid spacing.
    sigma : float
        Pixel noise of the ellipsoids drawn.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3d projection)

    sc = results.scene
    if sc.get("kind") != "stereo":
        raise ValueError(f"Expected results of the stereo experiment, got scene kind {sc.get('kind')!r}")
    P = np.asarray(sc["points"])
    Pp = np.asarray(sc["points_prime"])
    V = (sigma**2) * np.asarray(sc["V0"])
    Vp = (sigma**2) * np.asarray(sc["V0_prime"])
    rows, cols = sc["grid_shape"]
    G = P.reshape(rows, cols, 3)
    spacing = float(np.median(np.linalg.norm(np.diff(G, axis=1), axis=2)))
    biggest = float(np.sqrt(np.linalg.eigvalsh(np.concatenate([V, Vp])).max()))
    scale = ellipsoid_scale if ellipsoid_scale is not None else 0.6 * spacing / biggest

    # Drawn in (X, Z, -Y): the world's vertical (image y points down) up, depth into the page.
    T = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])

    def view(a):
        return np.asarray(a) @ T.T
    fig = _figure(figsize=(11.0, 5.2), layout="constrained")
    gs = fig.add_gridspec(2, 2, width_ratios=[1.25, 1.0])
    ax = fig.add_subplot(gs[:, 0], projection="3d")
    for pts, Cs, color, label in ((P, V, "tab:blue", "before"), (Pp, Vp, "tab:red", "after rotation")):
        g = view(pts).reshape(rows, cols, 3)
        for i in range(rows):
            ax.plot(*g[i].T, color=color, linewidth=0.5, alpha=0.5)
        for j in range(cols):
            ax.plot(*g[:, j].T, color=color, linewidth=0.5, alpha=0.5)
        ax.scatter(*view(pts).T, s=2, color=color, label=label)
        for a in range(len(pts)):
            E = _ellipsoid(view(pts[a]), T @ Cs[a] @ T.T, scale)
            ax.plot_surface(*E, color=color, alpha=0.35, linewidth=0, shade=True)
    # The lines of sight, towards the cameras, from the grid centre.
    tip = np.zeros(3)
    for cam in sc["cameras"]:
        c = np.asarray(cam["center"])
        d = c / np.linalg.norm(c)
        tip = 0.35 * spacing * cols * d
        ax.plot(*view(np.stack([np.zeros(3), tip])).T, color="gray", linewidth=1, linestyle="--")
    ax.text(*view(tip), "to the cameras", color="gray", fontsize=8)
    allp = view(np.concatenate([P, Pp, tip[None]]))
    span = allp.max(axis=0) - allp.min(axis=0)
    ax.set_box_aspect(np.maximum(span, 0.3 * span.max()))
    ax.set_xlabel("X")
    ax.set_ylabel("Z (depth)")
    ax.set_zlabel("-Y (up)")
    ax.view_init(elev=18, azim=-62)
    ax.set_title(f"grid and 1-sigma error ellipsoids at sigma = {sigma:g} px (magnified x{scale:.3g})", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)

    pix = sc["pixels"]
    for k, (name, before, after) in enumerate((("left", "x1", "x1_prime"), ("right", "x2", "x2_prime"))):
        a2 = fig.add_subplot(gs[k, 1])
        cam = sc["cameras"][k]
        w, h = (int(v) for v in cam["image_size"]) if cam.get("image_size") else (None, None)
        for key, color, lab in ((before, "tab:blue", "before"), (after, "tab:red", "after")):
            x = np.asarray(pix[key]).reshape(rows, cols, 2)
            for i in range(rows):
                a2.plot(*x[i].T, color=color, linewidth=0.6)
            for j in range(cols):
                a2.plot(*x[:, j].T, color=color, linewidth=0.6)
            a2.plot([], [], color=color, label=lab)
        if w is not None:
            a2.set_xlim(0, w)
            a2.set_ylim(h, 0)
        a2.set_aspect("equal")
        a2.set_title(f"{name} image ({w} x {h} px)" if w else f"{name} image", fontsize=9)
        a2.tick_params(labelsize=7)
        if k == 0:
            a2.legend(fontsize=7, loc="upper right")
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig
