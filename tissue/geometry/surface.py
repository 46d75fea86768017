"""DisplaySurface: a data / physics lattice -> refined, textured display mesh (SPEC 1.3-1.5).

Per frame::

    S = W @ X.reshape(m*n, 3)                       smooth surface, (R*R, 3)
    N = normalize((W_u X) x (W_v X))                its unit normals
    V = S + b'[:, None] * N     (base surface on)   displaced vertices, b' = b limited
                                                    where the surface bends tighter than
                                                    the relief is high (no fold)
    V = S                       (base surface off)  exactly the plain surface

``W, W_u, W_v`` come from :func:`tissue.geometry.operators.surface_operator`
(cached). With numba the normals, the fold check and ``V`` are one compiled pass
(:mod:`tissue.geometry.display_kernel`; ``compiled = False`` takes the NumPy path). The faces, UVs and the base-surface offsets ``b`` (R*R,) are
computed once. Vertex order: ``a * R + b`` for ``u = a/(R-1), v = b/(R-1)``.
"""

from __future__ import annotations

import copy

import numpy as np

from tissue.errors import ParameterError
from tissue.geometry.base_surface import BaseSurface
from tissue.geometry.display_kernel import NUMBA_AVAILABLE, displaced_vertices
from tissue.geometry.mesh import (
    grid_face_normals,
    grid_faces,
    grid_uv,
    grid_vertex_normals,
    unit_cross,
)
from tissue.geometry.operators import MAX_RESOLUTION, SurfaceOperator, _inner, surface_operator

__all__ = ["FOLD_ITERATIONS", "DisplaySurface"]

#: Halvings of the relief at a folded triangle's corners before it is flattened there
#: (:meth:`DisplaySurface.fold_free_offsets`).
FOLD_ITERATIONS = 6
#: Rings of grid vertices around one that :meth:`DisplaySurface.vertex` evaluates: a pass of
#: the fold check changes a vertex's relief only from the triangles around it (one ring), and
#: there are at most FOLD_ITERATIONS + 1 passes, so the vertex comes out as in the whole grid.
VERTEX_RINGS = FOLD_ITERATIONS + 2


