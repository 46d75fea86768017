"""``tissue serve``: the viewer (viser) and the REST API (FastAPI) behind one port.

The public ``--host:--port`` is one ASGI app (:mod:`tissue_app.web.gateway`): the REST API
under ``/api``, the viewer's files, and a websocket proxy to viser, which listens on
127.0.0.1 on a port of its own and accepts only the front's connections. The front
checks Host, Origin and the token before anything reaches the API or viser.

Threads: viser's own (websocket server, GUI callbacks), uvicorn's (the front),
and one simulation thread per session (:class:`tissue_app.runtime.loop.SimulationLoop`)
that steps its scene and streams its mesh. Callbacks only post commands.

Sessions (:mod:`tissue_app.runtime.sessions`): ``--mode shared`` shows the ``default`` session
to every browser on viser's shared scene and GUI; ``--mode private`` gives every browser
tab a session of its own on that tab's ``client.scene`` / ``client.gui``
(:class:`tissue_app.viewer.view.TissueView`); ``--mode class`` shows the lecturer's
(``default``) session read-only on every student tab until the student takes a copy of their
own (:mod:`tissue_app.runtime.classroom`, :mod:`tissue_app.viewer.classtabs`).
"""

from __future__ import annotations

import contextlib
import faulthandler
import gc
import io
import ipaddress
import logging
import os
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
from tissue_app.rendering import capture as _screenshot
from tissue_app.runtime.loop import SimulationLoop
from tissue_app.runtime.workers import UPSTREAM_ENV
from tissue_app.serve_settings import DEFAULTS, ServeSettings
from tissue_app.web.api import create_api
from tissue_app.web.connections import (
    FD_RESERVE,
    HEADER_TIMEOUT_S,
    ConnectionLimits,
    guarded_protocols,
    parse_networks,
    raise_file_limit,
)
from tissue_app.web.context import TOKEN_HOWTO, AppContext, ScreenshotBusy, Settings, resolve_tokens
from tissue_app.web.gateway import COOKIE_NAME, Policy, RedactTokens, allowed_hosts
from tissue_app.web.proxy import (
    CLIENT_MAX_MESSAGE,
    PING_INTERVAL_S,
    PING_TIMEOUT_S,
    add_viewer_routes,
    guard_upstream,
    upstream_identity,
)

log = logging.getLogger("tissue.server")

