"""Export of the current display surface with trimesh: GLB, OBJ (+MTL+PNG), PLY, STL.

:func:`export_mesh` picks the format from the file suffix:

``.glb``  binary glTF 2.0, the texture embedded (PBR material, base colour
          texture, metallic 0), UVs and vertex normals; no Draco compression.
``.obj``  Wavefront OBJ with UVs and normals, plus ``<stem>.mtl`` and the
          texture ``<stem>_texture.png`` written beside it.
``.ply``  binary PLY with per-vertex colours sampled from the texture at the
          UVs (PLY has no standard texture reference) and vertex normals.
``.stl``  binary STL, geometry only.

UV convention: UV = (u, v), u along the image width, v up the image (OpenGL /
trimesh convention; glTF's flipped v is handled by trimesh).

Every file is written atomically (:func:`tissue.files.write_file_bytes`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tissue.errors import DataError, ParameterError
from tissue.files import write_file_bytes, write_file_text

__all__ = ["EXPORT_FORMATS", "export_files", "export_mesh", "sample_texture"]

EXPORT_FORMATS = (".glb", ".obj", ".ply", ".stl")


def export_files(path: str | Path) -> list[Path]:
    """The files :func:`export_mesh` may write for ``path`` (an OBJ's MTL and texture too)."""
    p = Path(path)
    if p.suffix.lower() == ".obj":
        return [p, p.with_name(f"{p.stem}.mtl"), p.with_name(f"{p.stem}_texture.png")]
    return [p]


def _check(vertices, faces, uv, texture_rgb, normals):
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ParameterError(f"vertices: got shape {v.shape}, expected (N, 3) with N >= 3")
    if not np.isfinite(v).all():
        raise ParameterError("vertices: non-finite coordinates, expected finite numbers")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1 or f.dtype.kind not in "iu":
        raise ParameterError(f"faces: got shape {f.shape} dtype {f.dtype}, expected (F, 3) integers")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ParameterError(
            f"faces: indices in [{f.min()}, {f.max()}], expected [0, {v.shape[0] - 1}]"
        )
    t = None
    if uv is not None:
        t = np.asarray(uv, dtype=np.float64)
        if t.shape != (v.shape[0], 2):
            raise ParameterError(f"uv: got shape {t.shape}, expected ({v.shape[0]}, 2)")
    img = None
    if texture_rgb is not None:
        img = np.asarray(texture_rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ParameterError(
                f"texture_rgb: got shape {img.shape} dtype {img.dtype}, expected (H, W, 3) uint8"
            )
    n = None
    if normals is not None:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != v.shape:
            raise ParameterError(f"normals: got shape {n.shape}, expected {v.shape}")
    return v, f.astype(np.int64), t, img, n


def sample_texture(texture_rgb, uv) -> np.ndarray:
    """Bilinear texture lookup: texture (H, W, 3) uint8, uv (N, 2) in [0, 1] -> (N, 3) uint8.

    u -> column ``u (W-1)``, v -> row ``(1 - v)(H-1)`` (v up the image).
    """
    from scipy import ndimage

    img = np.asarray(texture_rgb, dtype=np.float64)
    uv = np.clip(np.asarray(uv, dtype=np.float64), 0.0, 1.0)
    h, w = img.shape[:2]
    coords = [(1.0 - uv[:, 1]) * (h - 1), uv[:, 0] * (w - 1)]
    out = np.stack(
        [ndimage.map_coordinates(img[..., c], coords, order=1, mode="nearest") for c in range(3)],
        axis=1,
    )
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def export_mesh(vertices, faces, uv, texture_rgb, path, normals=None) -> list[Path]:
    """Write the mesh to ``path``; the format comes from the suffix (see the module docstring).

    vertices : (N, 3) float64; faces : (F, 3) int; uv : (N, 2) float64 or None;
    texture_rgb : (H, W, 3) uint8 or None (None -> :func:`tissue.texture.load_texture`
    when uv is given); normals : (N, 3) or None (trimesh computes them).
    Returns the list of files written (OBJ: .obj, .mtl, .png).
    Raises ParameterError for bad arrays or an unknown suffix, DataError when
    the file cannot be written.
    """
    import trimesh
    from PIL import Image

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in EXPORT_FORMATS:
        raise ParameterError(
            f"export file {path}: unknown format {suffix or '(no suffix)'!r}, "
            f"expected one of {', '.join(EXPORT_FORMATS)}"
        )
    v, f, t, img, n = _check(vertices, faces, uv, texture_rgb, normals)
    if t is not None and img is None and suffix != ".stl":
        from tissue.texture import load_texture

        img = load_texture()
    if not path.parent.is_dir():
        raise DataError(f"export file {path}: directory {path.parent} does not exist")

    def mesh(visual=None):
        kwargs = {"vertex_normals": n} if n is not None else {}
        return trimesh.Trimesh(vertices=v, faces=f, visual=visual, process=False, **kwargs)

    written = [path]
    try:
        if suffix == ".glb":
            visual = None
            if t is not None:
                material = trimesh.visual.material.PBRMaterial(
                    name="tissue",
                    baseColorTexture=Image.fromarray(img, "RGB"),
                    metallicFactor=0.0,
                    roughnessFactor=0.7,
                    doubleSided=True,
                )
                visual = trimesh.visual.TextureVisuals(uv=t, material=material)
            write_file_bytes(path, mesh(visual).export(file_type="glb"))
        elif suffix == ".obj":
            from trimesh.exchange.obj import export_obj

            visual = None
            if t is not None:
                material = trimesh.visual.material.SimpleMaterial(
                    name=f"{path.stem}_texture",
                    image=Image.fromarray(img, "RGB"),
                    diffuse=(255, 255, 255, 255),
                    ambient=(255, 255, 255, 255),
                    specular=(25, 25, 25, 255),
                )
                visual = trimesh.visual.TextureVisuals(uv=t, material=material)
            text, extra = export_obj(
                mesh(visual),
                include_normals=True,
                include_texture=t is not None,
                return_texture=True,
                mtl_name=f"{path.stem}.mtl",
            )
            for name, data in extra.items():  # the MTL and texture first: the OBJ names them
                target = path.parent / name
                write_file_bytes(target, data)
                written.append(target)
            write_file_text(path, text)
        elif suffix == ".ply":
            visual = None
            if t is not None:
                colours = sample_texture(img, t)
                rgba = np.concatenate([colours, np.full((len(colours), 1), 255, np.uint8)], axis=1)
                visual = trimesh.visual.ColorVisuals(vertex_colors=rgba)
            write_file_bytes(path, mesh(visual).export(file_type="ply", encoding="binary"))
        else:  # .stl
            write_file_bytes(path, mesh().export(file_type="stl"))
    except OSError as exc:
        raise DataError(f"export file {path}: cannot write ({exc})") from None
    return written
