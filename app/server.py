"""``tissue serve``: the viewer (viser) and the REST API (FastAPI) behind one port.

The public ``--host:--port`` is one ASGI app (:mod:`tissue_app.front`): the REST API
under ``/api``, the viewer's files, and a websocket proxy to viser, which listens on
127.0.0.1 on a port of its own and accepts only the front's connections. The front
checks Host, Origin and the token before anything reaches the API or viser.

Threads: viser's own (websocket server, GUI callbacks), uvicorn's (the front),
and one simulation thread (:class:`tissue_app.session.SimulationSession`) that
steps the scene and streams the mesh. Callbacks only post commands.
"""

from __future__ import annotations

import ipaddress
import logging
import secrets
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np

from tissue.errors import ParameterError, TissueError
from tissue.simulation import FrameInfo, Simulation, build_simulation
from tissue.texture import load_texture
from tissue_app import screenshot as _screenshot
from tissue_app.api import create_api
from tissue_app.context import AppContext, ScreenshotBusy, Settings
from tissue_app.front import (
    CLIENT_MAX_MESSAGE,
    PING_INTERVAL_S,
    PING_TIMEOUT_S,
    add_viewer_routes,
    allowed_hosts,
    guard_upstream,
)
from tissue_app.session import SimulationSession

log = logging.getLogger("tissue.server")

FAMILY_COLORS = {
    "structural": (20, 20, 20),
    "shear": (40, 120, 220),
    "bending": (30, 160, 60),
    "reinforcing": (200, 60, 200),
}
#: A drag that gets no update for this long ends (the client is alive but silent, e.g. a
#: lost "end"); a client that stops answering is disconnected sooner (tissue_app.front).
DRAG_LEASE_S = 20.0
#: ``GET /api/screenshot.png``: one render at a time; a second request waits this long.
SCREENSHOT_WAIT_S = 2.0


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
    """A running viewer + API for one scene at a time, on one port. ``start()`` / ``stop()``.

    ``viewer_url`` and ``api_url`` are the same origin (``http://HOST:PORT/``);
    ``allow_hosts``: extra ``Host`` names the front answers to (``--allow-host``, e.g.
    the name a reverse proxy forwards). ``api_port`` is accepted for compatibility and
    ignored (the API is served on ``port``)."""

    def __init__(self, scene: str = "heart", host: str = "127.0.0.1", port: int = 8080,
                 api_port: int | None = None, token: str | None = None,
                 data_dir: str | None = None, allow_hosts: tuple[str, ...] = ()) -> None:
        token = Settings.token_from(token)
        if not is_loopback(host) and not token:
            raise ParameterError(
                f"--host {host} exposes the server beyond this machine: give a token with "
                "--token or $TISSUE_TOKEN (required for every request to the viewer and API)")
        for flag, value in (("--port", port), ("--api-port", api_port)):
            if value is None and flag == "--api-port":
                continue
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
                raise ParameterError(f"{flag} {value!r}: expected a TCP port 1..65535")
        for name in allow_hosts:
            if not name or any(c in name for c in "/ @?#"):
                raise ParameterError(f"--allow-host {name!r}: expected a host name "
                                     "(optionally name:port)")
        check_bindable(host)
        ddir = Path(data_dir).expanduser().resolve() if data_dir else None
        if ddir is not None and not ddir.is_dir():
            raise ParameterError(f"--data-dir {data_dir}: not a directory")
        self.host, self.port = host, port
        self.allow_hosts = tuple(allow_hosts)
        self.scene_spec = scene
        self.token = token
        self.data_dir = ddir
        self.viewer_url = ""
        self.api_url = ""
        self._uvicorn = None
        self._front_thread: threading.Thread | None = None
        self._topology = -1
        self._screenshot_lock = threading.Lock()
        self._measurement: tuple[str, object] | None = None  # (path, Measurement or None)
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
        from tissue_app.viewer import TissueViewer, create_server

        sim = self.prepare().simulation
        # The front proves itself to viser with this (viser listens on loopback only).
        self.upstream_secret = secret = secrets.token_urlsafe(32)
        self.viser = create_server("127.0.0.1", 0)  # loopback, a free port: the front's upstream
        guard_upstream(self.viser, secret)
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
        self._start_front(secret)
        return self

    def _start_front(self, secret: str) -> None:
        import uvicorn

        port = free_port(self.host, self.port)
        settings = Settings(host=self.host, token=self.token, data_dir=self.data_dir,
                            allowed_hosts=allowed_hosts(self.host, port, self.allow_hosts),
                            port=port)
        ctx = AppContext(session=self.session, settings=settings,
                         build_simulation=build_simulation, screenshot_png=self.screenshot_png)
        api = create_api(ctx)
        add_viewer_routes(api, self.viser.get_port(), secret)
        config = uvicorn.Config(api, host=self.host, port=port, log_level="warning",
                                access_log=False, lifespan="off", proxy_headers=False,
                                server_header=False, ws_ping_interval=PING_INTERVAL_S,
                                ws_ping_timeout=PING_TIMEOUT_S, ws_max_size=CLIENT_MAX_MESSAGE)
        self._uvicorn = uvicorn.Server(config)
        self._front_thread = threading.Thread(target=self._uvicorn.run, name="front",
                                              daemon=True)
        self._front_thread.start()
        deadline = time.time() + 10
        while not self._uvicorn.started and time.time() < deadline:
            time.sleep(0.02)
        if not self._uvicorn.started:
            raise TissueError(f"the server did not start on {self.host}:{port}")
        shown = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        self.viewer_url = self.api_url = f"http://{shown}:{port}/"

    def stop(self) -> None:
        if self.session is not None:
            self.session.stop()
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
            if self._front_thread is not None:
                self._front_thread.join(5)
        if getattr(self, "viser", None) is not None:
            self.viser.stop()

    # ------------------------------------------------------------------ events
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
        self.viewer.expire_drags(DRAG_LEASE_S)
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
        measured = self._measured_points(sim) if ov["measured"] else None
        if measured is not None and len(measured):
            self.viewer.show_points(measured, color=(255, 140, 0), key="measured")
        else:
            self.viewer.hide_points("measured")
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

    # ------------------------------------------------------------------ rendering
    def login_url(self) -> str:
        """The viewer URL a browser opens first: with ``?token=`` when the server has one
        (the front sets its cookie and redirects to the plain URL)."""
        return self.viewer_url + (f"?token={quote(self.token, safe='')}" if self.token else "")

    def screenshot_png(self, width: int, height: int) -> bytes:
        """A real render in a headless Chromium this method starts and owns (never a
        viewer's browser), through the front (with the token when set). One at a time:
        a second call waits ``SCREENSHOT_WAIT_S``, then raises :class:`ScreenshotBusy`."""
        if not self._screenshot_lock.acquire(timeout=SCREENSHOT_WAIT_S):
            raise ScreenshotBusy("another screenshot is being rendered; try again")
        try:
            return _screenshot.render_screenshot(self.login_url(), None, width, height,
                                                 camera=self.viewer.camera_pose("front"))
        finally:
            self._screenshot_lock.release()


