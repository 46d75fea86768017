"""Measure the interactive viewer end to end and print one JSON object.

    .venv/bin/python scripts/measure_viewer.py [--scene heart-fine] [--seconds 15]

Starts the app's server (no REST API) on the scene (default: 32 x 32 physics under a 64 x 64
display), holds a drag on an interior particle so that the physics runs every frame while
the heart beats, connects one headless Chromium page, and reports over ``--seconds``:
the server-side frame time (simulation thread: commands, playback, substeps, surface,
mesh update; median and max, ms), the achieved server frame rate, and the vertex updates
per second the headless (software-WebGL) browser actually drew.
"""

import argparse
import json
import time

import numpy as np

from tissue_app.rendering.chromium import headless_page, wait_for_scene_ready
from tissue_app.server import TissueServer
from tissue_tools.viewer_demo import measure_update_rate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="heart-fine")
    ap.add_argument("--seconds", type=float, default=15.0)
    args = ap.parse_args()
    srv = TissueServer(args.scene, port=8190).start()
    try:
        def grab(sim) -> None:
            k = (sim.shape[0] // 2) * sim.shape[1] + sim.shape[1] // 2
            p = sim.state.x[k]
            sim.begin_drag("measure", p, target=p + np.array([0.0, 0.0, 1.5]))

        srv.loop.call(grab)
        with headless_page(srv.login_url(), 800, 600) as page:
            wait_for_scene_ready(page, 60)
            time.sleep(2.0)
            srv.loop._frame_times.clear()  # measure only the window below
            rate = measure_update_rate(page, args.seconds)
            stats = srv.loop.stats()
            info = srv.loop.latest()
        sim = srv.loop.simulation
        print(json.dumps({
            "scene": args.scene, "physics_lattice": list(sim.shape),
            "display_resolution": sim.scene.geometry.resolution,
            "substeps": sim.scene.physics.substeps, "integrator": sim.scene.physics.integrator,
            "backend": getattr(sim.integrator, "backend", "numpy"),
            "physics_active": info.physics_active,
            "server_frame_ms_median": stats["frame_ms_median"],
            "server_frame_ms_max": stats["frame_ms_max"], "server_fps": stats["fps"],
            "viewer_update_ms": srv.viewer.last_update_ms,
            "browser": rate,
        }, indent=1))
    finally:
        srv.stop()


if __name__ == "__main__":
    main()