class DisplaySurface:
    """Refined display surface for an m x n lattice.

    Parameters
    ----------
    m, n : lattice size (>= 2 each)
    resolution : R, the display grid is R x R (2 <= R <= MAX_RESOLUTION)
    base : BaseSurface or None (the detail field; enabled when given)
    method : "auto" | "bezier" | "piecewise" (see :mod:`tissue.geometry.operators`)

    Attributes
    ----------
    operator : SurfaceOperator (shared, cached)
    faces : (2 (R-1)^2, 3) int32, oriented along S_u x S_v
    uv : (R*R, 2) float64, UV = (u, v)
    base_enabled : bool, settable (True needs a base surface)
    """

    def __init__(self, m: int, n: int, resolution: int, base: BaseSurface | None = None,
                 method: str = "auto"):
        if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer) or not (
            2 <= resolution <= MAX_RESOLUTION
        ):
            raise ParameterError(
                f"display resolution: got {resolution!r}, expected an integer in [2, {MAX_RESOLUTION}]"
            )
        self.resolution = int(resolution)
        self.operator: SurfaceOperator = surface_operator(m, n, self.resolution, self.resolution,
                                                          method)
        self.m, self.n = self.operator.m, self.operator.n
        self.faces = grid_faces(self.resolution, self.resolution)
        self.uv = grid_uv(self.resolution, self.resolution)
        self.faces.setflags(write=False)
        self.uv.setflags(write=False)
        self._base = None
        self._offsets = None
        self._base_enabled = False
        #: displace, normals and fold check in one compiled pass (numba; else NumPy)
        self.compiled = NUMBA_AVAILABLE
        self.set_base(base)

    def set_base(self, base: BaseSurface | None) -> None:
        """Replace the base surface (None removes it); enables it when one is given.

        The offsets ``b`` (R*R,) are resampled once here.
        """
        if base is not None and not isinstance(base, BaseSurface):
            raise ParameterError(f"base: got {type(base).__name__}, expected BaseSurface or None")
        offsets = None
        if base is not None:
            offsets = base.offsets(self.operator.u, self.operator.v).ravel()
            offsets.setflags(write=False)
        self._base, self._offsets, self._base_enabled = base, offsets, base is not None
        self._snapshot = None

    @property
    def method(self) -> str:
        return self.operator.method

    @property
    def base(self) -> BaseSurface | None:
        return self._base

    @property
    def base_offsets(self) -> np.ndarray | None:
        """(R*R,) float64 offsets along the normal (None without a base surface)."""
        return self._offsets

    @property
    def base_enabled(self) -> bool:
        return self._base_enabled

    @base_enabled.setter
    def base_enabled(self, value: bool) -> None:
        value = bool(value)
        if value and self._base is None:
            raise ParameterError("base_enabled: no base surface was given to this DisplaySurface")
        if value != self._base_enabled:
            self._base_enabled, self._snapshot = value, None

    def snapshot(self) -> DisplaySurface:
        """This surface as it stands now: a shallow copy sharing the operator, faces and the
        read-only offsets, which a later :meth:`set_base` or base toggle of this one does not
        change (a frame's vertices can be evaluated later, on demand, as they were). Kept
        until the next such change, so every frame between two changes shares one."""
        snap = self._snapshot
        if snap is None:
            snap = self._snapshot = copy.copy(self)
            snap._snapshot = snap
        return snap

    def evaluate(self, lattice) -> np.ndarray:
        """Display vertices for one lattice.

        lattice : (m, n, 3) float64 -> (R*R, 3) float64. With the base surface
        off this is exactly ``operator.apply(lattice)``.
        """
        if not self._base_enabled:
            return self.operator.apply(lattice)
        if self.compiled:
            smooth, su, sv = self.operator.apply_with_partials(lattice)
            r = self.resolution
            return displaced_vertices(smooth, su, sv, self._offsets, r, r, FOLD_ITERATIONS)
        smooth = self.operator.apply(lattice)
        normals = self.operator.normals(lattice)
        return smooth + self.fold_free_offsets(smooth, normals)[:, None] * normals

    def vertex(self, lattice, k: int) -> np.ndarray:
        """Display vertex ``k`` of :meth:`evaluate`, (3,) float64, without the rest of the grid.

        ``k = a R + b``. Base off: ``S_k = sum_ij Lu[a, i] Lv[b, j] X_ij``. Base on: the
        displaced surface (normals, relief, fold check) of the grid patch within
        ``VERTEX_RINGS`` rows and columns of ``(a, b)`` only, of which vertex k is exactly
        the whole grid's (see VERTEX_RINGS; a test compares on a folded pull): 17 x 17 of
        64 x 64 vertices. For one marker on the surface (the drag's grab sphere) every frame.
        """
        r = self.resolution
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 0 <= k < r * r:
            raise ParameterError(f"vertex: got {k!r}, expected an index in [0, {r * r - 1}]")
        op = self.operator
        op._flat(lattice)  # the shape check
        X = np.asarray(lattice, dtype=np.float64)
        a, b = divmod(int(k), r)
        if not self._base_enabled:
            return np.einsum("i,ijc,j->c", op.Lu[a], X, op.Lv[b])
        a0, a1 = max(0, a - VERTEX_RINGS), min(r, a + VERTEX_RINGS + 1)
        b0, b1 = max(0, b - VERTEX_RINGS), min(r, b + VERTEX_RINGS + 1)
        pu, pv = a1 - a0, b1 - b0
        V, Vd = _inner(op.Lv[b0:b1], X), _inner(op.dLv[b0:b1], X)
        smooth = (op.Lu[a0:a1] @ V).reshape(-1, 3)
        su, sv = (op.dLu[a0:a1] @ V).reshape(-1, 3), (op.Lu[a0:a1] @ Vd).reshape(-1, 3)
        offsets = self._offsets.reshape(r, r)[a0:a1, b0:b1].ravel()
        if self.compiled:
            patch = displaced_vertices(smooth, su, sv, offsets, pu, pv, FOLD_ITERATIONS)
        else:
            normals = unit_cross(su, sv)
            patch = smooth + _fold_free(smooth, normals, offsets, pu, pv)[:, None] * normals
        return patch[(a - a0) * pv + (b - b0)].copy()

    def normals(self, lattice, vertices=None) -> np.ndarray:
        """Unit vertex normals, (R*R, 3) float64.

        Base off: analytic ``normalize(W_u X x W_v X)``. Base on: normals of
        the displaced mesh itself (central differences of its grid vertices,
        :func:`tissue.geometry.mesh.grid_vertex_normals`; ``vertices`` reused
        when given).
        """
        if not self._base_enabled:
            return self.operator.normals(lattice)
        if vertices is None:
            vertices = self.evaluate(lattice)
        return grid_vertex_normals(vertices, self.resolution, self.resolution)

    def evaluate_with_normals(self, lattice) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices, normals)`` for one lattice, each (R*R, 3) float64 (one pass)."""
        smooth = self.operator.apply(lattice)
        n_smooth = self.operator.normals(lattice)
        if not self._base_enabled:
            return smooth, n_smooth
        vertices = smooth + self.fold_free_offsets(smooth, n_smooth)[:, None] * n_smooth
        return vertices, grid_vertex_normals(vertices, self.resolution, self.resolution)

    def fold_free_offsets(self, smooth: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """The base offsets ``b`` (R*R,) float64, reduced where the relief would fold the
        displayed surface over itself (a capped pull folded the sheet).

        ``V = S + b N`` is a surface only while the relief stays on its side of the
        centres of curvature: where the sheet bends tighter than the relief is high
        (``b k <= -1``, ``k`` the normal curvature, 1/length; a pull bends the 1 mm
        lattice to radii of 0.35 mm under a 0.49 mm ridge) the displaced triangles turn
        over. A solid layer cannot do that; it is squeezed. So every triangle of ``V``
        must face the way the same triangle of ``S`` faces (positive dot product of the
        two face normals); the offsets at the corners of a triangle that does not are
        halved, up to ``FOLD_ITERATIONS`` times (then set to 0 there: ``V = S`` cannot
        fold against ``S``). Anywhere the relief does not fold (at rest, the whole heart
        patch) ``b`` is returned exactly.

        smooth, normals: (R*R, 3) float64, ``S`` and its unit normals ``N``.
        """
        r = self.resolution
        return _fold_free(smooth, normals, self._offsets, r, r, self.faces)


def _fold_free(smooth: np.ndarray, normals: np.ndarray, b: np.ndarray, ru: int, rv: int,
               faces: np.ndarray | None = None) -> np.ndarray:
    """:meth:`DisplaySurface.fold_free_offsets` on a ru x rv grid (vertex ``a * rv + c``;
    smooth, normals (ru*rv, 3), b (ru*rv,) float64; ``faces``: its grid_faces, made when None)."""
    f = grid_faces(ru, rv) if faces is None else faces
    ref = grid_face_normals(smooth, ru, rv)
    out = b
    for it in range(FOLD_ITERATIONS + 1):
        folded = np.einsum("ij,ij->i", grid_face_normals(smooth + out[:, None] * normals, ru, rv),
                           ref) <= 0.0
        if not folded.any():
            return out
        if out is b:
            out = b.copy()
        corners = np.unique(f[folded])
        out[corners] *= 0.5 if it < FOLD_ITERATIONS - 1 else 0.0
    return out
