"""Headless Chromium for the viewer: screenshots, the screenshot API and browser tests.

Drives Debian's ``/usr/bin/chromium`` through Playwright (never ``playwright
install``: the browser comes from the system package). The launch flags are the
ones measured to render WebGL here (software rendering through ANGLE +
SwiftShader, see the project's design notes). Every launch gets a fresh
temporary user-data directory, and page URLs get ``?fixedDpr=1`` so a
screenshot is exactly ``width x height`` pixels.

What the page exposes (viser 1.1.1 client, pinned):

- ``window.__viserMutable.nodeRefFromName[name]`` - the THREE.Object3D of a
  scene node (the client's own end-to-end test hook),
- ``window.__viserTestpoints.rendererInfo`` - three.js ``renderer.info``
  (``render.frame`` counts drawn frames),
- ``window.__tissueTexture`` - installed by the texture keeper (``app/viewer/texture_carrier.py``, see
  ``static/viewer_texture.js``): per-mesh texture-attachment state and draw
  statistics.

The viser client shows a "Software WebGL rendering detected" notification in
the top left under SwiftShader; :func:`hide_overlays` hides notifications (and,
optionally, the GUI panel) with a style sheet so screenshots show the tissue
only.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import time
import uuid
from collections.abc import Iterator
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from tissue_app.viewer import MESH_NAME as DEFAULT_MESH_NAME

CHROMIUM_PATH = "/usr/bin/chromium"

#: Measured to give working (software) WebGL in headless Chromium here.
CHROMIUM_FLAGS: tuple[str, ...] = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
)


#: Hides viser's notification stack (the software-WebGL notice sits top left).
_HIDE_NOTIFICATIONS_CSS = """
.mantine-Notifications-root, [class*="mantine-Notifications-root"] {
  display: none !important;
}
"""
def chromium_available(path: str = CHROMIUM_PATH) -> bool:
    """True when the system Chromium binary exists and is executable."""
    return shutil.which(path) is not None


def viewer_url(url: str, **params: str | int | float) -> str:
    """``url`` with ``fixedDpr=1`` (and any extra query ``params``) added.

    Values already in the URL are kept unless overridden by ``params``;
    sequences such as camera vectors must already be formatted ``"x,y,z"``.
    """
    parts = urlsplit(url)
    query = dict(parse_qsl(parts.query, keep_blank_values=True))
    query.setdefault("fixedDpr", "1")
    for key, value in params.items():
        query[key] = str(value)
    # viser reads e.g. initialCameraPosition=1,2,3 unescaped; keep commas readable.
    return urlunsplit(parts._replace(query=urlencode(query, safe=",")))


@contextlib.contextmanager
def launch_context(
    width: int = 1280,
    height: int = 800,
    *,
    executable_path: str = CHROMIUM_PATH,
    extra_args: tuple[str, ...] = (),
) -> Iterator[Any]:
    """A Playwright persistent browser context on a fresh temporary profile.

    Yields a ``playwright.sync_api.BrowserContext`` (one Chromium process);
    open pages with ``context.new_page()``. The profile directory is deleted
    on exit. Raises ``FileNotFoundError`` when Chromium is missing.
    """
    if not chromium_available(executable_path):
        raise FileNotFoundError(
            f"Chromium not found at {executable_path!r}: install Debian's 'chromium' "
            "package (never `playwright install`)."
        )
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="tissue-chromium-")
    try:
        with sync_playwright() as pw:
            context = pw.chromium.launch_persistent_context(
                profile,
                executable_path=executable_path,
                headless=True,
                args=[*CHROMIUM_FLAGS, *extra_args],
                viewport={"width": int(width), "height": int(height)},
                device_scale_factor=1,
                service_workers="block",
            )
            try:
                yield context
            finally:
                context.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


@contextlib.contextmanager
def headless_page(
    url: str,
    width: int = 1280,
    height: int = 800,
    *,
    context: Any = None,
    block_external: bool = True,
    timeout: float = 30.0,
    cookies: list[dict] | None = None,
) -> Iterator[Any]:
    """Open ``url`` (with ``?fixedDpr=1``) in headless Chromium; yield the Page.

    ``context``: reuse an existing browser context (from :func:`launch_context`)
    instead of launching a browser; the page is closed on exit either way.
    ``block_external``: abort every request that does not go to 127.0.0.1 /
    localhost / ::1 (the viewer must work offline). ``timeout`` in seconds for
    the page load. ``cookies``: added to the context first (Playwright's cookie dicts: the
    server's login cookie, so no token ever sits in a URL an error message may show). The
    caller then usually calls :func:`wait_for_scene_ready`.
    """
    with contextlib.ExitStack() as stack:
        if context is None:
            context = stack.enter_context(launch_context(width, height))
        if cookies:
            context.add_cookies(cookies)
        page = context.new_page()
        stack.callback(_close_quietly, page)
        page.set_viewport_size({"width": int(width), "height": int(height)})
        if block_external:
            page.route("**/*", route_local_only)
        page.goto(viewer_url(url), wait_until="load", timeout=timeout * 1000.0)
        yield page


def _close_quietly(page: Any) -> None:
    with contextlib.suppress(Exception):
        page.close()


def is_local_url(url: str) -> bool:
    """True for URLs served from this machine (or inline data / blob URLs)."""
    parts = urlsplit(url)
    if parts.scheme in ("data", "blob", "about", "chrome-error"):
        return True
    return parts.hostname in ("127.0.0.1", "localhost", "::1")


def route_local_only(route: Any) -> None:
    """Playwright route handler: continue local requests (:func:`is_local_url`), abort others."""
    if is_local_url(route.request.url):
        route.continue_()
    else:
        route.abort()


_READY_JS = """
(args) => {
  const vm = window.__viserMutable;
  if (!vm || !vm.nodeRefFromName) return false;
  const root = vm.nodeRefFromName[args.name];
  if (!root) return false;
  let mesh = null;
  root.traverse((o) => {
    if (mesh === null && o.isMesh && o.material && o.material.isMeshStandardMaterial) mesh = o;
  });
  if (mesh === null || !mesh.geometry.attributes.position) return false;
  if (args.textured) {
    const uv = mesh.geometry.attributes.uv;
    const pos = mesh.geometry.attributes.position;
    if (!mesh.material.map || !uv || uv.count !== pos.count) return false;
    if (!mesh.material.map.image) return false;
  }
  if (args.textured) {
    // With the texture keeper installed, also require its own verdict.
    const K = window.__tissueTexture;
    const st = K && K.stats[args.name];
    if (st && !st.attached) return false;
  }
  // Require frames drawn after the mesh (and texture) were first seen in
  // place during THIS wait (args.token is unique per call).
  const info = window.__viserTestpoints && window.__viserTestpoints.rendererInfo;
  const frame = info ? info.render.frame : 0;
  const marks = (window.__tissueReadyMarks = window.__tissueReadyMarks || {});
  if (marks[args.token] === undefined) marks[args.token] = frame;
  if (typeof vm.requestRender === "function") vm.requestRender();
  return frame >= marks[args.token] + args.frames;
}
"""


#: The stages of :func:`wait_for_scene_ready`, in order: the viser client has booted (its
#: test hook exists), the scene replay has created the mesh node, the mesh is drawable
#: (textured when asked), and frames were drawn with it.
READY_STAGES = ("client", "mesh", "texture", "drawn")

_CLIENT_JS = "() => !!(window.__viserMutable && window.__viserMutable.nodeRefFromName)"
_NODE_JS = "(name) => !!window.__viserMutable.nodeRefFromName[name]"


def wait_for_scene_ready(
    page: Any,
    timeout: float = 30.0,
    *,
    mesh_name: str = DEFAULT_MESH_NAME,
    textured: bool = True,
    frames: int = 1,
    stages: dict[str, float] | None = None,
) -> float:
    """Block until the viewer has drawn the mesh ``mesh_name``; return seconds waited.

    Ready means: the scene node exists in the page's three.js scene graph (via
    ``window.__viserMutable.nodeRefFromName``), it holds a mesh with a
    position buffer, with ``textured`` also a ``material.map`` with a decoded
    image and a UV attribute of matching length, and ``frames`` further
    frames were drawn after that (three.js ``renderer.info.render.frame``;
    the counter is read between frames, so one frame is a complete draw in
    the canvas, which keeps its drawing buffer).
    ``stages``: a dict that receives the seconds each of :data:`READY_STAGES` took
    (the page is polled every 50 ms: a real readiness signal, no fixed sleeps).
    Raises ``TimeoutError`` (with the page's state and the stage) after ``timeout`` s.
    """
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    t0 = time.perf_counter()
    steps = (
        ("client", _CLIENT_JS, None),
        ("mesh", _NODE_JS, mesh_name),
        ("texture", _READY_JS, {"name": mesh_name, "textured": bool(textured), "frames": 0,
                                "token": uuid.uuid4().hex}),
        ("drawn", _READY_JS, {"name": mesh_name, "textured": bool(textured),
                              "frames": int(frames), "token": uuid.uuid4().hex}),
    )
    t_stage = t0
    for stage, js, arg in steps:
        left = max(0.05, timeout - (time.perf_counter() - t0))
        try:
            page.wait_for_function(js, arg=arg, timeout=left * 1000.0, polling=50)
        except PlaywrightTimeout as exc:
            state = mesh_state(page, mesh_name)
            raise TimeoutError(
                f"viewer scene not ready after {timeout:.1f} s (waiting for {stage!r}): "
                f"mesh {mesh_name!r} state {state}"
            ) from exc
        now = time.perf_counter()
        if stages is not None:
            stages[stage] = now - t_stage
        t_stage = now
    return time.perf_counter() - t0


_MESH_STATE_JS = """
(name) => {
  const vm = window.__viserMutable;
  const out = {viser: !!vm, node: false, mesh: false, vertices: 0, uv: 0, map: false,
               mapImage: false, mapWidth: 0, mapHeight: 0, visible: false,
               frame: -1, keeper: null};
  const info = window.__viserTestpoints && window.__viserTestpoints.rendererInfo;
  if (info) out.frame = info.render.frame;
  if (!vm || !vm.nodeRefFromName) return out;
  const root = vm.nodeRefFromName[name];
  if (!root) return out;
  out.node = true;
  let mesh = null;
  root.traverse((o) => {
    if (mesh === null && o.isMesh && o.material && o.material.isMeshStandardMaterial) mesh = o;
  });
  if (mesh === null) return out;
  out.mesh = true;
  let vis = true;
  for (let o = mesh; o; o = o.parent) { if (!o.visible) vis = false; }
  out.visible = vis;
  const g = mesh.geometry;
  out.vertices = g.attributes.position ? g.attributes.position.count : 0;
  out.uv = g.attributes.uv ? g.attributes.uv.count : 0;
  const map = mesh.material.map;
  out.map = !!map;
  if (map && map.image) {
    out.mapImage = true;
    out.mapWidth = map.image.width || 0;
    out.mapHeight = map.image.height || 0;
  }
  const K = window.__tissueTexture;
  if (K && K.stats[name]) {
    const s = K.stats[name];
    out.keeper = {attached: s.attached, renders: s.renders, updates: s.updates, key: s.key,
                  untexturedRenders: s.untexturedRenders};
  }
  return out;
}
"""


def mesh_state(page: Any, mesh_name: str = DEFAULT_MESH_NAME) -> dict:
    """The three.js state of the viewer mesh as the page sees it (a plain dict).

    Keys: ``viser`` (client hook present), ``node``, ``mesh``, ``visible``,
    ``vertices`` (position count), ``uv`` (uv count, 0 when absent), ``map``
    (material has a texture), ``mapImage``, ``mapWidth``, ``mapHeight``,
    ``frame`` (frames drawn), ``keeper`` (texture keeper stats or None).
    """
    return page.evaluate(_MESH_STATE_JS, mesh_name)


_HIDE_GUI_JS = """
() => {
  // Hide every element that is neither an ancestor nor a descendant of the
  // 3D canvas (the GUI panel, title bar, notifications), independent of the
  // client's hashed class names.
  const vm = window.__viserMutable;
  const canvas = vm && vm.canvas;
  if (!canvas) return 0;
  let hidden = 0;
  for (let node = canvas; node && node !== document.body; node = node.parentElement) {
    const parent = node.parentElement;
    if (!parent) break;
    for (const sib of parent.children) {
      if (sib === node || sib.tagName === "CANVAS" || sib.contains(vm.canvas2d)) continue;
      if (sib.tagName === "STYLE" || sib.tagName === "SCRIPT") continue;
      sib.style.setProperty("visibility", "hidden", "important");
      hidden += 1;
    }
  }
  return hidden;
}
"""


def hide_overlays(page: Any, *, gui: bool = False) -> None:
    """Hide viser's notifications (the software-WebGL notice) and optionally the GUI.

    Notifications: a style sheet on ``.mantine-Notifications-root``. ``gui=True``
    also hides everything outside the 3D canvas's own ancestor chain (control
    panel, title bar). Nothing is removed, so the viewer keeps working.
    """
    page.add_style_tag(content=_HIDE_NOTIFICATIONS_CSS)
    if gui:
        page.evaluate(_HIDE_GUI_JS)


_CANVAS_JS = """
(bg) => {
  const vm = window.__viserMutable;
  if (!vm || !vm.canvas) return null;
  // viser creates its WebGL context with preserveDrawingBuffer: true, so the
  // last drawn frame can be read back at any time. Composited over an opaque
  // background here, in the page (a 2D canvas), so Python gets the final PNG.
  const src = vm.canvas;
  const out = document.createElement("canvas");
  out.width = src.width;
  out.height = src.height;
  const g = out.getContext("2d");
  g.fillStyle = bg;
  g.fillRect(0, 0, out.width, out.height);
  g.drawImage(src, 0, 0);
  return out.toDataURL("image/png");
}
"""


def canvas_png(page: Any, background: tuple[int, int, int] = (255, 255, 255)) -> bytes:
    """PNG bytes of the 3D canvas only (what WebGL drew; no DOM overlay at all).

    Transparent pixels are composited over ``background`` (RGB 0-255) in the page, which
    also encodes the PNG (RGBA, alpha 255 everywhere; decoding and re-encoding it in
    Python cost 0.3 s per 1280 x 800 shot). Raises RuntimeError when the page has no
    viser canvas.
    """
    import base64

    r, g, b = (int(c) for c in background)
    data_url = page.evaluate(_CANVAS_JS, f"rgb({r},{g},{b})")
    if not data_url or "," not in data_url:
        raise RuntimeError("page has no viser canvas to read back")
    return base64.b64decode(data_url.split(",", 1)[1])
