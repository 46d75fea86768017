"""Camera poses that frame a tissue surface (front / top / side), as viser URL parameters.

Pure geometry (NumPy): vertices (V, 3) float64 in data units, faces (F, 3) int, uv (V, 2);
a :class:`CameraPose` holds (3,) float64 world points. The viewer
(:meth:`tissue_app.viewer.TissueViewer.camera_pose`) and the screenshots use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

View = Literal["front", "top", "side"]

#: Tilt of the "top" / "side" views away from the surface normal, degrees.
OBLIQUE_VIEW_DEG = 50.0


@dataclass(frozen=True)
class CameraPose:
    """A camera placement: ``position`` and ``look_at`` (3,) world points, ``up`` (3,) unit."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray

    def url_params(self) -> dict[str, str]:
        """viser URL parameters (``initialCameraPosition`` ...) for this pose."""

        def fmt(v: np.ndarray) -> str:
            return ",".join(f"{float(x):.6g}" for x in v)

        return {
            "initialCameraPosition": fmt(self.position),
            "initialCameraLookAt": fmt(self.look_at),
            "initialCameraUp": fmt(self.up),
        }


def surface_frame(
    vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Centroid, unit normal, two in-plane unit axes and bounding radius of a surface.

    vertices (V, 3) float, faces (F, 3) int, uv (V, 2) optional. The normal
    is the area-weighted mean face normal ``n = sum_f (b - a) x (c - a)``,
    normalised (the side the faces' winding points to). ``b_axis`` is the
    in-plane direction in which the texture's v grows (``sum_i (v_i - mean v)
    d_i`` projected on the plane, so the texture shows upright), or without
    usable uv the principal in-plane direction (PCA); ``a_axis = b_axis x n``
    so (a, b, n) is right-handed. Radius: max vertex distance from the
    centroid (vertex units). Returns (centroid, n, a_axis, b_axis) each (3,)
    float64, and radius float.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    centroid = v.mean(axis=0)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = cross.sum(axis=0)
    norm = np.linalg.norm(n)
    n = n / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
    d = v - centroid
    d_plane = d - np.outer(d @ n, n)
    b_axis = np.zeros(3)
    if uv is not None and len(uv) == len(v):
        vv = np.asarray(uv, dtype=np.float64)[:, 1]
        b_axis = (vv - vv.mean()) @ d_plane
    if np.linalg.norm(b_axis) < 1e-12 * max(1.0, float(np.abs(d).max(initial=0.0))):
        _, _, vt = np.linalg.svd(d_plane, full_matrices=False)
        b_axis = vt[1] if len(vt) > 1 else vt[0]
    b_axis = b_axis - (b_axis @ n) * n
    if np.linalg.norm(b_axis) < 1e-12:
        helper = np.array([0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        b_axis = helper - (helper @ n) * n
    b_axis = b_axis / np.linalg.norm(b_axis)
    a_axis = np.cross(b_axis, n)
    radius = float(np.linalg.norm(d, axis=1).max()) if len(v) else 1.0
    return centroid, n, a_axis, b_axis, max(radius, 1e-9)


def camera_for_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    view: View = "front",
    *,
    uv: np.ndarray | None = None,
    fov_deg: float = 50.0,
    margin: float = 0.8,
    flip_normal: bool = False,
) -> CameraPose:
    """A camera that frames the surface, looking at its centroid from its normal side.

    vertices (V, 3), faces (F, 3), uv (V, 2) optional (see
    :func:`surface_frame`; with uv the texture's v axis points up). ``view``:
    ``"front"`` along the normal; ``"top"`` tilted ``OBLIQUE_VIEW_DEG`` from
    the normal towards the surface's in-plane ``b`` axis (looking down over
    its upper edge); ``"side"`` tilted the same towards the in-plane ``a``
    axis. Distance ``d = margin * radius / sin(fov / 2)`` so the bounding
    sphere fits in the vertical field of view ``fov_deg``.
    """
    centroid, n, a_axis, b_axis, radius = surface_frame(vertices, faces, uv)
    if flip_normal:
        n, b_axis = -n, -b_axis
    tilt = math.radians(OBLIQUE_VIEW_DEG)
    if view == "front":
        direction, up = n, b_axis
    elif view == "top":
        direction = math.cos(tilt) * n + math.sin(tilt) * b_axis
        up = -math.sin(tilt) * n + math.cos(tilt) * b_axis
    elif view == "side":
        direction = math.cos(tilt) * n + math.sin(tilt) * a_axis
        up = b_axis
    else:
        raise ValueError(f"view must be 'front', 'top' or 'side', got {view!r}")
    dist = margin * radius / math.sin(math.radians(fov_deg) / 2.0)
    return CameraPose(
        position=centroid + dist * direction, look_at=centroid, up=up / np.linalg.norm(up)
    )
