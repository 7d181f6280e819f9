"""Synthetic rectified stereo sequences of a textured scene, with known poses.

For tests and demonstrations of the odometry without real data: a scene of
textured planes (:class:`TexturedPlane`, :func:`street_scene`: ground, two
walls, a far facade and a slanted board, at 5-30 m), a camera path
(:func:`forward_trajectory`), images rendered by per-pixel ray-plane
intersection for both cameras of a rectified rig (:func:`render_sequence`)
and the KITTI odometry layout on disk (:func:`write_kitti_sequence`:
``image_0/ image_1/ calib.txt poses.txt times.txt``).

Rendering
---------
Pixel (x, y) of a camera with intrinsics K and camera-to-world pose (R, c)
sees the ray c + lambda R K^-1 (x, y, 1); it meets plane k (n_k . r = n_k . o_k)
at lambda_k = n_k . (o_k - c) / n_k . (R K^-1 (x, y, 1)), which is also the
depth (K^-1 (x, y, 1) has unit z). The nearest plane in front (lambda > 0, and
inside its extent when finite) wins; its texture is sampled at the hit
point's plane coordinates, trilinearly from a mip pyramid (2^l x 2^l texel
averages) at the level of the pixel's footprint on the plane, so that far
and slanted texture is prefiltered instead of aliased. Each pixel averages
``supersample`` x ``supersample`` such rays spread over its area (a box
filter); the depth map is that of the ray through the pixel centre. Pixel centres are at integer coordinates
(OpenCV's convention). Optional Gaussian noise of ``noise_sigma`` grey levels
is added before rounding to 8 bits.

Textures are periodic band-limited noise with a 1/f amplitude spectrum
(wavelengths from 4 texels to half the tile) through a soft threshold
(tanh), so every scale from centimetres to metres has corners and edges.

Everything random comes from the ``rng`` (``np.random.Generator``) passed in:
the same seed gives the same images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.results import frozen_array as _frozen
from ..core.rotation import expmap
from ..stereo import StereoRig
from .trajectory import as_poses, write_kitti_poses

__all__ = [
    "TexturedPlane",
    "SyntheticScene",
    "SyntheticSequence",
    "procedural_texture",
    "street_scene",
    "forward_trajectory",
    "kitti_like_rig",
    "render_view",
    "render_sequence",
    "write_kitti_sequence",
]


def _check_rng(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"Expected `rng` to be a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    return rng


def procedural_texture(rng: np.random.Generator, size: int = 512, *, min_wavelength: float = 4.0,
                       max_wavelength: float | None = None, contrast: float = 1.2) -> np.ndarray:
    """A periodic multi-scale noise texture in [0, 1].

    Parameters
    ----------
    rng : numpy.random.Generator
    size : int, default 512
        Side of the square tile, texels (it tiles seamlessly).
    min_wavelength, max_wavelength : float
        Band of the spectrum, texels (default 4 and size / 2): above 2 texels
        so that bilinear sampling does not alias.
    contrast : float, default 1.2
        Gain of the tanh soft threshold (larger: sharper, more binary patches).

    Returns
    -------
    texture : ndarray, shape (size, size), float32
    """
    rng = _check_rng(rng)
    size = int(size)
    if size < 16:
        raise ValueError(f"Expected a texture size of at least 16 texels, got {size}")
    max_wavelength = size / 2 if max_wavelength is None else float(max_wavelength)
    if not 2.0 <= min_wavelength < max_wavelength:
        raise ValueError(f"Expected 2 <= min_wavelength < max_wavelength (texels), got {min_wavelength}, {max_wavelength}")
    f = np.fft.fftfreq(size)                                   # cycles per texel
    fr = np.hypot(f[:, None], f[None, :])
    band = (fr >= 1.0 / max_wavelength) & (fr <= 1.0 / min_wavelength)
    amp = np.zeros_like(fr)
    amp[band] = 1.0 / fr[band]                                 # 1/f amplitude: equal energy per octave
    spec = amp * (rng.standard_normal((size, size)) + 1j * rng.standard_normal((size, size)))
    t = np.fft.ifft2(spec).real
    t /= t.std()
    return (0.5 + 0.5 * np.tanh(contrast * t)).astype(np.float32)


@dataclass(frozen=True, eq=False)
class TexturedPlane:
    """A textured plane (or rectangle) in the world.

    Parameters
    ----------
    origin : array-like, shape (3,)
        A point of the plane, the texture's (0, 0), world units (metres).
    u_axis, v_axis : array-like, shape (3,)
        Orthogonal in-plane directions of the texture's columns and rows
        (normalized here); the normal is u x v.
    texture : array-like, shape (H, W)
        Intensities in [0, 1], repeated periodically over the plane.
    texel : float
        Size of a texel, world units.
    extent : (float, float) or None
        Half sizes along u and v of a finite rectangle centred at ``origin``;
        None for an infinite plane.
    """

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    texture: np.ndarray
    texel: float
    extent: tuple | None = None

    def __post_init__(self):
        o = np.asarray(self.origin, dtype=np.float64).reshape(3)
        u = np.asarray(self.u_axis, dtype=np.float64).reshape(3)
        v = np.asarray(self.v_axis, dtype=np.float64).reshape(3)
        u = u / np.linalg.norm(u)
        v = v / np.linalg.norm(v)
        if abs(u @ v) > 1e-9:
            raise ValueError(f"Expected orthogonal `u_axis` and `v_axis`, got u . v = {u @ v:.3g}")
        tex = np.asarray(self.texture, dtype=np.float32)
        if tex.ndim != 2 or min(tex.shape) < 2:
            raise ValueError(f"Expected a 2-D `texture`, got shape {tex.shape}")
        if not float(self.texel) > 0:
            raise ValueError(f"Expected a positive `texel` size, got {self.texel}")
        for name, a in (("origin", o), ("u_axis", u), ("v_axis", v)):
            object.__setattr__(self, name, _frozen(a))
        tex = tex.copy()
        tex.setflags(write=False)
        object.__setattr__(self, "texture", tex)
        # mip pyramid: level l averages 2^l x 2^l texels (a periodic box filter while the sides are even)
        levels = [tex]
        while min(levels[-1].shape) >= 8 and levels[-1].shape[0] % 2 == 0 and levels[-1].shape[1] % 2 == 0:
            t = levels[-1]
            t = 0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2])
            t.setflags(write=False)
            levels.append(t)
        object.__setattr__(self, "_mips", tuple(levels))
        object.__setattr__(self, "texel", float(self.texel))
        if self.extent is not None:
            object.__setattr__(self, "extent", (float(self.extent[0]), float(self.extent[1])))

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u_axis, self.v_axis)


@dataclass(frozen=True, eq=False)
class SyntheticScene:
    """Textured planes and the intensity (in [0, 1]) of rays that meet none."""

    planes: tuple
    background: float = 0.5


def street_scene(rng: np.random.Generator, *, texture_size: int = 512, texel: float = 0.06,
                 ground_height: float = 1.65, left_wall: float = -6.0, right_wall: float = 7.0,
                 facade: float = 32.0) -> SyntheticScene:
    """A street-like scene for a camera looking along +z (x right, y down, as KITTI's).

    Planes: the ground y = ``ground_height`` (below the camera), walls
    x = ``left_wall`` and x = ``right_wall``, a facade z = ``facade`` and a
    board 3 m x 2 m slanted by 35 degrees at (1.5, 0, 14). A camera on the
    z axis between z = 0 and 10 sees them at depths of about 5 to 30 m (the
    ground also nearer, at the bottom of the image). Texel 6 cm, tile 30 m.
    """
    rng = _check_rng(rng)

    def tex():
        return procedural_texture(rng, texture_size)

    ex, ey, ez = np.eye(3)
    planes = [
        TexturedPlane((0.0, ground_height, 0.0), ex, ez, tex(), texel),
        TexturedPlane((left_wall, 0.0, 0.0), ez, ey, tex(), texel),
        TexturedPlane((right_wall, 0.0, 0.0), ez, ey, tex(), texel),
        TexturedPlane((0.0, 0.0, facade), ex, ey, tex(), texel),
    ]
    a = np.radians(35.0)
    planes.append(
        TexturedPlane((1.5, 0.0, 14.0), (np.cos(a), 0.0, np.sin(a)), ey, tex(), texel / 2, extent=(1.5, 1.0))
    )
    return SyntheticScene(tuple(planes), background=0.5)


def forward_trajectory(n_frames: int, *, step: float = 0.8, yaw_deg: float = 1.5,
                       rng: np.random.Generator | None = None, jitter_deg: float = 0.2) -> np.ndarray:
    """Camera-to-world poses of a camera driving along +z, first pose the identity.

    Frame k is at z ~ k * ``step`` with a yaw that swings sinusoidally (peak
    ``yaw_deg`` per frame) and, with ``rng``, random roll/pitch/yaw jitter
    of ``jitter_deg`` (standard deviation) per frame.

    Returns
    -------
    poses : ndarray, shape (n_frames, 4, 4)
    """
    n = int(n_frames)
    if n < 1:
        raise ValueError(f"Expected at least one frame, got {n_frames!r}")
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(1, n):
        w = np.array([0.0, np.radians(yaw_deg) * np.sin(0.7 * k), 0.0])
        if rng is not None:
            w = w + np.radians(jitter_deg) * _check_rng(rng).standard_normal(3)
        dT = np.eye(4)
        dT[:3, :3] = expmap(w)
        dT[:3, 3] = (0.0, 0.0, step)
        T[k] = T[k - 1] @ dT
    return T


def kitti_like_rig(image_size=(320, 240), *, focal: float | None = None, baseline: float = 0.54) -> StereoRig:
    """A rectified rig like KITTI's grey cameras (baseline 0.54 m), scaled to ``image_size``.

    Default focal length: 0.93 x width (KITTI's horizontal field of view,
    about 82 degrees); principal point at the image centre.
    """
    w, h = (float(v) for v in image_size)
    f = 0.93 * w if focal is None else float(focal)
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    P1 = np.hstack([K, np.zeros((3, 1))])
    P2 = np.hstack([K, (K @ np.array([-baseline, 0.0, 0.0]))[:, None]])
    return StereoRig.from_projection_matrices(P1, P2, (w, h))


def _sample(texture: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Bilinear, periodic lookup of ``texture`` at column s, row t (texels)."""
    H, W = texture.shape
    s0 = np.floor(s)
    t0 = np.floor(t)
    a = (s - s0).astype(np.float32)
    b = (t - t0).astype(np.float32)
    i0 = s0.astype(np.int64) % W
    j0 = t0.astype(np.int64) % H
    i1 = (i0 + 1) % W
    j1 = (j0 + 1) % H
    top = texture[j0, i0] * (1 - a) + texture[j0, i1] * a
    bottom = texture[j1, i0] * (1 - a) + texture[j1, i1] * a
    return top * (1 - b) + bottom * b


def _hits(scene: SyntheticScene, c: np.ndarray, dw: np.ndarray):
    """Nearest plane hit along rays c + lambda dw (dw with unit camera z): (lambda (M,), plane index or -1)."""
    best = np.full(dw.shape[1], np.inf, dtype=np.float32)
    which = np.full(dw.shape[1], -1)
    for k, pl in enumerate(scene.planes):
        n = pl.normal.astype(np.float32)
        den = n @ dw
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            lam = np.float32(pl.normal @ (pl.origin - c)) / den    # ray-plane intersection
        ok = np.isfinite(lam) & (lam > 1e-6)
        if pl.extent is not None:
            # plane coordinates of the hit: u . (c - o) + lambda u . d
            cu, cv = np.float32(pl.u_axis @ (c - pl.origin)), np.float32(pl.v_axis @ (c - pl.origin))
            ok &= (np.abs(cu + lam * (pl.u_axis.astype(np.float32) @ dw)) <= pl.extent[0])
            ok &= (np.abs(cv + lam * (pl.v_axis.astype(np.float32) @ dw)) <= pl.extent[1])
        closer = ok & (lam < best)
        best[closer] = lam[closer]
        which[closer] = k
    return best, which


def _sample_mip(mips, s, t, level) -> np.ndarray:
    """Trilinear lookup: bilinear in the two mip levels around ``level`` (log2 footprint), blended."""
    level = np.clip(level, 0.0, len(mips) - 1.0)
    lo = np.floor(level).astype(np.int64)
    frac = (level - lo).astype(np.float32)
    out = np.empty(s.shape, dtype=np.float32)
    for l in np.unique(lo):
        m = lo == l
        sc = 0.5 ** l                          # texel coordinates of level l: s / 2^l (box centres shift by
        a = _sample(mips[l], s[m] * sc - 0.5 * (1 - sc), t[m] * sc - 0.5 * (1 - sc))   # (2^l - 1) / 2)
        if l + 1 < len(mips):
            sc2 = 0.5 * sc
            b = _sample(mips[l + 1], s[m] * sc2 - 0.5 * (1 - sc2), t[m] * sc2 - 0.5 * (1 - sc2))
            out[m] = a + frac[m] * (b - a)
        else:
            out[m] = a
    return out


def render_view(scene: SyntheticScene, K, pose, image_size, *, supersample: int = 2):
    """Render one camera: intensities in [0, 1] and depths.

    Parameters
    ----------
    scene : SyntheticScene
    K : array-like, shape (3, 3)
        Intrinsics (pixels).
    pose : array-like, shape (4, 4)
        Camera-to-world transform.
    image_size : (width, height)
    supersample : int, default 2
        Rays per pixel along each axis.

    Returns
    -------
    image : ndarray, shape (height, width), float32
    depth : ndarray, shape (height, width), float32
        Depth of the pixel centre's ray (np.inf where it meets no plane).
    """
    w, h = (int(v) for v in image_size)
    ss = int(supersample)
    if ss < 1:
        raise ValueError(f"Expected a positive `supersample`, got {supersample!r}")
    K = np.asarray(K, dtype=np.float64)
    T = as_poses(np.asarray(pose)[None], "pose")[0]
    R, c = T[:3, :3], T[:3, 3]
    offs = (np.arange(ss) + 0.5) / ss - 0.5                   # sub-pixel sample offsets
    xs = (np.arange(w)[:, None] + offs[None, :]).ravel()
    ys = (np.arange(h)[:, None] + offs[None, :]).ravel()
    X, Y = np.meshgrid(xs, ys)                                 # (h*ss, w*ss)
    Kinv = np.linalg.inv(K)
    # world ray directions R K^-1 (x, y, 1) (unit camera z: lambda is the depth), float32:
    # 1e-7 relative is 3 um at 30 m, 1e-4 texel -- far below what the images resolve
    dw = ((R @ Kinv) @ np.stack([X.ravel(), Y.ravel(), np.ones(X.size)])).astype(np.float32)
    best, which = _hits(scene, c, dw)
    img = np.full(X.size, scene.background, dtype=np.float32)
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    for k, pl in enumerate(scene.planes):
        m = which == k
        if not m.any():
            continue
        d = dw[:, m].astype(np.float64)
        lam = best[m].astype(np.float64)
        co = c - pl.origin
        s = ((pl.u_axis @ co) + lam * (pl.u_axis @ d)) / pl.texel    # plane coordinates, texels
        t = ((pl.v_axis @ co) + lam * (pl.v_axis @ d)) / pl.texel
        # a pixel's footprint on the plane, texels: depth / f stretched by the slant, 1/sqrt(cos)
        # (between the short and the long axis of the footprint); the mip level of that footprint
        # keeps the shortest wavelength (4 texels of the level) at >= 4 pixels, well below Nyquist
        cos = np.abs(pl.normal @ d) / np.linalg.norm(d, axis=0)
        foot = lam / (f * np.sqrt(np.maximum(cos, 1e-2))) / pl.texel
        img[m] = _sample_mip(pl._mips, s, t, np.log2(np.maximum(foot, 1e-12)))
    img = img.reshape(h, ss, w, ss).mean(axis=(1, 3))           # box filter over each pixel
    if ss % 2 == 1:
        mid = ss // 2
        depth = best.reshape(h, ss, w, ss)[:, mid, :, mid]
    else:  # no sample ray through the pixel centre: intersect the centre rays
        Xc, Yc = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        depth = _hits(scene, c, ((R @ Kinv) @ np.stack([Xc.ravel(), Yc.ravel(), np.ones(Xc.size)])).astype(np.float32))[0]
        depth = depth.reshape(h, w)
    return img.astype(np.float32), depth.astype(np.float32)


@dataclass(frozen=True, eq=False)
class SyntheticSequence:
    """A rendered stereo sequence with its ground truth.

    Attributes
    ----------
    left, right : ndarray, shape (F, H, W), uint8
    poses : ndarray, shape (F, 4, 4)
        Camera-to-world of the left camera, poses[0] = I.
    rig : StereoRig
    depth : ndarray, shape (F, H, W), float32
        Depth of each left pixel (np.inf: background).
    noise_sigma : float
        Grey levels of the added image noise.
    """

    left: np.ndarray
    right: np.ndarray
    poses: np.ndarray
    rig: StereoRig
    depth: np.ndarray
    noise_sigma: float = 0.0

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self):
        for k in range(len(self)):
            yield self.left[k], self.right[k]