def serve(scene: str = "heart", host: str = "127.0.0.1", port: int = 8080,
          api_port: int | None = None, headless: bool = False, token: str | None = None,
          data_dir: str | None = None, allow_hosts: tuple[str, ...] = ()) -> int:
    """Run until Ctrl-C / SIGTERM. Prints the real URL (a busy port moves to the next)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not is_loopback(host):
        print(f"WARNING: binding {host}: the viewer and API are reachable from other machines; "
              "every request needs the token.", file=sys.stderr)
    srv = TissueServer(scene, host, port, api_port, token=token, data_dir=data_dir,
                       allow_hosts=allow_hosts).start()
    print(f"viewer: {srv.viewer_url}", flush=True)
    print(f"api:    {srv.api_url}  (OpenAPI: {srv.api_url}docs)", flush=True)
    if srv.token:
        print(f"token set: open {srv.viewer_url}?token=<TOKEN> once in the browser; API "
              "clients send 'Authorization: Bearer <TOKEN>'", flush=True)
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

    Starts the viewer for ``scene`` on a free local port, holds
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
    srv = TissueServer(scene, port=8080)
    srv.prepare()

    def hold(sim) -> None:
        sim.set_playback(playing=False, frame=frame)
        sim.update_params({"geometry": {"base_surface": {"enabled": bool(base)}}})

    srv.session.call(hold)  # not started yet: runs inline, before the first frame
    srv.start()
    try:
        _screenshot.render_screenshot(srv.login_url(), out, width, height,
                                      camera=srv.viewer.camera_pose(view), timeout=timeout)
    finally:
        srv.stop()
    return out
