"""Camera poses that frame a tissue surface (front / top / side), as viser URL parameters.

Pure geometry (NumPy): vertices (V, 3) float64 in data units, faces (F, 3) int, uv (V, 2);
a :class:`CameraPose` holds (3,) float64 world points. The viewer
(:meth:`tissue_app.viewer.mesh.TissueViewer.camera_pose`) and the screenshots use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

View = Literal["front", "top", "side"]

#: Tilt of the "top" / "side" views away from the surface normal, degrees.
OBLIQUE_VIEW_DEG = 50.0

#: viser 1.1.1's control panel (measured in headless Chromium at 1280 x 800): 320 px wide,
#: floating 15 px from the right edge of the canvas, so the right 335 px are covered.
PANEL_PX = 335.0
#: The page size the server's initial camera is framed for (the screenshots' default).
DEFAULT_PAGE = (1280, 800)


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
    extent: np.ndarray | None = None,
    page: tuple[int, int] | None = None,
    panel_px: float = 0.0,
) -> CameraPose:
    """A camera that frames the surface, looking at its centroid from its normal side.

    vertices (V, 3), faces (F, 3), uv (V, 2) optional (see
    :func:`surface_frame`; with uv the texture's v axis points up). ``view``:
    ``"front"`` along the normal; ``"top"`` tilted ``OBLIQUE_VIEW_DEG`` from
    the normal towards the surface's in-plane ``b`` axis (looking down over
    its upper edge); ``"side"`` tilted the same towards the in-plane ``a``
    axis. Distance ``d = margin * radius / sin(fov / 2)`` so the bounding
    sphere fits in the vertical field of view ``fov_deg``.

    With ``extent`` (K, 3) points (e.g. the surface over the whole playback cycle) and
    ``page = (width, height)`` pixels, the camera is instead framed on those points:
    the smallest distance at which every point projects inside ``margin`` of the free
    part of the canvas, the left ``width - panel_px`` pixels (the GUI panel covers the
    right ``panel_px``), with the look-at moved along the camera's right so the points
    are centred in that free part (:func:`fit_points`).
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
    up = up / np.linalg.norm(up)
    if extent is not None and page is not None:
        return fit_points(np.asarray(extent, dtype=np.float64).reshape(-1, 3), direction, up,
                          fov_deg=fov_deg, page=page, panel_px=panel_px, margin=margin)
    dist = margin * radius / math.sin(math.radians(fov_deg) / 2.0)
    return CameraPose(position=centroid + dist * direction, look_at=centroid, up=up)


