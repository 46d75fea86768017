"""Fixtures for the browser tests: a streaming demo viewer and headless Chromium pages.

Skip rule: tests marked ``browser`` are skipped ONLY when /usr/bin/chromium is
missing AND the environment variable CI is unset. Under CI they run, and fail
when Chromium is missing.

One viser server and one Chromium process per test module (module-scoped
fixtures); the software-WebGL page load costs ~3-5 s, so pages are shared
where a test does not need its own.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
from dataclasses import dataclass, field

import numpy as np
import pytest
import timing

from tissue_app.rendering.chromium import (
    chromium_available,
    launch_context,
    route_local_only,
    viewer_url,
    wait_for_scene_ready,
)
from tissue_app.viewer.mesh import TissueViewer
from tissue_app.viewer.viser_server import create_server, server_url
from tissue_tools.viewer_demo import DemoStreamer, demo_texture, grid_surface, grid_topology

VIEW_W, VIEW_H = 800, 560
#: Extra pages are smaller: software WebGL cost grows with the pixel count.
SMALL_W, SMALL_H = 640, 448
RESOLUTION = 64
#: seconds a page may take to show the textured scene on the reference machine (idle share of
#: this 2-core VM: ~3-5 s; the margin covers a burst of other work)
READY_S = 45.0


def pytest_collection_modifyitems(config, items):
    if chromium_available() or os.environ.get("CI"):
        return
    skip = pytest.mark.skip(reason="/usr/bin/chromium missing (and CI unset)")
    for item in items:
        if item.get_closest_marker("browser") is not None:
            item.add_marker(skip)


def free_port() -> int:
    """A port that was free a moment ago (viser moves to +1 if it is taken meanwhile)."""
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class DragLog:
    """Thread-safe record of drag callbacks: (client_id, phase, hit (3,), pointer (3,))."""

    events: list[tuple[int, str, np.ndarray, np.ndarray]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    changed: threading.Condition = field(init=False)

    def __post_init__(self) -> None:
        self.changed = threading.Condition(self.lock)

    def __call__(self, client_id: int, phase: str, hit: np.ndarray, pointer: np.ndarray) -> None:
        with self.changed:
            self.events.append((client_id, phase, hit.copy(), pointer.copy()))
            self.changed.notify_all()

    def clear(self) -> None:
        with self.lock:
            self.events.clear()

    def wait_for_phase(self, phase: str, timeout: float) -> bool:
        with self.changed:
            return self.changed.wait_for(
                lambda: any(e[1] == phase for e in self.events), timeout=timeout
            )

    def snapshot(self) -> list[tuple[int, str, np.ndarray, np.ndarray]]:
        with self.lock:
            return list(self.events)


@dataclass
class DemoApp:
    """A running server + TissueViewer + streaming thread."""

    server: object
    viewer: TissueViewer
    streamer: DemoStreamer
    url: str
    drags: DragLog


def start_demo(*, attach_texture: bool = True, fps: float = 60.0) -> DemoApp:
    """Start a server on a free local port streaming the wavy demo grid."""
    server = create_server("127.0.0.1", free_port())
    faces, uv = grid_topology(RESOLUTION)
    drags = DragLog()
    viewer = TissueViewer(
        server,
        faces,
        uv,
        demo_texture(),
        grid_surface(RESOLUTION, 0.0),
        on_drag=drags,
        attach_texture=attach_texture,
    )
    viewer.set_view("front")
    streamer = DemoStreamer(viewer, RESOLUTION, fps).start()
    return DemoApp(server, viewer, streamer, server_url(server), drags)


def stop_demo(app: DemoApp) -> None:
    app.streamer.stop()
    app.server.stop()


def start_logged_server(*, token: str | None = None):
    """`tissue serve`'s server (heart scene, a free port) whose ``drag_log`` records every
    drag phase viser delivered, as (client_id, phase, hit (3,), pointer (3,))."""
    from tissue_app.server import TissueServer

    srv = TissueServer("heart", port=free_port(), token=token).start()
    srv.drag_log = []

    def logged(client_id, phase, hit, pointer):
        srv.drag_log.append((client_id, phase, hit.copy(), pointer.copy()))
        srv.view.on_drag(client_id, phase, hit, pointer)

    srv.viewer.set_drag_callback(logged)
    return srv


@pytest.fixture(scope="module")
def demo_app():
    """Module-wide demo viewer streaming a moving textured surface at 60 fps."""
    app = start_demo()
    try:
        yield app
    finally:
        stop_demo(app)


@pytest.fixture(scope="module")
def bare_demo_app():
    """Module-wide demo viewer WITHOUT the texture keeper (negative controls), its
    streamer paused: a test resumes it while it needs the surface moving."""
    app = start_demo(attach_texture=False)
    app.streamer.pause()
    try:
        yield app
    finally:
        stop_demo(app)


@pytest.fixture(scope="module")
def browser_context(demo_app, bare_demo_app):
    """One headless Chromium (persistent context, fresh profile) per module.

    Started after the demo servers, so it is closed before they stop: a running Chromium
    keeps an idle pre-connected socket to a server it visited a moment ago, and viser's
    stop() waits on that socket's handshake (6 s a server)."""
    with launch_context(VIEW_W, VIEW_H) as ctx:
        yield ctx


@dataclass
class PageRecord:
    """A page plus every request URL and websocket URL it made."""

    page: object
    requests: list[str]
    websockets: list[str]


def open_page(
    context,
    url: str,
    *,
    textured: bool = True,
    timeout: float | None = None,
    size: tuple[int, int] = (VIEW_W, VIEW_H),
) -> PageRecord:
    """Open ``url`` in a new page of ``context``, recording requests, and wait until ready
    (``timeout`` default: 45 s on the reference machine, scaled by tests/timing.py)."""
    timeout = timing.limit(READY_S) if timeout is None else timeout
    page = context.new_page()
    page.set_viewport_size({"width": size[0], "height": size[1]})
    requests: list[str] = []
    websockets: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    page.on("websocket", lambda ws: websockets.append(ws.url))
    page.on("worker", lambda w: requests.append(w.url))
    # Abort anything non-local (it is recorded first and fails the offline test).
    page.route("**/*", route_local_only)
    page.goto(viewer_url(url), wait_until="load", timeout=timeout * 1000.0)
    wait_for_scene_ready(page, timeout, textured=textured)
    return PageRecord(page, requests, websockets)


@pytest.fixture(scope="module")
def page_record(browser_context, demo_app):
    """The module's main page on the demo viewer, scene ready (texture attached)."""
    rec = open_page(browser_context, demo_app.url)
    try:
        yield rec
    finally:
        with contextlib.suppress(Exception):
            rec.page.close()


@pytest.fixture(scope="module")
def page(page_record):
    return page_record.page


#: Every vertex the page draws, (3 V,) (the tissue's surface mesh, as the browser holds it).
ALL_POSITIONS_JS = """
() => {
  const root = window.__viserMutable.nodeRefFromName["/tissue/surface"];
  let mesh = null;
  root.traverse((o) => { if (!mesh && o.isMesh) mesh = o; });
  return Array.from(mesh.geometry.attributes.position.array);
}
"""
