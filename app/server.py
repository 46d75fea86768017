"""``tissue serve``: the viewer (viser) and the REST API (FastAPI) behind one port.

The public ``--host:--port`` is one ASGI app (:mod:`tissue_app.front`): the REST API
under ``/api``, the viewer's files, and a websocket proxy to viser, which listens on
127.0.0.1 on a port of its own and accepts only the front's connections. The front
checks Host, Origin and the token before anything reaches the API or viser.

Threads: viser's own (websocket server, GUI callbacks), uvicorn's (the front),
and one simulation thread per session (:class:`tissue_app.session.SimulationSession`)
that steps its scene and streams its mesh. Callbacks only post commands.

Sessions (:mod:`tissue_app.sessions`): ``--mode shared`` shows the ``default`` session
to every browser on viser's shared scene and GUI; ``--mode private`` gives every browser
tab a session of its own on that tab's ``client.scene`` / ``client.gui``
(:class:`tissue_app.tab.SessionView`).
"""

from __future__ import annotations

import contextlib
import io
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

from tissue.errors import ParameterError, TissueError
from tissue.simulation import build_simulation
from tissue.texture import load_texture
from tissue_app import screenshot as _screenshot
from tissue_app.api import create_api
from tissue_app.connections import (
    FD_RESERVE,
    HEADER_TIMEOUT_S,
    PER_CLIENT,
    ConnectionLimits,
    guarded_protocols,
    parse_networks,
    raise_file_limit,
)
from tissue_app.context import TOKEN_HOWTO, AppContext, ScreenshotBusy, Settings, resolve_tokens
from tissue_app.front import (
    CLIENT_MAX_MESSAGE,
    COOKIE_NAME,
    PING_INTERVAL_S,
    PING_TIMEOUT_S,
    Policy,
    RedactTokens,
    add_viewer_routes,
    allowed_hosts,
    guard_upstream,
    upstream_identity,
)
from tissue_app.session import SimulationSession

log = logging.getLogger("tissue.server")

#: ``GET /api/screenshot.png``: one render at a time; a second request waits this long.
SCREENSHOT_WAIT_S = 2.0
#: an idle keep-alive connection is closed after this long (s)
KEEP_ALIVE_S = 5.0
#: ``stop()`` (SIGTERM, Ctrl-C) ends the server within about this long (s)
STOP_BUDGET_S = 2.5
#: on stop, requests still running get this long before the front closes them (s)
GRACE_S = 1.0
FULL_NOTICE = "## {title}\n\n{why}. Close another tab, or try again in a few minutes."


