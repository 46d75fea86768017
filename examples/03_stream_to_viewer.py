"""03 - streaming a surface to a viewer: the beating heart patch in the browser, no REST, no GUI.

The library computes each frame (`Simulation.advance`); the product's viewer
(`tissue_app.viewer.mesh.TissueViewer`, needs `pip install 'tissue-sim[app]'`) sends the
texture and UVs once and then only the vertex positions, (R*R, 3) float32.
Open the printed URL; Ctrl-C stops.

    python examples/03_stream_to_viewer.py [--seconds 30] [--port 8090]
"""

import argparse
import time

from tissue.simulation import build_simulation
from tissue.texture import load_texture
from tissue_app.viewer.mesh import TissueViewer
from tissue_app.viewer.viser_server import create_server, server_url


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--port", type=int, default=8090)
    args = parser.parse_args(argv)

    sim = build_simulation("heart")
    server = create_server("127.0.0.1", args.port)  # loopback only
    info = sim.frame_info()
    viewer = TissueViewer(server, sim.display.faces, sim.display.uv, load_texture(), info.vertices)
    viewer.set_view("front")
    print(f"viewer: {server_url(server)}", flush=True)
    frames, t_end, period = 0, time.monotonic() + args.seconds, 1.0 / 60.0
    try:
        while time.monotonic() < t_end:
            t0 = time.monotonic()
            viewer.update(sim.advance(period).vertices)  # physics + surface, then stream
            frames += 1
            time.sleep(max(0.0, period - (time.monotonic() - t0)))
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    print(f"streamed {frames} frames", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
