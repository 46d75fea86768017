"""Refinement grid: triangles, UVs and vertex normals of an R x R surface grid (SPEC 1.3).

Vertex ``(a, b)`` of an ``ru x rv`` grid (parameters ``u_a = a/(ru-1)``,
``v_b = b/(rv-1)``) has index ``a * rv + b`` (u index slow), the layout of
``SurfaceOperator.apply``. Each grid cell ``(a, b)`` is split along its
``(a, b)-(a+1, b+1)`` diagonal into the triangles::

    (a, b), (a+1, b), (a+1, b+1)     and     (a, b), (a+1, b+1), (a, b+1)

Both are counter-clockwise seen from the side of ``S_u x S_v`` (their face
normal ``(x1 - x0) x (x2 - x0)`` points along ``S_u x S_v``), so the whole mesh
is consistently oriented with the surface normal.
"""

from __future__ import annotations

import numpy as np

from tissue.errors import ParameterError

__all__ = ["grid_faces", "grid_uv", "face_normals", "vertex_normals", "grid_vertex_normals"]


def _res(name: str, r) -> int:
    if isinstance(r, bool) or not isinstance(r, int | np.integer) or r < 2:
        raise ParameterError(f"resolution {name}: got {r!r}, expected an integer >= 2")
    return int(r)


def grid_faces(ru: int, rv: int) -> np.ndarray:
    """Triangles of the ru x rv grid: (2 (ru-1)(rv-1), 3) int32 vertex indices.

    Orientation: face normal along ``S_u x S_v`` (see the module docstring).
    """
    ru, rv = _res("ru", ru), _res("rv", rv)
    a, b = np.meshgrid(np.arange(ru - 1), np.arange(rv - 1), indexing="ij")
    v00 = (a * rv + b).ravel()
    v10 = v00 + rv
    v11 = v10 + 1
    v01 = v00 + 1
    lower = np.stack([v00, v10, v11], axis=1)
    upper = np.stack([v00, v11, v01], axis=1)
    faces = np.stack([lower, upper], axis=1).reshape(-1, 3)
    return faces.astype(np.int32)


def grid_face_normals(vertices: np.ndarray, ru: int, rv: int) -> np.ndarray:
    """:func:`face_normals` of the :func:`grid_faces` triangles, from slices of the grid
    (no index gathers: ~5x faster at 64 x 64, for per-frame use).

    vertices : (ru*rv, 3) float64 -> (2 (ru-1)(rv-1), 3) float64, in the order of
    ``grid_faces(ru, rv)``: lower ``(v00, v10, v11)`` then upper ``(v00, v11, v01)`` of each
    cell, normal ``(x1 - x0) x (x2 - x0)``.
    """
    g = np.asarray(vertices, dtype=np.float64).reshape(ru, rv, 3)
    v00 = g[:-1, :-1]
    d10 = g[1:, :-1] - v00
    d11 = g[1:, 1:] - v00
    d01 = g[:-1, 1:] - v00
    out = np.empty((ru - 1, rv - 1, 2, 3))
    for k, (a, b) in enumerate(((d10, d11), (d11, d01))):
        out[:, :, k, 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
        out[:, :, k, 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
        out[:, :, k, 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out.reshape(-1, 3)


def grid_uv(ru: int, rv: int) -> np.ndarray:
    """Texture coordinates ``(u, v)`` of each grid vertex: (ru*rv, 2) float64 in [0, 1]."""
    ru, rv = _res("ru", ru), _res("rv", rv)
    u, v = np.meshgrid(np.linspace(0.0, 1.0, ru), np.linspace(0.0, 1.0, rv), indexing="ij")
    return np.stack([u.ravel(), v.ravel()], axis=1)


def face_normals(vertices, faces) -> np.ndarray:
    """Unnormalised face normals ``(x1 - x0) x (x2 - x0)`` (length = 2 x area).

    vertices : (N, 3) float64; faces : (F, 3) int -> (F, 3) float64.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    x0, x1, x2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return np.cross(x1 - x0, x2 - x0)


def vertex_normals(vertices, faces) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh, unit length.

    ``n_i = normalize(sum over faces f touching i of (x1 - x0) x (x2 - x0))``.

    vertices : (N, 3) float64; faces : (F, 3) int -> (N, 3) float64. A vertex
    touched by no (non-degenerate) face gets the zero vector.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ParameterError(f"vertices: got shape {v.shape}, expected (N, 3)")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ParameterError(f"faces: got shape {f.shape}, expected (F, 3)")
    fn = face_normals(v, f)
    out = np.empty_like(v)
    idx = f.ravel()
    for c in range(3):
        w = np.repeat(fn[:, c], 3)
        out[:, c] = np.bincount(idx, weights=w, minlength=v.shape[0])
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    res = np.zeros_like(out)
    np.divide(out, norm, out=res, where=norm > 0)
    return res


def grid_vertex_normals(vertices, ru: int, rv: int) -> np.ndarray:
    """Unit normals of an ru x rv grid mesh from its own vertices (finite differences).

    ``t_u = x[a+1, b] - x[a-1, b]``, ``t_v = x[a, b+1] - x[a, b-1]`` (one-sided at
    the borders), ``n = normalize(t_u x t_v)``: oriented like ``S_u x S_v`` and
    like :func:`grid_faces`. Much cheaper than :func:`vertex_normals` for the
    structured display grid, with the same limit as the grid is refined.

    vertices : (ru*rv, 3) float64, row-major (u index slow) -> (ru*rv, 3) float64.
    """
    ru, rv = _res("ru", ru), _res("rv", rv)
    x = np.asarray(vertices, dtype=np.float64)
    if x.shape != (ru * rv, 3):
        raise ParameterError(f"vertices: got shape {x.shape}, expected ({ru * rv}, 3)")
    g = x.reshape(ru, rv, 3)
    tu = np.empty_like(g)
    tu[1:-1] = g[2:] - g[:-2]
    tu[0] = g[1] - g[0]
    tu[-1] = g[-1] - g[-2]
    tv = np.empty_like(g)
    tv[:, 1:-1] = g[:, 2:] - g[:, :-2]
    tv[:, 0] = g[:, 1] - g[:, 0]
    tv[:, -1] = g[:, -1] - g[:, -2]
    return unit_cross(tu.reshape(-1, 3), tv.reshape(-1, 3))


def unit_cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``normalize(a x b)`` row-wise: a, b (N, 3) float64 -> (N, 3); zero where a x b = 0."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    norm = np.sqrt(np.einsum("ij,ij->i", out, out))[:, None]
    np.divide(out, norm, out=out, where=norm > 0)
    out[norm[:, 0] == 0] = 0.0
    return out
