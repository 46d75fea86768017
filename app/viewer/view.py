"""One session shown on one viser target: the streamed mesh, the control panel, the overlays.

A *target* is what :class:`tissue_app.viewer.mesh.TissueViewer` and
:class:`tissue_app.viewer.panel.TissueGui` draw on. In shared mode it is the
``viser.ViserServer`` itself (``server.scene`` / ``server.gui``: one tissue for every
browser, replayed to late joiners). In private mode it is a :class:`ClientTarget`: one
browser tab's ``client.scene`` / ``client.gui`` (viser's per-client scene and GUI), so
nothing of that tab's tissue ever reaches another tab or the shared replay buffer.

:class:`TissueView` is the frame listener of one session on one target (runs in the
session's simulation thread): it streams the vertices, the drag arrow, the overlays and the
GUI status. Drags on its mesh become commands for that session only (docs/design.md,
"Threads").
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from tissue.errors import TissueError
from tissue.simulation import FrameInfo, Simulation
from tissue_app.runtime.loop import SimulationLoop
from tissue_app.viewer.page_beat import beat_config
from tissue_app.viewer.pinned import message_backlog
from tissue_app.viewer.surface_stream import program_config

log = logging.getLogger("tissue.tab")

#: A drag that gets no update for this long ends (the client is alive but silent, e.g. a
#: lost "end"); a client that stops answering is disconnected sooner (tissue_app.web.gateway).
DRAG_LEASE_S = 20.0

FAMILY_COLORS = {
    "structural": (20, 20, 20),
    "shear": (40, 120, 220),
    "bending": (30, 160, 60),
    "reinforcing": (200, 60, 200),
}


class _NoInitialCamera:
    """Stands in for ``server.initial_camera`` on a client target: the viewer moves the
    client's own camera instead (a late joiner of a private tab does not exist)."""

    def __setattr__(self, _name: str, _value: Any) -> None:
        return None


class ClientTarget:
    """One browser tab (a ``viser.ClientHandle``) with the part of the server interface
    :class:`~tissue_app.viewer.mesh.TissueViewer` and :class:`~tissue_app.viewer.panel.TissueGui` use:
    ``scene``, ``gui``, ``get_clients()``, ``on_client_connect`` /
    ``on_client_disconnect`` and ``initial_camera``.

    The client is connected when the target is made, so a connect hook has nothing to wait
    for; disconnect hooks run from :meth:`disconnected` (called by the session manager
    from viser's disconnect hook)."""

    def __init__(self, client: Any) -> None:
        self.client = client
        self.client_id = int(client.client_id)
        self.scene = client.scene
        self.gui = client.gui
        self.initial_camera = _NoInitialCamera()
        self._gone = False
        self._client_connect_cb: list[Callable] = []
        self._client_disconnect_cb: list[Callable] = []

    def get_clients(self) -> dict[int, Any]:
        return {} if self._gone else {self.client_id: self.client}

    def atomic(self):
        """viser's ``atomic()`` of this tab's connection (messages sent as one)."""
        return self.client.atomic()

    def backlogged(self) -> bool:
        """Whether messages queued for this tab are still waiting to be sent (its link, or
        the server's sender, is behind): a new frame now would only replace the waiting one.
        Reads viser's per-client buffer (:func:`~tissue_app.viewer.pinned.message_backlog`)."""
        return message_backlog(self.client)

    def on_client_connect(self, cb: Callable) -> Callable:
        self._client_connect_cb.append(cb)
        return cb

    def on_client_disconnect(self, cb: Callable) -> Callable:
        self._client_disconnect_cb.append(cb)
        return cb

    def disconnected(self) -> None:
        """The tab went away: run the disconnect hooks once (e.g. the viewer's synthetic
        drag end)."""
        if self._gone:
            return
        self._gone = True
        for cb in list(self._client_disconnect_cb):
            try:
                cb(self.client)
            except Exception:  # noqa: BLE001 - one hook must not stop the others
                log.exception("disconnect hook failed")


