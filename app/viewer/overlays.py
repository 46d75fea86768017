"""What the viewer draws over the tissue: point sets, line families, and a drag's two spheres
and force arrow. Scene nodes named under the tissue frame (``/tissue/...``), so "follow" moves
them with the surface; sized from the surface's bounding radius, measured once per topology.
:class:`tissue_app.viewer.mesh.TissueViewer` makes one (``viewer.overlays``) and shares its lock.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable

import numpy as np
import viser

from tissue_app.viewer.camera import surface_frame
from tissue_app.viewer.pinned import put_position, put_prop

POINTS_NAME = "/tissue/data_points"
LINES_PREFIX = "/tissue/lines"
ARROW_NAME = "/tissue/drag_arrow"
GRAB_NAME = "/tissue/drag_grab"
TARGET_NAME = "/tissue/drag_target"


class Overlays:
    """The overlays of one viewer on ``server`` (a viser server or a tab's target).

    ``lock``: the viewer's (re-entrant) lock, held around every handle change;
    ``vertices()`` (called with it held): the drawn frame's vertices (V, 3) float32;
    ``faces()``: its triangles (F, 3); ``vertex(k)`` (with it held): one of those vertices,
    (3,) float64, without the rest where the viewer can (default: from ``vertices()``)."""

    def __init__(self, server, lock: threading.RLock, vertices: Callable[[], np.ndarray],
                 faces: Callable[[], np.ndarray],
                 vertex: Callable[[int], np.ndarray] | None = None) -> None:
        self.server = server
        self._lock = lock
        self._vertices = vertices
        self._faces = faces
        self._vertex = vertex or (lambda k: self._vertices()[k].astype(np.float64))
        self._line_handles: dict[str, viser.LineSegmentsHandle] = {}
        self._points_handles: dict[str, viser.PointCloudHandle] = {}
        self._arrow_handle: viser.ArrowsHandle | None = None
        self._arrow_look: tuple[float, tuple] | None = None  # (shaft radius, colour) it has
        self._marker_at: dict[str, tuple[float, float, float]] = {}  # sphere -> position sent
        self._marker_handles: dict[str, viser.IcosphereHandle] = {}
        self._radius: float | None = None  # bounding radius for marker sizes (_marker_scale)
        self._grab_vertex: int | None = None  # the drawn vertex the grab sphere sits on

    def new_topology(self) -> None:
        """The surface was replaced: sizes and the grabbed vertex are measured again."""
        with self._lock:
            self._radius = None
            self._grab_vertex = None

    def close(self) -> None:
        """Remove every overlay node."""
        with self._lock:
            for handle in [self._arrow_handle, *self._points_handles.values(),
                           *self._line_handles.values(), *self._marker_handles.values()]:
                if handle is not None:
                    with contextlib.suppress(Exception):  # already removed
                        handle.remove()
            self._line_handles.clear()
            self._points_handles.clear()
            self._marker_handles.clear()
            self._marker_at.clear()
            self._arrow_handle, self._arrow_look = None, None

    def show_points(
        self,
        points: np.ndarray,
        *,
        color: tuple[int, int, int] = (40, 90, 255),
        size: float | None = None,
        key: str = "data",
    ) -> None:
        """Show (or move) a point set: points (N, 3) float, size in scene units.

        key: which set (``"data"``: the data points, ``"measured"``: a measurement's
        points); one scene node per key. Default size: 1.5 % of the surface's
        bounding radius.
        """
        p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        if not np.isfinite(p).all():
            return
        with self._lock:
            if size is None:
                size = 0.03 * self._marker_scale()
            h = self._points_handles.get(key)
            if h is not None and h.points.shape == p.shape and h.point_size == size:
                h.points = p
                h.visible = True
                return
            if h is not None:
                h.remove()
            name = POINTS_NAME if key == "data" else f"{POINTS_NAME}_{key}"
            self._points_handles[key] = self.server.scene.add_point_cloud(
                name, p, colors=color, point_size=float(size),
                point_shape="circle", precision="float32",
            )

    def hide_points(self, key: str = "data") -> None:
        """Hide a point set (kept for a cheap re-show)."""
        h = self._points_handles.get(key)
        if h is not None:
            h.visible = False

    def show_lines(
        self,
        family: str,
        points: np.ndarray,
        pairs: np.ndarray | None = None,
        *,
        color: tuple[int, int, int] = (30, 30, 30),
        thickness: float = 1.5,
    ) -> None:
        """Show (or move) one line family, e.g. the lattice or a spring family.

        Either ``points`` (S, 2, 3) segment end points, or ``points`` (N, 3)
        with ``pairs`` (S, 2) int indices (the spring index arrays).
        ``thickness`` in screen pixels. One scene node per family:
        ``/tissue/lines/<family>``.
        """
        p = np.asarray(points, dtype=np.float32)
        if pairs is not None:
            idx = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
            segs = p.reshape(-1, 3)[idx]
        else:
            segs = p.reshape(-1, 2, 3)
        if not np.isfinite(segs).all():
            return
        name = f"{LINES_PREFIX}/{family}"
        with self._lock:
            h = self._line_handles.get(family)
            if h is not None and h.points.shape == segs.shape:
                h.points = segs
                h.visible = True
                return
            if h is not None:
                h.remove()
            if len(segs) == 0:
                self._line_handles.pop(family, None)
                return
            self._line_handles[family] = self.server.scene.add_line_segments(
                name, segs, colors=color, thickness=float(thickness), thickness_units="screen"
            )

    def hide_lines(self, family: str | None = None) -> None:
        """Hide one line family, or all of them with ``family=None``."""
        with self._lock:
            handles = (
                list(self._line_handles.values())
                if family is None
                else [h for f, h in self._line_handles.items() if f == family]
            )
        for h in handles:
            h.visible = False

    def show_force_arrow(
        self,
        start: np.ndarray,
        end: np.ndarray,
        *,
        color: tuple[int, int, int] = (255, 200, 0),
        radius: float | None = None,
    ) -> None:
        """Show the drag force as an arrow from ``start`` (3,) to ``end`` (3,) (scene units).

        ``radius``: shaft radius, default 0.8 % of the surface's bounding
        radius; head radius 2.5x, head length 6x the shaft radius (shortened
        for short arrows).
        """
        pts = np.stack([np.asarray(start, np.float32), np.asarray(end, np.float32)])[None]
        if not np.isfinite(pts).all():
            return
        length = float(np.linalg.norm(pts[0, 1] - pts[0, 0]))
        with self._lock:
            if radius is None:
                radius = 0.008 * self._marker_scale()
            head_len = float(min(6.0 * radius, 0.5 * length) if length > 0 else 6.0 * radius)
            h = self._arrow_handle
            look = (float(radius), tuple(color))
            if h is not None and self._arrow_look == look:
                # In place: a drag updates the arrow every frame.
                put_prop(h, "points", pts)
                if h.head_length != head_len:
                    put_prop(h, "head_length", head_len)
                if not h.visible:
                    h.visible = True
                return
            if h is not None:
                h.remove()
            self._arrow_handle = self.server.scene.add_arrows(
                ARROW_NAME, pts, colors=color, shaft_radius=float(radius),
                head_radius=float(2.5 * radius), head_length=head_len,
            )
            self._arrow_look = look

    def _marker_scale(self) -> float:
        """The surface's bounding radius (scene units) that sizes points, arrows and drag
        spheres: measured once per topology (a full :func:`surface_frame` costs ~0.5 ms at
        64 x 64, twice a frame while a drag is shown), so markers keep their size while the
        tissue beats. Call with ``self._lock`` held."""
        if self._radius is None:
            self._radius = float(surface_frame(self._vertices(), self._faces())[4])
        return self._radius

    def show_drag(self, grab: np.ndarray, target: np.ndarray) -> None:
        """Show a drag: a sphere on the grabbed point, one on the ``target`` (3,) it is
        pulled towards, and the pull arrow between them (tissue coordinates).

        ``grab`` (3,) is the grabbed material point (:class:`tissue.records.DragInfo`
        ``anchor``); the sphere is drawn on the displayed surface instead, at the mesh
        vertex nearest to it when the drag started (kept for the whole drag, so it moves
        with the drawn tissue): with the base surface on the drawn vertices lie up to the
        relief's height off the smooth surface the lattice spans, and a sphere on the
        lattice point sat under the relief, hidden. Sphere radii 3 % (grab, cyan: it
        sits on the red tissue) and 2 % (target, yellow) of the surface's bounding
        radius; moved in place while the drag lasts."""
        pts = {GRAB_NAME: np.asarray(grab, np.float64), TARGET_NAME: np.asarray(target, np.float64)}
        if not all(np.isfinite(p).all() for p in pts.values()):
            return
        with self._lock:
            if self._grab_vertex is None:
                d2 = ((self._vertices() - pts[GRAB_NAME]) ** 2).sum(axis=1)
                self._grab_vertex = int(np.argmin(d2))
            pts[GRAB_NAME] = self._vertex(self._grab_vertex)  # one vertex, not all, a frame
        self.show_force_arrow(pts[GRAB_NAME], pts[TARGET_NAME])
        with self._lock:
            size = self._marker_scale()
            for name, (frac, color) in ((GRAB_NAME, (0.03, (0, 200, 255))),
                                        (TARGET_NAME, (0.02, (255, 200, 0)))):
                h = self._marker_handles.get(name)
                if h is None:
                    h = self._marker_handles[name] = self.server.scene.add_icosphere(
                        name, radius=float(frac * size), color=color, subdivisions=2,
                        cast_shadow=False, receive_shadow=False)
                at = tuple(pts[name].tolist())
                if self._marker_at.get(name) != at:
                    put_position(h, at)
                    self._marker_at[name] = at
                if not h.visible:  # a setter call costs ~15 us even when nothing changes
                    h.visible = True

    def hide_drag(self) -> None:
        """Hide the drag's spheres and arrow (kept for the next drag)."""
        self.hide_force_arrow()
        with self._lock:
            self._grab_vertex = None
            for h in self._marker_handles.values():
                h.visible = False

    def hide_force_arrow(self) -> None:
        """Hide the drag-force arrow (kept for the next drag)."""
        with self._lock:
            if self._arrow_handle is not None:
                self._arrow_handle.visible = False
