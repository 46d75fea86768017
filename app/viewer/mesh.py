"""The viser viewer: a textured, smooth-shaded tissue mesh streamed every frame.

How the texture gets onto a streamed mesh (viser 1.1.1, pinned exactly):

viser's ``scene.add_mesh_simple`` handle takes new ``.vertices`` every frame
and the browser updates its GL buffers in place, but that mesh has one colour,
no UVs and no texture; textured GLBs are re-sent whole on every change and
flicker. So:

1. The texture image is sent ONCE inside a tiny hidden "carrier" GLB (a
   textured quad, ``scene.add_glb(..., visible=False)``,
   :func:`~tissue_app.viewer.texture_carrier.texture_carrier_glb`); the browser's
   GLTFLoader decodes it into a THREE.Texture (sRGB, ``flipY = false``).
2. The streamed surface is an ``add_mesh_simple`` mesh (white, smooth,
   double-sided); ``update()`` assigns its ``.vertices``.
3. A small JavaScript keeper (``static/viewer_texture.js``) is run in each client's page
   (:func:`~tissue_app.viewer.pinned.run_javascript`, viser's private API) with the UVs
   (base64 float32). It finds both nodes through ``window.__viserMutable
   .nodeRefFromName`` (the client's e2e-test hook), sets ``geometry.uv`` and
   ``material.map`` on the simple mesh, and re-attaches from the mesh's
   ``onBeforeRender`` whenever viser re-creates geometry or material.

4. With a display program (:meth:`TissueViewer.set_program`, from the simulation's
   display surface), a frame is the m x n lattice, not the mesh: a hidden float32 point
   cloud whose rows ``static/viewer_surface.js`` evaluates in the browser into the mesh's
   buffer, the server's own products and fold check (:mod:`.surface_stream`; 3 KB a frame
   instead of 48 KB at 64 x 64). Without one (the demo grid) the vertices are streamed.

Late joiners: scene nodes replay from viser's buffer; the keeper JS is sent
per client from ``server.on_client_connect`` (never broadcast, so stale UVs
never pile up in the replay buffer). ``tests/browser`` fails if the texture is
not on the streamed mesh.

Units: whatever the data uses (the sample heart data is in millimetres).
Arrays: positions (V, 3) float64 in the library, cast to float32 here.

Threads: ``update()`` / ``set_topology()`` may be called from the simulation
thread; a lock serialises handle swaps. Drag callbacks run on viser's event
loop (``async``, so phases arrive in order) and must only post a command.

Around it: the server's set-up in :mod:`.viser_server`, the carrier and keeper in
:mod:`.texture_carrier`, viser's private API in :mod:`.pinned`, the overlays (points, lines,
the drag's markers) in :mod:`.overlays` (``viewer.overlays``), the tabs' drags in
:mod:`.drags` (``viewer.drags``), the camera framing and the follow's low-pass in
:mod:`.camera`, the demo in :mod:`tissue_tools.viewer_demo`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np
import viser

from tissue.errors import TissueError
from tissue_app.viewer import MESH_NAME, ROOT_NAME
from tissue_app.viewer.camera import (
    DEFAULT_PAGE,
    PANEL_PX,
    CameraPose,
    Follower,
    View,
    camera_for_surface,
)
from tissue_app.viewer.drags import DragCallback, PointerDrags
from tissue_app.viewer.mesh_input import as_faces, as_uv, as_vertices
from tissue_app.viewer.overlays import Overlays
from tissue_app.viewer.page_beat import PageBeat
from tissue_app.viewer.pinned import put_position, put_prop, run_javascript
from tissue_app.viewer.surface_stream import lattice_name, lattice_rows, program_source
from tissue_app.viewer.texture_carrier import keeper_source, texture_carrier_glb

log = logging.getLogger(__name__)


#: The follow shift is re-sent when it moved more than this (data units: 0.1 um).
FOLLOW_SEND_TOL = 1e-4


# --------------------------------------------------------------------------- viewer


class TissueViewer:
    """A textured, smooth-shaded surface mesh whose vertices stream every frame.

    Args:
        server: a running ``viser.ViserServer`` (see :func:`create_server`).
        faces: (F, 3) int triangle indices into the vertices (consistent winding).
        uv: (V, 2) float texture coordinates in [0, 1], OpenGL / trimesh
            convention (v = 0 is the bottom row of the texture image).
        texture: (H, W, 3) uint8 RGB image, or the carrier GLB bytes of one
            (:func:`texture_carrier_glb`: encoding takes ~1 s at 1024 x 1024, so a
            server with a viewer per tab encodes once).
        vertices: (V, 3) float initial positions (data units, e.g. mm).
        name: scene-node name of the streamed mesh.
        on_drag: optional ``on_drag(client_id, phase, hit_point, pointer_point)``
            (see :meth:`set_drag_callback`).
        attach_texture: False shows the plain white mesh (no keeper JS sent);
            used by the browser tests' negative control.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        faces: np.ndarray,
        uv: np.ndarray,
        texture: np.ndarray | bytes,
        vertices: np.ndarray,
        *,
        name: str = MESH_NAME,
        on_drag: DragCallback | None = None,
        attach_texture: bool = True,
    ) -> None:
        self.server = server
        self.name = name
        self.carrier_name = f"{name}_texture"
        self.attach_texture = bool(attach_texture)
        self._lock = threading.RLock()
        self._topology_key = 0
        self._closed = False
        self.n_updates = 0
        self.n_rejected = 0
        self.last_update_ms = 0.0
        # The display program the browser evaluates (None: vertices are streamed instead)
        # and the hidden point cloud that carries the lattice for it.
        self._program: dict | None = None
        self._lattice_handle: viser.PointCloudHandle | None = None
        self._extent: np.ndarray | None = None  # (K, 3) points to keep in view
        self._view: tuple[View, float] = ("front", 50.0)  # the view framed last, its fov
        self._pages: dict[int, tuple[int, int]] = {}  # client -> canvas (w, h) it is framed for
        self.panel_px = PANEL_PX  # the GUI panel's width over the canvas (0: none, screenshots)
        self.follower = Follower()
        self.drags = PointerDrags(self._lock, lambda: self.follower.shift, on_drag)
        self._sent_shift = np.zeros(3)
        # The frame all tissue nodes hang under; "follow" moves it by -shift.
        self._root = server.scene.add_frame(ROOT_NAME, show_axes=False)

        verts = as_vertices(vertices)
        self._faces = as_faces(faces, len(verts))
        self._uv = as_uv(uv, len(verts))
        self._last_good = verts.copy()
        #: the last frame's vertices when only its lattice was sent: evaluated on first need
        self._pending: Callable[[], np.ndarray] | None = None
        self._pending_vertex: Callable[[int], np.ndarray] | None = None  # one of _pending's
        #: vertex centroid - lattice centroid, measured at the first frame of a program: the
        #: follower's centroid while the lattice streams is the lattice's plus this
        self._centroid_offset: np.ndarray | None = None
        self._centre: np.ndarray | None = None  # the last frame's centroid as "follow" saw it
        #: points, line families, the drag's spheres and arrow, drawn over the surface
        self.overlays = Overlays(server, self._lock, self._good, lambda: self._faces,
                                 vertex=self._vertex)
        glb = texture if isinstance(texture, bytes) else texture_carrier_glb(texture)
        self._carrier = server.scene.add_glb(
            self.carrier_name, glb, visible=False,
            cast_shadow=False, receive_shadow=False,
        )
        self._mesh = self._add_mesh(verts, self._faces)
        self._keeper_js = keeper_source(self.name, self.carrier_name, self._uv, 0)
        #: the beat the page plays while the tissue is at rest (:mod:`.page_beat`)
        self.beat = PageBeat(server, self.name, run_javascript, self.follow_state)

        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        for client in list(server.get_clients().values()):
            self._on_connect(client)

    # ---------------------------------------------------------------- mesh

    def _add_mesh(self, verts32: np.ndarray, faces: np.ndarray) -> viser.MeshHandle:
        handle = self.server.scene.add_mesh_simple(
            self.name,
            vertices=verts32,
            faces=faces,
            color=(255, 255, 255),
            # Transparent until the keeper JS attaches the texture (then opaque): the
            # first visible frame is the textured tissue, never a white ghost.
            opacity=0.0 if self.attach_texture else None,
            flat_shading=False,
            side="double",
            material="standard",
            cast_shadow=False,
            receive_shadow=False,
        )

        @handle.on_drag("left")
        async def _drag(event: viser.SceneNodeDragEvent) -> None:
            self.drags.forward(event.client_id, event.phase, event.start_position,
                               event.end_position)

        return handle

    @property
    def mesh_handle(self) -> viser.MeshHandle:
        """The current ``add_mesh_simple`` handle (replaced by :meth:`set_topology`)."""
        return self._mesh

    @property
    def vertices(self) -> np.ndarray:
        """The last frame sent to the browser, (V, 3) float32 (a copy)."""
        with self._lock:
            return self._good().copy()

    @property
    def faces(self) -> np.ndarray:
        """Current triangles, (F, 3) uint32 (a copy)."""
        return self._faces.copy()

    def update(self, vertices, lattice: np.ndarray | None = None, vertex=None,
               play: int = 0) -> bool:
        """Stream one frame: vertices (V, 3) float (float64 from the library), or a
        zero-argument callable that returns them.

        With ``lattice`` (m, n, 3) float64 and a program set (:meth:`set_program`), only the
        lattice goes to the browser, which evaluates the same vertices from it (3 KB a frame
        instead of 48 KB at 64 x 64); a callable is then called only when the server needs
        the vertices (the grab sphere, the camera, :attr:`vertices`), and "follow" follows
        the lattice's centroid (plus the vertex - lattice offset of the program's first
        frame); ``vertex(k)``, when given, is one of them, (3,) float64, for the grab sphere
        without evaluating the rest. Otherwise the vertices are sent, cast to float32. A
        frame with NaN / inf (before or after the cast), the wrong vertex count or a lattice
        with NaN / inf is refused: the last good frame stays on screen and False is returned
        (vertices evaluated later that turn out bad are dropped the same way). True when the
        frame was sent. Toggling the base surface is a new program (or vertex array) here.
        ``play``: the page's play this lattice hands the beat to (0: none; :mod:`.page_beat`).
        Cost: about 0.17 ms median at 64 x 64 with the vertices (0.25 ms at 128 x 128),
        measured on the shared 2-core dev machine.
        """
        t0 = time.perf_counter()
        with self._lock:
            if self._closed:
                self.n_rejected += 1
                return False
            if lattice is not None and self._program is not None:
                rows = lattice_rows(lattice, self._program["key"], play)
                if rows is None:
                    self.n_rejected += 1
                    return False
                self._stream_lattice(rows)
                self._pending = vertices if callable(vertices) else np.asarray(vertices)
                self._pending_vertex = vertex
                centre = self._lattice_centre(lattice)
            else:
                v32 = self._checked(vertices() if callable(vertices) else vertices)
                if v32 is None:
                    self.n_rejected += 1
                    return False
                self._mesh.vertices = v32
                self._last_good[...] = v32
                self._pending = None
                centre = v32.mean(axis=0, dtype=np.float64)
            self.n_updates += 1
            self._follow(centre, t0, send=True)
        self.last_update_ms = (time.perf_counter() - t0) * 1000.0
        return True

    def plays_beat(self) -> bool:
        """Whether the page may play the beat: a program, and :meth:`PageBeat.ready`."""
        return self._program is not None and self.beat.ready()

    def follow_along(self, lattice: np.ndarray) -> None:
        """A frame the page plays itself, lattice (m, n, 3): "follow" steps with it, unsent
        (the page follows on its own; a drag's points are taken with this shift)."""
        with self._lock:
            if not self._closed and self._centroid_offset is not None:
                self._follow(self._lattice_centre(lattice), time.perf_counter(), send=False)

    def _lattice_centre(self, lattice: np.ndarray) -> np.ndarray:
        """A lattice's (m, n, 3) vertex centroid (3,): + the program's first-frame offset."""
        centre = np.asarray(lattice, dtype=np.float64).reshape(-1, 3).mean(axis=0)
        if self._centroid_offset is None:
            self._centroid_offset = self._good().mean(axis=0, dtype=np.float64) - centre
        return centre + self._centroid_offset

    def _follow(self, centre: np.ndarray, now: float, send: bool) -> None:
        """"Follow" the centroid (3,) at ``now`` (s), held under a drag; sent when ``send``."""
        self._centre = centre
        if self.drags.held():
            self.follower.hold(now)
        elif self.follower.step(centre, now) and send:
            self._place_root()

    def sync_root(self) -> None:
        """The page stops playing the beat: the tissue frame to the server's follow shift."""
        with self._lock:
            self._place_root(force=True)

    def follow_state(self) -> dict | None:
        """What the page's own "follow" starts from: ``{tau (s), ref, shift, root}`` with
        ``ref`` the lattice centroid the tissue is held at (3 data units) and ``root`` the
        frame the shift moves, or None when off."""
        with self._lock:
            ref = self.follower.reference
            if not self.follower.enabled or ref is None or self._centroid_offset is None:
                return None
            return {"tau": self.follower.tau, "ref": (ref - self._centroid_offset).tolist(),
                    "shift": self.follower.shift.tolist(), "root": ROOT_NAME}

    def _checked(self, vertices) -> np.ndarray | None:
        """``vertices`` as (V, 3) float32 when finite and of the mesh's vertex count, else None."""
        v = np.asarray(vertices)
        if v.shape != self._last_good.shape:
            return None
        with np.errstate(over="ignore", invalid="ignore"):
            v32 = v.astype(np.float32, copy=False)
        return v32 if np.isfinite(v32).all() else None

    def _vertex(self, k: int) -> np.ndarray:
        """Vertex ``k`` (3,) float64 of the last good frame, alone when only its lattice was
        sent and the frame can evaluate one (else from :meth:`_good`). Call with the lock held."""
        one = self._pending_vertex if self._pending is not None else None
        if one is not None:
            try:
                p = np.asarray(one(k), dtype=np.float64)
                if p.shape == (3,) and np.isfinite(p).all():
                    return p
            except TissueError:
                pass  # the whole frame is evaluated, and refused, below
        return self._good()[k].astype(np.float64)

    def _good(self) -> np.ndarray:
        """The last good frame's vertices (V, 3) float32, evaluated now when only its lattice
        was sent (a frame whose vertices cannot be evaluated, or are bad, is counted in
        ``n_rejected`` and the frame before stays). Call with ``self._lock`` held."""
        pending, self._pending = self._pending, None
        if pending is not None:
            try:
                v32 = self._checked(pending() if callable(pending) else pending)
            except TissueError as exc:
                log.warning("a frame's vertices could not be evaluated: %s", exc)
                v32 = None
            if v32 is None:
                self.n_rejected += 1
            else:
                self._last_good[...] = v32
        return self._last_good

    def _stream_lattice(self, rows: np.ndarray) -> None:
        h = self._lattice_handle
        if h is not None and h.points.shape == rows.shape:
            put_prop(h, "points", rows)  # a fresh array a frame: no setter's cast and copies
            return
        if h is not None:
            h.remove()
        self._lattice_handle = self.server.scene.add_point_cloud(
            lattice_name(self.name), rows, colors=(0, 0, 0), point_size=0.0,
            precision="float32", visible=False)

    def set_program(self, config: dict) -> None:
        """Let the browser evaluate the display surface: ``config`` from
        :func:`tissue_app.viewer.surface_stream.program_config` (sent to every client now and
        to every client that connects later); later :meth:`update` calls with a lattice
        stream only the lattice. Without the keeper (``attach_texture=False``) nothing runs
        the program in the page, so the vertices stay streamed."""
        if not self.attach_texture:
            return
        with self._lock:
            self._program = config
            self._centroid_offset = None  # measured again at the program's first frame
            clients = list(self.server.get_clients().values())
        for client in clients:
            self._send_program(client)

    def set_topology(self, faces: np.ndarray, uv: np.ndarray, vertices: np.ndarray) -> None:
        """Replace the mesh (e.g. a new display resolution): faces (F, 3) int,
        uv (V, 2) float (OpenGL convention), vertices (V, 3) float.

        The mesh is re-created under the same name (drag callback kept) and
        every connected client gets the keeper JS with the new UVs; the
        texture itself is not re-sent.
        """
        verts = as_vertices(vertices)
        f = as_faces(faces, len(verts))
        u = as_uv(uv, len(verts))
        with self._lock:
            self._topology_key += 1
            self._faces, self._uv = f, u
            self._keeper_js = keeper_source(self.name, self.carrier_name, u, self._topology_key)
            clients = list(self.server.get_clients().values())
            # UVs first (the keeper holds UV sets per vertex count, so the old
            # mesh keeps its own until the new one arrives), then the mesh.
            for client in clients:
                self._send_keeper(client)
            self._mesh.remove()
            self._mesh = self._add_mesh(verts, f)
            self._last_good = verts.copy()
            self._pending, self._centroid_offset, self._centre = None, None, None
            self.overlays.new_topology()

    def set_texture(self, texture: np.ndarray) -> None:
        """Replace the texture image, (H, W, 3) uint8 (sent once to every client)."""
        glb = texture_carrier_glb(texture)
        with self._lock:
            self._carrier.remove()
            self._carrier = self.server.scene.add_glb(
                self.carrier_name, glb, visible=False, cast_shadow=False, receive_shadow=False
            )

    def set_visible(self, visible: bool) -> None:
        """Show / hide the tissue surface."""
        self._mesh.visible = bool(visible)

    def close(self) -> None:
        """Remove every scene node this viewer added (the server keeps running)."""
        with self._lock:
            self._closed = True
            for handle in [self._mesh, self._carrier, self._lattice_handle]:
                if handle is not None:
                    with contextlib.suppress(Exception):  # already removed
                        handle.remove()
            self.overlays.close()
        # viser has no public way to unregister connect hooks (private lists).
        for hooks, cb in (
            (getattr(self.server, "_client_connect_cb", None), self._on_connect),
            (getattr(self.server, "_client_disconnect_cb", None), self._on_disconnect),
        ):
            with contextlib.suppress(ValueError, AttributeError):
                hooks.remove(cb)

    # ---------------------------------------------------------------- clients

    def _send_keeper(self, client: viser.ClientHandle) -> None:
        if not self.attach_texture or self._closed:
            return
        with self._lock:
            source = self._keeper_js
        try:
            run_javascript(client, source)
        except Exception:  # client gone meanwhile
            log.debug("could not send texture keeper to client %s", client.client_id)

    def _send_program(self, client: viser.ClientHandle) -> None:
        with self._lock:
            config = self._program
        if config is None or self._closed:
            return
        try:
            run_javascript(client, program_source(self.name, config))
        except Exception:  # client gone meanwhile
            log.debug("could not send the display program to client %s", client.client_id)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        self._send_keeper(client)
        self._send_program(client)
        self.beat.connected(client)
        client.camera.on_update(lambda _cam, client=client: self.fit_client(client))

    def _page(self, client: viser.ClientHandle) -> tuple[int, int]:
        """The client's canvas (width, height) px as it reported it (the default page until
        its first camera message)."""
        w, h = int(client.camera.image_width), int(client.camera.image_height)
        return (w, h) if w > 0 and h > 0 else DEFAULT_PAGE

    def fit_client(self, client: viser.ClientHandle) -> bool:
        """Frame ``client``'s camera for its own canvas once it reports a size other than the
        one it is framed for (the GUI panel covers a larger share of a small window: at
        1024 x 700 the default framing put the patch's edge under it). True when moved."""
        page = self._page(client)
        with self._lock:
            if self._closed or self._extent is None or self._pages.get(client.client_id, DEFAULT_PAGE) == page:
                return False
            self._pages[client.client_id] = page
            view, fov = self._view
        self._aim([client], view, fov)
        return True

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._pages.pop(client.client_id, None)
        self.beat.left(client.client_id)
        self.drags.left(client.client_id)

    # ---------------------------------------------------------------- drag

    def set_drag_callback(self, callback: DragCallback | None) -> None:
        """Set the :data:`~tissue_app.viewer.drags.DragCallback` of drags on the mesh."""
        self.drags.callback = callback

    def _centroid(self) -> np.ndarray:
        """The centroid (3,) float64 "follow" follows, as :meth:`update` last stepped it
        (before any frame: the vertex mean). Call with ``self._lock`` held."""
        if self._centre is None:
            return self._good().mean(axis=0, dtype=np.float64)
        return self._centre.copy()

    def _place_root(self, force: bool = False) -> None:
        """Move the tissue frame to ``-shift`` when it moved more than FOLLOW_SEND_TOL."""
        shift = self.follower.shift
        if force or np.abs(shift - self._sent_shift).max() > FOLLOW_SEND_TOL:
            put_position(self._root, tuple((-shift).tolist()))  # sent while the tissue drifts
            self._sent_shift = shift.copy()

    def client_eye(self, client_id: int) -> np.ndarray | None:
        """A client's camera position (3,) in the tissue's coordinates (None when unknown),
        for the drag's lift towards the viewer."""
        client = self.server.get_clients().get(client_id)
        if client is None:
            return None
        shift = self.drags.shift_of(client_id)
        try:
            cam = client.camera.position
        except AssertionError:  # viser: this client never reported a camera (no browser)
            return None
        eye = np.asarray(cam, dtype=np.float64).reshape(3) + shift
        return eye if np.isfinite(eye).all() else None

    # ---------------------------------------------------------------- camera

    def set_extent(self, points: np.ndarray | None) -> None:
        """Points (K, 3) the camera must keep in view (e.g. the surface over the whole
        playback cycle, :meth:`tissue.simulation.Simulation.cycle_points`); None: the
        current frame's bounding sphere."""
        with self._lock:
            self._extent = None if points is None else np.asarray(points, np.float64).copy()

    def camera_pose(self, view: View = "front", *, fov_deg: float = 50.0,
                    page: tuple[int, int] | None = DEFAULT_PAGE,
                    panel_px: float | None = None) -> CameraPose:
        """The :func:`camera_for_surface` pose for the current frame, in world coordinates
        (not following: the frozen "follow" shift applied). With an extent (:meth:`set_extent`) and ``page``
        (width, height px) it frames the extent left of a GUI panel ``panel_px`` wide
        (0 for a canvas without the panel; None: :attr:`panel_px`)."""
        panel_px = self.panel_px if panel_px is None else panel_px
        with self._lock:
            pose = camera_for_surface(
                self._good(), self._faces, view, uv=self._uv, fov_deg=fov_deg,
                extent=self._extent, page=page if self._extent is not None else None,
                panel_px=panel_px)
            # Following, the tissue is held around the extent's middle: frame the extent
            # itself. Not following, the tissue stays moved by the frozen shift.
            shift = np.zeros(3) if self.follower.enabled else self.follower.shift.copy()
        return CameraPose(pose.position - shift, pose.look_at - shift, pose.up)

    def set_follow(self, enabled: bool) -> None:
        """"Follow the tissue" on / off (on: the view keeps the sliding patch in place;
        off: the tissue moves in a still view from where it is now). Applied at once, also
        while paused (no frame needs to come); during a held drag from its end."""
        with self._lock:
            self.follower.enabled = bool(enabled)
            if enabled and not self.drags.held():
                self.follower.snap(self._centroid())
                self._place_root(force=True)
        self.beat.anchor()  # a page playing the beat follows (or not) from here

    def set_view(
        self,
        view: View = "front",
        *,
        client: viser.ClientHandle | None = None,
        fov_deg: float = 50.0,
    ) -> CameraPose:
        """Point cameras at the surface (see :func:`camera_for_surface`).

        ``client=None`` sets the initial camera for clients that join later and
        moves every connected client's camera; otherwise only ``client``'s.
        """
        # Framing starts the follow afresh: the tissue is held (smoothly) at the middle
        # of the framed extent, starting from where it is now.
        with self._lock:
            now = self._centroid()
            ref = now if self._extent is None else self._extent.mean(axis=0)
            self.follower.reset(ref, now if self.follower.enabled else ref)
            self._place_root(force=True)
            self._view = (view, fov_deg)
        pose = self.camera_pose(view, fov_deg=fov_deg)
        if client is None:
            cam = self.server.initial_camera
            cam.fov = math.radians(fov_deg)
            cam.up = pose.up
            cam.position = pose.position
            cam.look_at = pose.look_at
            targets = list(self.server.get_clients().values())
        else:
            targets = [client]
        self._aim(targets, view, fov_deg)
        return pose

    def _aim(self, clients: list, view: View, fov_deg: float) -> None:
        """Point each client's camera at the surface, framed for its own canvas (one pose per
        canvas size: a class's tabs mostly share a few)."""
        poses: dict[tuple[int, int], CameraPose] = {}
        for c in clients:
            try:
                page = self._page(c)
                pose = poses.get(page)
                if pose is None:
                    pose = poses[page] = self.camera_pose(view, fov_deg=fov_deg, page=page)
                with self._lock:
                    self._pages[c.client_id] = page
                with c.atomic():
                    c.camera.fov = math.radians(fov_deg)
                    c.camera.up_direction = pose.up
                    c.camera.position = pose.position
                    c.camera.look_at = pose.look_at
            except Exception:
                log.debug("could not move camera of client %s", c.client_id)
