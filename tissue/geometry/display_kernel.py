"""The displaced display surface in one compiled pass (numba; the NumPy path otherwise).

Computes what :meth:`tissue.geometry.surface.DisplaySurface.evaluate` computes with the base
surface on, without the temporaries of the separable NumPy products:

    N = normalize(S_u x S_v)                 unit normals of the smooth surface (0 where
                                             the tangents are parallel)
    V = S + b' N                             b' = b, halved at the corners of every triangle
                                             of V that faces against the same triangle of S
                                             (face-normal dot product <= 0), up to
                                             ``iterations`` times, then 0 there

for a ru x rv grid (vertex ``a * rv + b``) and the triangles of
:func:`tissue.geometry.mesh.grid_faces` (each cell's lower ``(v00, v10, v11)`` and upper
``(v00, v11, v01)``). Lengths in data units (mm); arrays float64: S, S_u, S_v (ru*rv, 3),
b (ru*rv,); the result V (ru*rv, 3). Equal to the NumPy path to rounding (a test).
"""

from __future__ import annotations

import numpy as np

from tissue.jit import JIT, NUMBA_AVAILABLE, njit

__all__ = ["NUMBA_AVAILABLE", "displaced_vertices"]


@njit(**JIT)
def _tri_normal(arr, i0, i1, i2):
    """(x1 - x0) x (x2 - x0) of one triangle of ``arr`` (unnormalised), as a 3-tuple."""
    d1x = arr[i1, 0] - arr[i0, 0]
    d1y = arr[i1, 1] - arr[i0, 1]
    d1z = arr[i1, 2] - arr[i0, 2]
    d2x = arr[i2, 0] - arr[i0, 0]
    d2y = arr[i2, 1] - arr[i0, 1]
    d2z = arr[i2, 2] - arr[i0, 2]
    return d1y * d2z - d1z * d2y, d1z * d2x - d1x * d2z, d1x * d2y - d1y * d2x


@njit(**JIT)
def _faces_against(g, s, i0, i1, i2):
    """Whether triangle (i0, i1, i2) of g faces against (or across) the same one of s."""
    gx, gy, gz = _tri_normal(g, i0, i1, i2)
    sx, sy, sz = _tri_normal(s, i0, i1, i2)
    return gx * sx + gy * sy + gz * sz <= 0.0


@njit(**JIT)
def _displaced(smooth, su, sv, b, ru, rv, iterations):
    n = ru * rv
    normals = np.empty((n, 3))
    for i in range(n):
        x = su[i, 1] * sv[i, 2] - su[i, 2] * sv[i, 1]
        y = su[i, 2] * sv[i, 0] - su[i, 0] * sv[i, 2]
        z = su[i, 0] * sv[i, 1] - su[i, 1] * sv[i, 0]
        norm = np.sqrt(x * x + y * y + z * z)
        if norm > 0:
            normals[i, 0], normals[i, 1], normals[i, 2] = x / norm, y / norm, z / norm
        else:
            normals[i, 0] = normals[i, 1] = normals[i, 2] = 0.0
    offsets = b.copy()
    out = np.empty((n, 3))
    marked = np.zeros(n, dtype=np.bool_)
    for it in range(iterations + 1):
        for i in range(n):
            for k in range(3):
                out[i, k] = smooth[i, k] + offsets[i] * normals[i, k]
        folded = False
        for a in range(ru - 1):
            for c in range(rv - 1):
                i00 = a * rv + c
                i10, i01 = i00 + rv, i00 + 1
                i11 = i10 + 1
                if _faces_against(out, smooth, i00, i10, i11):
                    folded = True
                    marked[i00] = marked[i10] = marked[i11] = True
                if _faces_against(out, smooth, i00, i11, i01):
                    folded = True
                    marked[i00] = marked[i11] = marked[i01] = True
        if not folded:
            return out
        factor = 0.5 if it < iterations - 1 else 0.0
        for i in range(n):
            if marked[i]:
                offsets[i] *= factor
                marked[i] = False
    for i in range(n):
        for k in range(3):
            out[i, k] = smooth[i, k] + offsets[i] * normals[i, k]
    return out


def displaced_vertices(smooth: np.ndarray, su: np.ndarray, sv: np.ndarray, b: np.ndarray,
                       ru: int, rv: int, iterations: int) -> np.ndarray:
    """V (ru*rv, 3) float64 of the module docstring (numba only: check NUMBA_AVAILABLE)."""
    return _displaced(np.ascontiguousarray(smooth, dtype=np.float64),
                      np.ascontiguousarray(su, dtype=np.float64),
                      np.ascontiguousarray(sv, dtype=np.float64),
                      np.ascontiguousarray(b, dtype=np.float64), int(ru), int(rv),
                      int(iterations))
