"""Procedural myocardium-like tissue texture (no third-party images).

The texture maps onto the display surface by UV = (u, v) (u -> image x,
v -> image y; see :mod:`tissue.geometry.mesh`). :func:`generate_texture` builds
it from seeded noise, deterministically:

* reddish muscle fibres: anisotropic band-limited noise (long along the fibre
  direction, short across it) at two scales, bent by a smooth warp field so
  the fibres curve gently across the patch;
* fat: soft-edged yellow patches with a lobular (cell-like) texture, more of
  them near the larger vessels (as epicardial fat follows the coronaries);
* small vessels: a few smooth branching curves of decreasing width, dark
  purple-red with a faint lighter centre line.

``scripts/make_texture.py`` writes it to :data:`TEXTURE_PATH`
(``<repo>/static/tissue_texture.png``, 1024 x 1024); :func:`load_texture`
reads that file and falls back to generating the image in memory when it is
missing.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
from scipy import ndimage

from tissue.errors import DataError, ParameterError

__all__ = [
    "TEXTURE_PATH", "TEXTURE_SIZE", "TEXTURE_SEED", "generate_texture", "load_texture",
    "vessel_centrelines",
]

#: The installed assets (package data ``tissue.static``; ``static/`` in the repository).
STATIC_PATH = Path(str(resources.files("tissue.static")))
#: The texture file, shipped in every install (editable or wheel).
TEXTURE_PATH = STATIC_PATH / "tissue_texture.png"
TEXTURE_SIZE = 1024
TEXTURE_SEED = 2493  # the article's number in Applied Sciences 13


def _normalise(a: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(a, [0.5, 99.5])
    return np.clip((a - lo) / (hi - lo + 1e-12), 0.0, 1.0)


def _spectral_noise(rng, size: int, along: float, across: float, angle: float) -> np.ndarray:
    """Gaussian noise filtered in Fourier space: correlation lengths (px) along / across."""
    white = rng.standard_normal((size, size))
    ky = np.fft.fftfreq(size)[:, None]
    kx = np.fft.fftfreq(size)[None, :]
    c, s = np.cos(angle), np.sin(angle)
    k_par = kx * c + ky * s
    k_perp = -kx * s + ky * c
    filt = np.exp(-0.5 * ((k_par * along) ** 2 + (k_perp * across) ** 2) * (2 * np.pi) ** 2)
    out = np.fft.ifft2(np.fft.fft2(white) * filt).real
    return (out - out.mean()) / (out.std() + 1e-12)


def _smooth_noise(rng, size: int, scale: float) -> np.ndarray:
    return _spectral_noise(rng, size, scale, scale, 0.0)


def _vessel_paths(rng, size: int) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Branching vessel centre lines: [(points (K, 2) (x, y) px, radii (K,) px, level)].

    Each line turns smoothly (its curvature follows a damped random walk,
    typical radius of curvature ~ size / 6), is sampled every 0.7 px and
    tapers by 40 % along its length; 2-3 branches leave each line at 25-60 deg
    with 55 % of the local radius (levels 0, 1, 2).
    """
    paths = []
    step = 0.7
    kappa_sd = 6.0 / size  # rad per px

    def curve(start, heading, length, radius, level):
        steps = max(int(length / step), 8)
        kick = rng.normal(0.0, kappa_sd * np.sqrt(1 - 0.995**2), steps)
        kappa = np.empty(steps)
        kappa[0] = rng.normal(0.0, kappa_sd * 0.5)
        for k in range(1, steps):
            kappa[k] = 0.995 * kappa[k - 1] + kick[k]
        ang = heading + np.cumsum(kappa) * step
        pts = np.array(start, dtype=float) + step * np.cumsum(
            np.stack([np.cos(ang), np.sin(ang)], axis=1), axis=0
        )
        radii = radius * (1.0 - 0.4 * np.arange(steps) / steps)
        paths.append((pts, radii, level))
        if level < 2:
            for _ in range(int(rng.integers(2, 4))):
                at = int(rng.integers(steps // 6, steps * 5 // 6))
                side = 1.0 if rng.random() < 0.5 else -1.0
                curve(pts[at], ang[at] + side * np.deg2rad(rng.uniform(25, 60)),
                      length * rng.uniform(0.3, 0.5), radii[at] * 0.55, level + 1)

    curve((-0.02 * size, 0.30 * size), 0.35, 1.5 * size, 0.012 * size, 0)
    curve((0.70 * size, -0.02 * size), 1.95, 1.1 * size, 0.008 * size, 0)
    return paths


def _worley_septa(rng, size: int, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell-like pattern: (septa, shade), each (size, size) in [0, 1].

    Random seed points (~1 per cell^2 px^2); ``septa`` is 1 on the thin walls
    where the two nearest seeds are equidistant, ``shade`` a per-cell value.
    """
    from scipy.spatial import cKDTree

    count = int(size * size / cell**2)
    seeds = rng.uniform(0.0, size, (count, 2))
    shade = rng.uniform(0.0, 1.0, count)
    yy, xx = np.mgrid[0:size, 0:size]
    dist, idx = cKDTree(seeds).query(np.stack([xx.ravel(), yy.ravel()], axis=1), k=2)
    gap = (dist[:, 1] - dist[:, 0]).reshape(size, size)
    septa = np.exp(-((gap / (0.12 * cell)) ** 2))
    return septa, shade[idx[:, 0]].reshape(size, size)


def vessel_centrelines(seed: int = TEXTURE_SEED) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """The texture's vessel centre lines in texture coordinates, so that other layers
    (the generated base surface) can follow the vessels the texture shows.

    Returns [(uv (K, 2) float64, radius (K,) float64 in uv units, level int)],
    with UV = (x / size, 1 - y / size) of the image (v = 0 at the bottom row, the
    OpenGL / trimesh convention the mesh UVs use). Independent of the image size.
    """
    out = []
    for pts, radii, level in _vessel_paths(np.random.default_rng([seed, 1]), TEXTURE_SIZE):
        uv = np.stack([pts[:, 0] / TEXTURE_SIZE, 1.0 - pts[:, 1] / TEXTURE_SIZE], axis=1)
        out.append((uv, radii / TEXTURE_SIZE, level))
    return out


def generate_texture(size: int = TEXTURE_SIZE, seed: int = TEXTURE_SEED) -> np.ndarray:
    """Generate the tissue texture: (size, size, 3) uint8 RGB, deterministic in (size, seed).

    size : 64 .. 4096 px (features scale with the size).
    """
    if isinstance(size, bool) or not isinstance(size, int) or not 64 <= size <= 4096:
        raise ParameterError(f"texture size: got {size!r}, expected an integer in [64, 4096]")
    rng = np.random.default_rng(seed)
    px = size / 1024.0  # feature sizes below are for 1024 px
    angle = np.deg2rad(28.0)

    # --- fibres: anisotropic noise at two scales, warped
    bundles = _spectral_noise(rng, size, 140 * px, 9 * px, angle)
    fibres = _spectral_noise(rng, size, 60 * px, 2.2 * px, angle)
    warp_x = _smooth_noise(rng, size, 150 * px) * 22 * px
    warp_y = _smooth_noise(rng, size, 150 * px) * 22 * px
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    coords = [yy + warp_y, xx + warp_x]
    bundles = ndimage.map_coordinates(bundles, coords, order=1, mode="wrap")
    fibres = ndimage.map_coordinates(fibres, coords, order=1, mode="wrap")
    # gaps between bundles: dark thin seams where the bundle field crosses zero
    seams = np.exp(-((bundles / 0.18) ** 2))
    muscle = _normalise(0.55 * np.tanh(bundles) + 0.45 * fibres - 0.6 * seams)

    dark = np.array([92.0, 16.0, 22.0])
    mid = np.array([152.0, 34.0, 38.0])
    light = np.array([200.0, 74.0, 70.0])
    t = muscle[..., None]
    rgb = np.where(t < 0.5, dark + (mid - dark) * (t / 0.5), mid + (light - mid) * ((t - 0.5) / 0.5))
    tone = _smooth_noise(rng, size, 90 * px)[..., None]  # large-scale colour variation
    rgb = rgb * (1.0 + 0.06 * tone) + np.array([6.0, -3.0, 2.0]) * tone

    # --- vessels (distance to centre lines), computed before fat so fat can follow them
    vessel = np.zeros((size, size))
    centre = np.zeros((size, size))
    near = np.zeros((size, size))
    paths = _vessel_paths(np.random.default_rng([seed, 1]), size)
    for level in range(3):
        mask = np.ones((size, size), dtype=bool)
        rad = np.zeros((size, size))
        for pts, radii, lev in paths:
            if lev != level:
                continue
            ij = np.round(pts[:, ::-1]).astype(int)
            ok = (ij[:, 0] >= 0) & (ij[:, 0] < size) & (ij[:, 1] >= 0) & (ij[:, 1] < size)
            mask[ij[ok, 0], ij[ok, 1]] = False
            rad[ij[ok, 0], ij[ok, 1]] = radii[ok]
        if mask.all():
            continue
        dist, (ni, nj) = ndimage.distance_transform_edt(mask, return_indices=True)
        r = np.maximum(rad[ni, nj], 1.3 * px)
        vessel = np.maximum(vessel, np.clip(1.25 - dist / r, 0.0, 1.0) ** 0.7)
        centre = np.maximum(centre, np.exp(-((dist / (0.3 * r)) ** 2)) * (r > 3 * px))
        if level == 0:
            near = np.exp(-dist / (180 * px))

    # --- fat: low-frequency field, thresholded softly, lobular inside
    fat_field = _smooth_noise(rng, size, 60 * px) + 2.2 * near - 1.9
    fat = np.clip(fat_field / 0.6, 0.0, 1.0)
    fat = fat * fat * (3.0 - 2.0 * fat)  # smoothstep
    septa, cells = _worley_septa(rng, size, 11 * px)
    fat_rgb = np.array([236.0, 198.0, 114.0]) * (0.93 + 0.07 * cells[..., None]) - np.array(
        [40.0, 52.0, 40.0]
    ) * septa[..., None]
    fat_rgb = fat_rgb * (0.94 + 0.06 * tone)
    rgb = rgb * (1.0 - 0.9 * fat[..., None]) + fat_rgb * (0.9 * fat[..., None])

    vessel_rgb = np.array([88.0, 16.0, 40.0]) + np.array([50.0, 28.0, 40.0]) * centre[..., None]
    rgb = rgb * (1.0 - 0.9 * vessel[..., None]) + vessel_rgb * (0.9 * vessel[..., None])

    # --- fine grain
    rgb += rng.normal(0.0, 1.0, rgb.shape)
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def load_texture(path=None) -> np.ndarray:
    """The tissue texture as (H, W, 3) uint8 RGB.

    path : None -> :data:`TEXTURE_PATH`, generated in memory
    (:func:`generate_texture`) when that file is missing; otherwise an image
    file, and a missing or unreadable file raises DataError.
    """
    from PIL import Image, UnidentifiedImageError

    target = TEXTURE_PATH if path is None else Path(path)
    if not target.is_file():
        if path is None:
            return generate_texture()
        raise DataError(f"{target}: texture image not found")
    try:
        with Image.open(target) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()
    except (OSError, UnidentifiedImageError) as exc:
        raise DataError(f"{target}: not a readable image ({exc})") from None
