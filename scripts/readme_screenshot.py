"""Render docs/screenshot.png for the README: the heart scene being dragged, GUI visible.

    .venv/bin/python scripts/readme_screenshot.py [OUT.png]

Starts the app's server (no REST API), pauses playback at frame 120, pulls an interior
particle out of the surface (towards the viewer's side, seen from the side view) with a drag posted to the simulation (as a mouse drag would),
and takes a page screenshot in headless Chromium with the control panel shown.
"""

import sys
import time
from pathlib import Path

import numpy as np

from tissue_app.screenshot import render_screenshot
from tissue_app.server import TissueServer


def main(out: str = "docs/screenshot.png") -> None:
    srv = TissueServer("heart", port=8180).start()
    try:
        camera = srv.viewer.camera_pose("side")

        def pull(sim) -> None:
            sim.set_playback(playing=False, frame=120)
            p = sim.state.x[6 * sim.shape[1] + 7]
            normals = sim.display.operator.normals(sim.model.lattice(sim.model.rest))
            n = normals.reshape(-1, 3).mean(axis=0)
            n *= np.sign(n @ (camera.position - p)) / np.linalg.norm(n)  # out, viewer's side
            sim.begin_drag("readme", p, target=p + 3.0 * n)

        srv.session.call(pull)
        time.sleep(2.0)
        render_screenshot(srv.login_url(), out, 1280, 760, mode="page", show_gui=True,
                          camera=camera, settle=1.5)
    finally:
        srv.stop()
    print(f"wrote {Path(out).resolve()}")


if __name__ == "__main__":
    main(*sys.argv[1:])
