"""Real browser renders of the viewer (headless Chromium, software WebGL).

:func:`render_screenshot` opens a running viewer URL, waits until the tissue
mesh is drawn with its texture, and writes a PNG in which nothing covers the
tissue: by default the 3D canvas only (read back from WebGL, so no DOM
overlay can be in it); ``mode="page"`` keeps the page (GUI panel optional)
but hides viser's "software WebGL" notification.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

from tissue_app.browser import (
    DEFAULT_MESH_NAME,
    canvas_png,
    headless_page,
    hide_overlays,
    viewer_url,
    wait_for_scene_ready,
)


def render_screenshot(
    url: str,
    out_path: str | Path | None,
    width: int = 1280,
    height: int = 800,
    *,
    mode: Literal["canvas", "page"] = "canvas",
    show_gui: bool = False,
    camera: Any = None,
    mesh_name: str = DEFAULT_MESH_NAME,
    textured: bool = True,
    timeout: float = 60.0,
    settle: float = 0.3,
    context: Any = None,
) -> bytes:
    """Render the viewer at ``url`` to a ``width`` x ``height`` PNG; return its bytes.

    Args:
        url: the viser server's HTTP URL (e.g. ``http://127.0.0.1:8080/``).
        out_path: where to write the PNG (parent directories are created);
            None to only return the bytes.
        mode: ``"canvas"`` - the WebGL canvas alone; ``"page"`` - a page
            screenshot with notifications hidden (and the GUI panel too unless
            ``show_gui``).
        camera: optional pose with ``url_params()`` (``tissue_app.viewer.CameraPose``)
            passed as viser's ``initialCameraPosition/LookAt/Up`` URL parameters
            (they take priority over the server's initial camera).
        mesh_name / textured: what :func:`tissue_app.browser.wait_for_scene_ready`
            waits for.
        timeout: seconds for page load plus scene readiness.
        settle: extra seconds after readiness (software WebGL draws a few
            frames per second).
        context: reuse a browser context from ``tissue_app.browser.launch_context``.

    Raises TimeoutError when the scene does not become ready, FileNotFoundError
    when Chromium is missing.
    """
    params = camera.url_params() if camera is not None else {}
    full_url = viewer_url(url, **params)
    t0 = time.perf_counter()
    with headless_page(full_url, width, height, context=context, timeout=timeout) as page:
        hide_overlays(page)
        remaining = max(1.0, timeout - (time.perf_counter() - t0))
        wait_for_scene_ready(page, remaining, mesh_name=mesh_name, textured=textured)
        if mode == "page" and not show_gui:
            hide_overlays(page, gui=True)
        if settle > 0:
            page.wait_for_timeout(settle * 1000.0)
        if mode == "canvas":
            png = canvas_png(page)
        elif mode == "page":
            png = page.screenshot(type="png")
        else:
            raise ValueError(f"mode must be 'canvas' or 'page', got {mode!r}")
    if out_path is not None:
        out = Path(out_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
    return png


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
    from tissue.errors import ParameterError
    from tissue_app.server import TissueServer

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
        render_screenshot(srv.login_url(), out, width, height,
                          camera=srv.viewer.camera_pose(view), timeout=timeout)
    finally:
        srv.stop()
    return out
