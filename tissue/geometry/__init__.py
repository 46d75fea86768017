"""Geometry half of the method (SPEC section 1).

* :mod:`~tissue.geometry.bernstein` - Bernstein basis, derivatives, collocation matrix
* :mod:`~tissue.geometry.bezier` - tensor-product Bezier surfaces and the naive method
* :mod:`~tissue.geometry.operators` - re-parameterization operators ``S = W D``
  (single patch or piecewise C1), cached; the conditioning measurement
* :mod:`~tissue.geometry.mesh` - grid triangles, UVs, vertex normals
* :mod:`~tissue.geometry.base_surface` - base-surface detail field (SPEC 1.5)
* :mod:`~tissue.geometry.surface` - :class:`DisplaySurface` (lattice -> display mesh)
"""

from tissue.geometry.base_surface import BaseSurface, generated_prior
from tissue.geometry.bernstein import (
    bernstein_derivative_matrix,
    bernstein_matrix,
    collocation_matrix,
    uniform_nodes,
)
from tissue.geometry.bezier import evaluate, naive_surface, normals, partials
from tissue.geometry.mesh import grid_faces, grid_uv, vertex_normals
from tissue.geometry.operators import (
    MAX_SINGLE_PATCH_DEGREE,
    SurfaceOperator,
    surface_operator,
)
from tissue.geometry.surface import DisplaySurface

__all__ = [
    "MAX_SINGLE_PATCH_DEGREE",
    "BaseSurface",
    "DisplaySurface",
    "SurfaceOperator",
    "bernstein_derivative_matrix",
    "bernstein_matrix",
    "collocation_matrix",
    "evaluate",
    "generated_prior",
    "grid_faces",
    "grid_uv",
    "naive_surface",
    "normals",
    "partials",
    "surface_operator",
    "uniform_nodes",
    "vertex_normals",
]