def project_ndc(pose: CameraPose, points: np.ndarray, fov_deg: float,
                aspect: float) -> np.ndarray:
    """Normalised device coordinates (K, 2) of points (K, 3) for a perspective camera
    (vertical field of view ``fov_deg``, ``aspect`` = width / height); -1..1 on screen
    (x to the right, y up). Points behind the camera get +-inf."""
    fwd = pose.look_at - pose.position
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, pose.up)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    d = np.asarray(points, dtype=np.float64).reshape(-1, 3) - pose.position
    z = d @ fwd
    ty = math.tan(math.radians(fov_deg) / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (d @ right) / (z * ty * aspect)
        y = (d @ up) / (z * ty)
    bad = z <= 0
    x[bad], y[bad] = np.inf, np.inf
    return np.stack([x, y], axis=1)


#: passes of fit_points' centring (each moves the look-at by the projected box's offset)
CENTRE_PASSES = 4


def fit_points(points: np.ndarray, direction: np.ndarray, up: np.ndarray, *,
               fov_deg: float, page: tuple[int, int], panel_px: float = 0.0,
               margin: float = 0.8) -> CameraPose:
    """A camera looking along ``-direction`` (3,) unit with ``up`` (3,) unit that frames
    points (K, 3) in the part of a ``page = (width, height)`` px canvas left of a panel
    ``panel_px`` wide: in NDC the free part is ``x in [-1, 1 - 2 phi]``, ``phi =
    panel_px / width``; every point ends within ``margin`` of its half-extents around its
    centre. The look-at starts at the points' box centre moved along the camera's right by
    ``phi d tan(hfov / 2)`` (so that centre projects to the free part's centre); the
    distance ``d`` is the smallest that fits (in closed form, perspective exact: one pass
    over the points, where a bisection took ~45 projections of them). Seen
    obliquely, the box centre does not project to the middle of the points' projection
    (the near side looks larger), so the look-at is then moved by the projected box's
    offset and the distance fitted again (:data:`CENTRE_PASSES` passes at most)."""
    direction = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    w, h = float(page[0]), float(page[1])
    aspect = w / h
    phi = min(max(float(panel_px) / w, 0.0), 0.45)
    right = np.cross(-direction, up)
    right /= np.linalg.norm(right)
    screen_up = np.cross(right, -direction)
    screen_up /= np.linalg.norm(screen_up)
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    span = float(np.linalg.norm(np.ptp(points, axis=0))) or 1.0
    ty = math.tan(math.radians(fov_deg) / 2.0)
    tx = ty * aspect

    def pose_at(c: np.ndarray, d: float) -> CameraPose:
        look = c + phi * d * tx * right
        return CameraPose(position=look + d * direction, look_at=look, up=up)

    def distance(c: np.ndarray) -> float:
        # Closed form of the smallest fitting distance: with q = (p - c).direction,
        # r = (p - c).right, u = (p - c).screen_up, a point at distance d has depth d - q
        # and ndc (r - phi d tx) / ((d - q) tx), (u) / ((d - q) ty): inside the free part
        # iff d - q >= |r - phi q tx| / (margin (1 - phi) tx) and d - q >= |u| / (margin ty).
        rel = points - c
        q, r, u = rel @ direction, rel @ right, rel @ screen_up
        need = q + np.maximum(np.abs(r - phi * q * tx) / (margin * (1.0 - phi) * tx),
                              np.abs(u) / (margin * ty))
        d = float(need.max(initial=0.0))
        # the depth must stay > 0 (a point on the camera plane does not project), and
        # never nearer than a twentieth of the points' span
        return max(d + 1e-12 * span, 0.05 * span)

    d = distance(centre)
    for _ in range(CENTRE_PASSES):
        ndc = project_ndc(pose_at(centre, d), points, fov_deg, aspect)
        if not np.isfinite(ndc).all():
            break
        ox = 0.5 * (ndc[:, 0].min() + ndc[:, 0].max()) + phi  # from the free part's centre
        oy = 0.5 * (ndc[:, 1].min() + ndc[:, 1].max())
        if max(abs(ox), abs(oy)) < 1e-3:
            break
        centre = centre + ox * d * tx * right + oy * d * ty * screen_up
        d = distance(centre)
    return pose_at(centre, d)


class Follower:
    """"Follow the tissue": a low-passed shift of the tissue's centroid since framing.

    ``shift`` (3,) float64 (data units) follows ``centroid - reference`` through a
    first-order low-pass with time constant ``tau`` seconds,
    ``s += (1 - exp(-dt / tau)) (c - c_ref - s)``: with ``tau = 0.5`` s the slow
    respiratory slide (0.25 Hz, ~3.4 mm) is followed (gain 0.79) while the heartbeat
    (1.2 Hz) is damped to a quarter, so the view does not shake with every beat. The
    viewer shows the tissue moved by ``-shift`` (the same picture as a camera moved by
    ``+shift``, without racing the browser's own camera updates). Off: the shift stays
    where it is.
    """

    def __init__(self, tau: float = 0.5) -> None:
        self.tau = float(tau)
        self.enabled = True
        self.shift = np.zeros(3)
        self._ref: np.ndarray | None = None
        self._t: float | None = None

    @property
    def reference(self) -> np.ndarray | None:
        """The centroid (3,) the tissue is held at (None before framing)."""
        return None if self._ref is None else self._ref.copy()

    def reset(self, reference: np.ndarray, centroid: np.ndarray) -> None:
        """Frame again: hold the tissue at ``reference`` (3,) (e.g. its mean position over
        the playback cycle, the middle of the framed box), starting from the current
        ``centroid`` (3,) (shift = centroid - reference, so nothing jumps)."""
        self._ref = np.asarray(reference, dtype=np.float64).reshape(3).copy()
        self.shift = np.asarray(centroid, dtype=np.float64).reshape(3) - self._ref
        self._t = None

    def hold(self, now: float) -> None:
        """Keep the shift where it is up to wall time ``now`` (s): the view holds still (a
        drag is held: the grabbed point's target must stay under the pointer)."""
        self._t = now

    def snap(self, centroid: np.ndarray) -> None:
        """Jump to the followed position of ``centroid`` (3,) at once (follow turned on)."""
        if self._ref is not None:
            self.shift = np.asarray(centroid, dtype=np.float64).reshape(3) - self._ref
        self._t = None

    def step(self, centroid: np.ndarray, now: float) -> bool:
        """Advance to wall time ``now`` (s) with the current centroid (3,); True when the
        shift changed."""
        if not self.enabled or self._ref is None:
            self._t = now
            return False
        dt = 0.0 if self._t is None else max(0.0, now - self._t)
        self._t = now
        if dt == 0.0:
            return False
        alpha = 1.0 - math.exp(-dt / self.tau)
        self.shift = self.shift + alpha * (np.asarray(centroid, float) - self._ref - self.shift)
        return True