def show_full_notice(client, exc: Exception) -> None:
    """Tell a tab that gets no tissue why (a modal, not a hang): the class is full, or this
    computer runs its share already."""
    from tissue_app.sessions import ClientLimitError

    why = str(exc)
    title = "This computer has its share of tissues" if isinstance(exc, ClientLimitError) \
        else "The class is full"
    text = FULL_NOTICE.format(title=title, why=why[:1].upper() + why[1:])
    try:
        client.gui.add_markdown(text)
        with client.gui.add_modal("No tissue"):
            client.gui.add_markdown(text)
    except Exception:  # noqa: BLE001 - the tab left meanwhile
        log.debug("could not show the full notice to client %s", client.client_id)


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
    ignored (the API is served on ``port``). ``mode``: "shared" | "private", with
    ``max_sessions`` and ``idle_minutes`` (:mod:`tissue_app.sessions`)."""

    def __init__(self, scene: str = "heart", host: str = "127.0.0.1", port: int = 8080,
                 api_port: int | None = None, token: str | None = None,
                 data_dir: str | None = None, allow_hosts: tuple[str, ...] = (),
                 mode: str = "shared", max_sessions: int | None = None,
                 idle_minutes: float = 5.0, workers: int = 1, session_prefix: str = "",
                 admin_token: str | None = None, token_file: str | None = None,
                 admin_token_file: str | None = None,
                 connections_per_client: int = PER_CLIENT,
                 sessions_per_client: int | None = None, behind_pool: bool = False,
                 trusted_proxies: tuple[str, ...] = ()) -> None:
        from tissue_app.sessions import DEFAULT_MAX_SESSIONS, SESSIONS_PER_CLIENT, check_limits
        from tissue_app.workers import PREFIX_RE, check_workers

        token, admin_token = resolve_tokens(token, token_file, admin_token, admin_token_file)
        sessions_per_client = SESSIONS_PER_CLIENT if sessions_per_client is None \
            else sessions_per_client
        if isinstance(connections_per_client, bool) or \
                not isinstance(connections_per_client, int) or \
                not 1 <= connections_per_client <= 10_000:
            raise ParameterError(f"--connections-per-client {connections_per_client!r}: "
                                 "expected 1..10000")
        max_sessions = DEFAULT_MAX_SESSIONS if max_sessions is None else max_sessions
        check_limits(mode, max_sessions, idle_minutes, sessions_per_client)
        check_workers(workers, mode)
        if session_prefix and not PREFIX_RE.fullmatch(session_prefix):
            raise ParameterError(f"--session-prefix {session_prefix!r}: expected wK- (a worker's)")
        if not is_loopback(host) and not token:
            raise ParameterError(
                f"--host {host} exposes the server beyond this machine: give a token with "
                "$TISSUE_TOKEN or --token-file (or --token, which other users see in ps; "
                f"{TOKEN_HOWTO}); every request to the viewer and API needs it")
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
        self.token, self.admin_token = token, admin_token
        self.connections_per_client = connections_per_client
        self.sessions_per_client = sessions_per_client
        self.behind_pool = behind_pool
        self.trusted_proxies = parse_networks(trusted_proxies)
        self.data_dir = ddir
        self.mode, self.max_sessions, self.idle_minutes = mode, max_sessions, idle_minutes
        self.workers, self.session_prefix = workers, session_prefix
        self.pool = None  # the WorkerPool of a --workers N server, from start()
        self.sessions = None  # the SessionManager, from start()
        self.view = None  # shared mode: the SessionView on viser's shared scene / GUI
        self.viewer = self.gui = None  # shared mode: that view's viewer and control panel
        self.viewer_url = ""
        self.api_url = ""
        self.api = None  # the front's ASGI app (FastAPI), from start()
        self._uvicorn = None
        self._front_thread: threading.Thread | None = None
        self._screenshot_lock = threading.Lock()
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
        from tissue_app.sessions import SessionManager
        from tissue_app.viewer import create_server, texture_carrier_glb

        self.prepare()
        # The front proves itself to viser with this (viser listens on loopback only).
        self.upstream_secret = secret = secrets.token_urlsafe(32)
        self.viser = create_server("127.0.0.1", 0)  # loopback, a free port: the front's upstream
        guard_upstream(self.viser, secret)
        self._texture = texture_carrier_glb(load_texture())  # encoded once for every tab
        self.sessions = SessionManager(build_simulation, self.scene_spec, mode=self.mode,
                                       max_sessions=self.max_sessions,
                                       idle_minutes=self.idle_minutes, show=self._show,
                                       id_prefix=self.session_prefix,
                                       sessions_per_client=self.sessions_per_client,
                                       notify=self._notify_tab)
        default = self.sessions.start(self.session)
        if self.mode == "shared":
            # One tissue for every browser, on the shared (replayed) scene and GUI.
            self.view = default.views[-1] = self._show(self.viser, default)
            self.viewer, self.gui = self.view.viewer, self.view.gui
        else:
            self.viser.on_client_connect(self._on_tab_connect)
            self.viser.on_client_disconnect(self._on_tab_disconnect)
        # A key light from the viewer's side and a soft fill, so the base surface's relief
        # reads (shared by all tabs: nothing private).
        pose = self._front_pose()
        self.viser.scene.add_light_directional("/lights/key", intensity=1.6,
                                               position=tuple(pose.position - pose.look_at))
        self.viser.scene.add_light_ambient("/lights/fill", intensity=0.6)
        if self.workers > 1:
            from tissue_app.workers import WorkerPool

            self.pool = WorkerPool(self.workers, self._worker_argv(),
                                   local_room=lambda: self.sessions.room)
        self._start_front(secret)
        if self.pool is not None:
            self.pool.start()
            if not self.pool.wait_ready():
                dead = [w.index for w in self.pool.workers if not w.alive]
                self.stop()
                raise TissueError(f"--workers {self.workers}: worker process(es) {dead} did "
                                  "not start")
        return self

    def _worker_argv(self) -> list[str]:
        """The flags a worker process gets besides host, port, mode and token."""
        argv = ["--scene", str(self.scene_spec), "--max-sessions", str(self.max_sessions),
                "--idle-minutes", repr(float(self.idle_minutes)),
                "--sessions-per-client", str(self.sessions_per_client)]
        return argv + (["--data-dir", str(self.data_dir)] if self.data_dir else [])

    def _front_pose(self):
        from tissue_app.camera import camera_for_surface

        sim = self.session.simulation
        info = self.session.latest() if self.session.running else sim.frame_info()
        return camera_for_surface(info.vertices, sim.display.faces, "front", uv=sim.display.uv)

    def _show(self, target, entry):
        """The viewer + GUI of session ``entry`` on ``target`` (the server or one tab)."""
        from tissue_app.tab import SessionView

        return SessionView(target, entry.session, self._texture,
                           label=f"**session** `{entry.id}` ({self.mode})")

    def _on_tab_connect(self, client) -> None:
        """Private mode, viser's thread pool: a new tab gets its browser's session back or a
        new one (building it takes up to ~1 s), or a notice when there is no room."""
        from tissue_app.sessions import SessionLimitError
        from tissue_app.tab import ClientTarget

        if client.client_id not in self.viser.get_clients():
            return  # gone already
        owner, address = upstream_identity(self.viser, client.client_id)
        try:
            self.sessions.attach(ClientTarget(client), client.client_id, owner=owner,
                                 client=address)
        except SessionLimitError as exc:
            show_full_notice(client, exc)
            return
        if client.client_id not in self.viser.get_clients():
            self.sessions.detach(client.client_id)  # left while its session was built

    def _notify_tab(self, client_id: int, text: str, ended: bool) -> None:
        """Tell tab ``client_id`` about its session in a modal; ``ended``: the session it
        showed is gone, so its panel is cleared and a button starts a new one."""
        client = self.viser.get_clients().get(client_id)
        if client is None:
            return
        if ended:
            client.gui.reset()
        with client.gui.add_modal("Your session ended" if ended else "A new session") as modal:
            client.gui.add_markdown(text)
            button = client.gui.add_button("Start a new tissue" if ended else "OK")

        @button.on_click
        def _(_event) -> None:
            modal.close()
            if ended:
                self._on_tab_connect(client)

    def _on_tab_disconnect(self, client) -> None:
        self.sessions.detach(client.client_id)

    def _start_front(self, secret: str) -> None:
        import uvicorn

        port = free_port(self.host, self.port)
        settings = Settings(host=self.host, token=self.token, admin_token=self.admin_token,
                            behind_pool=self.behind_pool, data_dir=self.data_dir,
                            trusted_proxies=self.trusted_proxies,
                            allowed_hosts=allowed_hosts(self.host, port, self.allow_hosts),
                            port=port)
        # Private mode: no page shows the default session, and a headless page would be a
        # new tab with a tissue of its own, so screenshots are a shared-mode feature.
        ctx = AppContext(session=self.session, settings=settings,
                         build_simulation=build_simulation,
                         screenshot_png=self.screenshot_png if self.mode == "shared" else None,
                         sessions=self.sessions, workers=self.pool)
        self.api = api = create_api(ctx)
        add_viewer_routes(api, self.viser.get_port(), secret, pool=self.pool)
        self.connection_limits = limits = ConnectionLimits(
            per_client=self.connections_per_client,
            total=max(64, raise_file_limit() - FD_RESERVE), header_timeout_s=HEADER_TIMEOUT_S,
            exempt=self.trusted_proxies)
        http_protocol, ws_protocol = guarded_protocols(limits)
        config = uvicorn.Config(api, host=self.host, port=port, log_level="warning",
                                http=http_protocol, ws=ws_protocol,
                                log_config=None,  # uvicorn logs through ours (tokens redacted)
                                timeout_keep_alive=KEEP_ALIVE_S, timeout_graceful_shutdown=GRACE_S,
                                access_log=False, lifespan="off", proxy_headers=False,
                                server_header=False, ws_ping_interval=PING_INTERVAL_S,
                                ws_ping_timeout=PING_TIMEOUT_S, ws_max_size=CLIENT_MAX_MESSAGE,
                                # no permessage-deflate: it cost the front ~0.2 core per
                                # streaming tab for little gain on float32 vertex data
                                # (viser's own server does not compress either)
                                ws_per_message_deflate=False)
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

    def stop(self, budget: float = STOP_BUDGET_S) -> None:
        """Stop everything within about ``budget`` seconds: what can be told to stop is told
        at once (calibration jobs cancelled, worker processes sent SIGTERM, the front asked
        to exit), then each part is waited for with what is left of the budget (worker
        processes still running then are killed)."""
        deadline = time.monotonic() + budget

        def left() -> float:
            return max(0.1, deadline - time.monotonic())

        jobs = self.api.state.calibration_jobs if self.api is not None else None
        if jobs is not None:
            jobs.close()
        if self.pool is not None:
            self.pool.terminate()
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
        if self.sessions is not None:
            self.sessions.stop()
        if self.session is not None:
            self.session.stop()
        if self._front_thread is not None:
            self._front_thread.join(left())
        if getattr(self, "viser", None) is not None:
            # viser prints "(viser) Server stopped" on stdout: not ours to show (a
            # `tissue screenshot` prints only what it wrote).
            with contextlib.redirect_stdout(io.StringIO()):
                self.viser.stop()
        if jobs is not None:
            jobs.join(left())
        if self.pool is not None:
            self.pool.wait(left())

    # ------------------------------------------------------------------ rendering
    def login_url(self) -> str:
        """The viewer URL a browser opens first: with ``?token=`` when the server has one
        (the front sets its cookie and redirects to the plain URL)."""
        return self.viewer_url + (f"?token={quote(self.token, safe='')}" if self.token else "")

    def browser_cookies(self) -> list[dict]:
        """The login cookie for this server's own headless browser (Playwright's form):
        it authenticates without the token in any URL, so no error or log can show it."""
        if not self.token:
            return []
        return [{"name": COOKIE_NAME, "value": Policy(token=self.token).cookie_value(),
                 "url": self.viewer_url}]

    def screenshot_png(self, width: int, height: int) -> bytes:
        """A real render in a headless Chromium this method starts and owns (never a
        viewer's browser), through the front (with the login cookie when there is a
        token). One at a time: a second call waits ``SCREENSHOT_WAIT_S``, then raises
        :class:`ScreenshotBusy`."""
        if not self._screenshot_lock.acquire(timeout=SCREENSHOT_WAIT_S):
            raise ScreenshotBusy("another screenshot is being rendered; try again")
        try:
            return _screenshot.render_screenshot(self.viewer_url, None, width, height,
                                                 camera=self.viewer.camera_pose("front"),
                                                 cookies=self.browser_cookies())
        finally:
            self._screenshot_lock.release()


def serve(scene: str = "heart", host: str = "127.0.0.1", port: int = 8080,
          api_port: int | None = None, headless: bool = False, token: str | None = None,
          data_dir: str | None = None, allow_hosts: tuple[str, ...] = (),
          mode: str | None = None, max_sessions: int | None = None,
          idle_minutes: float = 5.0, workers: int | None = None,
          session_prefix: str = "", token_file: str | None = None,
          admin_token: str | None = None, admin_token_file: str | None = None,
          connections_per_client: int = PER_CLIENT,
          sessions_per_client: int | None = None,
          trusted_proxies: tuple[str, ...] = (), behind_pool: bool = False) -> int:
    """Run until Ctrl-C / SIGTERM. Prints the real URL (a busy port moves to the next).

    mode: "shared" | "private" (see :mod:`tissue_app.sessions`); None: the scene file's
    ``[serve] mode``, else shared. workers: processes of a private-mode server
    (:mod:`tissue_app.workers`); None: one per core in private mode, else 1.
    session_prefix: this process's session-id prefix, behind_pool: it is a worker process
    (both set by its pool, :mod:`tissue_app.workers`)."""
    from tissue_app.workers import auto_workers, check_workers

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # the worker pool's status reads
    if not is_loopback(host):
        print(f"WARNING: binding {host}: the viewer and API are reachable from other machines; "
              "every request needs the token.", file=sys.stderr)
    srv = TissueServer(scene, host, port, api_port, token=token, data_dir=data_dir,
                       allow_hosts=allow_hosts, mode=mode or "shared",
                       max_sessions=max_sessions, idle_minutes=idle_minutes,
                       session_prefix=session_prefix, token_file=token_file,
                       admin_token=admin_token, admin_token_file=admin_token_file,
                       connections_per_client=connections_per_client,
                       sessions_per_client=sessions_per_client,
                       trusted_proxies=trusted_proxies, behind_pool=behind_pool)
    logging.getLogger("websockets.server").setLevel(logging.WARNING)  # viser's inner port
    for handler in logging.getLogger().handlers:  # no log line may carry a token
        handler.addFilter(RedactTokens(srv.token, srv.admin_token))
    if mode is None:
        srv.mode = srv.prepare().simulation.scene.serve.mode
    srv.workers = (auto_workers() if srv.mode == "private" else 1) if workers is None \
        else workers
    check_workers(srv.workers, srv.mode)
    srv.start()
    print(f"viewer: {srv.viewer_url}", flush=True)
    print(f"api:    {srv.api_url}api  (its documentation: {srv.api_url}docs)", flush=True)
    print(f"mode:   {srv.mode} (max {srv.max_sessions} sessions per process, "
          f"{srv.workers} process{'es' if srv.workers > 1 else ''}, idle ones released after "
          f"{srv.idle_minutes:g} min)", flush=True)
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

