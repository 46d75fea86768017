"""Real browser renders of the viewer (headless Chromium, software WebGL).

:func:`render_screenshot` opens a running viewer URL, waits until the tissue
mesh is drawn with its texture, and writes a PNG in which nothing covers the
tissue: by default the 3D canvas only (read back from WebGL, so no DOM
overlay can be in it); ``mode="page"`` keeps the page (GUI panel optional)
but hides viser's "software WebGL" notification.

It renders a URL and knows nothing of the server: ``tissue screenshot``
(:func:`tissue_app.rendering.shots.screenshot_scene`, one browser for many shots) and
``GET /api/screenshot.png``
(:meth:`tissue_app.server.TissueServer.screenshot_png`) start or own the server
and call it (one direction only: server -> screenshot -> browser).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

from tissue.data.files import write_file_bytes
from tissue_app.rendering.chromium import (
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
    cookies: list[dict] | None = None,
) -> bytes:
    """Render the viewer at ``url`` to a ``width`` x ``height`` PNG; return its bytes.

    Args:
        url: the viser server's HTTP URL (e.g. ``http://127.0.0.1:8080/``).
        out_path: where to write the PNG (parent directories are created);
            None to only return the bytes.
        mode: ``"canvas"`` - the WebGL canvas alone; ``"page"`` - a page
            screenshot with notifications hidden (and the GUI panel too unless
            ``show_gui``).
        camera: optional pose with ``url_params()`` (``tissue_app.viewer.camera.CameraPose``)
            passed as viser's ``initialCameraPosition/LookAt/Up`` URL parameters
            (they take priority over the server's initial camera).
        mesh_name / textured: what :func:`tissue_app.rendering.chromium.wait_for_scene_ready`
            waits for.
        timeout: seconds for page load plus scene readiness.
        settle: extra seconds after readiness (software WebGL draws a few
            frames per second).
        context: reuse a browser context from ``tissue_app.rendering.chromium.launch_context``.
        cookies: added to the browser first (the server's login cookie).

    Raises TimeoutError when the scene does not become ready, FileNotFoundError
    when Chromium is missing.
    """
    params = camera.url_params() if camera is not None else {}
    full_url = viewer_url(url, **params)
    t0 = time.perf_counter()
    with headless_page(full_url, width, height, context=context, timeout=timeout,
                       cookies=cookies) as page:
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
        write_file_bytes(out, png)
    return png