class TissueView:
    """The viewer + control panel of ``session`` on ``target`` (a server or a
    :class:`ClientTarget`), kept in step with the session by a frame listener.

    ``label``: markdown shown at the top of the panel (the session id, so a REST client can
    address the tissue this page shows: ``/api/sessions/{id}/...``)."""

    def __init__(self, target: Any, session: SimulationLoop, texture: np.ndarray | bytes,
                 label: str = "", readonly: bool = False) -> None:
        """``readonly``: a watcher's view (class mode): the panel shows the session's values
        with its controls disabled, and drags on the mesh change nothing."""
        from tissue_app.viewer.mesh import TissueViewer
        from tissue_app.viewer.panel import TissueGui

        self.target = target
        self.loop = session
        self.readonly = bool(readonly)

        def snapshot(sim):
            """What the view starts from, read in one go (the frame, its mesh, the extent
            of the whole playback cycle)."""
            return sim.frame_info(), sim.display.faces, sim.display.uv, sim.cycle_points()

        # A running session is read in its own thread (between frames): a scene or
        # resolution change there cannot swap the display under this read.
        info, faces, uv, extent = (session.call(snapshot, reads=True) if session.running
                                   else snapshot(session.simulation))
        if label:
            self.label = target.gui.add_markdown(label)
        self.viewer = TissueViewer(target, faces, uv, texture, info.vertices,
                                   on_drag=self.on_drag)
        self._topology = info.topology
        # Framed on the patch over its whole playback cycle, clear of the GUI panel.
        self.viewer.set_extent(extent)
        self.pose = self.viewer.set_view("front")
        self.gui = TissueGui(target, session, on_view=lambda v: self.viewer.set_view(v),
                             on_follow=self.viewer.set_follow, readonly=self.readonly)
        self._closed = False
        self._sent: np.ndarray | None = info.positions  # positions last streamed, (N, 3) float64
        self._program: tuple | None = None  # (topology, base on, simulation) of the program sent
        self.skipped = 0  # frames not published: the tab was still waiting for the last
        self._params_seen = -1  # the params_version of the last published frame
        self._program_key = 0
        self._measurement: tuple[str, object] | None = None  # (path, Measurement or None)
        session.add_scene_listener(self.on_scene)
        session.add_listener(self.on_frame)
        session.add_frame_gate(self.wants_frame)

    def close(self) -> None:
        """Stop streaming (the target's nodes are left to the target: a gone client's scene
        goes with it)."""
        self._closed = True
        self.loop.remove_listener(self.on_frame)
        self.loop.remove_frame_gate(self.wants_frame)
        self.loop.remove_scene_listener(self.on_scene)
        if isinstance(self.target, ClientTarget):
            self.target.disconnected()

    # ------------------------------------------------------------------ events
    def on_drag(self, client_id: int, phase: str, hit: np.ndarray, pointer: np.ndarray) -> None:
        """viser drag event -> a command for this session's simulation thread (no physics
        here). One drag per client id, so two pages on a shared tissue drag separately.
        The client's camera position goes along for the pull's lift towards the viewer."""
        if self.readonly:  # a watcher's drag never reaches the session it watches
            return
        key = f"client-{client_id}"
        eye = self.viewer.client_eye(client_id) if phase != "end" else None
        if phase == "start":
            self.loop.post(lambda s: s.begin_drag(key, hit, target=pointer, eye=eye))
        elif phase == "update":
            self.loop.post(lambda s: s.move_drag(key, pointer, eye), key=("drag", key),
                           wake=False)  # the next frame takes it: nothing to do before
        else:
            self.loop.post(lambda s: s.end_drag(key))

    def on_scene(self, sim: Simulation) -> None:
        """A new scene (simulation thread): frame the camera on it."""
        if self._closed:
            return
        self.viewer.set_extent(sim.cycle_points())
        self.viewer.set_view("front")

    def on_frame(self, info: FrameInfo) -> None:
        """Runs in the simulation thread after every frame: stream the mesh. The frame's
        messages (lattice, follow shift, drag markers, panel) go out together: one wake-up
        of viser's sender per frame instead of one per message."""
        if self._closed:
            return
        self.viewer.drags.expire(DRAG_LEASE_S)  # a drag's lease runs whether or not we send
        if self._behind() and not self._must_publish(info):
            self.skipped += 1  # the frame waiting for this tab is sent instead (it culls)
            return
        with self._atomic():
            self._publish(info, self.loop.simulation)

    def wants_frame(self) -> bool:
        """Whether this tab would be sent a frame made now: not while its last one still
        waits to be sent, nor while its page plays the beat (the loop leaves out the frames
        of a tissue at rest that no tab would be sent: :meth:`SimulationLoop.add_frame_gate`)."""
        return not self._closed and not self._behind() and not self.viewer.beat.play_id

    def _behind(self) -> bool:
        backlogged = getattr(self.target, "backlogged", None)
        return backlogged is not None and backlogged()

    def _must_publish(self, info: FrameInfo) -> bool:
        """A frame that changes what the tab is built from (a new topology, parameters) is
        published even to a tab that is behind."""
        return info.topology != self._topology or info.params_version != self._params_seen

    def _atomic(self):
        atomic = getattr(self.target, "atomic", None)  # a viser server or a ClientTarget
        return atomic() if atomic is not None else contextlib.nullcontext()

    def _publish(self, info: FrameInfo, sim: Simulation) -> None:
        self._params_seen = info.params_version
        if info.topology != self._topology:
            self._topology = info.topology
            self.viewer.set_topology(sim.display.faces, sim.display.uv, info.vertices)
            self._sent = None
        self._check_program(info, sim)
        self.gui.beat_in_page = self._in_page(info, sim)
        if self.gui.beat_in_page:
            pass  # the page draws this frame itself
        elif self._sent is None or not np.array_equal(info.positions, self._sent):
            # A tissue at rest (paused, nothing to simulate) sends nothing: a few us to compare
            # instead of a websocket message per frame per tab. The vertices are a function of
            # the positions while the program stands (a new one resets ``_sent``); the viewer
            # evaluates them only when it needs them.
            if self.viewer.update(lambda: info.vertices, lattice=info.lattice,
                                  vertex=info.vertex):
                self._sent = info.positions
        if info.drags:
            drag = next(iter(info.drags.values()))
            self.viewer.overlays.show_drag(drag.anchor, drag.target)
        else:
            self.viewer.overlays.hide_drag()
        self._overlays(info, sim)
        self.gui.on_frame(info, sim)

    def _check_program(self, info: FrameInfo, sim: Simulation) -> None:
        """Give the browser the display's program again when it changed (a new topology or
        scene, the base surface toggled): it evaluates the streamed lattice with it. The
        scene's beat follows it (the page plays it with the program)."""
        ident = (info.topology, sim.display.base_enabled, id(sim))
        if ident != self._program:
            self._program, self._sent = ident, None
            self._program_key += 1
            self.viewer.set_program(program_config(sim.display, self._program_key))
            pb = sim.player
            op = pb.operator
            self.viewer.beat.set_beat(beat_config(
                pb.frames, pb.fps, sim.shape, None if op is None else (op.Lu, op.Lv),
                self._program_key))

    def _in_page(self, info: FrameInfo, sim: Simulation) -> bool:
        """Whether the page draws this frame itself (:mod:`~tissue_app.viewer.page_beat`): a
        tissue at rest, playing, with no overlay that moves, on a page that has the beat.
        The first such frame hands the beat over with its lattice; the ones after it send
        nothing while the play still shows them. Any other frame takes the beat back."""
        beat = self.viewer.beat
        still = (not info.physics_active and not info.drags and sim.playing and sim.speed > 0
                 and not any(self.gui.overlays.values()) and self.viewer.plays_beat())
        if not still:
            if beat.play_id:
                beat.stop()  # the next lattice (play id 0) takes the beat back
                self.viewer.sync_root()
            return False
        offset = info.positions - info.rest_positions
        if beat.play_id and beat.holds(info.time, sim.speed, offset):
            self.viewer.follow_along(info.lattice)
            return True
        play = beat.start(info.time, sim.speed, sim.player.period, offset)
        self._sent = None  # when the beat comes back, the next frame is streamed
        if not self.viewer.update(lambda: info.vertices, lattice=info.lattice,
                                  vertex=info.vertex, play=play):
            beat.stop()
        return True

    def _overlays(self, info: FrameInfo, sim: Simulation) -> None:
        ov = self.gui.overlays
        if ov["points"]:
            self.viewer.overlays.show_points(sim.data_points())
        else:
            self.viewer.overlays.hide_points()
        measured = self._measured_points(sim) if ov["measured"] else None
        if measured is not None and len(measured):
            self.viewer.overlays.show_points(measured, color=(255, 140, 0), key="measured")
        else:
            self.viewer.overlays.hide_points("measured")
        if ov["lattice"]:
            pairs = sim.model.springs.pairs[sim.model.families.get("structural", slice(0, 0))]
            self.viewer.overlays.show_lines("lattice", info.positions, pairs, color=(60, 60, 60))
        else:
            self.viewer.overlays.hide_lines("lattice")
        for fam, color in FAMILY_COLORS.items():
            sl = sim.model.families.get(fam)
            if ov[fam] and sl is not None:
                self.viewer.overlays.show_lines(fam, info.positions,
                                                sim.model.springs.pairs[sl], color=color)
            else:
                self.viewer.overlays.hide_lines(fam)

    def _measured_points(self, sim: Simulation):
        """The scene's measurement file's points for the current loads (K, 3), or None.

        The file is read once per scene file name (in the simulation thread, when the
        overlay is first shown); a bad file shows nothing and logs why."""
        from tissue.calibration.measurement import load_measurement, measured_points

        if not sim.scene.measurement:
            return None
        path = str(sim.scene.resolve(sim.scene.measurement))
        if self._measurement is None or self._measurement[0] != path:
            try:
                self._measurement = (path, load_measurement(path))
            except TissueError as exc:
                log.warning("measurement overlay: %s", exc)
                self._measurement = (path, None)
        meas = self._measurement[1]
        if meas is None:
            return None
        return measured_points(meas, {ld["particle"]: ld["force"] for ld in sim.loads()})
