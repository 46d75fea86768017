"""Stream the lattice, not the display mesh: the browser evaluates the display surface.

A frame of the 64 x 64 display mesh is 64 * 64 * 3 float32 = 48 KB; the 16 x 16 lattice it is
computed from is 3 KB. So a viewer that knows the display's *program* (the surface operator's
1-D factors, the base surface's offsets, the fold-check iterations: what
:class:`tissue.geometry.surface.DisplaySurface` evaluates) sends it once per client and then
streams only the lattice, as a hidden float32 point cloud whose last row is
``(program key, play id, 0)`` (a tissue at rest is played by the page: :mod:`.page_beat`). ``static/viewer_surface.js`` evaluates exactly
:func:`tissue.geometry.display_kernel.displaced_vertices` (same products, same fold check) and
writes the result into the surface mesh's buffer.

Arrays: lattice (m, n, 3) float64 in data units (mm) -> rows (m*n + 1, 3) float32.
"""

from __future__ import annotations

import base64
import functools
import json

import numpy as np

from tissue.geometry.surface import FOLD_ITERATIONS
from tissue.texture import STATIC_PATH

SURFACE_JS_PATH = STATIC_PATH / "viewer_surface.js"


def lattice_name(mesh_name: str) -> str:
    """The scene name of the hidden point cloud that carries the lattice of the surface mesh
    ``mesh_name``, beside the mesh it feeds."""
    return mesh_name + "_lattice"


def _b64(arr) -> str:
    return base64.b64encode(np.ascontiguousarray(arr, dtype="<f8").tobytes()).decode("ascii")


def program_config(display, key: int) -> dict:
    """What the browser needs to evaluate ``display`` (a DisplaySurface) with its base surface
    as it is now; ``key`` (int < 2**24, exact in float32) names it in the lattice rows."""
    op = display.operator
    offsets = display.base_offsets if display.base_enabled else None
    return {
        "key": int(key), "m": int(op.m), "n": int(op.n), "ru": int(op.ru), "rv": int(op.rv),
        "it": int(FOLD_ITERATIONS),
        "Lu": _b64(op.Lu), "Lv": _b64(op.Lv), "dLu": _b64(op.dLu), "dLv": _b64(op.dLv),
        "b": None if offsets is None else _b64(offsets),
    }


def program_source(mesh_name: str, config: dict) -> str:
    """The evaluator JS (static/viewer_surface.js) called with one program for ``mesh_name``."""
    cfg = dict(config, mesh=mesh_name, lattice=lattice_name(mesh_name))
    return _surface_js_text() + "(" + json.dumps(cfg) + ");\n"


@functools.cache
def _surface_js_text() -> str:
    return SURFACE_JS_PATH.read_text(encoding="utf-8")


def lattice_rows(lattice: np.ndarray, key: int, play: int = 0) -> np.ndarray | None:
    """The point cloud's rows for one frame, (m*n + 1, 3) float32, or None when a value is
    not finite (before or after the cast: nothing non-finite reaches the browser). The last
    row is ``(key, play, 0)``: ``play`` > 0 hands the beat to the page (:mod:`.page_beat`)."""
    lat = np.asarray(lattice, dtype=np.float64).reshape(-1, 3)
    rows = np.zeros((len(lat) + 1, 3), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        rows[:-1] = lat
    rows[-1, 0], rows[-1, 1] = key, play
    return rows if np.isfinite(rows).all() else None