#: ``GET /api/screenshot.png``: one render at a time; a second request waits this long.
SCREENSHOT_WAIT_S = 2.0
#: an idle keep-alive connection is closed after this long (s)
KEEP_ALIVE_S = 5.0
#: ``stop()`` (SIGTERM, Ctrl-C) ends the server within about this long (s)
STOP_BUDGET_S = 2.5
#: on stop, requests still running get this long before the front closes them (s)
GRACE_S = 1.0
#: a process still alive this long after SIGTERM / Ctrl-C writes every thread's stack to
#: stderr and exits with code 1 (a thread blocked somewhere must not keep it alive) (s)
EXIT_DEADLINE_S = 10.0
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
    ignored (the API is served on ``port``). ``mode``: "shared" | "private" | "class", with
    ``max_sessions`` and ``idle_minutes`` (:mod:`tissue_app.runtime.sessions`)."""

    def __init__(self, scene: str = "heart", settings: ServeSettings | None = None,
                 **options) -> None:
        """``settings`` (default :data:`~tissue_app.serve_settings.DEFAULTS`), with ``options``
        (ServeSettings fields, e.g. ``port=0, mode="private"``) replacing its values."""
        from tissue_app.runtime.sessions import check_limits
        from tissue_app.runtime.workers import PREFIX_RE, check_workers

        st = (settings or DEFAULTS).replace(**options)
        self.settings = st
        host, port, api_port, allow_hosts = st.host, st.port, st.api_port, st.allow_hosts
        mode, max_sessions, idle_minutes = st.mode or "shared", st.max_sessions, st.idle_minutes
        workers, session_prefix = st.workers or 1, st.session_prefix
        connections_per_client, sessions_per_client = st.connections_per_client, \
            st.sessions_per_client
        data_dir = st.data_dir
        token, admin_token = resolve_tokens(st.token, st.token_file, st.admin_token,
                                            st.admin_token_file)
        if isinstance(connections_per_client, bool) or \
                not isinstance(connections_per_client, int) or \
                not 1 <= connections_per_client <= 10_000:
            raise ParameterError(f"--connections-per-client {connections_per_client!r}: "
                                 "expected 1..10000")
        check_limits(mode, max_sessions, idle_minutes, sessions_per_client)
        check_workers(workers, mode)
        if mode == "class":
            from tissue_app.runtime.classroom import check_class_tokens

            check_class_tokens(token, admin_token)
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
        self.behind_pool = st.behind_pool
        self.journal_dir = st.journal_dir
        self.trusted_proxies = parse_networks(st.trusted_proxies)
        self.data_dir = ddir
        self.mode, self.max_sessions, self.idle_minutes = mode, max_sessions, idle_minutes
        self.workers, self.session_prefix = workers, session_prefix
        self.pool = None  # the WorkerPool of a --workers N server, from start()
        self.sessions = None  # the SessionManager, from start()
        self.classroom = None  # class mode: the Classroom (the lecturer's session), from start()
        self.view = None  # shared mode: the TissueView on viser's shared scene / GUI
        self.viewer = self.gui = None  # shared mode: that view's viewer and control panel
        self.viewer_url = ""
        self.api_url = ""
        self.upstream_url = ""  # a worker's viser port, for its pool's front (from start())
        self.api = None  # the front's ASGI app (FastAPI), from start()
        self._uvicorn = None
        self._front_thread: threading.Thread | None = None
        self._screenshot_lock = threading.Lock()
        self.loop: SimulationLoop | None = None

    # ------------------------------------------------------------------ lifecycle
    def prepare(self) -> SimulationLoop:
        """Build the simulation and its (not yet running) session; user errors surface
        here, before any port opens."""
        if self.loop is None:
            sim = build_simulation(self.scene_spec)
            self.loop = SimulationLoop(sim, fps=sim.scene.playback.fps)
        return self.loop

    def start(self) -> TissueServer:
        from tissue_app.runtime.sessions import SessionManager
        from tissue_app.viewer.texture_carrier import texture_carrier_glb
        from tissue_app.viewer.viser_server import create_server

        self.prepare()
        # The front proves itself to viser with this (viser listens on loopback only); a
        # worker's comes from its pool, whose front then connects the worker's tabs here.
        pooled = os.environ.get(UPSTREAM_ENV, "") if self.behind_pool else ""
        self.upstream_secret = secret = pooled or secrets.token_urlsafe(32)
        self.viser = create_server("127.0.0.1", 0)  # loopback, a free port: the front's upstream
        self.upstream_url = f"ws://127.0.0.1:{self.viser.get_port()}/" if pooled else ""
        guard_upstream(self.viser, secret)
        self._texture = texture_carrier_glb(load_texture())  # encoded once for every tab
        self.sessions = SessionManager(build_simulation, self.scene_spec, mode=self.mode,
                                       max_sessions=self.max_sessions,
                                       idle_minutes=self.idle_minutes, show=self._show,
                                       id_prefix=self.session_prefix,
                                       sessions_per_client=self.sessions_per_client,
                                       notify=lambda *a: self.tabs.notify(*a),
                                       journal=self._journal())
        self.tabs = self._tabs()
        default = self.sessions.start(self.loop)
        self.sessions.restore(self._restorable_scene)  # before the front answers anyone
        if self.mode == "shared":
            # One tissue for every browser, on the shared (replayed) scene and GUI.
            self.view = default.views[-1] = self._show(self.viser, default)
            self.viewer, self.gui = self.view.viewer, self.view.gui
        else:
            self.viser.on_client_connect(self.tabs.connect)
            self.viser.on_client_disconnect(self.tabs.disconnect)
        # A key light from the viewer's side and a soft fill, so the base surface's relief
        # reads (shared by all tabs: nothing private).
        pose = self._front_pose()
        self.viser.scene.add_light_directional("/lights/key", intensity=1.6,
                                               position=tuple(pose.position - pose.look_at))
        self.viser.scene.add_light_ambient("/lights/fill", intensity=0.6)
        if self.workers > 1:
            from tissue_app.runtime.workers import WorkerPool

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

    def _tabs(self):
        """The tabs of viser's clients: private mode's (a session per tab) or class mode's
        (the lecturer's session watched, a student's own on request)."""
        from tissue_app.viewer.tabs import Tabs

        identify = lambda cid: upstream_identity(self.viser, cid)  # noqa: E731
        if self.mode != "class":
            return Tabs(self.viser, identify, self.sessions)
        from tissue_app.runtime.classroom import Classroom
        from tissue_app.viewer.classtabs import ClassTabs
        from tissue_app.web.proxy import upstream_role

        self.classroom = Classroom(self.sessions, build_simulation)
        self.sessions.start_from = self.classroom.fork_simulation  # a student's: the lecturer's
        return ClassTabs(self.viser, identify, lambda cid: upstream_role(self.viser, cid),
                         self.classroom, self._show_class)

    def _show_class(self, target, entry, readonly: bool):
        """Class mode: session ``entry`` on a tab (``readonly``: a student watching)."""
        from tissue_app.viewer.view import TissueView

        who = ("the lecturer's: you watch it" if readonly else
               "the lecturer's: every student's tab watches it" if entry.id == "default"
               else "your own")
        return TissueView(target, entry.loop, self._texture, readonly=readonly,
                          label=f"**session** `{entry.id}` (class, {who})")

    def _journal(self):
        """A worker process's session journal (private mode with ``--journal-dir``), else None."""
        if not self.journal_dir or self.mode != "private":
            return None
        from tissue_app.runtime.journal import SessionJournal

        return SessionJournal(self.journal_dir, self.session_prefix)

    def _restorable_scene(self, spec: str) -> bool:
        """Whether a journal record's scene is one this server may load: its own, a built-in
        one, or a file in its data directory (what ``POST /scene`` accepts)."""
        from tissue.scene import builtin_scene_names, builtin_scene_path

        names = builtin_scene_names()
        if spec in names or spec == str(self.scene_spec):
            return True
        try:
            target = Path(spec).resolve()
            known = {builtin_scene_path(n).resolve() for n in names}
            known.add(Path(str(self.scene_spec)).resolve())
        except (OSError, ValueError):
            return False
        return target in known or (self.data_dir is not None and
                                   target.is_relative_to(self.data_dir))

    def _worker_argv(self) -> list[str]:
        """The flags a worker process gets besides host, port, mode and token."""
        argv = ["--scene", str(self.scene_spec), "--max-sessions", str(self.max_sessions),
                "--idle-minutes", repr(float(self.idle_minutes)),
                "--sessions-per-client", str(self.sessions_per_client),
                # the front forwards each tab's address: a worker counts it as the front does
                "--connections-per-client", str(self.connections_per_client)]
        return argv + (["--data-dir", str(self.data_dir)] if self.data_dir else [])

    def _front_pose(self):
        from tissue_app.viewer.camera import camera_for_surface

        sim = self.loop.simulation
        info = self.loop.latest() if self.loop.running else sim.frame_info()
        return camera_for_surface(info.vertices, sim.display.faces, "front", uv=sim.display.uv)

    def _show(self, target, entry):
        """The viewer + GUI of session ``entry`` on ``target`` (the server or one tab)."""
        from tissue_app.viewer.view import TissueView

        return TissueView(target, entry.loop, self._texture,
                           label=f"**session** `{entry.id}` ({self.mode})")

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
        ctx = AppContext(loop=self.loop, settings=settings,
                         build_simulation=build_simulation,
                         screenshot_png=self.screenshot_png if self.mode == "shared" else None,
                         sessions=self.sessions, workers=self.pool, classroom=self.classroom)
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
        if self.loop is not None:
            self.loop.stop()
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