def render_sequence(scene: SyntheticScene, rig: StereoRig, poses, *, noise_sigma: float = 0.0,
                    rng: np.random.Generator | None = None, supersample: int = 2) -> SyntheticSequence:
    """Render both cameras of a rectified rig along camera-to-world ``poses``.

    Parameters
    ----------
    scene : SyntheticScene
    rig : StereoRig
        Rectified (``camera2`` at (b, 0, 0) of ``camera1``, both R = I), with
        ``image_size``; e.g. :func:`kitti_like_rig`.
    poses : array-like, shape (F, 4, 4)
        Camera-to-world of the left camera.
    noise_sigma : float, default 0
        Standard deviation of Gaussian image noise, grey levels (0-255).
    rng : numpy.random.Generator or None
        Required when ``noise_sigma > 0``.
    supersample : int, default 2

    Returns
    -------
    SyntheticSequence
    """
    T = as_poses(poses)
    if rig.camera1.image_size is None:
        raise ValueError("Expected a rig with an image_size (width, height), got None")
    if not noise_sigma >= 0:
        raise ValueError(f"Expected a non-negative `noise_sigma` (grey levels), got {noise_sigma}")
    if noise_sigma > 0:
        rng = _check_rng(rng)
    w, h = (int(v) for v in rig.camera1.image_size)
    # camera-to-world of each camera: world from camera k = T_left @ [R_k | t_k] (left frame = rig world)
    rel = []
    for cam in (rig.camera1, rig.camera2):
        M = np.eye(4)
        M[:3, :3] = cam.R
        M[:3, 3] = cam.t
        rel.append(M)
    out = {"left": [], "right": []}
    depths = []
    for Tk in T:
        for side, cam, M in (("left", rig.camera1, rel[0]), ("right", rig.camera2, rel[1])):
            img, depth = render_view(scene, cam.K, Tk @ M, (w, h), supersample=supersample)
            img = img * 255.0
            if noise_sigma > 0:
                img = img + rng.normal(0.0, noise_sigma, img.shape)
            out[side].append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
            if side == "left":
                depths.append(depth)
    left, right = np.stack(out["left"]), np.stack(out["right"])
    depth = np.stack(depths)
    for a in (left, right, depth):
        a.setflags(write=False)
    return SyntheticSequence(left, right, _frozen(T), rig, depth, float(noise_sigma))


