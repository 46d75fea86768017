"""The viewer's input checks: a mesh's faces, UVs and vertices, each refused with a message
that names the array, its shape and the bad row."""

from __future__ import annotations

import numpy as np


def check_finite(name: str, arr: np.ndarray) -> None:
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).reshape(len(arr), -1).all(axis=1))[0])
        raise ValueError(f"{name}: row {bad} is not finite ({arr[bad]!r}); expected finite values")


def as_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected (F, 3) integer array, got {f.shape} {f.dtype}")
    if len(f) and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(
            f"faces: indices must be in [0, {n_vertices}), got [{f.min()}, {f.max()}]"
        )
    return np.ascontiguousarray(f, dtype=np.uint32)


def as_uv(uv: np.ndarray, n_vertices: int) -> np.ndarray:
    u = np.asarray(uv, dtype=np.float64)
    if u.shape != (n_vertices, 2):
        raise ValueError(f"uv: expected ({n_vertices}, 2), got {u.shape}")
    check_finite("uv", u)
    return u


def as_vertices(vertices: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected (V, 3) array, got shape {v.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        v32 = np.ascontiguousarray(v, dtype=np.float32)
    check_finite("vertices (as float32)", v32)
    return v32
