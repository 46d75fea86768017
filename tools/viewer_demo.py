"""The viewer demo: a wavy textured grid streamed into a :class:`tissue_app.viewer.mesh.TissueViewer`.

``python -m tissue_tools.viewer_demo [--host H] [--port P] [--resolution R] [--fps F]
[--seconds S] [--measure-browser S]`` streams :func:`grid_surface` at ``--fps`` (no physics);
``--measure-browser S`` connects a headless Chromium and counts the vertex updates it draws
(:func:`measure_update_rate`, also used by scripts/measure_viewer.py and the browser tests).
The browser tests use the same pieces as fixtures (:func:`grid_surface`, :func:`grid_topology`,
:func:`procedural_texture`, :func:`demo_texture`, :class:`DemoStreamer`).

Units: the grid spans ``size`` (default 10) in x and y; vertices (R*R, 3) float64, row-major
(u index slow); faces (2 (R-1)^2, 3) int32; uv (R*R, 2) float64; textures (H, W, 3) uint8.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np
import viser

from tissue_app.rendering.chromium import DEFAULT_MESH_NAME
from tissue_app.viewer.mesh import TissueViewer
from tissue_app.viewer.texture_carrier import STATIC_DIR
from tissue_app.viewer.viser_server import create_server, server_url

log = logging.getLogger(__name__)


def grid_surface(resolution: int = 64, t: float = 0.0, *, size: float = 10.0) -> np.ndarray:
    """A wavy grid for demos and browser tests: vertices (R*R, 3) float64.

    Row-major (u index slow), x = size * (u - 0.5), y = size * (v - 0.5),
    z = 0.06 size [sin(2 pi (u + 0.6 t)) + cos(2 pi (1.5 v - 0.4 t))] in the
    units of ``size``; ``t`` in seconds.
    """
    r = int(resolution)
    u, v = np.meshgrid(np.linspace(0.0, 1.0, r), np.linspace(0.0, 1.0, r), indexing="ij")
    z = 0.06 * size * (
        np.sin(2 * np.pi * (u + 0.6 * t)) + np.cos(2 * np.pi * (1.5 * v - 0.4 * t))
    )
    return np.stack([size * (u - 0.5), size * (v - 0.5), z], axis=-1).reshape(-1, 3)


def grid_topology(resolution: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Faces (2 (R-1)^2, 3) int32 and uv (R*R, 2) float64 of :func:`grid_surface`.

    Winding gives normal = dS/du x dS/dv (+z for the flat grid); uv = (u, v).
    """
    r = int(resolution)
    i, j = np.meshgrid(np.arange(r - 1), np.arange(r - 1), indexing="ij")
    a = (i * r + j).ravel()
    b, c, d = a + r, a + r + 1, a + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
    u, v = np.meshgrid(np.linspace(0.0, 1.0, r), np.linspace(0.0, 1.0, r), indexing="ij")
    return faces, np.stack([u.ravel(), v.ravel()], axis=1)


