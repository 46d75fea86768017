"""``tissue serve``: the viewer (viser) and the REST API (FastAPI) in one process.

Threads: viser's own (websocket server, GUI callbacks), uvicorn's (the API),
and one simulation thread (:class:`tissue_app.session.SimulationSession`) that
steps the scene and streams the mesh. Callbacks only post commands.
"""

from __future__ import annotations

import asyncio
import io
import ipaddress
import logging
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

from tissue.errors import ParameterError, TissueError
from tissue.simulation import FrameInfo, Simulation, build_simulation
from tissue.texture import load_texture
from tissue_app.api import create_api
from tissue_app.context import AppContext, Settings
from tissue_app.screenshot import render_screenshot
from tissue_app.session import SimulationSession

log = logging.getLogger("tissue.server")

FAMILY_COLORS = {
    "structural": (20, 20, 20),
    "shear": (40, 120, 220),
    "bending": (30, 160, 60),
    "reinforcing": (200, 60, 200),
}


def is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bindable(host: str) -> int:
    """The address family of ``host`` if this machine can bind it, else ParameterError.

    (viser binds in its own thread: an address it cannot bind would otherwise hang the
    start-up with a traceback in that thread.)"""
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise ParameterError(f"--host {host!r}: not a valid address ({exc})") from None
    family = infos[0][0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, 0))
        except OSError as exc:
            raise ParameterError(f"--host {host}: cannot bind it on this machine "
                                 f"({exc.strerror or exc})") from None
    return family


