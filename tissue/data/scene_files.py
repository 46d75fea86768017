"""The files a scene names, loaded: its frame sequence and its base surface.

Both go through the bounded loaders (:mod:`tissue.data.loaders`,
:class:`tissue.geometry.base_surface.BaseSurface`): sizes are checked before
anything is decoded, and every problem is a :class:`tissue.errors.DataError`.
"""

from __future__ import annotations

import numpy as np

from tissue.geometry.base_surface import BaseSurface, generated_prior
from tissue.scene import Scene

__all__ = ["load_base_surface", "load_scene_frames"]


def load_scene_frames(scene: Scene) -> np.ndarray:
    """The scene's frame sequence, (F, m, n, 3) float64."""
    from tissue.data.loaders import load_frames
    from tissue.data.sample import sample_sequence

    if scene.data.source == "sample":
        m, n = scene.data.lattice
        return sample_sequence(scene.data.frames, m, n)
    if scene.data.source == "inline":
        m, n = scene.data.lattice
        return np.asarray(scene.data.points, dtype=np.float64).reshape(1, m, n, 3)
    path = scene.resolve(scene.data.source)
    return load_frames(path)


def load_base_surface(scene: Scene) -> BaseSurface | None:
    """The scene's base surface (SPEC 1.5), or None when it has none."""
    spec = scene.geometry.base_surface
    src = spec.source
    if src == "generated":
        return generated_prior()
    if src in ("", "none"):
        return None
    path = scene.resolve(src)
    if path.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        return BaseSurface.from_height_image(path, scale=spec.scale)
    return BaseSurface.from_points_file(path)
