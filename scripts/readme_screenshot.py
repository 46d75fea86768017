"""Render the pictures of the README and docs/viewer.md: the heart scene with a drag held (side and front view, GUI
shown) and the plots panel, as a new user sees them in the browser.

    .venv/bin/python scripts/readme_screenshot.py [OUT_DIR]   # default docs/

Writes ``screenshot.png`` (side view), ``screenshot_front.png`` and ``screenshot_plots.png``.
Starts the app's server (no REST API) at 1280 x 800 (the default page), pauses playback at
frame 120 and holds a drag at the patch's centre exactly as a 150 px mouse pull to the
right would make it (the pointer on the camera-facing plane through the grab point, the
camera position for the lift), then takes page screenshots in headless Chromium.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from tissue_app.rendering.chromium import (
    hide_overlays,
    launch_context,
    route_local_only,
    viewer_url,
)
from tissue_app.rendering.chromium import wait_for_scene_ready as ready
from tissue_app.rendering.shots import hold_pull
from tissue_app.server import TissueServer

W, H = 1280, 800
PULL_PX = 150.0


def _shot(ctx, srv, pose, out: Path, *, plots: bool = False) -> None:
    page = ctx.new_page()
    page.route("**/*", route_local_only)
    page.goto(viewer_url(srv.login_url(), **pose.url_params()), wait_until="load",
              timeout=90_000)
    hide_overlays(page)
    ready(page, 120)
    if plots:
        # fold the other open folders so the three plots fit in the panel
        for folder in ("Playback", "Geometry", "Interaction", "Plots"):
            page.get_by_text(folder, exact=True).first.click()
            page.wait_for_timeout(500)
        page.wait_for_timeout(3000)  # a few plot updates
        # the Plots folder at the top of the panel: its three charts in view
        page.get_by_text("Plots", exact=True).first.evaluate(
            "(e) => e.scrollIntoView({block: 'start'})")
    page.wait_for_timeout(2000)  # software WebGL draws a few frames per second
    png = page.screenshot(timeout=180_000)
    page.close()
    _save_small(png, out)
    print(f"wrote {out.resolve()} ({out.stat().st_size // 1024} kB)")


def _save_small(png: bytes, out: Path) -> None:
    """The page screenshot as a 256-colour PNG (dithered): 70-140 kB instead of 190-380 kB
    for the repository, the picture the same to the eye."""
    import io

    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        q = im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT,
                                       dither=Image.Dither.FLOYDSTEINBERG)
    q.save(out, optimize=True)


def main(out_dir: str = "docs") -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    srv = TissueServer("heart", port=8180).start()
    try:
        with launch_context(W, H) as ctx:
            for view, name in (("side", "screenshot.png"), ("front", "screenshot_front.png")):
                srv.loop.call(lambda sim: sim.end_all_drags())
                srv.viewer.set_view(view)
                pose = srv.viewer.camera_pose(view)
                hold_pull(srv, pose, PULL_PX, H, drag_id="readme")
                time.sleep(2.0)  # the tissue follows the pull
                _shot(ctx, srv, pose, out / name)
            _shot(ctx, srv, srv.viewer.camera_pose("front"), out / "screenshot_plots.png",
                  plots=True)
    finally:
        srv.stop()


if __name__ == "__main__":
    main(*sys.argv[1:])