def free_port(host: str, start: int, tries: int = 50) -> int:
    """The first port >= ``start`` that can be bound on ``host``."""
    family = check_bindable(host)
    for port in range(start, min(start + tries, 65536)):
        with socket.socket(family, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    raise ParameterError(f"no free port in {start}..{start + tries - 1} on {host}")


class TissueServer:
    """A running viewer + API for one scene at a time. ``start()`` / ``stop()``."""

    def __init__(self, scene: str = "heart", host: str = "127.0.0.1", port: int = 8080,
                 api_port: int = 8000, token: str | None = None, data_dir: str | None = None,
                 api: bool = True) -> None:
        token = Settings.token_from(token)
        if not is_loopback(host) and not token:
            raise ParameterError(
                f"--host {host} exposes the server beyond this machine: give a token with "
                "--token or $TISSUE_TOKEN (required for every state-changing REST call)")
        for flag, value in (("--port", port), ("--api-port", api_port)):
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
                raise ParameterError(f"{flag} {value!r}: expected a TCP port 1..65535")
        check_bindable(host)
        ddir = Path(data_dir).expanduser().resolve() if data_dir else None
        if ddir is not None and not ddir.is_dir():
            raise ParameterError(f"--data-dir {data_dir}: not a directory")
        self.host, self.port, self.api_port = host, port, api_port
        self.scene_spec = scene
        self.token = token
        self.data_dir = ddir
        self.with_api = api
        self.viewer_url = ""
        self.api_url = ""
        self._uvicorn = None
        self._api_thread: threading.Thread | None = None
        self._topology = -1
        self.session: SimulationSession | None = None

    # ------------------------------------------------------------------ lifecycle
    def prepare(self) -> SimulationSession:
        """Build the simulation and its (not yet running) session; user errors surface
        here, before any port opens."""
        if self.session is None:
            sim = build_simulation(self.scene_spec)
            self.session = SimulationSession(sim, fps=sim.scene.playback.fps)
        return self.session

    def start(self) -> TissueServer:
        from tissue_app.gui import TissueGui
        from tissue_app.viewer import TissueViewer, create_server, server_url

        sim = self.prepare().simulation
        self.viser = create_server(self.host, self.port)
        self.viser.on_client_connect(self._refuse_foreign_origin)
        self.viewer_url = server_url(self.viser)
        info = sim.frame_info()
        self.viewer = TissueViewer(self.viser, sim.display.faces, sim.display.uv, load_texture(),
                                   info.vertices, on_drag=self._on_drag)
        self._topology = info.topology
        pose = self.viewer.set_view("front")
        # A key light from the viewer's side and a soft fill, so the base surface's relief reads.
        self.viser.scene.add_light_directional("/lights/key", intensity=1.6,
                                               position=tuple(pose.position - pose.look_at))
        self.viser.scene.add_light_ambient("/lights/fill", intensity=0.6)
        self.gui = TissueGui(self.viser, self.session, on_view=lambda v: self.viewer.set_view(v))
        self.session.add_listener(self._on_frame)
        self.session.start()
        if self.with_api:
            self._start_api()
        return self

    def _start_api(self) -> None:
        import uvicorn

        origin = self.viewer_url.rstrip("/")
        settings = Settings(host=self.host, token=self.token, data_dir=self.data_dir,
                            viewer_origin=origin)
        ctx = AppContext(session=self.session, settings=settings,
                         build_simulation=build_simulation, screenshot_png=self.screenshot_png)
        api = create_api(ctx)
        port = free_port(self.host, self.api_port)
        config = uvicorn.Config(api, host=self.host, port=port, log_level="warning",
                                access_log=False, lifespan="off")
        self._uvicorn = uvicorn.Server(config)
        self._api_thread = threading.Thread(target=self._uvicorn.run, name="api", daemon=True)
        self._api_thread.start()
        deadline = time.time() + 10
        while not self._uvicorn.started and time.time() < deadline:
            time.sleep(0.02)
        if not self._uvicorn.started:
            raise TissueError(f"the REST API did not start on {self.host}:{port}")
        shown = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        self.api_url = f"http://{shown}:{port}/"

    def stop(self) -> None:
        if self.session is not None:
            self.session.stop()
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
            if self._api_thread is not None:
                self._api_thread.join(5)
        if getattr(self, "viser", None) is not None:
            self.viser.stop()

    # ------------------------------------------------------------------ events
    async def _refuse_foreign_origin(self, client) -> None:
        """viser 1.1.1 accepts websocket upgrades from any ``Origin``: a page on another
        site could drive the GUI and drag the tissue. A client whose Origin is present and
        not the viewer's own (same rule as the REST API) is dropped as soon as viser
        registers it (its first camera message), before its other messages are handled.
        Non-browser clients send no Origin and are kept. (Private viser API, pinned.)"""
        from tissue_app.api.app import same_origin

        conn = self.viser._websock_server._live_connections.get(client.client_id)  # noqa: SLF001
        if conn is None or conn.request is None:
            return
        origin = conn.request.headers.get("Origin")
        if origin is None or same_origin(origin, conn.request.headers.get("Host", ""),
                                         self.host):
            return
        log.warning("refused a viewer connection from origin %s", origin)
        with self.viser._client_lock:  # noqa: SLF001 - its messages now find no client
            self.viser._connected_clients.pop(client.client_id, None)  # noqa: SLF001
        asyncio.ensure_future(conn.close(1008, "origin not allowed"))

    def _on_drag(self, client_id: int, phase: str, hit: np.ndarray, pointer: np.ndarray) -> None:
        """viser drag event -> a command for the simulation thread (no physics here)."""
        key = f"client-{client_id}"
        if phase == "start":
            self.session.post(lambda s: s.begin_drag(key, hit, target=pointer))
        elif phase == "update":
            self.session.post(lambda s: s.move_drag(key, pointer), key=("drag", key))
        else:
            self.session.post(lambda s: s.end_drag(key))

    def _on_frame(self, info: FrameInfo) -> None:
        """Runs in the simulation thread after every frame: stream the mesh."""
        sim: Simulation = self.session.simulation
        if info.topology != self._topology:
            self._topology = info.topology
            self.viewer.set_topology(sim.display.faces, sim.display.uv, info.vertices)
        else:
            self.viewer.update(info.vertices)
        if info.drags:
            drag = next(iter(info.drags.values()))
            self.viewer.show_force_arrow(drag.anchor, drag.target)
        else:
            self.viewer.hide_force_arrow()
        self._overlays(info, sim)
        self.gui.on_frame(info, sim)

    def _overlays(self, info: FrameInfo, sim: Simulation) -> None:
        ov = self.gui.overlays
        if ov["points"]:
            self.viewer.show_points(sim.data_points())
        else:
            self.viewer.hide_points()
        if ov["lattice"]:
            pairs = sim.model.springs.pairs[sim.model.families.get("structural", slice(0, 0))]
            self.viewer.show_lines("lattice", info.positions, pairs, color=(60, 60, 60))
        else:
            self.viewer.hide_lines("lattice")
        for fam, color in FAMILY_COLORS.items():
            sl = sim.model.families.get(fam)
            if ov[fam] and sl is not None:
                self.viewer.show_lines(fam, info.positions, sim.model.springs.pairs[sl],
                                       color=color)
            else:
                self.viewer.hide_lines(fam)

    # ------------------------------------------------------------------ rendering
    def screenshot_png(self, width: int, height: int) -> bytes:
        """A real render: through a connected browser, else a headless one started here."""
        from PIL import Image

        clients = list(self.viser.get_clients().values())
        if clients:
            img = clients[0].get_render(height=height, width=width, transport_format="png")
            buf = io.BytesIO()
            Image.fromarray(np.asarray(img)[..., :3]).save(buf, format="PNG")
            return buf.getvalue()
        return render_screenshot(self.viewer_url, None, width, height,
                                 camera=self.viewer.camera_pose("front"))


def serve(scene: str = "heart", host: str = "127.0.0.1", port: int = 8080,
          api_port: int = 8000, headless: bool = False, token: str | None = None,
          data_dir: str | None = None) -> int:
    """Run until Ctrl-C / SIGTERM. Prints both real URLs (ports may have shifted)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not is_loopback(host):
        print(f"WARNING: binding {host}: the viewer and API are reachable from other machines; "
              "state-changing REST calls require the token.", file=sys.stderr)
    srv = TissueServer(scene, host, port, api_port, token=token, data_dir=data_dir).start()
    print(f"viewer: {srv.viewer_url}", flush=True)
    print(f"api:    {srv.api_url}  (OpenAPI: {srv.api_url}docs)", flush=True)
    stop = threading.Event()

    def _stop(_sig, _frm) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    if not headless:
        print("press Ctrl-C to stop", flush=True)
    try:
        while not stop.is_set():
            stop.wait(0.5)
    finally:
        srv.stop()
        print("stopped", flush=True)
    return 0


def screenshot_scene(
    scene: str,
    out_path: str | Path,
    width: int = 1280,
    height: int = 800,
    *,
    frame: int = 0,
    view: str = "front",
    base: bool = True,
    timeout: float = 90.0,
) -> Path:
    """``tissue screenshot``: render a scene at data frame ``frame`` in headless Chromium.

    Starts the viewer for ``scene`` on a free local port (no REST API), holds
    playback at ``frame`` with the base surface on or off, points the camera
    (``view``: front / top / side), and writes the canvas (texture visible,
    nothing drawn over the tissue) to ``out_path``. Raises TissueError for a
    bad scene, size or frame before anything starts.
    """
    for name, val in (("width", width), ("height", height)):
        if not 64 <= int(val) <= 4096:
            raise ParameterError(f"--{name} {val}: expected 64..4096 pixels")
    if view not in ("front", "top", "side"):
        raise ParameterError(f"--view {view!r}: expected front, top or side")
    out = Path(out_path)
    if out.suffix.lower() != ".png":
        raise ParameterError(f"--out {out}: expected a .png file")
    if not out.parent.exists():
        raise ParameterError(f"--out {out}: directory {out.parent} does not exist")
    srv = TissueServer(scene, port=8080, api=False)
    srv.prepare()

    def hold(sim) -> None:
        sim.set_playback(playing=False, frame=frame)
        sim.update_params({"geometry": {"base_surface": {"enabled": bool(base)}}})

    srv.session.call(hold)  # not started yet: runs inline, before the first frame
    srv.start()
    try:
        render_screenshot(srv.viewer_url, out, width, height,
                          camera=srv.viewer.camera_pose(view), timeout=timeout)
    finally:
        srv.stop()
    return out