def serve(scene: str = "heart", settings: ServeSettings = DEFAULTS) -> int:
    """Run until Ctrl-C / SIGTERM. Prints the real URL (a busy port moves to the next).

    settings.mode None: the scene file's ``[serve] mode``, else shared; settings.workers
    None: one per core in private mode, else 1 (:mod:`tissue_app.runtime.workers`)."""
    from tissue_app.runtime.workers import auto_workers, check_workers

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # the worker pool's status reads
    host, mode, workers, headless = settings.host, settings.mode, settings.workers, \
        settings.headless
    if not is_loopback(host):
        print(f"WARNING: binding {host}: the viewer and API are reachable from other machines; "
              "every request needs the token.", file=sys.stderr)
    srv = TissueServer(scene, settings)
    logging.getLogger("websockets.server").setLevel(logging.WARNING)  # viser's inner port
    for handler in logging.getLogger().handlers:  # no log line may carry a token
        handler.addFilter(RedactTokens(srv.token, srv.admin_token))
    if mode is None:
        srv.mode = srv.prepare().simulation.scene.serve.mode
        if srv.mode == "class":  # the scene's [serve] mode: checked as --mode class is
            from tissue_app.runtime.classroom import check_class_tokens

            check_class_tokens(srv.token, srv.admin_token)
    # class mode runs in one process: the lecturer's session must be in the watchers' process
    srv.workers = (auto_workers() if srv.mode == "private" else 1) if workers is None \
        else workers
    check_workers(srv.workers, srv.mode)
    srv.start()
    # What start-up made (modules, compiled kernels, the server) stays: a full collection that
    # walked it all again stalled every session's frames ~150 ms (docs/classroom.md)
    gc.freeze()
    print(f"viewer: {srv.viewer_url}", flush=True)
    if srv.upstream_url:  # a worker: its pool's front connects its tabs to viser there
        print(f"upstream: {srv.upstream_url}", flush=True)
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
        exit_guard(EXIT_DEADLINE_S)
        srv.stop()
        print("stopped", flush=True)
    return 0


def exit_guard(after_s: float) -> None:
    """End the process ``after_s`` seconds from now if it is still alive then (stopping, or
    the interpreter waiting for a thread at exit): every thread's stack goes to stderr, so
    the log names what held it, and the exit code is 1."""
    def guard() -> None:
        time.sleep(after_s)
        print(f"ERROR the server did not stop within {after_s:g} s; every thread's stack:",
              file=sys.stderr, flush=True)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stderr.flush()
        os._exit(1)

    threading.Thread(target=guard, name="exit-guard", daemon=True).start()