def _kitti_matrix_line(label: str | None, P: np.ndarray) -> str:
    nums = " ".join(f"{v:.12e}" for v in P.ravel())
    return nums if label is None else f"{label}: {nums}"


def write_kitti_sequence(folder, sequence: SyntheticSequence, *, layout: str = "image_0",
                         labelled: bool = True, period: float = 0.1) -> Path:
    """Write a sequence in the KITTI odometry layout; returns the folder.

    Writes ``image_0/`` and ``image_1/`` (``layout="image_0"``) or
    ``image_l/`` and ``image_r/`` (``layout="image_l"``) with ``000000.png``
    ..., ``calib.txt`` (``P0:`` ... ``P3:`` lines, P2 = P0 and P3 = P1, or with
    ``labelled=False`` the two unlabelled lines), ``poses.txt`` (KITTI format,
    the ground truth) and ``times.txt`` (``period`` seconds apart).
    """
    import cv2

    names = {"image_0": ("image_0", "image_1"), "image_l": ("image_l", "image_r")}
    if layout not in names:
        raise ValueError(f"Expected `layout` 'image_0' or 'image_l', got {layout!r}")
    root = Path(folder)
    for sub, frames in zip(names[layout], (sequence.left, sequence.right)):
        d = root / sub
        d.mkdir(parents=True, exist_ok=True)
        for k, img in enumerate(frames):
            if not cv2.imwrite(str(d / f"{k:06d}.png"), img):
                raise OSError(f"{d / f'{k:06d}.png'}: cannot write the image")
    P1, P2 = sequence.rig.projection_matrices()
    if labelled:
        lines = [_kitti_matrix_line(f"P{i}", P) for i, P in enumerate((P1, P2, P1, P2))]
        lines.append(_kitti_matrix_line("Tr", np.hstack([np.eye(3), np.zeros((3, 1))])))
    else:
        lines = [_kitti_matrix_line(None, P1), _kitti_matrix_line(None, P2)]
    (root / "calib.txt").write_text("\n".join(lines) + "\n")
    write_kitti_poses(root / "poses.txt", sequence.poses)
    np.savetxt(root / "times.txt", np.arange(len(sequence)) * float(period), fmt="%.6e")
    return root
