"""How the texture reaches a streamed mesh: viser's ``add_mesh_simple`` mesh has no UVs and no
texture, so the image travels once inside a tiny hidden "carrier" GLB (the browser's
GLTFLoader decodes it into a texture) and a small JavaScript keeper (static/viewer_texture.js,
run in each page through :func:`tissue_app.viewer.pinned.run_javascript`) puts the UVs and
that texture on the mesh, and again whenever viser re-creates its geometry or material.
:class:`tissue_app.viewer.mesh.TissueViewer` uses both.
"""

from __future__ import annotations

import base64
import functools
import io
import json

import numpy as np

from tissue.texture import STATIC_PATH

STATIC_DIR = STATIC_PATH  # the installed package data tissue.static (static/ in the repository)
KEEPER_JS_PATH = STATIC_DIR / "viewer_texture.js"


def _as_texture(texture: np.ndarray) -> np.ndarray:
    t = np.asarray(texture)
    if t.ndim != 3 or t.shape[2] != 3 or t.dtype != np.uint8:
        raise ValueError(f"texture: expected (H, W, 3) uint8, got {t.shape} {t.dtype}")
    return np.ascontiguousarray(t)


def texture_carrier_glb(texture: np.ndarray) -> bytes:
    """A GLB holding one tiny textured quad whose material's base colour texture is ``texture``.

    texture (H, W, 3) uint8, stored as JPEG (trimesh re-encodes it at quality 75: 113 KB
    for the 1024 x 1024 texture instead of a 1.3 MB PNG, so it
    arrives and decodes sooner; no Draco: its decoder would be fetched from the
    internet). Only the decoded texture is used by the browser; the quad itself stays
    hidden.
    """
    import trimesh
    from PIL import Image

    tex = _as_texture(texture)
    quad = np.array([[0, 0, 0], [1e-3, 0, 0], [1e-3, 1e-3, 0], [0, 1e-3, 0]], dtype=np.float64)
    quad_uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    buf = io.BytesIO()
    Image.fromarray(tex, mode="RGB").save(buf, format="JPEG", quality=92)
    image = Image.open(io.BytesIO(buf.getvalue()))  # format JPEG: trimesh keeps the bytes
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=image,
        metallicFactor=0.0,
        roughnessFactor=1.0,
    )
    mesh = trimesh.Trimesh(
        vertices=quad,
        faces=np.array([[0, 1, 2], [0, 2, 3]]),
        visual=trimesh.visual.TextureVisuals(uv=quad_uv, material=material),
        process=False,
    )
    return mesh.export(file_type="glb")


def keeper_source(mesh_name: str, carrier_name: str, uv: np.ndarray, key: int) -> str:
    """The keeper JS (static/viewer_texture.js) called with this mesh's config.

    uv (V, 2) in the OpenGL / trimesh convention (v = 0 is the BOTTOM row of
    the texture image) is flipped to glTF's (v = 0 top row) because the
    carrier's texture comes from GLTFLoader with ``flipY = false``.
    """
    gl_uv = np.empty((len(uv), 2), dtype=np.float32)
    gl_uv[:, 0] = uv[:, 0]
    gl_uv[:, 1] = 1.0 - uv[:, 1]
    cfg = {
        "mesh": mesh_name,
        "tex": carrier_name,
        "uv": base64.b64encode(gl_uv.tobytes()).decode("ascii"),
        "count": int(len(uv)),
        "key": int(key),
    }
    return _keeper_js_text() + "(" + json.dumps(cfg) + ");\n"


@functools.cache
def _keeper_js_text() -> str:
    return KEEPER_JS_PATH.read_text(encoding="utf-8")