def procedural_texture(size: int = 512) -> np.ndarray:
    """A reddish tissue-like texture, (size, size, 3) uint8 (deterministic).

    Muscle-fibre stripes, a coarse 8 x 8 light/dark checker (shows the
    orientation) and a yellow-ish marker in the top-left corner.
    """
    y, x = np.mgrid[0:size, 0:size] / size
    fibres = 0.5 + 0.5 * np.sin(2 * np.pi * (14 * x + 3 * np.sin(2 * np.pi * y)))
    checker = ((np.floor(8 * x) + np.floor(8 * y)) % 2).astype(np.float64)
    r = 150 + 60 * fibres + 25 * checker
    g = 35 + 30 * fibres * (1 - checker) + 10 * checker
    b = 45 + 25 * fibres
    img = np.stack([r, g, b], axis=-1)
    img[: size // 8, : size // 8] = (240, 200, 60)
    return np.clip(img, 0, 255).astype(np.uint8)


def demo_texture() -> np.ndarray:
    """static/tissue_texture.png when present and readable, else :func:`procedural_texture`."""
    path = STATIC_DIR / "tissue_texture.png"
    if path.exists():
        try:
            from PIL import Image

            with Image.open(path) as im:
                return np.asarray(im.convert("RGB"), dtype=np.uint8)
        except Exception:
            log.warning("could not read %s, using a procedural texture", path)
    return procedural_texture()


class DemoStreamer:
    """Streams :func:`grid_surface` into a :class:`TissueViewer` at ``fps`` on a thread.

    ``start()`` / ``stop()``, ``pause()`` / ``resume()`` (the last frame stays
    on screen); ``frames`` counts frames sent, ``update_ms`` collects
    server-side ``update()`` times (ms), ``last_vertices`` is the last frame
    sent, (V, 3) float64.
    """

    def __init__(self, viewer: TissueViewer, resolution: int = 64, fps: float = 60.0) -> None:
        self.viewer = viewer
        self.resolution = int(resolution)
        self.fps = float(fps)
        self.frames = 0
        self.update_ms: list[float] = []
        self.last_vertices: np.ndarray | None = None
        self._stop = threading.Event()
        self._running = threading.Event()
        self._running.set()
        self._idle = threading.Event()
        self._thread: threading.Thread | None = None

    def pause(self, timeout: float = 2.0) -> None:
        """Stop sending frames; returns once the streaming thread is idle."""
        self._idle.clear()
        self._running.clear()
        self._idle.wait(timeout)

    def resume(self) -> None:
        """Continue streaming after :meth:`pause`."""
        self._running.set()

    def start(self) -> DemoStreamer:
        self._thread = threading.Thread(target=self._run, name="demo-streamer", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._running.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        period = 1.0 / self.fps
        t_start = time.perf_counter()
        next_t = t_start
        while not self._stop.is_set():
            if not self._running.is_set():
                self._idle.set()
                self._running.wait()
                next_t = time.perf_counter()
                continue
            now = time.perf_counter()
            verts = grid_surface(self.resolution, now - t_start)
            t0 = time.perf_counter()
            self.viewer.update(verts)
            self.last_vertices = verts
            self.update_ms.append((time.perf_counter() - t0) * 1000.0)
            if len(self.update_ms) > 10000:
                del self.update_ms[:5000]
            self.frames += 1
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.perf_counter()


def demo_surface(
    server: viser.ViserServer | None = None,
    *,
    resolution: int = 64,
    fps: float = 60.0,
    texture: np.ndarray | None = None,
) -> tuple[viser.ViserServer, TissueViewer, DemoStreamer]:
    """Start a wavy textured grid streaming at ``fps``; returns (server, viewer, streamer).

    Creates a server on 127.0.0.1:8080 (or the next free port) unless one is
    given. Drags print to the log and show an arrow from hit to pointer.
    """
    if server is None:
        server = create_server()
    faces, uv = grid_topology(resolution)
    viewer = TissueViewer(
        server, faces, uv, demo_texture() if texture is None else texture,
        grid_surface(resolution, 0.0),
    )

    def on_drag(client_id: int, phase: str, hit: np.ndarray, pointer: np.ndarray) -> None:
        log.info("drag client=%s %s hit=%s pointer=%s", client_id, phase, hit, pointer)
        if phase == "end":
            viewer.overlays.hide_force_arrow()
        else:
            viewer.overlays.show_force_arrow(hit, pointer)

    viewer.set_drag_callback(on_drag)
    viewer.set_view("front")
    streamer = DemoStreamer(viewer, resolution, fps).start()
    return server, viewer, streamer


_RATE_JS = """
async (args) => {
  const K = window.__tissueTexture;
  const s = K && K.stats[args.name];
  const info = window.__viserTestpoints && window.__viserTestpoints.rendererInfo;
  if (!s || !info) return null;
  const u0 = s.updates, f0 = info.render.frame, t0 = performance.now();
  await new Promise((r) => setTimeout(r, args.ms));
  const dt = (performance.now() - t0) / 1000.0;
  return {seconds: dt, updates: s.updates - u0, frames: info.render.frame - f0,
          updates_per_s: (s.updates - u0) / dt, frames_per_s: (info.render.frame - f0) / dt};
}
"""


def measure_update_rate(
    page, seconds: float = 5.0, mesh_name: str = DEFAULT_MESH_NAME
) -> dict | None:
    """Streamed vertex updates actually drawn by the page, per second.

    Counts changes of the mesh's position-attribute version seen right before
    each draw (hook installed by ``static/viewer_texture.js``), over
    ``seconds`` of wall time. Returns ``{"seconds", "updates", "frames",
    "updates_per_s", "frames_per_s"}`` or None when the keeper is absent.
    """
    return page.evaluate(_RATE_JS, {"name": mesh_name, "ms": float(seconds) * 1000.0})


def main(argv: list[str] | None = None) -> int:
    """``python -m tissue_tools.viewer_demo [--host H] [--port P] [--resolution R] [--seconds S]``."""
    parser = argparse.ArgumentParser(prog="python -m tissue_tools.viewer_demo",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--fps", type=float, default=60.0)
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after S s (0: run until Ctrl-C)")
    parser.add_argument(
        "--measure-browser", type=float, default=0.0, metavar="S",
        help="connect a headless Chromium and count vertex updates it draws over S s",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    server = create_server(args.host, args.port)
    _, viewer, streamer = demo_surface(server, resolution=args.resolution, fps=args.fps)
    print(f"viewer: {server_url(server)}", flush=True)
    try:
        if args.measure_browser > 0:
            from tissue_app.rendering.chromium import headless_page, wait_for_scene_ready

            with headless_page(server_url(server)) as page:
                ready = wait_for_scene_ready(page, 60.0)
                rate = measure_update_rate(page, args.measure_browser)
            print(f"headless browser: scene ready after {ready:.1f} s; {rate}", flush=True)
        elif args.seconds > 0:
            time.sleep(args.seconds)
        else:
            while True:
                time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        streamer.stop()
        ms = np.array(streamer.update_ms or [0.0])
        print(
            f"frames sent: {streamer.frames}, update() median {np.median(ms):.3f} ms, "
            f"p95 {np.percentile(ms, 95):.3f} ms, rejected {viewer.n_rejected}",
            flush=True,
        )
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
